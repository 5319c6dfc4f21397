"""Stage 3, second half: the rigid alignment refined by the dense correspondence.

Point-to-plane ICP on the upper face (:mod:`scanrig.align`) is blind along the surface: the
forehead is close to a sphere, so rotations about its centre (yaw, roll, and
a vertical slide) barely change the point-to-plane distances, and a depth
error of a few tenths of a millimetre that varies slowly over the face (a
fused scan's registration drift) drags the fit along them by ~1 deg / 1 mm.
After stage 5 every neutral pixel has its corresponding expression point
from the *texture* (`Correspondence.warped`), which fixes the motion in all
directions.  :func:`refine_with_correspondence` turns those pairs into a
corrective rigid motion; see its Notes for the noise model and the
robustness to skin that really slides (raised brows).  Which skin is rigid is
left to the data: the region (:func:`correspondence_regions`) spans the upper
face, the mid face and the skull-fixed temples and sides of the head
(:func:`skull_sides_mask`), and the redescending kernel settles on the largest
part of it that moved rigidly.

This runs after stage 5 (:mod:`scanrig.correspond`) because it needs its
output; :mod:`scanrig.align` holds the landmark + ICP half it corrects.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from ..core import lazy_kernels, rotation_angle_deg, rotation_from_vector
from .rigid import face_coordinates, upper_face_mask

#: Pixels whose flow confidence is below this are not used by :func:`refine_with_correspondence`.
REFINE_MIN_CONFIDENCE = 0.5
#: :func:`refine_with_correspondence` uses a regular subsample of about this many pixels.
REFINE_MAX_POINTS = 6000
#: Weight of a pair's two across-ray residual components relative to its along-ray (depth) one.
#: The texture pins a point across the ray to ~0.1-0.5 mm (flow noise); a fused scan's depth
#: drifts by a few tenths of a millimetre over centimetres, an error that does not average out.
#: At 1000 the depth only matters in directions the texture cannot see (measured on the virtual
#: subject: 30 -> 100 -> 1000 gave 0.18 -> 0.17 -> 0.17 mm on the structure sensor).
REFINE_TANGENT_WEIGHT = 1000.0
#: The final kernel width is this many times the estimated across-ray noise (see the Notes of
#: :func:`refine_with_correspondence`), and at least :data:`REFINE_MIN_TAU_MM`.
REFINE_TAU_FACTOR = 1.5
REFINE_MIN_TAU_MM = 0.1
#: Kernel width (mm) the graduated schedule of :func:`refine_with_correspondence` starts from.
REFINE_START_TAU_MM = 2.0
#: A correction moving the region's points by more than this (mean, mm) is not applied: the
#: correspondence, not the ICP, is then the suspect.
REFINE_MAX_CORRECTION_MM = 10.0
#: Fewer usable pixels than this: no refinement.
REFINE_MIN_POINTS = 300
#: High-pass width (map pixels at a 1024-wide map) of the noise estimate, and its calibration
#: (flow errors are correlated over the flow's patch, so the high-passed residual underestimates
#: them: measured ratio ~2.3 on the virtual subject for the structure, realsense and kinect1 sensors).
_NOISE_HIGHPASS_PX = 12.0
_NOISE_CALIBRATION = 2.3
#: Bottom of :func:`skull_sides_mask`, in outer eye-corner distances above the eye corners
#: (negative: below).  Measured on tuning seeds 100-105 with 11 expressions each (63 in all):
#: from 0.1 s below the corners, 57 % of the expressions meet 0.2 deg and 0.3 mm, mean vertex error
#: 1.000 mm; from 0.1 s above them (the skin in front of the ears at the eyes' height left out, which
#: a smile and an open jaw move), 52 % and 1.015 mm: better for jawOpen and smile, worse for sneer
#: (0.37 -> 0.46 deg mean), raised and lowered brows, pucker and jawForward; from the corners' own
#: height 51 %, 1.006 mm.  (Chosen first on jawOpen, smile and blink alone, where 0.1 s above won:
#: 26 of 36 expressions against 23.)
SIDES_BOTTOM = -0.1
#: IRLS passes of :func:`refine_with_correspondence`: the Cauchy start, each intermediate kernel
#: width, the final width (stops earlier on convergence).
_REFINE_PASSES = (8, 3, 10)


def mid_face_mask(vertices: np.ndarray, landmarks: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    """(N,) bool: the nose below the upper face's nose strip, and the cheekbones.

    Same face frame as :func:`upper_face_mask` (``u`` to the subject's left,
    ``v`` up, ``w`` forward; ``s`` the outer eye-corner distance, ~90 mm):

    * nose: ``|u| <= 0.2 s``, from ``0.05 s`` below the nose tip up to
      ``0.1 s`` above the eye corners, in front of the inner eye corners, and
      not in :func:`upper_face_mask`;
    * cheekbones: ``0.2 s <= |u| <= 0.6 s``, from the nose tip's height up to
      ``0.12 s`` below the eye corners (below the lower lids), in front of
      ``0.1 s`` behind the outer eye corners.

    This skin does move with some expressions (smile, sneer, puff), but not
    with those that move the forehead's skin (raised brows); used
    with :func:`upper_face_mask` as the texture region of
    :func:`refine_with_correspondence`, whose robust kernel keeps whichever
    part did not move.

    Raises
    ------
    ValueError
        When the landmarks needed (both eyes, some below the nose) are missing.
    """
    return _nose_and_cheekbones(vertices, landmarks, valid) & ~upper_face_mask(vertices, landmarks, valid)


def skull_sides_mask(vertices: np.ndarray, landmarks: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    """(N,) bool: the temples and the sides of the head, skin fixed to the skull in most expressions.

    Same face frame as :func:`upper_face_mask` (``s`` the outer eye-corner distance, ~90 mm):
    ``|u| >= 0.55 s`` (outside the outer eye corners, ~5 mm beyond them, and on round the head as
    far as the maps reach), from :data:`SIDES_BOTTOM` x ``s`` above the eye corners up to ``0.85 s``
    above them, plus the top of the forehead (``0.45 s`` to ``0.85 s`` above the eye corners) at
    any ``u`` and depth.

    Few expressions move this skin much (the brows, the lids, the cheeks and the nose lie outside
    it; a smile pulls the skin in front of the ears at the eyes' height towards the mouth, 1.8 mm
    median on ICT-FaceKit's ground truth, and an open jaw drags it, 0.9 mm), so when an
    expression deforms the fixed upper face (brows raised or lowered, a sneer wrinkling the nose
    bridge) or the mid face (a smile lifting the cheekbones), it still holds
    the largest rigid consensus for the redescending kernel of
    :func:`refine_with_correspondence`.  Its depth is not used (the sides of a scan are seen
    obliquely, their depth is the noisiest).

    Raises
    ------
    ValueError
        When the landmarks needed (both eyes, some below the nose) are missing.
    """
    p, q, ok, s, v_eye, w_outer, w_inner = face_coordinates(vertices, landmarks, valid)
    u, v = p[:, 0], p[:, 1]
    temples = (np.abs(u) >= 0.55 * s) & (v >= v_eye + SIDES_BOTTOM * s) & (v <= v_eye + 0.85 * s)
    top = (v >= v_eye + 0.45 * s) & (v <= v_eye + 0.85 * s)
    return temples | top


def _nose_and_cheekbones(vertices: np.ndarray, landmarks: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    """:func:`mid_face_mask` before removing :func:`upper_face_mask`."""
    p, q, ok, s, v_eye, w_outer, w_inner = face_coordinates(vertices, landmarks, valid)
    if ok[30]:
        v_tip = q[30, 1]
    elif ok[29]:
        v_tip = q[29, 1] - 0.05 * s
    else:
        v_tip = v_eye - 0.35 * s
    u, v, w = p[:, 0], p[:, 1], p[:, 2]
    au = np.abs(u)
    nose = (au <= 0.2 * s) & (v >= v_tip - 0.05 * s) & (v <= v_eye + 0.1 * s) & (w >= w_inner)
    cheeks = ((au >= 0.2 * s) & (au <= 0.6 * s) & (v >= v_tip) & (v <= v_eye - 0.12 * s)
              & (w >= w_outer - 0.1 * s))
    return nose | cheeks


def correspondence_regions(neutral_maps, landmarks_mm: np.ndarray,
                           landmarks_valid: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The two pixel regions of :func:`refine_with_correspondence` on the neutral's maps.

    Parameters
    ----------
    neutral_maps : FaceMaps
        The neutral's maps (head frame, mm).
    landmarks_mm : (68, 3) float
        The neutral's landmarks, head frame, mm (NaN or ``landmarks_valid``
        false where unknown).
    landmarks_valid : (68,) bool or None

    Returns
    -------
    texture_region : (H, W) bool
        :func:`upper_face_mask`, :func:`mid_face_mask` or :func:`skull_sides_mask`
        of the pixels' positions (forehead, nose, cheekbones, temples and the
        sides of the head), valid pixels only.  The upper face alone is not
        enough when the brows rise: only its lower nose bridge (~10 % of it)
        keeps still then; the face alone is not enough when an expression moves
        both the brows and the mid face (a sneer lowers the brows, wrinkles the
        nose bridge and lifts the cheeks): the skull-fixed temples and top of
        the forehead then hold the largest rigid part, which the redescending
        kernel finds (population benchmark, tuning seeds, quick: residual rigid
        rotation on the static skin worst 1.29 -> 0.96 deg, median 0.25 -> 0.14 deg).
    depth_region : (H, W) bool
        :func:`upper_face_mask` only: where the along-ray (depth) residual is
        used too (a cheek puffs out: its depth is never trusted).

    Raises
    ------
    ValueError
        When the landmarks cannot place the regions (see :func:`upper_face_mask`).

    Notes
    -----
    Depends on the neutral only: compute it once per build (~50 ms at
    1024 x 1024 on one core).
    """
    valid = np.asarray(neutral_maps.valid, dtype=bool)
    pts = np.asarray(neutral_maps.position, dtype=np.float64)[valid]
    up = upper_face_mask(pts, landmarks_mm, landmarks_valid)
    mid = _nose_and_cheekbones(pts, landmarks_mm, landmarks_valid) & ~up
    sides = skull_sides_mask(pts, landmarks_mm, landmarks_valid) & ~up
    texture = np.zeros(valid.shape, dtype=bool)
    depth = np.zeros(valid.shape, dtype=bool)
    texture[valid] = up | mid | sides
    depth[valid] = up
    return texture, depth


def transform_maps(matrix: np.ndarray, maps):
    """A copy of ``maps`` (FaceMaps) moved by the rigid (4, 4) ``matrix``.

    Positions (valid pixels; the others stay 0) are moved, normals rotated;
    colours and ``valid`` are shared with ``maps`` (not copied).  Used to apply
    the correction of :func:`refine_with_correspondence` to the warped maps.
    """

    m = np.asarray(matrix, dtype=np.float64)
    valid = np.asarray(maps.valid, dtype=bool)[..., None]
    h, w = valid.shape[:2]
    # cv2.transform: one pass of C++ over the whole map (~5 ms at 1024x1024, against ~100 ms
    # for boolean-indexed numpy products); invalid pixels are zeroed afterwards.
    pos = cv2.transform(np.ascontiguousarray(maps.position, np.float32).reshape(-1, 1, 3), m[:3, :4])
    rot = np.c_[m[:3, :3], np.zeros(3)]
    nrm = cv2.transform(np.ascontiguousarray(maps.normal, np.float32).reshape(-1, 1, 3), rot)
    pos = np.where(valid, pos.reshape(h, w, 3), 0.0).astype(np.float32)
    nrm = np.where(valid, nrm.reshape(h, w, 3), 0.0).astype(np.float32)
    return type(maps)(position=pos, color=maps.color, normal=nrm, valid=maps.valid)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@lazy_kernels
def _pair_kernel():
    """Compile (once per process, cached on disk by numba) one IRLS pass of :func:`_pair_irls`.

    For each pair: residual, its depth/across split, robust weights, and the
    pair's contribution to the Gauss-Newton normal equations, accumulated as
    moments (a numpy version spent ~2.3 ms per pass on 10k pairs in small
    array operations, this one ~0.4 ms, both measured on a loaded core).
    """
    import numba  # heavy: numba compiles on first use

    @numba.njit(cache=True, nogil=True)
    def kernel(q, g, p, rot, t, centre, wt_prior, wd_prior, tangent_weight, cd, ct, redescending,
               rd_out, ra_out, wk_out, moments, jj, rhs):
        # moments: [sum a, sum a x (3), sum a x x^T (9)]; jj (6, 6): sum b jg jg^T; rhs (6,)
        moments[:] = 0.0
        jj[:, :] = 0.0
        rhs[:] = 0.0
        jg = np.empty(6)
        for i in range(q.shape[0]):
            px = rot[0, 0] * p[i, 0] + rot[0, 1] * p[i, 1] + rot[0, 2] * p[i, 2] + t[0]
            py = rot[1, 0] * p[i, 0] + rot[1, 1] * p[i, 1] + rot[1, 2] * p[i, 2] + t[1]
            pz = rot[2, 0] * p[i, 0] + rot[2, 1] * p[i, 1] + rot[2, 2] * p[i, 2] + t[2]
            dx, dy, dz = px - q[i, 0], py - q[i, 1], pz - q[i, 2]
            gx, gy, gz = g[i, 0], g[i, 1], g[i, 2]
            rd = dx * gx + dy * gy + dz * gz
            ax, ay, az = dx - rd * gx, dy - rd * gy, dz - rd * gz
            ra = np.sqrt(ax * ax + ay * ay + az * az)
            rd_out[i] = rd
            ra_out[i] = ra
            wd = wd_prior[i] / (1.0 + (rd / cd) ** 2)
            wk = 1.0 / (1.0 + (ra / ct) ** 2)
            if redescending:
                wk = wk * wk
            wk_out[i] = wk
            a = tangent_weight * wt_prior[i] * wk
            b = wd - a
            x0, x1, x2 = px - centre[0], py - centre[1], pz - centre[2]
            moments[0] += a
            moments[1] += a * x0
            moments[2] += a * x1
            moments[3] += a * x2
            moments[4] += a * x0 * x0
            moments[5] += a * x0 * x1
            moments[6] += a * x0 * x2
            moments[7] += a * x1 * x1
            moments[8] += a * x1 * x2
            moments[9] += a * x2 * x2
            jg[0] = x1 * gz - x2 * gy
            jg[1] = x2 * gx - x0 * gz
            jg[2] = x0 * gy - x1 * gx
            jg[3], jg[4], jg[5] = gx, gy, gz
            for r in range(6):
                br = b * jg[r]
                for c in range(r, 6):
                    jj[r, c] += br * jg[c]
            # rhs = -(a J^T d + b rd J^T g),  J^T d = [x cross d, d]
            brd = b * rd
            rhs[0] -= a * (x1 * dz - x2 * dy) + brd * jg[0]
            rhs[1] -= a * (x2 * dx - x0 * dz) + brd * jg[1]
            rhs[2] -= a * (x0 * dy - x1 * dx) + brd * jg[2]
            rhs[3] -= a * dx + brd * jg[3]
            rhs[4] -= a * dy + brd * jg[4]
            rhs[5] -= a * dz + brd * jg[5]

    return kernel


def _pair_irls(q, g, p, wt_prior, wd_prior, r_mat, t_vec, *, tangent_weight, tau, iterations):
    """Robust rigid fit of pairs ``p -> q`` with a depth/across split of the residuals.

    Residual ``r = R p + t - q`` of a pair, split along its unit depth
    direction ``g`` (``r.g``) and across it (``|r - (r.g) g|``).  Cost
    ``sum wd_prior * rho_d(r.g) + tangent_weight * wt_prior * rho_t(|r_across|)``:
    the depth kernel is Cauchy scaled by the median absolute depth residual;
    the across kernel is Cauchy scaled by the median across residual when
    ``tau`` is None, else Geman-McClure of width ``tau`` mm (redescending: a
    pair whose skin slid by several ``tau`` gets ~no weight).  Gauss-Newton
    on a small rotation about the pairs' centroid plus a translation; IRLS
    weights from the previous pass's residuals.  Returns ``(R, t, across
    kernel weights, passes run)``.
    """
    kernel = _pair_kernel()
    m = len(q)
    rd, ra, wk = np.empty(m), np.empty(m), np.empty(m)
    moments, jj, rhs = np.empty(10), np.empty((6, 6)), np.empty(6)
    centre = q.mean(axis=0)
    dsel = wd_prior > 0
    tsel = wt_prior > 0
    d0 = p @ r_mat.T + t_vec - q if m else np.zeros((0, 3))
    rd[:] = np.einsum("ij,ij->i", d0, g)
    ra[:] = np.sqrt(np.maximum(np.einsum("ij,ij->i", d0, d0) - rd ** 2, 0.0))
    it = 0
    for it in range(1, iterations + 1):
        cd = 2.385 * max(1.4826 * float(np.median(np.abs(rd[dsel]))) if dsel.any() else 1.0, 0.05)
        if tau is None:  # median of a 2D Gaussian's norm = 1.1774 sigma
            ct = 2.385 * max(float(np.median(ra[tsel])) / 1.1774 if tsel.any() else 1.0, 0.15)
        else:
            ct = float(tau)
        kernel(q, g, p, r_mat, t_vec, centre, wt_prior, wd_prior, float(tangent_weight), cd, ct, tau is not None,
               rd, ra, wk, moments, jj, rhs)
        xa = moments[1:4]
        xx = np.array([[moments[4], moments[5], moments[6]], [moments[5], moments[7], moments[8]],
                       [moments[6], moments[8], moments[9]]])
        mat = np.triu(jj) + np.triu(jj, 1).T
        mat[:3, :3] += np.trace(xx) * np.eye(3) - xx
        mat[:3, 3:] += _skew(xa)
        mat[3:, :3] -= _skew(xa)
        mat[3:, 3:] += moments[0] * np.eye(3)
        mat[np.diag_indices(6)] += 1e-9 * max(np.trace(mat), 1e-12)
        try:
            step = np.linalg.solve(mat, rhs)
        except np.linalg.LinAlgError:
            break
        dr = rotation_from_vector(step[:3])
        # p' = dR (p - c) + c + tau
        r_mat = dr @ r_mat
        t_vec = dr @ (t_vec - centre) + centre + step[3:]
        if np.linalg.norm(step[:3]) < 1e-6 and np.linalg.norm(step[3:]) < 1e-4:
            break
    u_, _, vt = np.linalg.svd(r_mat)
    return u_ @ vt, t_vec, wk, it


def refine_with_correspondence(neutral_maps, warped_maps, region: np.ndarray, *, weights: np.ndarray | None = None,
                               confidence: np.ndarray | None = None, depth_region: np.ndarray | None = None,
                               cylinder=None, min_confidence: float = REFINE_MIN_CONFIDENCE,
                               max_points: int = REFINE_MAX_POINTS,
                               tangent_weight: float = REFINE_TANGENT_WEIGHT,
                               max_correction_mm: float = REFINE_MAX_CORRECTION_MM) -> tuple[np.ndarray, dict]:
    """Corrective rigid motion of an aligned expression from its dense texture correspondence.

    Each neutral pixel ``i`` of ``region`` gives a pair: ``q_i`` =
    ``neutral_maps.position[i]`` and ``p_i`` = ``warped_maps.position[i]``, the
    expression's point showing the same skin (stage 5).  Both are in the head
    frame, the expression's after its ICP alignment; for skin that does not
    move, ``p_i`` should coincide with ``q_i`` up to noise.  The returned
    ``delta`` is the robust rigid fit taking the ``p_i`` onto the ``q_i``.

    Parameters
    ----------
    neutral_maps : FaceMaps
        The neutral's maps, (H, W) pixels, head frame, mm.
    warped_maps : FaceMaps
        The expression's maps resampled into the neutral's UV
        (``Correspondence.warped``), same (H, W), head frame (after the ICP
        alignment), mm.
    region : (H, W) bool
        Neutral pixels whose skin is expected not to move: across-ray
        (texture) residuals are used there.  Recommended: the
        ``texture_region`` of :func:`correspondence_regions` (upper face,
        nose, cheekbones).
    weights : (H, W) float, optional
        Prior weight (>= 0) of each pixel's two residuals, e.g. to discount
        an area; zero leaves the pixel out.
    confidence : (H, W) float, optional
        ``Correspondence.confidence``: pixels under ``min_confidence`` are not
        used (``warped_maps.valid`` already requires 0.2).
    depth_region : (H, W) bool, optional
        Where the along-ray (depth) residual is used too; default ``region``.
        Recommended: the ``depth_region`` of :func:`correspondence_regions`
        (the upper face).
    cylinder : Cylinder, optional
        The maps' cylinder: depth noise is then modelled along each pixel's
        map ray (horizontal, away from the axis), which is how a scan's
        depth error enters its position map.  Without it, along the
        neutral's normal.
    min_confidence : float
    max_points : int
        The region is subsampled on a regular grid (every ``k``-th row and
        column) to about this many pixels.
    tangent_weight : float
        Weight of the across-ray residuals relative to the depth ones.
    max_correction_mm : float
        A correction moving the used pixels by more than this (mean) is
        reported but not returned (identity instead, ``stats["applied"]``
        false).

    Returns
    -------
    delta : (4, 4) float64
        Rigid motion (det +1) from the ICP-aligned expression's head-frame
        coordinates (mm) to the corrected ones: apply it to the warped
        positions and normals (:func:`transform_maps`) and compose it with
        the alignment (``delta @ alignment.matrix``).  The UV
        correspondence stays valid (it came from texture).  Identity when
        the refinement is not applied.
    stats : dict
        ``applied`` (bool), ``reason`` (why not, or ""), ``points`` (pairs
        used), ``stride``, ``noise_mm`` (estimated across-ray noise),
        ``tau_mm`` (final kernel width), ``inlier_fraction`` (mean final
        across-ray kernel weight: the share of the region whose skin did not
        move), ``rotation_deg``, ``correction_mm`` (mean displacement of the
        used points by ``delta``), ``max_correction_mm``, ``iterations``,
        ``time_ms``.

    Notes
    -----
    *Noise model.*  A pair's residual is split along its depth direction (the
    map ray, or the normal) and across it.  Across the ray, the texture pins
    the point to the flow's accuracy (~0.1 mm on the structure sensor's
    virtual scans); along it, a fused scan's low-frequency depth drift is
    several tenths of a millimetre and correlated over centimetres, so the
    depth part gets ``1 / tangent_weight`` of the weight (only where
    ``depth_region``).

    *Skin that slides.*  Raised brows drag most of the forehead's skin up
    (by up to ~8 mm at the brows, still ~0.5 mm near the hairline): its
    pairs say "moved up", exactly the direction ICP could not see.  The
    across-ray kernel is therefore redescending (Geman-McClure) and
    graduated: a Cauchy fit first, then the kernel width shrinks from
    :data:`REFINE_START_TAU_MM` by 0.6x per stage to ``tau_mm`` =
    :data:`REFINE_TAU_FACTOR` x the noise, so the fit settles on the
    largest part of the region that moved rigidly (the nose and cheekbones
    when the brows rise, the forehead when the mouth moves).  The noise is
    estimated from the high-passed across-ray residual (a rigid error and a
    slide are both smooth, noise is not), times a calibration for the flow's
    correlation.  Including the mid face in ``region`` matters for raised
    brows: with the upper face alone only the lower nose bridge (~10 % of
    the pixels) stays still.

    *Measured* on the builtin virtual subject (stage-5 output of 9
    expressions x 3 seeds; mean displacement of the alignment error over
    the neutral scan): structure sensor 1.23 -> 0.14 mm (raised brows 1.57
    -> 0.27 mm), realsense 2.51 -> 0.36 mm, kinect1 4.8 -> 0.67 mm,
    photogrammetry 0.29 -> 0.05 mm.

    ~11-17 ms at 1024 x 1024 (~5000 pairs, ~30 IRLS passes) on one busy
    core; the first call in a process loads the numba kernel (compiled once,
    cached on disk).
    """

    t_start = time.perf_counter()
    nvalid = np.asarray(neutral_maps.valid, dtype=bool)
    h, w = nvalid.shape
    eye = np.eye(4)

    def result(applied: bool, reason: str, **extra):
        st = {"applied": applied, "reason": reason, "points": 0, "stride": 0, "noise_mm": float("nan"),
              "tau_mm": float("nan"), "inlier_fraction": 0.0, "rotation_deg": 0.0, "correction_mm": 0.0,
              "max_correction_mm": float(max_correction_mm), "iterations": 0}
        st.update(extra)
        st["time_ms"] = round((time.perf_counter() - t_start) * 1e3, 2)
        return st

    use = np.asarray(region, dtype=bool) & nvalid & np.asarray(warped_maps.valid, dtype=bool)
    if confidence is not None:
        use &= np.asarray(confidence) >= min_confidence
    if weights is not None:
        use &= np.asarray(weights) > 0
    count = int(use.sum())
    stride = max(1, int(np.ceil(np.sqrt(count / max(int(max_points), 1)))))
    grid = use[::stride, ::stride]
    rows, cols = np.nonzero(grid)
    ri, ci = rows * stride, cols * stride
    q = np.asarray(neutral_maps.position[ri, ci], dtype=np.float64)
    p = np.asarray(warped_maps.position[ri, ci], dtype=np.float64)
    if cylinder is not None:
        axis = np.asarray(cylinder.axis, dtype=np.float64)
        g = q - np.asarray(cylinder.origin, dtype=np.float64)
        g -= np.outer(g @ axis, axis)
    else:
        g = np.asarray(neutral_maps.normal[ri, ci], dtype=np.float64)
    gn = np.sqrt(np.einsum("ij,ij->i", g, g))
    ok = np.isfinite(q).all(1) & np.isfinite(p).all(1) & (gn > 1e-6)
    if cylinder is None:
        ok &= gn > 0.5
    g = g / np.where(gn > 1e-6, gn, 1.0)[:, None]
    prior = np.ones(len(q)) if weights is None else np.asarray(weights, dtype=np.float64)[ri, ci]
    depth = (np.ones(len(q), dtype=bool) if depth_region is None
             else np.asarray(depth_region, dtype=bool)[ri, ci])
    ok &= np.isfinite(prior)
    if ok.sum() < REFINE_MIN_POINTS:
        return eye, result(False, f"only {int(ok.sum())} usable pixels in the region (need {REFINE_MIN_POINTS})",
                           points=int(ok.sum()), stride=stride)
    q, p, g, prior, depth, rows, cols = q[ok], p[ok], g[ok], prior[ok], depth[ok], rows[ok], cols[ok]
    wd_prior = prior * depth
    if not (wd_prior > 0).any():
        wd_prior = prior.copy()  # no depth region given inside the region: use depth everywhere

    # across-ray noise: high-passed residual (normalised convolution on the subsampled grid)
    d0 = p - q
    a0 = d0 - np.einsum("ij,ij->i", d0, g)[:, None] * g
    img = np.zeros(grid.shape + (4,), np.float32)
    img[rows, cols, :3] = a0
    img[rows, cols, 3] = 1.0
    sig_px = _NOISE_HIGHPASS_PX * w / 1024.0 / stride
    blur = cv2.GaussianBlur(img, (0, 0), sig_px)[rows, cols]
    hf = a0 - blur[:, :3] / np.maximum(blur[:, 3:], 1e-6)
    noise = _NOISE_CALIBRATION * float(np.median(np.sqrt(np.einsum("ij,ij->i", hf, hf)))) / 1.1774
    tau_final = max(REFINE_TAU_FACTOR * noise, REFINE_MIN_TAU_MM)
    taus = []
    tau = max(REFINE_START_TAU_MM, 4.0 * tau_final)
    while tau > 1.001 * tau_final:
        taus.append(tau)
        tau *= 0.6
    taus.append(tau_final)

    r_mat, t_vec = np.eye(3), np.zeros(3)
    n_start, n_stage, n_final = _REFINE_PASSES
    r_mat, t_vec, wk, iters = _pair_irls(q, g, p, prior, wd_prior, r_mat, t_vec, tangent_weight=tangent_weight,
                                         tau=None, iterations=n_start)
    total = iters
    for k, tau in enumerate(taus):
        r_mat, t_vec, wk, iters = _pair_irls(q, g, p, prior, wd_prior, r_mat, t_vec, tangent_weight=tangent_weight,
                                             tau=tau, iterations=n_final if k == len(taus) - 1 else n_stage)
        total += iters
    delta = np.eye(4)
    delta[:3, :3] = r_mat
    delta[:3, 3] = t_vec
    moved = float(np.mean(np.linalg.norm(p @ r_mat.T + t_vec - p, axis=1)))
    angle = rotation_angle_deg(r_mat)
    inl = float((wk * prior).sum() / prior.sum())
    info = dict(points=int(len(q)), stride=stride, noise_mm=noise, tau_mm=float(tau_final), inlier_fraction=inl,
                rotation_deg=angle, correction_mm=moved, iterations=int(total))
    if not np.isfinite(delta).all():
        return eye, result(False, "the fit did not converge (non-finite)", **info)
    if moved > max_correction_mm:
        return eye, result(False, f"the correction would move the region by {moved:.1f} mm (limit "
                                  f"{max_correction_mm:g} mm): the correspondence is suspect", **info)
    return delta, result(True, "", **info)
