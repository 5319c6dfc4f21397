"""Stage 3, align: rigidly register each expression scan to the neutral.

Every expression is brought into the **head frame** (the neutral's frame, in
millimetres) by a rigid motion estimated on the part of the face that does not
deform (paper, section 3: "we perform the rigid alignment only at the forehead
regions of each face"):

1. **Initialisation** from the rigid landmarks (:data:`RIGID_LANDMARKS`) by a
   weighted Kabsch fit, dropping up to two landmarks that disagree grossly
   with the others (a mis-detected nose tip must not spoil the start).
2. **Refinement** by point-to-plane ICP restricted to the upper face
   (:func:`upper_face_mask`: forehead above the brows, temples, glabella and
   nose bridge) with a Cauchy robust kernel (iteratively reweighted least squares, scale
   from the median absolute residual) so the parts of the upper face that do
   move (raised brows, forehead wrinkles, hair) are down-weighted instead of
   pulling the fit.  Correspondences come from a k-d tree on the neutral's
   full-resolution upper face, with the neutral's mesh normals; the
   expression is voxel-downsampled (1.4 mm) for speed.
3. **Checks**: the scan is refused with a :class:`~scanrig.errors.StageError`
   naming it when the result is clearly wrong: too few rigid landmarks, too
   little upper face scanned (:data:`MIN_COVERAGE`), too little of it lying
   on the neutral's after ICP (inlier fraction), the residual too large, or
   the rigid landmarks disagreeing with the neutral's after ICP.
4. **Correction after stage 5** (:func:`scanrig.align_refine.refine_with_correspondence`): the
   forehead is nearly a sphere, so point-to-plane ICP cannot see rotations
   about its centre, and a scan's slowly varying depth error drags it along
   them (~1 deg, ~1 mm).  The texture correspondence pins every skin point
   in all directions; a robust fit of the neutral/expression point pairs
   over the upper face, nose, cheekbones, temples and sides of the head (the
   redescending kernel keeps whichever part moved rigidly: the skull-fixed
   temples when an expression moves both the brows and the mid face) gives the corrective motion,
   applied to the warped maps (:func:`scanrig.align_refine.transform_maps`).

Why not ``small_gicp.align``?  Its Python binding exposes no robust kernel and
its PLANE_ICP stops early at the default rotation epsilon (see the toolchain
note).  The ICP here is a ~40-line Gauss-Newton loop around small_gicp's k-d
tree (:class:`PointTree`); it converges in 5-20 iterations (to ~0.005 deg on exact,
differently-meshed data) and is fast enough (see :func:`align_to_neutral`).

Frames: all inputs are in millimetres.  ``vertices_mm`` / ``landmarks_mm``
of the expression are in its own (scaled) scan frame, the neutral's in the
head frame; :attr:`Alignment.matrix` maps the former to the latter.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core import (
    EYE_CORNERS,
    INNER_EYE_CORNERS,
    LEFT_EYE,
    MOUTH_AND_CHIN,
    OUTER_EYE_CORNERS,
    RIGHT_EYE,
    StageError,
    lazy_kernels,
    rigid_from_points,
    rotation_from_vector,
    transform_points,
    vertex_normals,
)
from ..landmarks import landmark_outliers

#: Landmarks used to initialise the alignment (iBUG 68-point indices).
#:
#: * 36, 39, 42, 45 -- the eye corners (canthi): tied to the orbital bone by
#:   the canthal tendons, they barely move with expressions (a hard squint
#:   moves the outer ones by a millimetre or two) and they span the face's
#:   width, which fixes yaw and roll.
#: * 27, 28, 29 -- the nose bridge, on the nasal bones and upper cartilage:
#:   rigid.
#: * 30 -- the nose tip: its cartilage moves slightly in a sneer or a wide
#:   mouth stretch, but it is the only rigid-ish point well below and in front
#:   of the eye line, so it is what constrains pitch (the eye corners and the
#:   upper bridge are nearly on one line); it gets half weight
#:   (:data:`RIGID_WEIGHTS`).
#:
#: Not used: brows (raised and frowned), eyelids (blink), jaw line and mouth
#: (move with the jaw), nostrils (flare).
RIGID_LANDMARKS: tuple[int, ...] = (27, 28, 29, 30, 36, 39, 42, 45)
#: Kabsch weights of :data:`RIGID_LANDMARKS`, same order.
RIGID_WEIGHTS: tuple[float, ...] = (1.0, 1.0, 1.0, 0.5, 1.0, 1.0, 1.0, 1.0)

#: A correspondence farther than this (point to point) after ICP is not an
#: inlier: it is a part of the upper face that moved, or no overlap.
INLIER_DISTANCE_MM = 4.0
#: Refuse a scan when less than this fraction of its upper face has an inlier.
MIN_INLIER_FRACTION = 0.5
#: Refuse a scan when its rigid landmarks (outliers left out) are farther than this (RMS) from
#: the neutral's after an alignment the geometry is not sure of: the landmarks or the geometry are
#: wrong.  Landmarks are evidence, not the judge: a confident alignment stands (below).
MAX_LANDMARK_RMS_MM = 10.0
#: An ICP alignment with at least this inlier fraction and at most this residual is confident: the
#: forehead and nose bridge lie on the neutral's to a fraction of a millimetre, which wrong
#: landmarks cannot fake.
CONFIDENT_INLIER_FRACTION = 0.7
CONFIDENT_RESIDUAL_MM = 1.0
#: Fewer upper-face points than this (after downsampling) is not a face scan
#: we can align.
MIN_UPPER_FACE_POINTS = 150

#: Refuse a scan whose upper-face region holds less than this fraction of the
#: neutral's (same voxel sampling): too little of the forehead to trust.
MIN_COVERAGE = 0.5
#: Voxel size (mm) of the expression's upper-face samples for ICP.
SOURCE_VOXEL_MM = 1.4
#: Voxel size (mm) at which the upper face's coverage is compared with the neutral's: coarser than
#: any scanner's point spacing (a Kinect v1 scan samples the face every ~1.8 mm, a map every ~0.3),
#: so the count measures area, not sampling density.
COVERAGE_VOXEL_MM = 4.0
#: Extra margin (mm) around the neutral's upper-face region used as the ICP
#: target, so the expression's region (from its own, noisy landmarks) always
#: finds surface under it.
TARGET_MARGIN_MM = 10.0
#: Voxel size (mm) of the neutral's samples when it is given as a point cloud
#: (``neutral_faces=None``, e.g. its position map): normals then come from PCA.
TARGET_CLOUD_VOXEL_MM = 1.0
#: ICP iterations allowed at the final correspondence distance.
FINAL_ITERATIONS = 15
#: Smoothing passes of the mesh normals used by ICP (see :func:`vertex_normals`):
#: accuracy is the same with 0, but on noisy scans (0.3 mm) the ICP converges
#: in ~15 iterations instead of dithering for 40-60.
NORMAL_SMOOTHING = 2


@dataclass
class Alignment:
    """Rigid alignment of one expression scan to the neutral.

    Attributes
    ----------
    matrix : (4, 4) float64
        Expression head-mm coordinates -> neutral head frame (rotation and
        translation only, ``det = +1``).  Apply with :func:`apply`.
    residual_mm : float
        RMS point-to-plane distance of the upper-face inliers after ICP.
    landmark_rms_mm : float
        RMS distance between the expression's rigid landmarks (aligned, outliers
        left out) and the neutral's.
    inlier_fraction : float
        Fraction of the expression's upper-face samples that lie on the
        neutral's surface (within :data:`INLIER_DISTANCE_MM`).
    iterations : int
        ICP iterations run.
    landmark_outliers : (68,) bool
        The expression's landmarks that disagree with the others once aligned
        (:func:`scanrig.landmarks.landmark_outliers`): later stages leave them out.
    """

    matrix: np.ndarray
    residual_mm: float
    landmark_rms_mm: float
    inlier_fraction: float
    iterations: int
    landmark_outliers: np.ndarray = field(default_factory=lambda: np.zeros(68, dtype=bool))

    def to_dict(self) -> dict:
        """JSON-able form (for rig.json and the cache)."""
        return {"matrix": np.asarray(self.matrix, dtype=float).tolist(), "residual_mm": float(self.residual_mm),
                "landmark_rms_mm": float(self.landmark_rms_mm), "inlier_fraction": float(self.inlier_fraction),
                "iterations": int(self.iterations),
                "landmark_outliers": np.flatnonzero(self.landmark_outliers).tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> Alignment:
        return cls(matrix=np.asarray(d["matrix"], dtype=np.float64).reshape(4, 4),
                   residual_mm=float(d["residual_mm"]), landmark_rms_mm=float(d["landmark_rms_mm"]),
                   inlier_fraction=float(d["inlier_fraction"]), iterations=int(d["iterations"]),
                   landmark_outliers=np.isin(np.arange(68), d.get("landmark_outliers", [])))


# --------------------------------------------------------------------------- landmark frame and masks

def _valid(landmarks: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    lm = np.asarray(landmarks, dtype=np.float64).reshape(68, 3)
    ok = np.isfinite(lm).all(axis=1)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool).reshape(68)
    return ok


def _mean_of(lm: np.ndarray, ok: np.ndarray, idx) -> np.ndarray | None:
    idx = [i for i in idx if ok[i]]
    return lm[idx].mean(axis=0) if idx else None


def landmark_frame(landmarks: np.ndarray, valid: np.ndarray | None, *, upper=RIGHT_EYE + LEFT_EYE,
                   lower=MOUTH_AND_CHIN, eyes=(RIGHT_EYE, LEFT_EYE),
                   priority: str = "left") -> tuple[np.ndarray, np.ndarray, float]:
    """A face-aligned frame from 68 landmarks.

    Returns ``(origin, rotation, scale)``: ``origin`` (3,) the midpoint of the
    two eye centres (the means of the ``eyes`` landmark groups, right then left); ``rotation`` (3, 3) whose columns are ``x`` towards the
    subject's left (right eye -> left eye), ``y`` up (from the mean of the
    ``lower`` landmarks to the mean of the ``upper`` ones), ``z = x cross y``
    out of the face; ``scale`` the outer eye-corner distance (36-45, about
    90 mm on an adult; estimated from the eye centres when a corner is missing).

    ``priority="left"`` keeps ``x`` exactly along the eye line and
    orthogonalises ``y``; ``priority="up"`` keeps ``y`` exactly and
    orthogonalises ``x``.

    Raises
    ------
    ValueError
        An eye or every ``upper``/``lower`` landmark is missing, or the
        landmarks are degenerate (eye line parallel to the up direction).
    """
    lm = np.asarray(landmarks, dtype=np.float64).reshape(68, 3)
    ok = _valid(lm, valid)
    re = _mean_of(lm, ok, eyes[0])
    le = _mean_of(lm, ok, eyes[1])
    if re is None or le is None:
        raise ValueError(f"both eyes' landmarks are needed ({list(eyes[0])} and {list(eyes[1])})")
    top = _mean_of(lm, ok, upper)
    bottom = _mean_of(lm, ok, lower)
    if top is None or bottom is None:
        raise ValueError("landmarks above and below the nose are needed to find the face's up direction")
    left = le - re
    up = top - bottom
    ln, un = np.linalg.norm(left), np.linalg.norm(up)
    if ln < 1e-9 or un < 1e-9:
        raise ValueError("degenerate landmarks (coincident eyes, or no vertical extent)")
    left, up = left / ln, up / un
    if abs(left @ up) > 0.7:
        raise ValueError("degenerate landmarks (the eye line is nearly parallel to the face's up direction)")
    z = np.cross(left, up)
    z /= np.linalg.norm(z)
    if priority == "up":
        y = up
        x = np.cross(y, z)
    else:
        x = left
        y = np.cross(z, x)
    rot = np.stack([x / np.linalg.norm(x), y / np.linalg.norm(y), z], axis=1)
    if ok[36] and ok[45]:
        scale = float(np.linalg.norm(lm[45] - lm[36]))
    else:
        scale = 1.45 * ln  # outer canthal width is ~1.45x the eye-centre distance
    return (re + le) / 2.0, rot, scale


def upper_face_mask(vertices: np.ndarray, landmarks: np.ndarray, valid: np.ndarray | None, *,
                    margin_mm: float = 0.0) -> np.ndarray:
    """(N,) bool: vertices of the upper face, which does not deform with expressions.

    The region is defined from the rigid landmarks only (eye corners, nose),
    so it is the same patch of skin in every expression, in the face frame of
    :func:`landmark_frame` with ``s`` the outer eye-corner distance (~90 mm)
    and heights ``v`` measured from the eye corners:

    * forehead band, from just above the brows to about the hairline:
      ``0.3 s <= v <= 0.85 s`` (~27 to ~75 mm above the eye corners),
      ``|u| <= 0.75 s`` (into the temples, whose sideways normals pin the
      left-right translation), and in front of ``0.35 s`` behind the outer
      eye corners (excludes the back of a full-head scan);
    * nose strip (glabella between the brows, nose bridge, upper nose):
      ``|u| <= 0.15 s``, from just above the nose tip up to the forehead band,
      in front of the inner eye corners.

    Eyes, eyelids, the brows themselves (they rise and fall by 5-10 mm:
    including them biased the fit by ~0.3 mm per 4 mm of brow raise in the
    tests, against ~0.2 mm without), cheeks, nostrils, mouth and jaw are
    excluded; what moves inside the region anyway (forehead wrinkles, hair)
    is the robust kernel's job.
    ``margin_mm`` grows every bound (the ICP target is the neutral's region
    grown by :data:`TARGET_MARGIN_MM`).

    Raises
    ------
    ValueError
        When the landmarks needed (both eyes, some below the nose) are missing.
    """
    p, q, ok, s, v_eye, w_outer, w_inner = face_coordinates(vertices, landmarks, valid)
    if ok[30]:
        v_tip = q[30, 1] + 0.05 * s
    elif ok[29]:
        v_tip = q[29, 1]
    else:
        v_tip = v_eye - 0.3 * s
    m = float(margin_mm)
    u, v, w = p[:, 0], p[:, 1], p[:, 2]
    v_band = v_eye + 0.3 * s
    forehead = ((v >= v_band - m) & (v <= v_eye + 0.85 * s + m) & (np.abs(u) <= 0.75 * s + m)
                & (w >= w_outer - 0.35 * s - m))
    nose = ((np.abs(u) <= 0.15 * s + m) & (v >= v_tip - m) & (v <= v_band + m)
            & (w >= w_inner - 0.02 * s - m))
    return forehead | nose


def face_coordinates(vertices: np.ndarray, landmarks: np.ndarray, valid: np.ndarray | None):
    """Points in the landmarks' face frame, and the eye levels face masks are cut at.

    Returns
    -------
    p : (N, 3) float64
        ``vertices`` as ``(u, v, w)`` in :func:`landmark_frame` (``u`` to the
        subject's left, ``v`` up, ``w`` out of the face), mm.
    q : (68, 3) float64
        The landmarks in the same frame.
    ok : (68,) bool
        Usable landmarks.
    s : float
        Face scale (outer eye-corner distance), mm.
    v_eye : float
        Height of the eye corners.
    w_outer, w_inner : float
        Depth of the outer (front-most of them) and inner (mean) eye corners.
    """
    lm = np.asarray(landmarks, dtype=np.float64).reshape(68, 3)
    ok = _valid(lm, valid)
    origin, rot, s = landmark_frame(lm, ok)
    # einsum, not matmul: (N, 3) @ (3, 3) goes through a threaded BLAS, ~40x slower on a busy machine
    p = np.einsum("ij,jk->ik", np.asarray(vertices, dtype=np.float64) - origin, rot)
    q = (lm - origin) @ rot
    corners = [i for i in EYE_CORNERS if ok[i]] or [i for i in RIGHT_EYE + LEFT_EYE if ok[i]]
    v_eye = q[corners, 1].mean()
    outer = [i for i in OUTER_EYE_CORNERS if ok[i]] or corners
    inner = [i for i in INNER_EYE_CORNERS if ok[i]] or corners
    return p, q, ok, s, v_eye, q[outer, 2].min(), q[inner, 2].mean()


def _voxel_representatives(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point per occupied voxel (the first), as a sorted array."""
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, first = np.unique(flat, return_index=True)
    return np.sort(first)


def _oriented_samples(vertices: np.ndarray, faces: np.ndarray | None, mask: np.ndarray, idx: np.ndarray,
                      cloud_voxel: float, origin: np.ndarray, forward: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ICP samples of a region and their outward unit normals, (M, 3) each.

    With ``faces``: the vertices ``idx`` and their mesh normals (of the faces touching ``mask``),
    turned outwards (towards ``forward``, out of the face) whatever the winding.  Without: voxel-
    averaged samples of the cloud ``vertices[idx]`` (``cloud_voxel`` mm) with PCA normals facing a
    point 400 mm in front of ``origin``.  Samples without a usable normal are dropped.
    """
    if faces is None:
        pts, nrm = _cloud_samples(vertices[idx], cloud_voxel, origin + 400.0 * forward)
    else:
        pts = vertices[idx]
        nrm = vertex_normals(vertices, faces, mask, smooth=NORMAL_SMOOTHING)[idx]
        if np.mean(nrm @ forward) < 0:
            nrm = -nrm
    keep = np.einsum("ij,ij->i", nrm, nrm) > 0.5
    return pts[keep], nrm[keep]


def _cloud_samples(points: np.ndarray, voxel: float, viewpoint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Voxel-averaged samples of a point cloud and PCA normals (small_gicp), turned towards ``viewpoint``.

    Used when a scan comes without faces (e.g. the neutral's position map as a
    cloud).  PCA normals have no sign: each is flipped to face a point in
    front of the face, which orients every surface a frontal view sees.
    """
    import small_gicp  # heavy: only for ICP

    cloud, _ = small_gicp.preprocess_points(np.ascontiguousarray(points, dtype=np.float64),
                                            downsampling_resolution=float(voxel), num_neighbors=12)
    pts = np.asarray(cloud.points())[:, :3].copy()
    nrm = np.asarray(cloud.normals())[:, :3].copy()
    flip = np.einsum("ij,ij->i", nrm, viewpoint - pts) < 0
    nrm[flip] = -nrm[flip]
    return pts, nrm


# --------------------------------------------------------------------------- ICP

class PointTree:
    """Nearest-neighbour queries on a fixed point set (mm), for the ICP.

    small_gicp's k-d tree answers the same nearest neighbours as scipy's ``cKDTree`` in about
    half the time (an 8,000-point expression sample against a 28,000-point neutral: 2.4 against
    4.5 ms a query), and the ICP is almost all queries.
    """

    def __init__(self, points: np.ndarray):
        import small_gicp  # heavy: only for ICP

        self._points = np.ascontiguousarray(points, dtype=np.float64)
        self.n = len(self._points)
        self._tree = small_gicp.KdTree(self._points, num_threads=1)

    def __getstate__(self):  # the native tree does not pickle (a build's stages go to Dask workers)
        return {"points": self._points}

    def __setstate__(self, state):
        self.__init__(state["points"])

    def nearest(self, points: np.ndarray, max_distance: float) -> tuple[np.ndarray, np.ndarray]:
        """``(distance, index)`` of each of ``points`` ((N, 3)) nearest point, each (N,): ``inf``
        and ``n`` (one past the last point) where it is farther than ``max_distance``, as scipy's
        ``cKDTree.query`` with ``distance_upper_bound``."""
        idx, sq = self._tree.batch_nearest_neighbor_search(np.ascontiguousarray(points, dtype=np.float64),
                                                           num_threads=1)
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        dist = np.sqrt(np.asarray(sq, dtype=np.float64).reshape(-1))
        far = (idx < 0) | ~(dist <= max_distance)
        dist[far] = np.inf
        idx[far] = self.n
        return dist, idx


@lazy_kernels
def _icp_kernels():
    """Compile (once per process, cached on disk by numba) one pass of :func:`_robust_plane_icp`.

    ``residuals``: each source point's point-to-plane residual against its nearest target and
    whether the pair is used (found within the search radius, normals agreeing);
    ``normal_equations``: the Cauchy weights and the 6x6 Gauss-Newton system about the weighted
    centre, accumulated without the (M, 6) Jacobian.  The numpy version spent ~2.5 ms a pass on
    8,000 points in small array operations.
    """
    import numba  # heavy: numba compiles on first use

    @numba.njit(cache=True, nogil=True)
    def residuals(p, src_n, tgt, tgt_n, idx, found, rot, res, use):
        n_use = 0
        for i in range(p.shape[0]):
            use[i] = False
            if not found[i]:
                continue
            j = idx[i]
            nx, ny, nz = tgt_n[j, 0], tgt_n[j, 1], tgt_n[j, 2]
            sx, sy, sz = src_n[i, 0], src_n[i, 1], src_n[i, 2]
            agree = ((rot[0, 0] * sx + rot[0, 1] * sy + rot[0, 2] * sz) * nx
                     + (rot[1, 0] * sx + rot[1, 1] * sy + rot[1, 2] * sz) * ny
                     + (rot[2, 0] * sx + rot[2, 1] * sy + rot[2, 2] * sz) * nz)
            if agree > 0.5:
                use[i] = True
                res[i] = nx * (p[i, 0] - tgt[j, 0]) + ny * (p[i, 1] - tgt[j, 1]) + nz * (p[i, 2] - tgt[j, 2])
                n_use += 1
        return n_use

    @numba.njit(cache=True, nogil=True)
    def normal_equations(p, tgt_n, idx, use, res, c, a, b, centre):
        wsum = 0.0
        centre[:] = 0.0
        weight = np.zeros(p.shape[0])
        for i in range(p.shape[0]):
            if use[i]:
                weight[i] = 1.0 / (1.0 + (res[i] / c) ** 2)
                wsum += weight[i]
                for k in range(3):
                    centre[k] += weight[i] * p[i, k]
        for k in range(3):
            centre[k] /= wsum
        a[:, :] = 0.0
        b[:] = 0.0
        jac = np.empty(6)
        for i in range(p.shape[0]):
            if not use[i]:
                continue
            w = weight[i]
            j = idx[i]
            nx, ny, nz = tgt_n[j, 0], tgt_n[j, 1], tgt_n[j, 2]
            x0, x1, x2 = p[i, 0] - centre[0], p[i, 1] - centre[1], p[i, 2] - centre[2]
            jac[0] = x1 * nz - x2 * ny
            jac[1] = x2 * nx - x0 * nz
            jac[2] = x0 * ny - x1 * nx
            jac[3], jac[4], jac[5] = nx, ny, nz
            for r in range(6):
                wr = w * jac[r]
                b[r] -= wr * res[i]
                for col in range(r, 6):
                    a[r, col] += wr * jac[col]
        for r in range(6):
            for col in range(r):
                a[r, col] = a[col, r]

    return residuals, normal_equations


def _robust_plane_icp(src, src_n, tgt, tgt_n, tree, init, *, d_start, d_end, max_iterations=60):
    """Point-to-plane ICP with a Cauchy kernel (IRLS).  Returns (matrix, iterations)."""
    residuals, normal_equations = _icp_kernels()
    src = np.ascontiguousarray(src, dtype=np.float64)
    src_n = np.ascontiguousarray(src_n, dtype=np.float64)
    tgt = np.ascontiguousarray(tgt, dtype=np.float64)
    tgt_n = np.ascontiguousarray(tgt_n, dtype=np.float64)
    r_mat = init[:3, :3].copy()
    t_vec = init[:3, 3].copy()
    res = np.empty(len(src))
    use = np.empty(len(src), dtype=np.bool_)
    a, b, centre = np.empty((6, 6)), np.empty(6), np.empty(3)
    d_max = d_start
    it = final = 0
    for it in range(1, max_iterations + 1):
        p = np.ascontiguousarray(src @ r_mat.T + t_vec)
        dist, idx = tree.nearest(p, d_max)
        found = np.isfinite(dist)
        if found.sum() < 12:
            break
        if residuals(p, src_n, tgt, tgt_n, idx, found, r_mat, res, use) < 12:
            break
        sigma = max(1.4826 * float(np.median(np.abs(res[use]))), 0.05)
        normal_equations(p, tgt_n, idx, use, res, 2.385 * sigma, a, b, centre)
        a[np.diag_indices(6)] += 1e-9 * np.trace(a)
        x = np.linalg.solve(a, b)
        dr = rotation_from_vector(x[:3])
        # p' = dR (p - c) + c + tau
        r_mat = dr @ r_mat
        t_vec = dr @ (t_vec - centre) + centre + x[3:]
        small = np.linalg.norm(x[:3]) < 1e-5 and np.linalg.norm(x[3:]) < 1e-3
        if d_max <= d_end:
            final += 1
            # converged; or, on noisy data, dithering between correspondence sets (steps ~1e-4 rad)
            if small or final >= FINAL_ITERATIONS:
                break
        d_max = max(d_end, (0.5 if small else 0.85) * d_max)
    u, _, vt = np.linalg.svd(r_mat)  # re-orthonormalise
    r_mat = u @ vt
    m = np.eye(4)
    m[:3, :3] = r_mat
    m[:3, 3] = t_vec
    return m, it


def _landmark_init(lm_src, ok_src, lm_dst, ok_dst):
    """Kabsch on the rigid landmarks valid in both, dropping up to two gross outliers."""
    idx = [i for i in RIGID_LANDMARKS if ok_src[i] and ok_dst[i]]
    wmap = dict(zip(RIGID_LANDMARKS, RIGID_WEIGHTS))
    if len(idx) < 3:
        raise ValueError(f"only {len(idx)} of the rigid landmarks {list(RIGID_LANDMARKS)} are valid in both "
                         "this scan and the neutral (need 3)")
    used = list(idx)
    for _ in range(3):
        m = rigid_from_points(lm_src[used], lm_dst[used], [wmap[i] for i in used])
        err = np.linalg.norm(transform_points(m, lm_src[used]) - lm_dst[used], axis=1)
        rms = float(np.sqrt(np.mean(err ** 2)))
        if len(used) <= 4 or rms < 3.0:
            break
        worst = int(np.argmax(err))
        if err[worst] < 2.5 * np.median(err) or err[worst] < 5.0:
            break
        used.pop(worst)
    return m, rms, idx


@dataclass(eq=False)
class NeutralReference:
    """The neutral's side of the alignment, prepared once by :func:`prepare_neutral`.

    Attributes
    ----------
    landmarks : (68, 3) float64
        The neutral's landmarks (head frame, mm; NaN where invalid).
    valid : (68,) bool
    points, normals : (M, 3) float64
        ICP target: the neutral's upper face grown by :data:`TARGET_MARGIN_MM`
        (mesh vertices, or voxel-averaged cloud samples), outward unit normals.
    tree : PointTree
        On ``points``.
    n_reference : int
        Number of :data:`COVERAGE_VOXEL_MM` voxels of the neutral's upper-face
        region (the coverage an expression is compared with).
    """

    landmarks: np.ndarray
    valid: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    tree: PointTree
    n_reference: int


def prepare_neutral(vertices_mm: np.ndarray, faces: np.ndarray | None, landmarks_mm: np.ndarray,
                    valid: np.ndarray | None, *, path: str | Path | None = None) -> NeutralReference:
    """Prepare the neutral's upper face once for :func:`align_to_neutral` (``reference=``).

    ``faces`` may be ``None`` for a point cloud (e.g. ``maps.position[maps.valid]``
    of the neutral's unwrap): samples are then voxel-averaged
    (:data:`TARGET_CLOUD_VOXEL_MM`) with PCA normals.

    Raises
    ------
    StageError
        Naming ``path`` when the neutral's landmarks cannot place the region
        or its upper face holds fewer than :data:`MIN_UPPER_FACE_POINTS` samples.
    """

    v = np.asarray(vertices_mm, dtype=np.float64).reshape(-1, 3)
    lm = np.asarray(landmarks_mm, dtype=np.float64).reshape(68, 3)
    ok = _valid(lm, valid)
    try:
        mask = upper_face_mask(v, lm, ok, margin_mm=TARGET_MARGIN_MM)
        origin, rot, _ = landmark_frame(lm, ok)
    except ValueError as exc:
        raise StageError(path, f"cannot place the upper-face region: {exc}") from None
    idx = np.flatnonzero(mask)
    core = idx[upper_face_mask(v[idx], lm, ok)] if len(idx) else idx
    n_samples = len(_voxel_representatives(v[core], SOURCE_VOXEL_MM)) if len(core) else 0
    n_ref = len(_voxel_representatives(v[core], COVERAGE_VOXEL_MM)) if len(core) else 0
    if n_samples < MIN_UPPER_FACE_POINTS:
        raise StageError(path, f"too little upper face ({n_samples} samples of {SOURCE_VOXEL_MM:g} mm, need "
                         f"{MIN_UPPER_FACE_POINTS}): the forehead and nose bridge must be scanned")
    pts, nrm = _oriented_samples(v, faces, mask, idx, TARGET_CLOUD_VOXEL_MM, origin, rot[:, 2])
    pts, nrm = np.ascontiguousarray(pts), np.ascontiguousarray(nrm)
    lm = lm.copy()
    lm[~ok] = np.nan
    return NeutralReference(landmarks=lm, valid=ok, points=pts, normals=nrm, tree=PointTree(pts), n_reference=n_ref)


def align_to_neutral(vertices_mm: np.ndarray, faces: np.ndarray | None, landmarks_mm: np.ndarray,
                     valid: np.ndarray, neutral_vertices_mm: np.ndarray, neutral_faces: np.ndarray | None,
                     neutral_landmarks_mm: np.ndarray, neutral_valid: np.ndarray, *,
                     path: str | Path | None = None, max_residual_mm: float = 3.0,
                     max_landmark_rms_mm: float = MAX_LANDMARK_RMS_MM,
                     min_inlier_fraction: float = MIN_INLIER_FRACTION,
                     reference: NeutralReference | None = None) -> Alignment:
    """Rigidly align an expression scan to the neutral on the upper face.

    Parameters
    ----------
    vertices_mm, faces, landmarks_mm, valid
        The expression: (N, 3) vertices and (68, 3) landmarks in millimetres
        (its own scan frame scaled to mm), (F, 3) triangles, (68,) validity.
    neutral_vertices_mm, neutral_faces, neutral_landmarks_mm, neutral_valid
        The neutral, in the head frame.  Either ``faces`` may be ``None``: the
        vertices are then a point cloud (e.g. the neutral's position map,
        ``maps.position[maps.valid]``), voxel-averaged, with PCA normals.
    path
        The expression's file, named by any error.
    max_residual_mm, max_landmark_rms_mm, min_inlier_fraction
        Refusal thresholds (see the module docstring).
    reference
        The neutral's side prepared once by :func:`prepare_neutral`; the
        ``neutral_*`` arguments are then ignored (pass ``None``).  Saves
        ~15 ms per expression for a 100k-vertex neutral mesh, ~100 ms for a
        1024x1024 position map given as a cloud.

    Returns
    -------
    Alignment
        ``matrix`` maps the expression's coordinates into the head frame.
        Aligning the neutral to itself gives the identity.

    Raises
    ------
    StageError
        Naming ``path``: too few rigid landmarks, no upper face to align on
        (or less than :data:`MIN_COVERAGE` of the neutral's), too little
        overlap with the neutral's upper face, residual above
        ``max_residual_mm``, or rigid landmarks (outliers left out) farther than
        ``max_landmark_rms_mm`` from the neutral's after an alignment that is not
        confident (:data:`CONFIDENT_INLIER_FRACTION`, :data:`CONFIDENT_RESIDUAL_MM`).

    Notes
    -----
    About 40-60 ms for two 100k-vertex scans on one core, ~25-35 ms with a
    prepared ``reference`` (``align_s`` in ``rig.json``'s per-expression
    timings, reported by ``make bench``).
    """
    v_src = np.asarray(vertices_mm, dtype=np.float64)
    lm_src = np.asarray(landmarks_mm, dtype=np.float64).reshape(68, 3)
    ok_src = _valid(lm_src, valid)

    def fail(problem: str):
        return StageError(path, f"cannot align this scan to the neutral: {problem}")

    if reference is None:
        try:
            reference = prepare_neutral(neutral_vertices_mm, neutral_faces, neutral_landmarks_mm, neutral_valid)
        except StageError as exc:
            raise fail(f"the neutral is unusable: {exc.problem}") from None
    ref = reference
    lm_dst, ok_dst = ref.landmarks, ref.valid
    try:
        init, init_rms, common = _landmark_init(lm_src, ok_src, lm_dst, ok_dst)
    except ValueError as exc:
        raise fail(str(exc)) from None
    try:
        src_mask = upper_face_mask(v_src, lm_src, ok_src)
        o_s, rot_s, _ = landmark_frame(lm_src, ok_src)
    except ValueError as exc:
        raise fail(f"cannot place the upper-face region: {exc}") from None
    src_all = np.flatnonzero(src_mask)
    if len(src_all) == 0:
        raise fail("no vertex in the upper-face region (forehead/nose bridge) from its landmarks; "
                   "check the landmarks and that the scan covers the forehead")
    sel = src_all[_voxel_representatives(v_src[src_all], SOURCE_VOXEL_MM)]
    if len(sel) < MIN_UPPER_FACE_POINTS:
        raise fail(f"too little upper face ({len(sel)} samples of {SOURCE_VOXEL_MM:g} mm, need "
                   f"{MIN_UPPER_FACE_POINTS}): the forehead and nose bridge must be scanned")
    coverage = len(_voxel_representatives(v_src[src_all], COVERAGE_VOXEL_MM)) / max(ref.n_reference, 1)
    if coverage < MIN_COVERAGE:
        raise fail(f"its upper face (forehead, nose bridge) covers only {coverage:.0%} of the "
                   f"area the neutral's does (need {MIN_COVERAGE:.0%}): the forehead is missing or hidden "
                   "(hair, a cap, a crop), or its landmarks are misplaced")
    if faces is None:
        src, n_src = _oriented_samples(v_src, None, src_mask, src_all, SOURCE_VOXEL_MM, o_s, rot_s[:, 2])
    else:
        src, n_src = _oriented_samples(v_src, faces, src_mask, sel, SOURCE_VOXEL_MM, o_s, rot_s[:, 2])
    tgt, n_dst, tree = ref.points, ref.normals, ref.tree

    d_start = float(np.clip(3.0 * init_rms, 10.0, 25.0))
    matrix, iterations = _robust_plane_icp(src, n_src, tgt, n_dst, tree, init, d_start=d_start, d_end=3.0)

    # quality figures
    p = transform_points(matrix, src)
    dist, idx = tree.nearest(p, INLIER_DISTANCE_MM)
    found = np.isfinite(dist)
    inl = np.zeros(len(p), dtype=bool)
    ii = idx[found]
    inl[found] = np.einsum("ij,ij->i", n_src[found] @ matrix[:3, :3].T, n_dst[ii]) > 0.5
    inlier_fraction = float(inl.mean())
    if inl.any():
        r = np.einsum("ij,ij->i", n_dst[idx[inl]], p[inl] - tgt[idx[inl]])
        residual = float(np.sqrt(np.mean(r ** 2)))
    else:
        residual = float("inf")
    outliers = landmark_outliers(transform_points(matrix, np.nan_to_num(lm_src)), lm_dst, ok_src & ok_dst,
                                 rigid=RIGID_LANDMARKS)
    kept = [i for i in common if not outliers[i]] or common
    err = np.linalg.norm(transform_points(matrix, lm_src[kept]) - lm_dst[kept], axis=1)
    landmark_rms = float(np.sqrt(np.mean(err ** 2)))
    confident = inlier_fraction >= CONFIDENT_INLIER_FRACTION and residual <= CONFIDENT_RESIDUAL_MM

    if inlier_fraction < min_inlier_fraction:
        raise fail(f"only {inlier_fraction:.0%} of its upper face (forehead, nose bridge) lies on the neutral's "
                   f"after ICP (need {min_inlier_fraction:.0%}): a different shape or subject, a wrong scale, "
                   "or wrong landmarks")
    if residual > max_residual_mm:
        raise fail(f"upper-face residual {residual:.2f} mm after ICP exceeds {max_residual_mm:g} mm: "
                   "the scan does not match the neutral's forehead (different subject or badly wrong landmarks?)")
    if landmark_rms > max_landmark_rms_mm and not confident:
        raise fail(f"its rigid landmarks (eye corners, nose bridge) are {landmark_rms:.1f} mm RMS from the "
                   f"neutral's after alignment (limit {max_landmark_rms_mm:g} mm): the landmarks are wrong, "
                   "or the alignment is")
    return Alignment(matrix=matrix, residual_mm=residual, landmark_rms_mm=landmark_rms,
                     inlier_fraction=inlier_fraction, iterations=int(iterations), landmark_outliers=outliers)
