"""Score a rig against a virtual subject's exact ground truth.

What is measured
----------------
Every rig vertex is a point of the neutral scan's skin.  Its *skin point* is
found on the neutral subject mesh (``groundtruth/subject.npz``): the rig's
neutral vertex is mapped into the subject's canonical frame (millimetres) with
the inverse of the neutral scan's pose and projected onto the closest point of
the neutral subject mesh (a triangle and barycentric coordinates).  Only
vertices whose closest triangle lies in the ``face`` region (all three corners
face skin) and that are within ``max_surface_mm`` of it are *scored*.

The true position of that skin point in expression ``e`` is the same triangle
and barycentric coordinates on ``expression_vertices[e]``.  The rig's frame is
the neutral scan's (expression scans were rigidly aligned onto it), so rig
positions and true positions are compared in the canonical frame after
mapping the rig through the inverse neutral pose, which is a similarity that
also converts the scan unit to millimetres.  Per expression:

* ``error_mm``: |rig_e - true_e|, the correspondence error (mean, median, p95, max);
* ``motion_mm``: |true_e - true_neutral|, how far the skin really moved (what an
  all-neutral rig would score);
* ``surface_mm``: distance of rig_e to the true expression surface (closest
  point on the expression subject mesh); small ``surface_mm`` with large
  ``error_mm`` means the shape has the right surface but slid along it;
* ``rigid`` / ``error_after_rigid_mm``: :func:`rigid_part`, the share of the
  error that is a rigid misalignment, measured on the skin that does not move
  (the alignment's error and the correspondence's, mixed);
* ``alignment`` (:func:`score_rig_dir`, when rig.json records the alignment the
  build applied): that alignment against the true poses (rotation, mean
  displacement over the face);
* ``texture``: :func:`texture_drift` of the expression texture against the
  neutral texture over the face texels (the rig's UV layout rasterised from
  the triangles whose three vertices are scored).

All figures are millimetres; texture PSNR in dB with peak 1, MAD in [0, 1].
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from ..core import (
    InputError,
    as_unit_float,
    lazy_kernels,
    rasterize,
    read_image,
    read_obj,
    rigid_from_points,
    rotation_angle_deg,
    transform_points,
)
from ..scans import uv_to_pixels
from .alignment import alignment_errors

__all__ = [
    "GroundTruth",
    "MeshQuery",
    "closest_points",
    "face_texture_mask",
    "load_groundtruth",
    "read_rig_dir",
    "rigid_part",
    "score_rig",
    "score_rig_dir",
    "score_rig_object",
    "stats",
    "summarize",
    "texture_drift",
]

#: Rig vertices farther than this from the neutral subject surface are not scored (mm).
MAX_SURFACE_MM = 3.0


# --------------------------------------------------------------------------- closest points on a mesh

@lazy_kernels
def _closest_kernel():
    """Closest point of each query among candidate triangles (numba, compiled once)."""
    import numba  # heavy: numba compiles on first use

    @numba.njit(cache=True, nogil=True)
    def kernel(vertices, faces, points, nearest, offsets, vf, out_tri, out_bary, out_d2):
        # one function (no jitted helper captured from the enclosing scope: numba's on-disk cache
        # would not recognise the closure in the next process and compile again)
        for q in range(points.shape[0]):
            px, py, pz = points[q, 0], points[q, 1], points[q, 2]
            best = np.inf
            best_t = -1
            bu = bv = bw = 0.0
            for j in range(nearest.shape[1]):
                vi = nearest[q, j]
                if vi < 0:
                    continue
                for s in range(offsets[vi], offsets[vi + 1]):
                    t = vf[s]
                    ia, ib, ic = faces[t, 0], faces[t, 1], faces[t, 2]
                    ax, ay, az = vertices[ia, 0], vertices[ia, 1], vertices[ia, 2]
                    bx, by, bz = vertices[ib, 0], vertices[ib, 1], vertices[ib, 2]
                    cx, cy, cz = vertices[ic, 0], vertices[ic, 1], vertices[ic, 2]
                    # Ericson, Real-Time Collision Detection, 5.1.5: barycentrics (u, v, w) of a, b, c
                    abx, aby, abz = bx - ax, by - ay, bz - az
                    acx, acy, acz = cx - ax, cy - ay, cz - az
                    apx, apy, apz = px - ax, py - ay, pz - az
                    d1 = abx * apx + aby * apy + abz * apz
                    d2 = acx * apx + acy * apy + acz * apz
                    bpx, bpy, bpz = px - bx, py - by, pz - bz
                    d3 = abx * bpx + aby * bpy + abz * bpz
                    d4 = acx * bpx + acy * bpy + acz * bpz
                    cpx, cpy, cpz = px - cx, py - cy, pz - cz
                    d5 = abx * cpx + aby * cpy + abz * cpz
                    d6 = acx * cpx + acy * cpy + acz * cpz
                    vc = d1 * d4 - d3 * d2
                    vb = d5 * d2 - d1 * d6
                    va = d3 * d6 - d5 * d4
                    if d1 <= 0.0 and d2 <= 0.0:
                        u, v, w = 1.0, 0.0, 0.0
                    elif d3 >= 0.0 and d4 <= d3:
                        u, v, w = 0.0, 1.0, 0.0
                    elif vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
                        e = d1 / (d1 - d3) if d1 - d3 != 0.0 else 0.0
                        u, v, w = 1.0 - e, e, 0.0
                    elif d6 >= 0.0 and d5 <= d6:
                        u, v, w = 0.0, 0.0, 1.0
                    elif vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
                        e = d2 / (d2 - d6) if d2 - d6 != 0.0 else 0.0
                        u, v, w = 1.0 - e, 0.0, e
                    elif va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
                        den = (d4 - d3) + (d5 - d6)
                        e = (d4 - d3) / den if den != 0.0 else 0.0
                        u, v, w = 0.0, 1.0 - e, e
                    else:
                        den = va + vb + vc
                        if den == 0.0:  # degenerate triangle: its first corner
                            u, v, w = 1.0, 0.0, 0.0
                        else:
                            v = vb / den
                            w = vc / den
                            u = 1.0 - v - w
                    qx = u * ax + v * bx + w * cx
                    qy = u * ay + v * by + w * cy
                    qz = u * az + v * bz + w * cz
                    dd = (qx - px) ** 2 + (qy - py) ** 2 + (qz - pz) ** 2
                    if dd < best:
                        best, best_t, bu, bv, bw = dd, t, u, v, w
            out_tri[q] = best_t
            out_bary[q, 0], out_bary[q, 1], out_bary[q, 2] = bu, bv, bw
            out_d2[q] = best

    return kernel


class MeshQuery:
    """Closest points on a triangle mesh, for many queries at once.

    The candidates of a query are the triangles around its ``k`` nearest mesh
    vertices (a KD-tree); among them the exact closest point is taken.  On
    the meshes scanrig deals with (scans, subject meshes, artist meshes:
    triangles of similar size around each vertex) this finds the same point
    as an exhaustive search (checked against ``trimesh.proximity.closest_point``
    in the tests) at a fraction of its cost: ~0.1 s for 12k queries, ~1 s for
    a million.

    Parameters
    ----------
    vertices : (N, 3) float
    faces : (F, 3) int
    face_mask : (F,) bool, optional
        Only these triangles are candidates (vertices of no candidate triangle
        are left out of the KD-tree).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, *, face_mask: np.ndarray | None = None):

        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        ids = np.arange(len(self.faces)) if face_mask is None else np.flatnonzero(face_mask)
        corners = self.faces[ids].ravel()
        order = np.argsort(corners, kind="stable")
        self._vf = np.ascontiguousarray(np.repeat(ids, 3)[order], dtype=np.int64)
        counts = np.bincount(corners, minlength=len(self.vertices))
        self._offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._used = np.flatnonzero(counts > 0)
        if len(self._used) == 0:
            raise ValueError("MeshQuery: the mesh has no (candidate) triangle")
        self._tree = cKDTree(self.vertices[self._used])

    def query(self, points: np.ndarray, *, k: int = 8, workers: int = 1):
        """Closest mesh points of ``points`` (Q, 3).

        Returns
        -------
        closest : (Q, 3) float64
        distance : (Q,) float64
        triangle : (Q,) int64
        bary : (Q, 3) float64
            Barycentric coordinates of ``closest`` in ``triangle``.
        """
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        k = int(max(1, min(k, len(self._used))))
        _, nn = self._tree.query(pts, k=k, workers=workers)
        nn = np.asarray(nn).reshape(len(pts), k)
        nn = np.where(nn < len(self._used), self._used[np.minimum(nn, len(self._used) - 1)], -1).astype(np.int64)
        tri = np.empty(len(pts), dtype=np.int64)
        bary = np.empty((len(pts), 3), dtype=np.float64)
        d2 = np.empty(len(pts), dtype=np.float64)
        _closest_kernel()(self.vertices, self.faces, pts, np.ascontiguousarray(nn), self._offsets, self._vf,
                          tri, bary, d2)
        closest = np.einsum("qk,qkc->qc", bary, self.vertices[self.faces[tri]])
        return closest, np.sqrt(d2), tri, bary


