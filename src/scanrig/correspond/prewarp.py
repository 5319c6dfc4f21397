"""Landmark pre-warp of stage 5 (correspond): a piecewise-affine field from point pairs.

Step 1 of :func:`scanrig.correspond.correspond`.  A Delaunay triangulation of
the neutral's (target) points, plus fixed anchors on the map border, is mapped
triangle by triangle, affinely, onto the expression's (source) points
(:func:`prewarp_field`), removing the large motion before the dense flow.
Landmarks that would fold the map over itself are dropped (``_triangulate``),
and isolated detector blunders that a coarse independent flow contradicts are
rejected before that (``_vet_landmarks``).

Convention
----------
Map pixels ``(x, y) = (column, row)``, pixel centres at integers; the field is
indexed by target pixel ``[row, col]`` and holds source map coordinates ``(x, y)``.
"""

from __future__ import annotations

import math
import types

import cv2
import numpy as np
from scipy.spatial import Delaunay

from ..core import LEFT_BROW, LEFT_EYE, RIGHT_BROW, RIGHT_EYE, lazy_kernels, sample_texture
from ..unwrap import Cylinder, FaceMaps
from .flow import dense_flow

__all__ = ["CLOSED_LID_GAP_PX", "CLOSING_EYE_RATIO", "DETECTED_LID_BAND", "LID_BAND", "closing_eyes",
           "eye_closure_weight", "pin_closing_corners", "prewarp_field", "prewarp_in_3d", "uncross_lids"]

#: Two map points closer than this (pixels) are one point for the triangulation.
_MIN_POINT_SEPARATION = 1.0


def _border_anchors(shape: tuple[int, int], anchors) -> np.ndarray:
    """(A, 2) fixed points: the four map corners first, then the rest."""
    h, w = shape
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], dtype=np.float64)
    if isinstance(anchors, (int, np.integer)):
        n = int(anchors)
        if n < 1:
            raise ValueError(f"anchors must be >= 1 segments per border edge, got {n}")
        xs = np.linspace(0, w - 1, n + 1)[1:-1]
        ys = np.linspace(0, h - 1, n + 1)[1:-1]
        edge = np.concatenate([
            np.stack([xs, np.zeros_like(xs)], 1), np.stack([xs, np.full_like(xs, h - 1)], 1),
            np.stack([np.zeros_like(ys), ys], 1), np.stack([np.full_like(ys, w - 1), ys], 1),
        ])
    else:
        edge = np.asarray(anchors, dtype=np.float64).reshape(-1, 2)
    return np.concatenate([corners, edge])


