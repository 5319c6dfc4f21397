"""Finishing the head map for ``scanrig capture``: confidence-weighted bilateral filter, hole filling, meshing.

The fused cylindrical map (:mod:`scanrig.capture_fusion`) is noisy where few
samples fell and has gaps (dropouts, grazing views); it is smoothed with an
edge-preserving filter that trusts well-sampled neighbours more, its largest
connected region kept, small holes filled from their borders, and
neighbouring cells triangulated into the scan's mesh.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..core import lazy_kernels


@lazy_kernels
def _bilateral_kernel():
    """The bilateral filter's loop over the map, compiled on first use."""
    import numba  # heavy: numba compiles on first use

    @numba.njit(cache=True, nogil=True)
    def kernel(r, conf, valid, radius, sigma_s, sigma_r, out):
        h, w = r.shape
        inv_s = -0.5 / (sigma_s * sigma_s)
        inv_r = -0.5 / (sigma_r * sigma_r)
        for y in range(h):
            for x in range(w):
                if not valid[y, x]:
                    out[y, x] = 0.0
                    continue
                r0 = r[y, x]
                num = 0.0
                den = 0.0
                for dy in range(-radius, radius + 1):
                    yy = y + dy
                    if yy < 0 or yy >= h:
                        continue
                    for dx in range(-radius, radius + 1):
                        xx = x + dx
                        if xx < 0 or xx >= w or not valid[yy, xx]:
                            continue
                        d = r[yy, xx] - r0
                        wgt = conf[yy, xx] * np.exp((dx * dx + dy * dy) * inv_s + d * d * inv_r)
                        num += wgt * r[yy, xx]
                        den += wgt
                out[y, x] = num / den if den > 0 else r0

    return kernel


def bilateral(r: np.ndarray, conf: np.ndarray, valid: np.ndarray, *, sigma_cells: float = 1.2,
              sigma_mm: float = 1.5) -> np.ndarray:
    """Edge-preserving smoothing of a radius map, each neighbour weighted by its confidence."""
    out = np.zeros_like(r, dtype=np.float64)
    radius = max(1, int(np.ceil(2.0 * sigma_cells)))
    _bilateral_kernel()(np.ascontiguousarray(r, np.float64), np.ascontiguousarray(conf, np.float64),
                        np.ascontiguousarray(valid, np.bool_), radius, float(sigma_cells), float(sigma_mm), out)
    return out


def clean_region(valid: np.ndarray, *, max_hole_cells: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """Largest connected region of a map mask with its small holes closed.

    Returns the region and the mask of filled holes.
    """

    v = cv2.morphologyEx(valid.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(v, connectivity=4)
    if n <= 1:
        return np.zeros_like(valid), np.zeros_like(valid)
    keep = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    region = lab == keep
    inv = (~region).astype(np.uint8)
    n2, lab2, stats2, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
    holes = np.zeros_like(region)
    h, w = region.shape
    for k in range(1, n2):
        x, y, bw, bh, area = stats2[k]
        touches = x == 0 or y == 0 or x + bw == w or y + bh == h
        if not touches and area <= max_hole_cells:
            holes |= lab2 == k
    return region | holes, holes


def fill_holes(r: np.ndarray, known: np.ndarray, holes: np.ndarray) -> np.ndarray:
    """Fill ``holes`` of a radius map from the surrounding ``known`` cells (membrane interpolation)."""

    if not holes.any():
        return r
    out = np.where(known, r, 0.0).astype(np.float32)
    m = known.astype(np.float32)
    # push-pull style: repeated normalised blurs, keeping known cells fixed
    cur = out.copy()
    for s in (8.0, 4.0, 2.0, 1.0):
        num = cv2.GaussianBlur(out * m, (0, 0), s)
        den = cv2.GaussianBlur(m, (0, 0), s)
        est = np.where(den > 1e-6, num / np.maximum(den, 1e-6), 0)
        cur = np.where(holes, est, cur)
    for _ in range(60):
        avg = cv2.blur(cur, (3, 3))
        cur = np.where(holes, avg, np.where(known, out, cur))
    return np.where(holes, cur, r)


def grid_mesh(valid: np.ndarray, pts: np.ndarray, *, max_edge_mm: float = 8.0) -> tuple[np.ndarray, np.ndarray,
                                                                                          np.ndarray]:
    """Triangulate neighbouring valid cells of a map.

    Returns vertices (N, 3) (``pts`` of the valid cells), faces (F, 3)
    outward facing, and the (N,) linear cell index of each vertex.
    """
    h, w = valid.shape
    cell = np.flatnonzero(valid.ravel())
    index = -np.ones(h * w, np.int64)
    index[cell] = np.arange(len(cell))
    index = index.reshape(h, w)
    a, b = index[:-1, :-1], index[:-1, 1:]  # top-left, top-right
    c, d = index[1:, :-1], index[1:, 1:]  # bottom-left, bottom-right
    faces = []
    full = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)
    # diagonal: split along the shorter one
    p = pts.reshape(h * w, 3)
    faces.append(np.stack([a[full], c[full], b[full]], 1))
    faces.append(np.stack([b[full], c[full], d[full]], 1))
    for tri, m in (((a, c, b), (a >= 0) & (c >= 0) & (b >= 0) & (d < 0)),
                   ((b, c, d), (b >= 0) & (c >= 0) & (d >= 0) & (a < 0)),
                   ((a, c, d), (a >= 0) & (c >= 0) & (d >= 0) & (b < 0)),
                   ((a, d, b), (a >= 0) & (d >= 0) & (b >= 0) & (c < 0))):
        faces.append(np.stack([tri[0][m], tri[1][m], tri[2][m]], 1))
    f = np.concatenate(faces).astype(np.int64)
    v = p[cell]
    e = np.maximum.reduce([np.linalg.norm(v[f[:, i]] - v[f[:, (i + 1) % 3]], axis=1) for i in range(3)])
    f = f[e <= max_edge_mm]
    # drop vertices no triangle uses (OBJ readers mishandle them)
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    remap = -np.ones(len(v), np.int64)
    remap[used] = np.arange(int(used.sum()))
    return v[used], remap[f], cell[used]