def closest_points(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, *, k: int = 8,
                   face_mask: np.ndarray | None = None):
    """One-off :meth:`MeshQuery.query`: ``(closest, distance, triangle, bary)``."""
    return MeshQuery(vertices, faces, face_mask=face_mask).query(points, k=k)


# --------------------------------------------------------------------------- ground truth

@dataclass
class GroundTruth:
    """A virtual subject's ground truth (``scanrig synth OUT`` -> ``OUT/groundtruth``).

    Attributes
    ----------
    vertices : (M, 3) float64
        Neutral subject mesh, canonical frame, mm.
    faces : (T, 3) int64
    face : (M,) bool
        Scoring region: face skin.
    expression_names : list of str
    expression_vertices : (E, M, 3) float64
        Each expression of the subject, same topology, canonical mm.
    poses : dict name -> (4, 4)
        Canonical mm -> that scan's frame and unit.
    mm_per_unit : dict name -> float
    landmarks : (68,) int or None
        Subject vertex of each iBUG landmark.
    folder : Path
    skin : (M,) bool or None
        Skin vertices (the surface a rig vertex can lie on).
    """

    vertices: np.ndarray
    faces: np.ndarray
    face: np.ndarray
    expression_names: list
    expression_vertices: np.ndarray
    poses: dict
    mm_per_unit: dict
    landmarks: np.ndarray | None
    folder: Path
    skin: np.ndarray | None = None

    @property
    def face_triangles(self) -> np.ndarray:
        """(T,) bool: triangles whose three corners are face skin."""
        return self.face[self.faces].all(axis=1)

    @property
    def skin_triangles(self) -> np.ndarray:
        """(T,) bool: triangles whose three corners are skin (all of them when unknown)."""
        if self.skin is None:
            return np.ones(len(self.faces), dtype=bool)
        return self.skin[self.faces].all(axis=1) | self.face_triangles

    def positions(self, name: str, neutral_name: str = "neutral") -> np.ndarray:
        """(M, 3) canonical-mm subject vertices of expression ``name`` (the neutral too)."""
        if name in self.expression_names:
            return self.expression_vertices[self.expression_names.index(name)]
        if name == neutral_name:
            return self.vertices
        raise KeyError(name)