def _signed_area2(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


def _triangulate(src: np.ndarray, tgt: np.ndarray, removable: np.ndarray):
    """Delaunay of ``tgt``; drop removable points until no source triangle is flipped.

    A flipped (or collapsed to negative area) source triangle folds the
    pre-warp over itself; the landmark whose displacement disagrees most with
    its neighbours' is the likely detector error, and is dropped.

    Returns ``(keep, triangles)``: a bool mask over the points and (T, 3) int
    indices into the kept points.
    """

    keep = np.ones(len(tgt), dtype=bool)
    while True:
        idx = np.flatnonzero(keep)
        tri = Delaunay(tgt[idx]).simplices.astype(np.int64)
        area_t = _signed_area2(tgt[idx], tri)
        area_s = _signed_area2(src[idx], tri)
        # orient every triangle counter-clockwise in the target
        flip = area_s * np.sign(area_t) < -1e-9 * np.abs(area_t)
        bad = np.unique(tri[flip])
        bad = bad[removable[idx[bad]]]
        if not flip.any() or bad.size == 0:
            return keep, tri
        disp = src[idx] - tgt[idx]
        scores = []
        for v in bad:
            ring = np.unique(tri[(tri == v).any(axis=1)])
            ring = ring[ring != v]
            scores.append(np.linalg.norm(disp[v] - np.median(disp[ring], axis=0)))
        keep[idx[bad[int(np.argmax(scores))]]] = False


@lazy_kernels
def _kernels() -> types.SimpleNamespace:
    """The numba loop of the pre-warp, compiled on first use (once per process, cached on disk).

    ``affine_field`` rasterises the piecewise-affine field in one pass (~5 ms
    at 1024x1024, against ~65 ms for per-triangle warpAffine and ~300 ms for a
    dense ``find_simplex``, toolchain note).  ``nogil`` lets expressions run
    in parallel threads.
    """
    import numba  # heavy: numba compiles on first use

    jit = numba.njit(cache=True, nogil=True, fastmath=False)

    @jit
    def affine_field(tgt, src, tris, out, disp, label):
        height, width = label.shape
        for py in range(height):
            for px in range(width):
                label[py, px] = -1
        for t in range(tris.shape[0]):
            i0, i1, i2 = tris[t, 0], tris[t, 1], tris[t, 2]
            ax, ay = tgt[i0, 0], tgt[i0, 1]
            bx, by = tgt[i1, 0], tgt[i1, 1]
            cx, cy = tgt[i2, 0], tgt[i2, 1]
            area2 = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
            if abs(area2) < 1e-12:
                continue
            inv = 1.0 / area2
            # barycentric weights are affine in (px, py): w = gx * px + gy * py + g0
            g0x, g0y = -(cy - by) * inv, (cx - bx) * inv
            g00 = (bx * cy - by * cx) * inv
            g1x, g1y = -(ay - cy) * inv, (ax - cx) * inv
            g10 = (cx * ay - cy * ax) * inv
            y0 = max(int(np.ceil(min(ay, by, cy) - 1e-6)), 0)
            y1 = min(int(np.floor(max(ay, by, cy) + 1e-6)), height - 1)
            xlo = max(int(np.ceil(min(ax, bx, cx) - 1e-6)), 0)
            xhi = min(int(np.floor(max(ax, bx, cx) + 1e-6)), width - 1)
            for py in range(y0, y1 + 1):
                # the row's span: where all three weights are >= 0 (scanline interval)
                lo, hi = float(xlo), float(xhi)
                for gx, c0 in ((g0x, g0y * py + g00), (g1x, g1y * py + g10),
                               (-g0x - g1x, 1.0 - (g0y + g1y) * py - g00 - g10)):
                    if abs(gx) < 1e-15:
                        if c0 < -1e-9:
                            hi = -1.0
                    elif gx > 0:
                        lo = max(lo, (-1e-9 - c0) / gx)
                    else:
                        hi = min(hi, (-1e-9 - c0) / gx)
                for px in range(max(int(np.ceil(lo - 1e-9)), xlo), min(int(np.floor(hi + 1e-9)), xhi) + 1):
                    w0 = g0x * px + g0y * py + g00
                    w1 = g1x * px + g1y * py + g10
                    w2 = 1.0 - w0 - w1
                    if w0 < -1e-9 or w1 < -1e-9 or w2 < -1e-9:
                        continue
                    sx = w0 * src[i0, 0] + w1 * src[i1, 0] + w2 * src[i2, 0]
                    sy = w0 * src[i0, 1] + w1 * src[i1, 1] + w2 * src[i2, 1]
                    out[py, px, 0] = sx
                    out[py, px, 1] = sy
                    disp[py, px, 0] = sx - px
                    disp[py, px, 1] = sy - py
                    label[py, px] = t
        for py in range(height):  # identity where no triangle covers (never, with the corner anchors)
            for px in range(width):
                if label[py, px] < 0:
                    out[py, px, 0] = px
                    out[py, px, 1] = py
                    disp[py, px, 0] = 0.0
                    disp[py, px, 1] = 0.0

    @jit
    def lifted_field(label, tris, tgt, motion, known, position, valid, field, origin, rot, ranges, n, out):
        """:func:`prewarp_in_3d` per pixel: the triangle's barycentric blend of its corners' 3D
        motion added to the neutral's point, projected through the cylinder (``ranges``: theta0,
        theta1, h0, h1), blended with ``field`` by the corners' ``known`` weights."""
        height, width = label.shape
        t0, t1, h0, h1 = ranges[0], ranges[1], ranges[2], ranges[3]
        for py in range(height):
            for px in range(width):
                out[py, px, 0] = field[py, px, 0]
                out[py, px, 1] = field[py, px, 1]
                t = label[py, px]
                if t < 0 or not valid[py, px]:
                    continue
                i0, i1, i2 = tris[t, 0], tris[t, 1], tris[t, 2]
                ax, ay = tgt[i0, 0], tgt[i0, 1]
                abx, aby = tgt[i1, 0] - ax, tgt[i1, 1] - ay
                acx, acy = tgt[i2, 0] - ax, tgt[i2, 1] - ay
                area2 = abx * acy - acx * aby
                if abs(area2) < 1e-12:
                    continue
                qx, qy = px - ax, py - ay
                w1 = (qx * acy - acx * qy) / area2
                w2 = (abx * qy - qx * aby) / area2
                w0 = 1.0 - w1 - w2
                lx = position[py, px, 0] + w0 * motion[i0, 0] + w1 * motion[i1, 0] + w2 * motion[i2, 0] - origin[0]
                ly = position[py, px, 1] + w0 * motion[i0, 1] + w1 * motion[i1, 1] + w2 * motion[i2, 1] - origin[1]
                lz = position[py, px, 2] + w0 * motion[i0, 2] + w1 * motion[i1, 2] + w2 * motion[i2, 2] - origin[2]
                x = lx * rot[0, 0] + ly * rot[1, 0] + lz * rot[2, 0]
                y = lx * rot[0, 1] + ly * rot[1, 1] + lz * rot[2, 1]
                z = lx * rot[0, 2] + ly * rot[1, 2] + lz * rot[2, 2]
                col = (math.atan2(x, z) - t0) / (t1 - t0) * n - 0.5
                row = (h1 - y) / (h1 - h0) * n - 0.5
                weight = w0 * known[i0] + w1 * known[i1] + w2 * known[i2]
                out[py, px, 0] = weight * col + (1.0 - weight) * field[py, px, 0]
                out[py, px, 1] = weight * row + (1.0 - weight) * field[py, px, 1]

    return types.SimpleNamespace(affine_field=affine_field, lifted_field=lifted_field)


def prewarp(source_pts, target_pts, *, shape, anchors=8, n_protected=0):
    """Pre-warp field plus what it did (see :func:`prewarp_field`).

    The first ``n_protected`` points (pins) are never dropped.  Returns
    ``(field, info)``; ``info`` holds ``triangles`` (T, 3) into ``points``
    (``points`` = (N, 2, 2) kept [source, target] pairs, anchors included),
    ``label`` (H, W) triangle per pixel, ``displacement`` (H, W, 2) the field
    minus the pixel coordinates, ``kept`` / ``dropped`` indices into the given
    points.
    """
    h, w = shape
    src = np.asarray(source_pts, dtype=np.float64).reshape(-1, 2)
    tgt = np.asarray(target_pts, dtype=np.float64).reshape(-1, 2)
    if src.shape != tgt.shape:
        raise ValueError(f"source_pts {src.shape} and target_pts {tgt.shape} differ in shape")
    anc = _border_anchors((h, w), anchors)
    n_anc = len(anc)
    n_corner = 4
    # priority: corners (coverage), protected points (pins), landmarks, other anchors
    order_src = np.concatenate([anc[:n_corner], src, anc[n_corner:]])
    order_tgt = np.concatenate([anc[:n_corner], tgt, anc[n_corner:]])
    given = np.concatenate([np.full(n_corner, -1), np.arange(len(src)), np.full(n_anc - n_corner, -1)])
    ok = np.isfinite(order_src).all(1) & np.isfinite(order_tgt).all(1)
    ok &= (order_tgt[:, 0] >= 0) & (order_tgt[:, 0] <= w - 1) & (order_tgt[:, 1] >= 0) & (order_tgt[:, 1] <= h - 1)
    accepted: list[int] = []
    for i in range(len(order_tgt)):
        if not ok[i]:
            continue
        if accepted:
            d = np.linalg.norm(order_tgt[accepted] - order_tgt[i], axis=1)
            if d.min() < _MIN_POINT_SEPARATION:
                continue
        accepted.append(i)
    acc = np.array(accepted)
    p_src, p_tgt, p_given = order_src[acc], order_tgt[acc], given[acc]
    removable = (p_given >= n_protected)  # landmarks only; corners/anchors/pins stay
    keep, tri = _triangulate(p_src, p_tgt, removable)
    p_src, p_tgt, p_given = p_src[keep], p_tgt[keep], p_given[keep]

    out = np.empty((h, w, 2), dtype=np.float32)
    disp = np.empty((h, w, 2), dtype=np.float32)
    label = np.empty((h, w), dtype=np.int32)
    _kernels().affine_field(p_tgt, p_src, tri, out, disp, label)
    kept = p_given[p_given >= 0]
    dropped = np.setdiff1d(np.arange(len(src)), kept)
    info = {"triangles": tri, "points": np.stack([p_src, p_tgt], 1), "label": label,
            "displacement": disp, "kept": kept, "dropped": dropped}
    return out, info


def prewarp_field(source_pts, target_pts, *, shape, anchors=8) -> np.ndarray:
    """Piecewise-affine pre-warp: source coordinates for every target pixel.

    A Delaunay triangulation of the **target** points (plus fixed anchors on
    the map border) is mapped triangle by triangle, affinely, onto the same
    triangles of the source points.  Anchors do not move: the maps are rigidly
    aligned, so far from the face nothing does.

    Parameters
    ----------
    source_pts, target_pts : (N, 2) float
        Corresponding points, map pixels ``(x, y)``.  Non-finite points, target
        points outside the map and points within 1 px of an earlier one are
        ignored.
    shape : (int, int)
        ``(H, W)`` of the maps.
    anchors : int or (A, 2) float
        Number of segments per border edge for evenly spaced border anchors
        (8: one anchor every 128 px at 1024), or explicit fixed points.  The
        four map corners are always anchors.

    Returns
    -------
    (H, W, 2) float32
        ``field[row, col] = (x, y)`` in the source map.  Each target point maps
        exactly onto its source point, and the map is affine inside each
        triangle.  A point whose triangles would be flipped in the source (a
        fold-over: two landmarks crossing) is dropped from the triangulation,
        the one disagreeing most with its neighbours first.

    Convention
    ----------
    Map pixels, ``(x, y) = (col, row)``, pixel centres at integers.
    """
    out, _ = prewarp(source_pts, target_pts, shape=shape, anchors=anchors)
    return out


def _surface_points(maps: FaceMaps, xy: np.ndarray, cylinder: Cylinder) -> np.ndarray:
    """(N, 3) head-frame points (mm) the maps show at map pixels ``xy`` (N, 2), bilinearly; NaN where
    any pixel of the 2x2 footprint has no data, or where the blend does not project back onto ``xy``
    (within 1 px): across a fold of the surface, such as an open jaw's chin over its underside."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    points = sample_texture(maps.position, xy, outside="nan").reshape(-1, 3).astype(np.float64)
    seen = sample_texture(np.asarray(maps.valid, np.float32), xy, outside="nan").reshape(-1)
    points[~(seen > 0.999)] = np.nan
    have = np.isfinite(points).all(1)
    off = np.linalg.norm(cylinder.to_map(points[have])[0] - xy[have], axis=1) > 1.0
    points[np.flatnonzero(have)[off]] = np.nan
    return points


def prewarp_in_3d(field: np.ndarray, info: dict, source: FaceMaps, target: FaceMaps,
                  cylinder: Cylinder) -> np.ndarray:
    """The pre-warp with each triangle interpolating its corners' motion on the head, not in the map.

    :func:`prewarp` interpolates the points' map motion: a point between an open jaw's chin (which
    drops and moves back, straight down the map) and the static border then moves straight down
    the map too.  On the head, the same backwards motion carries the jaw's sides round the
    cylinder, towards the ears: interpolating the motion in 3D and projecting it back onto the map
    follows that (on the tuning subjects' open jaws, the median pre-warp error on the jaw's sides
    13-28 -> 11-19 px at 512).  Each pair's 3D motion is the expression's surface point at its
    source pixel minus the neutral's at its target pixel (the border anchors do not move).  Where
    either map has no data at a pair, its motion is its map motion at the neutral's radius, and
    towards it the field fades to the map's interpolation, which holds at the pair itself (the
    blend is continuous across the triangles' edges).

    Parameters
    ----------
    field : (H, W, 2) float
        The pre-warp (:func:`prewarp`), source map coordinates per target pixel.
    info : dict
        What :func:`prewarp` returned with it: its ``points``, ``triangles`` and ``label``.
    source, target : FaceMaps
        Expression and neutral maps (head frame, mm), both in ``cylinder``'s UV.
    cylinder : Cylinder
        The maps' cylinder.

    Returns
    -------
    (H, W, 2) float32
        The field, changed where the neutral has data; each point pair still maps onto its source
        (within the pixel its surface points are checked to project back to).
    """
    pairs = np.asarray(info["points"], np.float64)
    triangles, label = np.asarray(info["triangles"]), np.asarray(info["label"])
    src_xy, tgt_xy = np.ascontiguousarray(pairs[:, 0]), np.ascontiguousarray(pairs[:, 1])
    h, w = label.shape
    target_points = _surface_points(target, tgt_xy, cylinder)
    motion = _surface_points(source, src_xy, cylinder) - target_points
    known = np.isfinite(motion).all(1)
    still = (src_xy == tgt_xy).all(1)  # the border anchors
    motion[still], known[still] = 0.0, True
    seen = np.asarray(target.valid, bool)
    flat = np.flatnonzero(~known)
    if len(flat):  # the map motion at the neutral's radius there (or its typical radius)
        radii = cylinder.to_map(np.asarray(target.position, np.float64)[seen][::16])[1]
        radius = np.full(len(flat), float(np.median(radii)) if len(radii) else 1.0)
        have = np.isfinite(target_points[flat]).all(1)
        radius[have] = cylinder.to_map(target_points[flat][have])[1]
        motion[flat] = cylinder.from_map(src_xy[flat], radius) - cylinder.from_map(tgt_xy[flat], radius)

    out = np.empty((h, w, 2), np.float32)
    _kernels().lifted_field(label, np.ascontiguousarray(triangles, np.int64), tgt_xy, np.ascontiguousarray(motion),
                            known.astype(np.float64), np.asarray(target.position, np.float32), seen,
                            np.ascontiguousarray(field, np.float32), cylinder.origin, cylinder.rotation,
                            np.array([*cylinder.theta_range, *cylinder.height_range]), float(cylinder.resolution), out)
    return out


def _vet_landmarks(src_img: np.ndarray, tgt_img: np.ndarray, src_pts: np.ndarray, tgt_pts: np.ndarray) -> np.ndarray:
    """(N,) bool: landmarks to reject as gross detection errors.

    A landmark is rejected only when it is an isolated outlier (a nose tip
    found below the mouth): its displacement differs by more than 25 px (5 mm
    at 1024) from every Delaunay neighbour's, and a coarse DIS flow on the
    un-warped flow images (1/8 resolution at 1024, ~10 ms for both
    directions), forward-backward consistent there, disagrees with it by more
    than 25 px while agreeing with its neighbours at least 3x better.  Lips
    parting in a jaw-open move apart, but each lip landmark moves like the
    ones beside it, so none is isolated, and the coarse flow cannot resolve a
    lip line anyway.
    """
    n = len(tgt_pts)
    out = np.zeros(n, dtype=bool)
    if n < 4:
        return out

    h, w = tgt_img.shape
    scale = w / 1024.0
    level = max(0, int(round(math.log2(max(w, 1) / 128.0))))
    fwd = dense_flow(src_img, tgt_img, finest_scale=level, refine_iterations=0)
    bwd = dense_flow(tgt_img, src_img, finest_scale=level, refine_iterations=0)
    f = sample_texture(fwd, tgt_pts, outside="nan")
    fb = np.linalg.norm(f + sample_texture(bwd, tgt_pts + f, outside="nan"), axis=1)
    disagree = np.linalg.norm((src_pts - tgt_pts) - f, axis=1)
    disagree = np.where(np.isfinite(disagree), disagree, 0.0)
    fb = np.where(np.isfinite(fb), fb, np.inf)
    try:
        tri = Delaunay(tgt_pts)
    except Exception:  # degenerate (collinear) landmarks: nothing to compare with
        return out
    indptr, nbrs = tri.vertex_neighbor_vertices
    disp = src_pts - tgt_pts
    for i in range(n):
        ring = nbrs[indptr[i]:indptr[i + 1]]
        if ring.size == 0:
            continue
        ref = max(float(np.median(disagree[ring])), 2.0 * scale)
        isolated = np.linalg.norm(disp[ring] - disp[i], axis=1).min() > 25.0 * scale
        out[i] = isolated and fb[i] < 3.0 * scale and disagree[i] > 25.0 * scale and disagree[i] > 3.0 * ref
    return out


#: dlib 68 indices of each eye's contour (outer corner, two upper-lid points, inner corner, two
#: lower-lid points) and of the brow above it, on the subject's right and left.
_EYES = ((np.array(RIGHT_EYE), np.array(RIGHT_BROW)), (np.array(LEFT_EYE), np.array(LEFT_BROW)))
#: How far up the upper lid towards the brow a closing eye follows the pre-warp (the rest of the
#: lid skin is the flow's: the lid folds as it closes, which the pre-warp's linear stretch between
#: lid and brow overstates).  Measured on the population's tuning subjects with the lid points
#: refined on the maps (:func:`scanrig.landmarks.refine_lids`): blink error mean / p95 0.25:
#: 0.18-0.46 / 0.61-1.40 mm, 2/3 (before the refinement): 0.21-0.50 / 0.93-1.62 mm, the lids
#: closing alike.
LID_BAND = 0.25
#: The same for an eye whose lid points are the detector's (not refined on the maps): they stop
#: short of the closed lid, and the pre-warp over more of the lid makes up part of that (the
#: built-in subject's smileBlink: 46 % of the truth's closure with 2/3, 6 % with LID_BAND).
DETECTED_LID_BAND = 2.0 / 3.0


#: An eye is closing when its opening in the expression (the mean distance between its facing
#: upper and lower lid points) is under this share of the neutral's.
CLOSING_EYE_RATIO = 0.6


def closing_eyes(source_pts: np.ndarray, target_pts: np.ndarray, usable: np.ndarray, *,
                 max_ratio: float = CLOSING_EYE_RATIO) -> tuple[bool, bool]:
    """Which eyes (subject's right, left) close in the expression.

    An eye closes when its opening in ``source_pts`` is under ``max_ratio``
    of its opening in ``target_pts``, over the facing upper/lower lid pairs
    usable in both; an eye without such a pair is not closing.

    Parameters
    ----------
    source_pts, target_pts : (68, 2) float
        Expression and neutral landmarks, map pixels ``(x, y)`` (or any (68, D) points: the build
        asks it of the rig's lid vertices, in mm).
    usable : (68,) bool
    """
    src = np.asarray(source_pts, np.float64)
    tgt = np.asarray(target_pts, np.float64)
    usable = np.asarray(usable, bool)
    out = []
    for eye, _ in _EYES:
        pairs = [(u, d) for u, d in zip(eye[[1, 2]], eye[[5, 4]]) if usable[u] and usable[d]]
        if not pairs:
            out.append(False)
            continue
        open_src = np.mean([np.linalg.norm(src[u] - src[d]) for u, d in pairs])
        open_tgt = np.mean([np.linalg.norm(tgt[u] - tgt[d]) for u, d in pairs])
        out.append(bool(open_src < max_ratio * max(open_tgt, 1e-6)))
    return out[0], out[1]


def pin_closing_corners(source_pts: np.ndarray, target_pts: np.ndarray, usable: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """The expression's landmarks with a closing eye's corners put where the neutral has them.

    The lids close between the eye's corners, and the corners stay: the
    canthi are tied to the orbit's rim (the canthal tendons).  Both maps are
    in the neutral's head frame once the expression is rigidly aligned, so a
    point fixed to the skull has the same map pixel in both.  A detector,
    though, reads a closed eye's corners off the line of its lashes: on the
    population's tuning blinks (seeds 100-111, maps at 512) its corners were
    5.1 px off the true corners' motion on average and up to 12 px, where
    the true corners moved under 2.6 px; pinned, 1.3 px off.  A corner off
    the skull's place drags the lid skin along the eye in the pre-warp, and
    the closed lids meet askew (the quick population's tuning builds, lid
    closure mean over the eyes: 57 % of the truth's as detected, 60 %
    pinned; blink's error 0.594 -> 0.586 mm).

    Parameters
    ----------
    source_pts, target_pts : (68, 2) float
        Expression and neutral landmarks, map pixels ``(x, y)``; NaN where unknown.
    usable : (68,) bool
        Landmarks the pre-warp uses.  A closing eye's corner becomes usable
        where the neutral has it (finite in ``target_pts``), even where the
        expression's detection was left out.

    Returns
    -------
    points : (68, 2) float64
        A copy of ``source_pts``, closing eyes' corners replaced.
    usable : (68,) bool
        A copy of ``usable``, those corners usable.
    """
    out = np.array(source_pts, dtype=np.float64, copy=True)
    tgt = np.asarray(target_pts, np.float64)
    ok = np.array(usable, dtype=bool, copy=True)
    for (eye, _), closing in zip(_EYES, closing_eyes(out, tgt, ok)):
        if not closing:
            continue
        for corner in eye[[0, 3]]:
            if np.isfinite(tgt[corner]).all():
                out[corner] = tgt[corner]
                ok[corner] = True
    return out, ok


def eye_closure_weight(source_pts: np.ndarray, target_pts: np.ndarray, usable: np.ndarray, *,
                       shape: tuple[int, int], max_ratio: float = CLOSING_EYE_RATIO,
                       refined_eyes: tuple[bool, bool] = (False, False)) -> np.ndarray | None:
    """Where a closing eye's lids should follow the landmarks' pre-warp rather than the flow.

    When an eye closes, the upper lid stretches down over the eyeball: the
    neutral's thin band of lid skin becomes the whole closed lid, and the
    eyeball disappears under it.  No optical flow follows a stretch of that
    size (its confidence collapses there, and the rig would keep the neutral's
    open eye), but the pre-warp does: the lid landmarks move with the lid.  For
    every eye whose opening in the expression is under ``max_ratio`` of the
    neutral's, this returns a weight that is 1 over the neutral's eye and its
    upper lid (up to :data:`LID_BAND` of the way to the brow for an eye in
    ``refined_eyes``, :data:`DETECTED_LID_BAND` for one whose lid points are
    the detector's) and fades out over about a fifth of the eye's width, else
    None.

    Parameters
    ----------
    source_pts, target_pts : (68, 2) float
        Expression and neutral landmarks, map pixels ``(x, y)``.
    usable : (68,) bool
        Landmarks that the pre-warp used.  An eye needs one upper/lower lid
        pair; a lid point missing (on a hole of the neutral, as eyes often
        are) takes its partner's place mirrored across the eye.  The corners
        only outline the neutral's eye: one the pre-warp left out (an outlier
        of the expression's detection) is taken where the neutral has it
        (finite in ``target_pts``).
    shape : (H, W)
    refined_eyes : (bool, bool)
        Subject's right and left eye: lid points refined on the maps
        (:func:`scanrig.landmarks.paired_lids`).

    Returns
    -------
    (H, W) float32 in [0, 1], or None when no eye closes.
    """

    src = np.asarray(source_pts, np.float64)
    tgt = np.asarray(target_pts, np.float64)
    usable = np.asarray(usable, bool)
    weight = np.zeros(shape, np.float32)
    closing = False
    closes_now = closing_eyes(src, tgt, usable, max_ratio=max_ratio)
    for (eye, brow), refined, closes in zip(_EYES, refined_eyes, closes_now):
        band = LID_BAND if refined else DETECTED_LID_BAND
        corners, upper, lower = eye[[0, 3]], eye[[1, 2]], eye[[5, 4]]  # lower[i] is below upper[i]
        if not closes or not np.isfinite(tgt[corners]).all():
            continue
        closing = True
        contour = tgt[eye].copy()
        c0, c1 = contour[0], contour[3]
        axis = (c1 - c0) / max(float(np.linalg.norm(c1 - c0)), 1e-6)
        mid = 0.5 * (c0 + c1)
        for lid in (upper, lower):  # a lid point on a hole of the neutral: its partner, mirrored
            for i, j in ((0, 1), (1, 0)):
                if not usable[lid[i]] and usable[lid[j]]:
                    q = tgt[lid[j]]
                    contour[eye.tolist().index(lid[i])] = q - 2.0 * ((q - mid) @ axis) * axis
        if not (usable[upper].any() and usable[lower].any()):
            continue
        width = float(np.linalg.norm(c1 - c0))
        if usable[brow].all():
            contour[1:3] += band * (tgt[brow].mean(0) - contour[1:3]) * [0.0, 1.0]
        else:
            contour[1:3] -= [0.0, band * 0.6 * width]  # a brow sits about 0.6 eye widths above
        mask = np.zeros(shape, np.uint8)
        cv2.fillPoly(mask, [np.rint(contour * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)
        soft = cv2.GaussianBlur(mask.astype(np.float32) / 255.0, (0, 0), max(1.0, width / 9.0))
        weight = np.maximum(weight, np.clip(2.0 * soft, 0.0, 1.0))  # 1 inside, fading outside
    return weight if closing else None


#: A closing eye's upper lid point stays this far (map pixels at 1024, scaled with the width) above
#: its lower partner in the pre-warp: lids meet, they do not cross.
CLOSED_LID_GAP_PX = 3.0


def uncross_lids(source_pts: np.ndarray, usable: np.ndarray, *, width: int) -> np.ndarray:
    """The expression's landmarks with each upper lid point kept above its lower partner.

    A closed eye's detected (or refined) upper lid lands on the lower lid, and
    by a pixel's noise below it; the pre-warp's triangles between the two lids
    then fold over, and :func:`prewarp` drops the lid point as a detector error,
    so the eye stays open.  The lids meet but never cross: an upper point
    below ``lower - gap`` (:data:`CLOSED_LID_GAP_PX`) is raised to it.

    Parameters
    ----------
    source_pts : (68, 2) float
        Expression landmarks, map pixels ``(x, y)`` (y grows downwards).
    usable : (68,) bool
        Only pairs of usable points are adjusted.
    width : int
        Map width, px.

    Returns
    -------
    (68, 2) float64
        A copy, lids uncrossed.
    """
    out = np.array(source_pts, dtype=np.float64, copy=True)
    usable = np.asarray(usable, bool)
    gap = CLOSED_LID_GAP_PX * width / 1024.0
    for eye, _ in _EYES:
        for up, down in ((eye[1], eye[5]), (eye[2], eye[4])):
            if usable[up] and usable[down]:
                out[up, 1] = min(out[up, 1], out[down, 1] - gap)
    return out