def _gt_folder(gt_dir: str | Path) -> Path:
    gt_dir = Path(gt_dir)
    if (gt_dir / "subject.npz").is_file():
        return gt_dir
    if (gt_dir / "groundtruth" / "subject.npz").is_file():
        return gt_dir / "groundtruth"
    raise InputError(gt_dir, "no ground truth here (expected subject.npz, or groundtruth/subject.npz as "
                     "written by `scanrig synth`)")


def load_groundtruth(gt_dir: str | Path) -> GroundTruth:
    """Read ``subject.npz`` and every ``<scan>.npz`` of a synth ground-truth folder.

    ``gt_dir`` is the ``groundtruth`` folder or the synth output folder holding it.
    """
    folder = _gt_folder(gt_dir)
    with np.load(folder / "subject.npz", allow_pickle=False) as d:
        missing = [k for k in ("vertices", "faces", "face", "expression_names", "expression_vertices")
                   if k not in d.files]
        if missing:
            raise InputError(folder / "subject.npz", f"missing arrays: {', '.join(missing)}")
        vertices = np.asarray(d["vertices"], dtype=np.float64)
        faces = np.asarray(d["faces"], dtype=np.int64)
        face = np.asarray(d["face"], dtype=bool)
        names = [str(n) for n in d["expression_names"]]
        expr = np.asarray(d["expression_vertices"], dtype=np.float64)
        lms = np.asarray(d["landmarks"], dtype=np.int64) if "landmarks" in d.files else None
        skin = np.asarray(d["skin"], dtype=bool) if "skin" in d.files else None
    if expr.shape != (len(names),) + vertices.shape:
        raise InputError(folder / "subject.npz", f"expression_vertices has shape {expr.shape}, expected "
                         f"{(len(names),) + vertices.shape}")
    poses, mpu = {}, {}
    for path in sorted(folder.glob("*.npz")):
        if path.name == "subject.npz":
            continue
        with np.load(path, allow_pickle=False) as d:
            if "pose" not in d.files:
                continue
            poses[path.stem] = np.asarray(d["pose"], dtype=np.float64).reshape(4, 4)
            mpu[path.stem] = float(d["mm_per_unit"]) if "mm_per_unit" in d.files else float(
                1.0 / np.cbrt(abs(np.linalg.det(poses[path.stem][:3, :3]))))
    return GroundTruth(vertices=vertices, faces=faces, face=face, expression_names=names,
                       expression_vertices=expr, poses=poses, mm_per_unit=mpu, landmarks=lms, folder=folder,
                       skin=skin)


# --------------------------------------------------------------------------- figures

def stats(values: np.ndarray) -> dict:
    """mean, median, p95, max of a 1-D array (NaN for an empty one)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "max": float(v.max())}


def texture_drift(neutral_texture: np.ndarray, expr_texture: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """PSNR (dB, peak 1, capped at 100) and mean absolute difference (in [0, 1]) over ``mask``.

    Both textures are (S, S, 3), float in [0, 1] or uint8; ``mask`` (S, S) bool.
    A texture that drifted (the skin slid in UV space) differs from the neutral
    where the skin has features; with unchanged skin colour a perfect rig
    scores a very high PSNR.
    """
    a, b = as_unit_float(neutral_texture), as_unit_float(expr_texture)
    if a.shape != b.shape:
        raise ValueError(f"texture_drift: texture shapes differ ({a.shape} vs {b.shape})")
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != a.shape[:2]:
        raise ValueError(f"texture_drift: mask shape {mask.shape} does not match the textures {a.shape[:2]}")
    if not mask.any():
        return float("nan"), float("nan")
    diff = a[mask] - b[mask]
    mse = float(np.mean(diff ** 2))
    psnr = float(10.0 * np.log10(1.0 / max(mse, 1e-10)))
    return psnr, float(np.mean(np.abs(diff)))


def face_texture_mask(uv: np.ndarray, faces: np.ndarray, vertex_mask: np.ndarray, size: int | tuple[int, int],
                      *, erode: int = 1) -> np.ndarray:
    """(H, W) bool: texels covered by the triangles whose three vertices are in ``vertex_mask``.

    ``uv`` (V, 2) follows the OBJ convention (:func:`scanrig.scans.uv_to_pixels`).
    ``erode`` texels are taken off the border (bilinear texture lookups there
    mix in what lies outside the face).
    """

    h, w = (size, size) if np.isscalar(size) else size
    faces = np.asarray(faces, dtype=np.int64)
    keep = np.asarray(vertex_mask, dtype=bool)[faces].all(axis=1)
    gb = rasterize(uv_to_pixels(uv, w, h), np.zeros(len(uv)), faces, width=w, height=h, face_mask=keep)
    mask = gb.mask
    if erode > 0 and mask.any():
        mask = cv2.erode(mask.astype(np.uint8), np.ones((2 * erode + 1, 2 * erode + 1), np.uint8)) > 0
    return mask


def _exact_closest(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray):
    """Exhaustive closest points (trimesh; ~0.5 s for 12k queries on a 50k-triangle subject).

    Used for the neutral projection, which decides each vertex's skin point:
    subject meshes carry thin non-skin parts (eyelashes, eye occlusion
    strips) where the nearest-vertex candidates of :class:`MeshQuery` can miss.
    """
    import trimesh  # heavy: trimesh (and its optional deps) on first use
    from trimesh.triangles import points_to_barycentric  # heavy: trimesh (and its optional deps) on first use

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    closest, dist, tri = trimesh.proximity.closest_point(mesh, points)
    tri = np.asarray(tri, dtype=np.int64)
    bary = points_to_barycentric(mesh.vertices[mesh.faces[tri]], closest)
    bary = np.clip(np.nan_to_num(bary, nan=1.0 / 3.0), 0.0, 1.0)  # NaN: a degenerate triangle
    bary /= np.maximum(bary.sum(axis=1, keepdims=True), 1e-12)
    closest = np.einsum("qk,qkc->qc", bary, np.asarray(vertices, dtype=np.float64)[np.asarray(faces)[tri]])
    return closest, np.asarray(dist, dtype=np.float64), tri, bary


def _apply(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    return np.asarray(points, dtype=np.float64) @ matrix[:3, :3].T + matrix[:3, 3]


def score_rig(rig_neutral: np.ndarray, rig_shapes: dict, gt_dir: str | Path | GroundTruth, *,
              neutral_name: str = "neutral", faces: np.ndarray | None = None, uv: np.ndarray | None = None,
              neutral_texture: np.ndarray | None = None, textures: dict | None = None,
              texture_mask: np.ndarray | None = None, max_surface_mm: float = MAX_SURFACE_MM) -> dict:
    """Score a rig's shapes (and textures) against ground truth; see the module docstring.

    Parameters
    ----------
    rig_neutral : (V, 3)
        The rig's neutral vertices, in the neutral scan's frame and unit.
    rig_shapes : dict name -> (V, 3)
        Each expression's vertices, same frame (an entry named ``neutral_name``
        is ignored).
    gt_dir : path or GroundTruth
        The synth ground truth (``OUT/groundtruth`` or ``OUT``).
    neutral_name : str
        Name of the neutral scan, whose pose defines the rig's frame.
    faces, uv : optional
        The rig's triangles and UVs (OBJ convention), to make the texture mask.
    neutral_texture, textures : optional
        (S, S, 3) neutral texture and dict name -> (S, S, 3) expression textures
        (rig UV layout); with them each expression gets ``texture`` figures.
    texture_mask : (S, S) bool, optional
        Texels to compare; by default the scored face vertices' triangles.
    max_surface_mm : float
        Vertices farther than this from the neutral subject surface are not scored.

    Returns
    -------
    dict
        ``vertices``, ``scored``, ``scored_fraction``, ``neutral_surface_mm``
        (stats), ``expressions`` (name -> ``error_mm``, ``motion_mm``,
        ``surface_mm`` stats and optionally ``texture`` {psnr_db, mad}),
        ``summary`` (over expressions), ``missing`` (rig shapes without
        ground truth).
    """
    gt = gt_dir if isinstance(gt_dir, GroundTruth) else load_groundtruth(gt_dir)
    if neutral_name not in gt.poses:
        raise InputError(gt.folder, f"no pose for the neutral scan {neutral_name!r} "
                         f"(ground truth has: {', '.join(sorted(gt.poses))})")
    to_canon = np.linalg.inv(gt.poses[neutral_name])
    rig_n = _apply(to_canon, rig_neutral)

    # only triangles that can be within max_surface_mm of a rig vertex matter (a farther vertex is not
    # scored whatever its closest point): search the subject mesh inside the rig's box grown by that
    tri_lo = gt.vertices[gt.faces].min(axis=1)
    tri_hi = gt.vertices[gt.faces].max(axis=1)
    lo, hi = rig_n.min(axis=0) - max_surface_mm, rig_n.max(axis=0) + max_surface_mm
    near = np.flatnonzero(np.all((tri_hi >= lo) & (tri_lo <= hi), axis=1))
    closest, dist, sub_tri, bary = _exact_closest(gt.vertices, gt.faces[near], rig_n)
    tri = near[sub_tri]
    scored = gt.face_triangles[tri] & (dist <= max_surface_mm)
    idx = np.flatnonzero(scored)
    corners = gt.faces[tri[idx]]  # (S, 3)
    b = bary[idx]
    true_n = closest[idx]

    mask = texture_mask
    if mask is None and neutral_texture is not None and textures and faces is not None and uv is not None:
        mask = face_texture_mask(uv, faces, scored, np.asarray(neutral_texture).shape[:2])

    out = {"vertices": int(len(rig_n)), "scored": int(len(idx)),
           "scored_fraction": float(len(idx) / max(1, len(rig_n))),
           "neutral_surface_mm": stats(dist[idx]), "texture_texels": int(mask.sum()) if mask is not None else 0,
           "expressions": {}, "missing": []}
    skin_tris = gt.skin_triangles
    for name, shape in rig_shapes.items():
        if name == neutral_name:
            continue
        try:
            pos = gt.positions(name, neutral_name)
        except KeyError:
            out["missing"].append(name)
            continue
        true_e = np.einsum("sk,skc->sc", b, pos[corners])
        rig_e = _apply(to_canon, np.asarray(shape, dtype=np.float64))[idx]
        err = np.linalg.norm(rig_e - true_e, axis=1)
        motion = np.linalg.norm(true_e - true_n, axis=1)
        # distance to the true expression surface (its skin)
        _, surf, _, _ = MeshQuery(pos, gt.faces, face_mask=skin_tris).query(rig_e, k=16)
        entry = {"error_mm": stats(err), "motion_mm": stats(motion), "surface_mm": stats(surf)}
        entry.update(rigid_part(rig_e, true_e, motion))
        if mask is not None and textures is not None and name in textures and neutral_texture is not None:
            psnr, mad = texture_drift(neutral_texture, textures[name], mask)
            entry["texture"] = {"psnr_db": psnr, "mad": mad}
        out["expressions"][name] = entry
    out["summary"] = summarize(out["expressions"])
    return out


#: Skin points that move less than this (mm) in an expression are its *static* skin.
STATIC_MM = 0.2


def rigid_part(rig_e: np.ndarray, true_e: np.ndarray, motion: np.ndarray, *, static_mm: float = STATIC_MM,
               min_points: int = 50) -> dict:
    """How much of an expression's error is a rigid misalignment (a diagnostic of stage 3).

    On the expression's *static* skin (true motion below ``static_mm``, e.g. the
    forehead in jawOpen) any error comes from the rigid alignment or the
    correspondence; the best rigid transform taking the rig's static points
    onto their true positions measures the alignment's share.

    Returns ``static_error_mm`` (stats over the static points), ``rigid`` with
    ``rotation_deg``, ``translation_mm`` (displacement of the static points'
    centroid) and ``displacement_mm`` (mean displacement the transform makes
    over all scored points), and ``error_after_rigid_mm`` (stats over all
    scored points once it is applied); empty with fewer than ``min_points``
    static points.
    """
    static = motion < static_mm
    if static.sum() < min_points:
        return {}
    a, b = rig_e[static], true_e[static]
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    m = rigid_from_points(a, b)
    moved = transform_points(m, rig_e)
    angle = rotation_angle_deg(m[:3, :3])
    return {"static_points": int(static.sum()), "static_error_mm": stats(np.linalg.norm(a - b, axis=1)),
            "rigid": {"rotation_deg": angle, "translation_mm": float(np.linalg.norm(cb - ca)),
                      "displacement_mm": float(np.linalg.norm(moved - rig_e, axis=1).mean())},
            "error_after_rigid_mm": stats(np.linalg.norm(moved - true_e, axis=1))}


def summarize(expressions: dict) -> dict:
    """Figures over all expressions of one score (mean of the means, worst p95...)."""
    if not expressions:
        return {}
    e = list(expressions.values())

    def col(key, field):
        return np.array([x[key][field] for x in e], dtype=np.float64)

    s = {
        "expressions": len(e),
        "error_mean_mm": float(col("error_mm", "mean").mean()),
        "error_median_mm": float(np.median(col("error_mm", "median"))),
        "error_p95_worst_mm": float(col("error_mm", "p95").max()),
        "error_mean_worst_mm": float(col("error_mm", "mean").max()),
        "error_max_mm": float(col("error_mm", "max").max()),
        "motion_mean_mm": float(col("motion_mm", "mean").mean()),
        "surface_mean_mm": float(col("surface_mm", "mean").mean()),
    }
    if all("texture" in x for x in e):
        psnr = np.array([x["texture"]["psnr_db"] for x in e])
        s["psnr_min_db"] = float(psnr.min())
        s["psnr_mean_db"] = float(psnr.mean())
        s["mad_mean"] = float(np.mean([x["texture"]["mad"] for x in e]))
    return s


# --------------------------------------------------------------------------- a rig folder

def read_rig_dir(rig_dir: str | Path) -> dict:
    """Read a RIG_DIR's shapes, UVs and textures.

    Returns a dict with ``neutral_name``, ``names``, ``neutral`` (V, 3),
    ``shapes`` (name -> (V, 3)), ``faces``, ``uv`` (V, 2), ``neutral_texture``
    and ``textures`` (name -> (S, S, 3); absent files are skipped), ``metadata``.
    """

    rig_dir = Path(rig_dir)
    manifest = rig_dir / "rig.json"
    if not manifest.is_file():
        raise InputError(rig_dir, "not a rig folder (no rig.json)")
    meta = json.loads(manifest.read_text())
    neutral_name = meta.get("neutral", "neutral")
    names = list(meta.get("expressions", []))
    v, faces, tex, face_tex = read_obj(rig_dir / "shapes" / f"{neutral_name}.obj")
    uv = None
    if tex is not None:
        uv = np.zeros((len(v), 2))
        uv[faces.ravel()] = tex[face_tex.ravel()]
    shapes = {}
    for n in names:
        sv, sf, _, _ = read_obj(rig_dir / "shapes" / f"{n}.obj")
        if sv.shape != v.shape:
            raise InputError(rig_dir / "shapes" / f"{n}.obj", f"has {len(sv)} vertices, the neutral {len(v)}")
        shapes[n] = sv
    textures = {}
    neutral_texture = None
    if (rig_dir / "textures" / f"{neutral_name}.png").is_file():
        neutral_texture = read_image(rig_dir / "textures" / f"{neutral_name}.png")
        for n in names:
            p = rig_dir / "textures" / f"{n}.png"
            if p.is_file():
                textures[n] = read_image(p)
    return {"neutral_name": neutral_name, "names": names, "neutral": v, "shapes": shapes, "faces": faces, "uv": uv,
            "neutral_texture": neutral_texture, "textures": textures, "metadata": meta}


def score_rig_dir(rig_dir: str | Path, gt_dir: str | Path | GroundTruth, **kwargs) -> dict:
    """:func:`score_rig` of the rig written in ``rig_dir`` (shapes/*.obj, textures/*.png, rig.json),
    with each expression's ``alignment``: the rigid alignment the build applied (rig.json's
    ``quality[name]["alignment_mm"]``, after its refinement by the correspondence) against the
    exact one from the synth poses (:func:`scanrig.bench.alignment.alignment_errors`, over the
    rig's neutral vertices), where rig.json records it."""
    r = read_rig_dir(rig_dir)
    gt = gt_dir if isinstance(gt_dir, GroundTruth) else load_groundtruth(gt_dir)
    out = score_rig(r["neutral"], r["shapes"], gt, neutral_name=r["neutral_name"], faces=r["faces"],
                    uv=r["uv"], neutral_texture=r["neutral_texture"], textures=r["textures"] or None, **kwargs)
    meta = r["metadata"]
    quality, scale = meta.get("quality", {}), float(meta.get("mm_per_unit", 1.0))
    applied = {n: (np.asarray(q["alignment_mm"], np.float64), float(q.get("unit_mm_per_unit", scale)))
               for n, q in quality.items() if "alignment_mm" in q}
    errors = alignment_errors(applied, gt, r["neutral_name"], scale, np.asarray(r["neutral"]) * scale)
    for name, entry in out.get("expressions", {}).items():
        if name in errors:
            entry["alignment"] = errors[name]
    return out


def score_rig_object(rig, gt_dir: str | Path | GroundTruth, *, neutral_name: str | None = None, **kwargs) -> dict:
    """:func:`score_rig` of a :class:`scanrig.rig.Rig`."""
    neutral_name = neutral_name or rig.metadata.get("neutral", "neutral")
    return score_rig(rig.neutral, dict(zip(rig.names, rig.shapes)), gt_dir, neutral_name=neutral_name,
                     faces=rig.faces, uv=rig.uv, neutral_texture=rig.neutral_texture,
                     textures=dict(zip(rig.names, rig.textures)), **kwargs)
