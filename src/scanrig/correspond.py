"""Stage 5, correspond: dense correspondence from an expression's maps to the neutral's.

For every pixel of the neutral (*target*) map we find the pixel of the
expression (*source*) map that shows the same skin, in three steps (paper,
section 4.3):

1. **pre-warp**: a Delaunay triangulation of the neutral's landmarks (those
   found in both scans, plus pinned points and fixed anchors on the map border)
   maps each neutral triangle affinely onto the expression's triangle, removing
   the large motion (:func:`prewarp_field`).  Landmarks that would fold the map
   over itself, and isolated blunders that a coarse independent flow
   contradicts, are left out first;
2. **dense flow**: OpenCV DIS optical flow from the neutral to the pre-warped
   expression, computed on a local-contrast-normalised luminance image that
   keeps skin texture and discards the shading of indoor captures
   (:func:`flow_image`, :func:`dense_flow`).  A forward-backward check and a
   photometric residual give a per-pixel confidence; low-confidence flow (a
   mouth interior the neutral never showed, skin the expression hides, painted
   occlusions) and its immediate neighbourhood are replaced by a smooth
   multi-scale fill from confident neighbours, so the correspondence degrades
   gracefully (stretches) instead of tearing or spiking;
3. **compose and resample**: ``source_xy = prewarp(target_xy + flow)``; the
   expression's position, colour and normal maps are resampled there
   (:func:`warp_maps`), giving the expression in the neutral's UV.  Only
   trusted correspondences are marked valid, so the rig never reads a mouth
   interior as lip.

At 1024x1024 :func:`correspond` takes ~250 ms on 2 cores (see
``Correspondence.stats["timings_ms"]``); the numba loops it uses compile once
and are cached on disk.

Two user aids for hard cases come from an optional ``SCANS_DIR/<name>.edits.json``
(:func:`load_edits`): painted occlusion polygons, blanked out of the flow
images, and pinned point pairs, drawn as small black dots in both flow images
and honoured exactly by the pre-warp.

Convention
----------
Map pixels are ``(x, y) = (column, row)`` with pixel centres at integers; a map
of width ``W`` spans ``[-0.5, W - 0.5]`` (OpenCV ``remap`` convention, see
ARCHITECTURE.md).  Every field returned here is indexed by **target (neutral)**
pixel ``[row, col]`` and holds **source (expression)** map coordinates
``(x, y)`` (or displacements in pixels).  Edits use normalised image coordinates
``u = (x + 0.5) / W``, ``v = (y + 0.5) / H``: fractions of the map's width and
height from its top-left corner (``v`` down), as an image editor reports them.  Sizes that depend on
resolution (blur widths, dot radii, thresholds) are given for a 1024-pixel-wide
map and scale with ``W / 1024``.
"""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError
from .unwrap import FaceMaps

__all__ = [
    "Correspondence",
    "Edits",
    "correspond",
    "dense_flow",
    "find_edits",
    "flow_image",
    "load_edits",
    "prewarp_field",
    "warp_maps",
]

#: Suffix of the optional per-expression edits file beside the scans.
EDITS_SUFFIX = ".edits.json"

#: Grey level of "no information" in flow images (the mean of a normalised image).
NEUTRAL_GREY = 128
#: Grey levels per local standard deviation in flow images (+-4 sigma fit in uint8).
_GREY_PER_SIGMA = 32.0
#: Luminance contrast below which texture counts as flat (avoids amplifying noise).
_LCN_EPS = 0.005
#: Forward-backward inconsistency at which confidence falls to 1/e: this many times the pair's
#: median inconsistency, at least the minimum (px at 1024).
_FB_TOL_FACTOR = 4.0
_FB_TOL_PX = 1.5
#: Photometric residual (local std units) at which confidence falls to 1/e: this many times
#: the pair's median residual, at least the minimum.
_PHOTO_TOL_FACTOR = 4.0
_PHOTO_TOL_MIN = 0.25
#: Confidence is eroded by this radius (px at 1024): neighbours of untrusted flow are suspect.
_CONF_ERODE_PX = 4.0
#: Flow with confidence below LO is replaced by the smooth fill, above HI kept, blended between.
_BLEND_LO, _BLEND_HI = 0.1, 0.5
#: Two map points closer than this (pixels) are one point for the triangulation.
_MIN_POINT_SEPARATION = 1.0


# --------------------------------------------------------------------------- edits


@dataclass
class Edits:
    """User aids for one expression (paper, section 4.3).

    Attributes
    ----------
    occlusion_source : list of (P, 2) float64
        Polygons, normalised map coordinates ``(u, v)``, to black out in the
        source (expression) map before the flow.
    occlusion_target : list of (P, 2) float64
        Same for the target (neutral) map.
    pins : (K, 2, 2) float64
        Pinned pairs: ``pins[k, 0]`` the source point, ``pins[k, 1]`` the
        target point, normalised map coordinates.

    Convention
    ----------
    ``u = (x + 0.5) / W``, ``v = (y + 0.5) / H`` with ``(x, y)`` map pixels
    (column, row; pixel centres at integers): fractions of the map's size from
    its top-left corner.
    """

    occlusion_source: list[np.ndarray] = field(default_factory=list)
    occlusion_target: list[np.ndarray] = field(default_factory=list)
    pins: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))

    @property
    def is_empty(self) -> bool:
        return not self.occlusion_source and not self.occlusion_target and len(self.pins) == 0


def find_edits(scans_dir: str | Path, name: str) -> Edits | None:
    """Load ``scans_dir/<name>.edits.json`` if it exists, else return None.

    Raises
    ------
    InputError
        If the file exists but is malformed (see :func:`load_edits`).
    """
    path = Path(scans_dir) / f"{name}{EDITS_SUFFIX}"
    return load_edits(path) if path.is_file() else None


def load_edits(path: str | Path) -> Edits:
    """Read and strictly validate an edits file.

    The file is JSON::

        {"occlusion": {"source": [[[u, v], ...], ...], "target": [...]},
         "pins": [{"source": [u, v], "target": [u, v]}, ...]}

    Both top-level keys, and both ``occlusion`` keys, are optional.  Polygons
    need at least 3 points; every coordinate is a number in ``[0, 1]``.

    Returns
    -------
    Edits

    Raises
    ------
    InputError
        Naming the file and the offending entry (missing file, invalid JSON,
        unknown key, wrong type, coordinate out of range...).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "edits file not found")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise InputError(path, f"not UTF-8 text ({exc})") from exc
    except json.JSONDecodeError as exc:
        raise InputError(path, f"invalid JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}") from exc

    def fail(where: str, problem: str):
        raise InputError(path, f"{where}: {problem}")

    def check_keys(obj, where: str, allowed: set[str]):
        if not isinstance(obj, dict):
            fail(where, f"expected an object, got {type(obj).__name__}")
        unknown = sorted(set(obj) - allowed)
        if unknown:
            fail(where, f"unknown key(s) {', '.join(map(repr, unknown))} (allowed: {', '.join(sorted(allowed))})")

    def point(obj, where: str) -> tuple[float, float]:
        ok = (isinstance(obj, list) and len(obj) == 2
              and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in obj))
        if not ok:
            fail(where, f"expected a point [u, v] of two numbers, got {json.dumps(obj)[:60]}")
        u, v = float(obj[0]), float(obj[1])
        if not (math.isfinite(u) and math.isfinite(v) and 0.0 <= u <= 1.0 and 0.0 <= v <= 1.0):
            fail(where, f"point {json.dumps(obj)} is outside the map (normalised u, v must be in [0, 1])")
        return u, v

    def polygons(obj, where: str) -> list[np.ndarray]:
        if not isinstance(obj, list):
            fail(where, f"expected a list of polygons, got {type(obj).__name__}")
        out = []
        for i, poly in enumerate(obj):
            if not isinstance(poly, list) or len(poly) < 3:
                fail(f"{where}[{i}]", "a polygon needs a list of at least 3 points [u, v]")
            out.append(np.array([point(p, f"{where}[{i}][{j}]") for j, p in enumerate(poly)], dtype=np.float64))
        return out

    check_keys(doc, "top level", {"occlusion", "pins"})
    occ = doc.get("occlusion", {})
    check_keys(occ, "occlusion", {"source", "target"})
    occ_src = polygons(occ.get("source", []), "occlusion.source")
    occ_tgt = polygons(occ.get("target", []), "occlusion.target")
    pins_doc = doc.get("pins", [])
    if not isinstance(pins_doc, list):
        fail("pins", f"expected a list of {{\"source\": [u, v], \"target\": [u, v]}}, got {type(pins_doc).__name__}")
    pins = np.zeros((len(pins_doc), 2, 2), dtype=np.float64)
    for k, pin in enumerate(pins_doc):
        check_keys(pin, f"pins[{k}]", {"source", "target"})
        for j, side in enumerate(("source", "target")):
            if side not in pin:
                fail(f"pins[{k}]", f"missing {side!r} point")
            pins[k, j] = point(pin[side], f"pins[{k}].{side}")
    return Edits(occlusion_source=occ_src, occlusion_target=occ_tgt, pins=pins)


# --------------------------------------------------------------------------- result


@dataclass
class Correspondence:
    """Dense correspondence of one expression to the neutral.

    Attributes
    ----------
    source_xy : (H, W, 2) float32
        For each target (neutral) pixel ``[row, col]``, the source (expression)
        map coordinates ``(x, y)`` of the same skin: the composed warp
        ``prewarp(target_xy + flow)``.  NaN where there is no correspondence
        (the neutral has no data there, or the warp leaves the source map).
    warped : FaceMaps
        The source maps resampled at ``source_xy``: the expression in the
        neutral's UV.  ``warped.valid`` is where the source had data at the
        correspondence and ``confidence >= min_confidence``; elsewhere the maps
        hold zeros.
    confidence : (H, W) float32
        Trust in the correspondence, in [0, 1]: forward-backward flow
        consistency times photometric agreement, zero outside the neutral's
        data, where the source has none and inside painted occlusions.
    landmark_residual_px : float
        RMS over the valid landmarks of ``|source_xy(target landmark) - source
        landmark|`` (pixels).  Landmarks are only an initialisation: a few
        pixels here is detector noise the flow corrected, not an error.
    stats : dict
        ``timings_ms`` per step (and ``total``); ``confidence`` summary over
        the neutral's data (mean, p10, fraction under ``min_confidence``,
        fraction valid); ``fb_error_px`` (median, p95); ``tolerances`` (the
        pair-adaptive photometric and forward-backward tolerances);
        ``flow_px`` (magnitude of the last pass's flow: what the pre-warp left);
        ``pins`` (count, residual max/RMS px, dropped); ``landmarks`` (valid,
        used, ``rejected`` as isolated blunders, ``dropped`` to avoid
        fold-overs, residual RMS over all valid and over used ones);
        ``triangles`` of the pre-warp.

    Convention
    ----------
    See the module docstring: indexed by target pixel, holding source pixel
    coordinates, pixel centres at integers.
    """

    source_xy: np.ndarray
    warped: FaceMaps
    confidence: np.ndarray
    landmark_residual_px: float
    stats: dict


# --------------------------------------------------------------------------- pre-warp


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
    from scipy.spatial import Delaunay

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


_KERNELS = None


def _kernels():
    """Numba loops, compiled once per process and cached on disk.

    Each fuses what would be several full-image numpy passes (each ~5-15 ms at
    1024x1024 on this machine kind) into one: the piecewise-affine field
    (~5 ms, against ~65 ms for per-triangle warpAffine and ~300 ms for a dense
    ``find_simplex``, toolchain note), the flow-image quantisation, the
    confidence, the push-pull blend, the composition and the normalised
    resampling.  ``nogil`` lets expressions run in parallel threads.
    """
    global _KERNELS
    if _KERNELS is not None:
        return _KERNELS
    import types

    import numba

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
    def split_map(xy, mapx, mapy, bad):
        h, w, _ = xy.shape
        for i in range(h):
            for j in range(w):
                x = xy[i, j, 0]
                y = xy[i, j, 1]
                if np.isfinite(x) and np.isfinite(y):
                    mapx[i, j] = x
                    mapy[i, j] = y
                    bad[i, j] = False
                else:
                    mapx[i, j] = -1000.0
                    mapy[i, j] = -1000.0
                    bad[i, j] = True

    @jit
    def lcn_grey(image, moments, valid, eps2, gain, neutral, out):
        h, w = image.shape
        for i in range(h):
            for j in range(w):
                norm = moments[i, j, 2]
                if not valid[i, j] or norm < 1e-3:
                    out[i, j] = neutral
                    continue
                mean = moments[i, j, 0] / norm
                var = max(moments[i, j, 1] / norm - mean * mean, 0.0)
                g = neutral + gain * (image[i, j] - mean) / np.sqrt(var + eps2) + 0.5
                out[i, j] = min(max(g, 0.0), 255.0)

    @jit
    def dark_weight(image, level, valid, dark, out):
        # 1 for ordinary pixels, ramping to 0 from dark to dark / 2 of the local level
        h, w = image.shape
        for i in range(h):
            for j in range(w):
                if not valid[i, j]:
                    out[i, j] = 0.0
                    continue
                lv = level[i, j, 0] / max(level[i, j, 1], 1e-6)
                r = image[i, j] / max(lv, 1e-6)
                out[i, j] = min(max(2.0 * r / dark - 1.0, 0.0), 1.0) if dark > 0 else 1.0

    @jit
    def fb_photo(fwd, atq, tgt_img, inv_gain, fb, resid):
        h, w = fb.shape
        for i in range(h):
            for j in range(w):
                ex = fwd[i, j, 0] + atq[i, j, 0]
                ey = fwd[i, j, 1] + atq[i, j, 1]
                fb[i, j] = np.sqrt(ex * ex + ey * ey)
                resid[i, j] = abs(np.float32(tgt_img[i, j]) - atq[i, j, 2]) * inv_gain

    @jit
    def confidence(fb, resid, atq, tgt_ok, tau_fb, tau_p, conf):
        # outside the neutral's data: 1 for now, so that the erosion that follows does not eat
        # into the rim of the data (``ramp`` zeroes it afterwards)
        h, w = fb.shape
        for i in range(h):
            for j in range(w):
                c = 1.0
                if tgt_ok[i, j]:
                    data = min(max((atq[i, j, 3] - 0.5) * 2.0, 0.0), 1.0)
                    a = fb[i, j] / tau_fb
                    b = resid[i, j] / tau_p
                    c = np.exp(-(a * a) - (b * b)) * data
                conf[i, j] = c

    @jit
    def ramp(conf, tgt_ok, lo, hi, blend):
        h, w = conf.shape
        for i in range(h):
            for j in range(w):
                if not tgt_ok[i, j]:
                    conf[i, j] = 0.0
                blend[i, j] = min(max((conf[i, j] - lo) / (hi - lo), 0.0), 1.0)

    @jit
    def premultiply(values, weight, out):
        h, w, c = values.shape
        for i in range(h):
            for j in range(w):
                for k in range(c):
                    out[i, j, k] = values[i, j, k] * weight[i, j]

    @jit
    def pull(p, wt, up, out):
        h, w, c = p.shape
        for i in range(h):
            for j in range(w):
                a = min(2.0 * wt[i, j], 1.0)
                inv = 1.0 / max(wt[i, j], 1e-8)
                for k in range(c):
                    out[i, j, k] = a * p[i, j, k] * inv + (1.0 - a) * up[i, j, k]

    @jit
    def add_grid(flow, out):
        h, w, _ = flow.shape
        for i in range(h):
            for j in range(w):
                out[i, j, 0] = j + flow[i, j, 0]
                out[i, j, 1] = i + flow[i, j, 1]

    @jit
    def compose(q, disp, out, out_disp):
        h, w, _ = q.shape
        for i in range(h):
            for j in range(w):
                x = q[i, j, 0] + disp[i, j, 0]
                y = q[i, j, 1] + disp[i, j, 1]
                out[i, j, 0] = x
                out[i, j, 1] = y
                out_disp[i, j, 0] = x - j
                out_disp[i, j, 1] = y - i

    @jit
    def mask_xy(xy, valid, out):
        h, w, _ = xy.shape
        for i in range(h):
            for j in range(w):
                x = xy[i, j, 0]
                y = xy[i, j, 1]
                if valid[i, j] and x >= -0.5 and y >= -0.5 and x <= w - 0.5 and y <= h - 0.5:
                    out[i, j, 0] = x
                    out[i, j, 1] = y
                else:
                    out[i, j, 0] = np.nan
                    out[i, j, 1] = np.nan

    @jit
    def pack_maps(position, color, normal, valid, out):
        h, w = valid.shape
        for i in range(h):
            for j in range(w):
                m = 1.0 if valid[i, j] else 0.0
                for k in range(3):
                    out[i, j, k] = position[i, j, k] * m
                    out[i, j, 3 + k] = color[i, j, k] * m
                    out[i, j, 6 + k] = normal[i, j, k] * m
                out[i, j, 9] = m

    @jit
    def unpack_maps(res, bad, keep, min_weight, position, color, normal, valid):
        h, w = bad.shape
        for i in range(h):
            for j in range(w):
                wt = res[i, j, 9]
                ok = wt >= min_weight and not bad[i, j] and keep[i, j]
                valid[i, j] = ok
                if not ok:
                    for k in range(3):
                        position[i, j, k] = 0.0
                        color[i, j, k] = 0.0
                        normal[i, j, k] = 0.0
                    continue
                inv = 1.0 / wt
                nn = 0.0
                for k in range(3):
                    position[i, j, k] = res[i, j, k] * inv
                    color[i, j, k] = min(max(res[i, j, 3 + k] * inv, 0.0), 1.0)
                    nn += res[i, j, 6 + k] * res[i, j, 6 + k]
                nn = np.sqrt(nn)
                for k in range(3):
                    normal[i, j, k] = res[i, j, 6 + k] / nn if nn > 1e-12 else 0.0

    _KERNELS = types.SimpleNamespace(**{f.__name__: f for f in (
        affine_field, split_map, lcn_grey, dark_weight, fb_photo, confidence, ramp, premultiply, pull,
        add_grid, compose, mask_xy,
        pack_maps, unpack_maps)})
    return _KERNELS


def _prewarp(source_pts, target_pts, *, shape, anchors=8, n_protected=0):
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
    out, _ = _prewarp(source_pts, target_pts, shape=shape, anchors=anchors)
    return out


# --------------------------------------------------------------------------- flow images


def _luminance(color: np.ndarray) -> np.ndarray:
    c = np.ascontiguousarray(color, dtype=np.float32)
    return cv2.cvtColor(c, cv2.COLOR_RGB2GRAY) if c.ndim == 3 else c


def _blur_moments(channels: list[np.ndarray], sigma: float) -> np.ndarray:
    """(H, W, C) float32 Gaussian blur of the stacked channels, computed at reduced resolution.

    The moments are low-pass, so they are blurred on a copy downsampled by a
    power of two (at most ``sigma / 3``) and upsampled linearly: a few ms
    instead of ~40 ms at 1024x1024 for sigma 12.
    """
    h, w = channels[0].shape
    stack = cv2.merge([np.asarray(c, dtype=np.float32) for c in channels])
    f = 1
    while f * 2 <= sigma / 3.0 and min(h, w) // (f * 2) >= 16:
        f *= 2
    small = cv2.resize(stack, (max(w // f, 1), max(h // f, 1)), interpolation=cv2.INTER_AREA) if f > 1 else stack
    small = cv2.GaussianBlur(small, (0, 0), sigma / f, borderType=cv2.BORDER_REFLECT)
    out = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR) if f > 1 else small
    return out.reshape(h, w, len(channels))


def _local_moments(image: np.ndarray, weight: np.ndarray, sigma: float) -> np.ndarray:
    """(H, W, 3) Gaussian-weighted sums of (w I, w I^2, w): local statistics over weighted pixels."""
    wi = image * weight
    return _blur_moments([wi, wi * image, weight], sigma)


def _local_normalise(image: np.ndarray, weight: np.ndarray, sigma: float) -> np.ndarray:
    """Float (I - local mean) / local std over weighted pixels (normalised convolution)."""
    mom = _local_moments(image, weight.astype(np.float32), sigma)
    norm = np.maximum(mom[..., 2], 1e-6)
    mean = mom[..., 0] / norm
    var = np.maximum(mom[..., 1] / norm - mean * mean, 0.0)
    return (image - mean) / np.sqrt(var + _LCN_EPS**2)


def flow_image(maps: FaceMaps, *, sigma: float | None = None, dark: float = 0.35,
               exclude: np.ndarray | None = None, geometry_weight: float = 0.0) -> np.ndarray:
    """The image optical flow runs on: locally normalised luminance, uint8.

    Luminance minus its Gaussian local mean, divided by its local standard
    deviation (both over valid pixels only: normalised convolution), so skin
    texture survives and the slowly varying shading and white balance of
    indoor captures cancel out.  ``NEUTRAL_GREY`` (128) is the local mean; one
    local standard deviation is 32 grey levels (contrast under 0.5 % of full
    scale is not amplified).  Pixels without data (and ``exclude``: painted
    occlusions) are 128: no texture, no edge.

    Small openings much darker than the skin around them (a mouth interior,
    nostrils) are left out of their neighbours' statistics, so the skin next to
    an opening that only one scan has is normalised the same way in both
    scans; they themselves come out black, like the paper's painted masks.
    "Darker" is relative to the luminance averaged over ~5 ``sigma``, so it
    does not change under smooth shading, and the weight ramps softly so a
    pixel near the threshold is not in one scan and out in the other.

    Parameters
    ----------
    maps : FaceMaps
    sigma : float, optional
        Gaussian width of the local statistics in pixels (default 12 at a
        1024-wide map, scaled with the width).
    dark : float
        Pixels under ``dark / 2`` times the surrounding luminance are left out
        of the statistics, ramping back in up to ``dark`` times (0 disables).
    exclude : (H, W) bool, optional
        Pixels to treat as having no data.
    geometry_weight : float
        Mix in ``geometry_weight`` of the locally normalised shading of the
        normal map under a fixed frontal light (a texture-free cue; off by
        default because the shape, unlike the skin texture, changes between
        expressions).

    Returns
    -------
    (H, W) uint8
    """
    k = _kernels()
    valid = np.ascontiguousarray(maps.valid, dtype=bool)
    h, w = valid.shape
    if sigma is None:
        sigma = 12.0 * w / 1024.0
    if exclude is not None:
        valid = np.ascontiguousarray(valid & ~np.asarray(exclude, dtype=bool))
    lum = _luminance(maps.color)
    m = valid.astype(np.float32)
    if dark > 0:
        level = _blur_moments([lum * m, m], 5.0 * sigma)
        weight = np.empty((h, w), np.float32)
        k.dark_weight(lum, level, valid, float(dark), weight)
    else:
        weight = m
    if geometry_weight > 0:
        light = np.array([0.3, 0.4, 0.866], dtype=np.float32)
        shade = np.asarray(maps.normal, dtype=np.float32) @ light
        norm = ((1.0 - geometry_weight) * _local_normalise(lum, weight, sigma)
                + geometry_weight * _local_normalise(shade, weight, sigma))
        grey = np.where(valid, NEUTRAL_GREY + _GREY_PER_SIGMA * norm, NEUTRAL_GREY)
        return np.clip(grey + 0.5, 0, 255).astype(np.uint8)
    out = np.empty((h, w), dtype=np.uint8)
    k.lcn_grey(lum, _local_moments(lum, weight, sigma), valid, _LCN_EPS**2, _GREY_PER_SIGMA,
               float(NEUTRAL_GREY), out)
    return out


# --------------------------------------------------------------------------- flow


def _push_pull(values: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Fill ``values`` (H, W, C) where ``weight`` (H, W, in [0, 1]) is low, smoothly.

    Multi-scale normalised convolution ("push-pull"): weighted averages are
    pushed down a pyramid until the holes close, then pulled back up, each
    level keeping its own estimate where it has enough weight and taking the
    coarser one elsewhere.  Pixels with ``weight >= 0.5`` keep their value;
    holes of any size get a smooth interpolation of their rim.
    """
    k = _kernels()
    values = np.ascontiguousarray(values, dtype=np.float32)
    if values.ndim == 2:
        return _push_pull(values[..., None], weight)[..., 0]
    wt = np.ascontiguousarray(weight, dtype=np.float32)
    p = np.empty_like(values)
    k.premultiply(values, wt, p)
    levels = []
    while min(wt.shape) > 4:
        levels.append((p, wt))
        size = ((wt.shape[1] + 1) // 2, (wt.shape[0] + 1) // 2)
        p = cv2.resize(p, size, interpolation=cv2.INTER_AREA).reshape(size[1], size[0], -1)
        wt = cv2.resize(wt, size, interpolation=cv2.INTER_AREA)
    est = p / np.maximum(wt, 1e-8)[..., None]
    est[wt <= 1e-8] = 0.0
    for p, wt in reversed(levels):
        up = cv2.resize(est, (wt.shape[1], wt.shape[0]), interpolation=cv2.INTER_LINEAR).reshape(p.shape)
        est = np.empty_like(p)
        k.pull(p, wt, up, est)
    return est


def dense_flow(source_img, target_img, *, mask=None, finest_scale: int = 1, patch_size: int = 8,
               patch_stride: int = 4, refine_iterations: int = 5) -> np.ndarray:
    """DIS optical flow from target pixels to source pixels.

    Parameters
    ----------
    source_img, target_img : (H, W) uint8
        Flow images (:func:`flow_image`); the source is normally already
        pre-warped onto the target.
    mask : (H, W) bool, optional
        Target pixels whose flow may be trusted; elsewhere the flow is
        replaced by a smooth fill from the masked-in neighbours.
    finest_scale : int
        Finest DIS pyramid level (0 = full resolution).  OpenCV's presets use
        2 (a quarter of the resolution); 1 is ~4x slower and ~4x more accurate
        (0.07 px against 0.29 px on a +-3 px test warp, ~90 ms at 1024x1024).
    patch_size, patch_stride, refine_iterations : int
        DIS patch size and stride, variational refinement iterations.

    Returns
    -------
    (H, W, 2) float32
        ``flow[row, col] = (dx, dy)`` such that ``target(p) ~ source(p + flow(p))``.

    Convention
    ----------
    Map pixels, ``(x, y) = (col, row)``, pixel centres at integers.
    """
    src = np.ascontiguousarray(source_img)
    tgt = np.ascontiguousarray(target_img)
    if src.dtype != np.uint8 or tgt.dtype != np.uint8 or src.ndim != 2 or src.shape != tgt.shape:
        raise ValueError("dense_flow needs two single-channel uint8 images of the same shape "
                         f"(got {src.dtype}{src.shape} and {tgt.dtype}{tgt.shape})")
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    dis.setFinestScale(int(finest_scale))
    dis.setPatchSize(int(patch_size))
    dis.setPatchStride(int(patch_stride))
    dis.setGradientDescentIterations(16)
    dis.setVariationalRefinementIterations(int(refine_iterations))
    dis.setUseMeanNormalization(True)
    dis.setUseSpatialPropagation(True)
    flow = dis.calc(tgt, src, None)
    if mask is not None:
        flow = _push_pull(flow, np.asarray(mask, dtype=np.float32))
    return flow


# --------------------------------------------------------------------------- resampling


def _remap(image: np.ndarray, xy: np.ndarray, *, border=cv2.BORDER_CONSTANT) -> np.ndarray:
    """Bilinear ``image`` at ``xy`` (H, W, 2) float32 map coordinates, any channel count."""
    out = cv2.remap(image, xy[..., 0], xy[..., 1], cv2.INTER_LINEAR, borderMode=border, borderValue=0)
    return out.reshape(xy.shape[:2] + image.shape[2:])


def _sample(image: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear ``image`` (H, W, C) at points (N, 2); NaN outside."""
    pts = np.asarray(pts, dtype=np.float32).reshape(1, -1, 2)
    if pts.shape[1] == 0:
        return np.zeros((0,) + image.shape[2:], dtype=np.float32)
    out = cv2.remap(image, pts[..., 0], pts[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=float("nan"))
    return out.reshape((-1,) + image.shape[2:])


_SCRATCH = threading.local()


def _scratch(name: str, shape: tuple[int, ...], dtype) -> np.ndarray:
    """A per-thread reusable buffer for a large intermediate (never returned to callers).

    Arrays over glibc's 32 MB mmap limit are mapped fresh and page-faulted on
    every allocation (~25 ms for the 40 MB 10-channel stacks of
    :func:`warp_maps`); reusing them keeps the resampling memory-bound.
    """
    store = getattr(_SCRATCH, "arrays", None)
    if store is None:
        store = _SCRATCH.arrays = {}
    buf = store.get(name)
    if buf is None or buf.shape != tuple(shape) or buf.dtype != np.dtype(dtype):
        buf = store[name] = np.empty(shape, dtype=dtype)
    return buf


def warp_maps(maps: FaceMaps, source_xy: np.ndarray, *, min_weight: float = 0.5,
              keep: np.ndarray | None = None) -> FaceMaps:
    """Resample all of ``maps`` at ``source_xy`` (bilinear, one ``cv2.remap`` call).

    Invalid pixels never leak into valid ones: every channel is multiplied by
    the validity before resampling and divided by the resampled validity
    afterwards, so only valid samples contribute, with renormalised weights.

    Parameters
    ----------
    maps : FaceMaps
        Maps to resample (the source).
    source_xy : (H', W', 2) float
        Coordinates in ``maps`` for each output pixel; NaN = no sample.
    min_weight : float
        An output pixel is valid when at least this much of its bilinear
        weight falls on valid pixels (0.5: the nearest valid data is within
        half a pixel in each direction).
    keep : (H', W') bool, optional
        Output pixels allowed to be valid (e.g. trusted correspondences).

    Returns
    -------
    FaceMaps
        Shape (H', W'); position and colour renormalised, normals renormalised
        to unit length, zeros where invalid.

    Convention
    ----------
    Map pixels, ``(x, y) = (col, row)``, pixel centres at integers.
    """
    k = _kernels()
    valid = np.ascontiguousarray(maps.valid, dtype=bool)
    h, w = valid.shape
    stack = _scratch("warp_stack", (h, w, 10), np.float32)
    k.pack_maps(np.ascontiguousarray(maps.position, np.float32), np.ascontiguousarray(maps.color, np.float32),
                np.ascontiguousarray(maps.normal, np.float32), valid, stack)
    xy = np.ascontiguousarray(source_xy, dtype=np.float32)
    oh, ow = xy.shape[:2]
    mapx = np.empty((oh, ow), np.float32)
    mapy = np.empty((oh, ow), np.float32)
    bad = np.empty((oh, ow), bool)
    k.split_map(xy, mapx, mapy, bad)
    m1, m2 = cv2.convertMaps(mapx, mapy, cv2.CV_16SC2)
    res = _scratch("warp_result", (oh, ow, 10), np.float32)
    cv2.remap(stack, m1, m2, cv2.INTER_LINEAR, dst=res, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    keep = np.ones((oh, ow), dtype=bool) if keep is None else np.ascontiguousarray(keep, dtype=bool)
    position = np.empty((oh, ow, 3), np.float32)
    color = np.empty((oh, ow, 3), np.float32)
    normal = np.empty((oh, ow, 3), np.float32)
    ok = np.empty((oh, ow), bool)
    k.unpack_maps(res, bad, keep, float(min_weight), position, color, normal, ok)
    return FaceMaps(position=position, color=color, normal=normal, valid=ok)


# --------------------------------------------------------------------------- correspond


def _polygon_mask(polygons: list[np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    h, w = shape
    mask = np.zeros((h, w), dtype=np.uint8)
    shift = 4
    for poly in polygons:
        pts = np.asarray(poly, dtype=np.float64) * np.array([w, h]) - 0.5
        cv2.fillPoly(mask, [np.rint(pts * (1 << shift)).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=shift)
    return mask.astype(bool)


def _draw_dots(image: np.ndarray, pts: np.ndarray, radius: float) -> None:
    shift = 4
    for x, y in pts:
        cv2.circle(image, (int(round(x * (1 << shift))), int(round(y * (1 << shift)))),
                   int(round(radius * (1 << shift))), 0, thickness=-1, lineType=cv2.LINE_8, shift=shift)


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
    from scipy.spatial import Delaunay

    h, w = tgt_img.shape
    scale = w / 1024.0
    level = max(0, int(round(math.log2(max(w, 1) / 128.0))))
    fwd = dense_flow(src_img, tgt_img, finest_scale=level, refine_iterations=0)
    bwd = dense_flow(tgt_img, src_img, finest_scale=level, refine_iterations=0)
    f = _sample(fwd, tgt_pts)
    fb = np.linalg.norm(f + _sample(bwd, tgt_pts + f), axis=1)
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


def _flow_pass(src_img, tgt_img, src_ok, tgt_ok, xy, xy_disp, *, finest_scale, pins, dot_radius, lap,
               suffix=""):
    """One dense-flow refinement of the correspondence ``xy`` (target px -> source px, (H, W, 2)).

    Warps the source flow image by ``xy``, computes the forward flow (and a
    cheaper backward flow for the consistency check), rates it, replaces
    untrusted flow by a smooth fill and composes: ``xy'(p) = xy(p + flow(p))``.
    ``xy_disp`` is ``xy`` minus the pixel grid.  Returns ``(xy', xy' - grid,
    confidence, fb_error, flow, tolerances)``.
    """
    k = _kernels()
    h, w = tgt_img.shape
    scale = w / 1024.0
    # pre-warp the source flow image and its usable-data mask (one remap)
    stack = cv2.merge([src_img.astype(np.float32), src_ok.astype(np.float32)])
    warped_src = _remap(stack, xy)
    src_img_w = np.clip(warped_src[..., 0] + 0.5, 0, 255).astype(np.uint8)
    lap("prewarp_images" + suffix)

    # forward flow (accurate) and backward flow (one level coarser, only for the consistency check)
    fwd = dense_flow(src_img_w, tgt_img, finest_scale=finest_scale)
    lap("flow_forward" + suffix)
    bwd = dense_flow(tgt_img, src_img_w, finest_scale=finest_scale + 1)
    lap("flow_backward" + suffix)

    # confidence: forward-backward consistency x photometric agreement x data on both sides
    q = np.empty_like(fwd)
    k.add_grid(fwd, q)
    warped_src[..., 0] = src_img_w  # the quantised image DIS saw
    at_q = _remap(cv2.merge([bwd, warped_src]), q)  # (bwd x, bwd y, source image, source data)
    fb_err = np.empty((h, w), np.float32)
    resid = np.empty((h, w), np.float32)
    k.fb_photo(fwd, at_q, tgt_img, 1.0 / _GREY_PER_SIGMA, fb_err, resid)
    resid = cv2.GaussianBlur(resid, (0, 0), 3.0 * scale)
    # photometric tolerance relative to this pair's typical residual (captures differ in noise and
    # texture change), never below a quarter of a local standard deviation
    both = (tgt_ok & (at_q[..., 3] > 0.99))[::4, ::4]
    typical = float(np.median(resid[::4, ::4][both])) if both.any() else 0.0
    tau_p = max(_PHOTO_TOL_MIN, _PHOTO_TOL_FACTOR * typical)
    # likewise the forward-backward tolerance follows this pair's typical inconsistency
    typical_fb = float(np.median(fb_err[::4, ::4][both])) if both.any() else 0.0
    tau_fb = max(_FB_TOL_PX * scale, _FB_TOL_FACTOR * typical_fb)
    conf = np.empty((h, w), np.float32)
    k.confidence(fb_err, resid, at_q, tgt_ok, tau_fb, tau_p, conf)
    # a correspondence next to an untrusted one is suspect too (DIS patches straddle the border);
    # the rim of the neutral's own data is not a disocclusion, so it does not erode
    radius = max(1, int(round(_CONF_ERODE_PX * scale)))
    conf = cv2.erode(conf, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1)))
    blend = np.empty((h, w), np.float32)
    k.ramp(conf, tgt_ok, _BLEND_LO, _BLEND_HI, blend)
    lap("confidence" + suffix)

    # replace untrusted flow by a smooth fill from trusted neighbours; pins keep zero flow
    flow = _push_pull(fwd, blend)
    reach = int(math.ceil(4 * dot_radius))
    for tx, ty in pins:
        x0, x1 = max(int(tx) - reach, 0), min(int(tx) + reach + 1, w)
        y0, y1 = max(int(ty) - reach, 0), min(int(ty) + reach + 1, h)
        if x0 >= x1 or y0 >= y1:
            continue
        gy, gx = np.mgrid[y0:y1, x0:x1]
        d2 = (gx - tx) ** 2 + (gy - ty) ** 2
        flow[y0:y1, x0:x1] *= (1.0 - np.exp(-d2 / (2 * (1.5 * dot_radius) ** 2)))[..., None].astype(np.float32)
    lap("fill" + suffix)

    # compose: xy'(p) = xy(p + flow(p)), the displacement being 0 past the border (fixed anchors)
    k.add_grid(flow, q)
    disp_q = _remap(xy_disp, q, border=cv2.BORDER_REPLICATE)
    out = np.empty_like(q)
    out_disp = np.empty_like(q)
    k.compose(q, disp_q, out, out_disp)
    lap("compose" + suffix)
    return out, out_disp, conf, fb_err, flow, {"photometric": tau_p, "fb_px": tau_fb}


def correspond(source: FaceMaps, target: FaceMaps, source_landmarks, target_landmarks, valid, *,
               edits: Edits | None = None, method: str = "both", anchors=8, finest_scale: int | None = None,
               passes: int = 1, min_confidence: float = 0.2, sigma: float | None = None) -> Correspondence:
    """Dense correspondence of an expression (source) to the neutral (target).

    Parameters
    ----------
    source, target : FaceMaps
        Expression and neutral maps, rigidly aligned, same (H, W).
    source_landmarks, target_landmarks : (68, 2) float
        Landmarks in map pixels ``(x, y)``.
    valid : (68,) bool
        Landmarks found in both maps; only these are used.
    edits : Edits, optional
        Occlusion polygons and pins (:func:`load_edits`).
    method : {"both", "landmarks", "flow"}
        ``"both"`` is the method; the others are ablations for the benchmark:
        ``"landmarks"`` the pre-warp alone (pins included; confidence is then
        only "the source has data there"), ``"flow"`` the flow alone (no
        landmarks; pins and border anchors still pre-warp).
    anchors : int or (A, 2) float
        Border anchors of the pre-warp (:func:`prewarp_field`).
    finest_scale : int, optional
        Finest DIS level of the forward flow (:func:`dense_flow`); default 1
        for maps wider than 640 px (half resolution: ~60 ms at 1024), else 0.
    passes : int
        Flow passes; a second one, starting from the first's correspondence,
        helps large non-rigid stretch (a wide-open jaw) for ~100 ms more.
    min_confidence : float
        ``warped.valid`` needs at least this confidence.
    sigma : float, optional
        Local-normalisation width of the flow images (:func:`flow_image`).

    Returns
    -------
    Correspondence

    Convention
    ----------
    Landmarks, pins and ``source_xy`` in map pixels ``(x, y) = (col, row)``,
    pixel centres at integers; edits in normalised ``(u, v) = (x / W, y / H)``.
    """
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    clock = [t_start]

    def lap(name: str) -> None:
        now = time.perf_counter()
        timings[name] = round((now - clock[0]) * 1e3, 2)
        clock[0] = now

    if method not in ("both", "landmarks", "flow"):
        raise ValueError(f"method must be 'both', 'landmarks' or 'flow', got {method!r}")
    h, w = target.valid.shape
    if source.valid.shape != (h, w):
        raise ValueError(f"source maps {source.valid.shape} and target maps {(h, w)} differ in size")
    scale = w / 1024.0
    if finest_scale is None:
        finest_scale = 1 if w > 640 else 0
    src_lm = np.asarray(source_landmarks, dtype=np.float64).reshape(-1, 2)
    tgt_lm = np.asarray(target_landmarks, dtype=np.float64).reshape(-1, 2)
    lm_ok = np.asarray(valid, dtype=bool).reshape(-1)
    if not (src_lm.shape == tgt_lm.shape and lm_ok.shape == (len(src_lm),)):
        raise ValueError(f"landmark shapes disagree: source {src_lm.shape}, target {tgt_lm.shape}, valid {lm_ok.shape}")
    lm_ok = lm_ok & np.isfinite(src_lm).all(1) & np.isfinite(tgt_lm).all(1)
    edits = edits if edits is not None else Edits()
    pins_px = np.asarray(edits.pins, dtype=np.float64).reshape(-1, 2, 2) * np.array([w, h], dtype=np.float64) - 0.5
    n_pins = len(pins_px)

    # 1. flow images, with painted occlusions blanked out (as no data) and pins drawn as black dots
    occ_src = _polygon_mask(edits.occlusion_source, (h, w)) if edits.occlusion_source else None
    occ_tgt = _polygon_mask(edits.occlusion_target, (h, w)) if edits.occlusion_target else None
    src_img = flow_image(source, sigma=sigma, exclude=occ_src)
    tgt_img = flow_image(target, sigma=sigma, exclude=occ_tgt)
    src_ok = np.ascontiguousarray(source.valid if occ_src is None else source.valid & ~occ_src, dtype=bool)
    tgt_ok = np.ascontiguousarray(target.valid if occ_tgt is None else target.valid & ~occ_tgt, dtype=bool)
    dot_radius = max(2.0, 2.5 * scale)
    if n_pins:
        _draw_dots(src_img, pins_px[:, 0], dot_radius)
        _draw_dots(tgt_img, pins_px[:, 1], dot_radius)
    lap("flow_images")

    # 2. vet the landmarks against a coarse independent flow, then the pre-warp field from
    #    pins (protected) + landmarks + border anchors
    lm_idx = np.flatnonzero(lm_ok) if method != "flow" else np.zeros(0, dtype=np.int64)
    rejected = _vet_landmarks(src_img, tgt_img, src_lm[lm_idx], tgt_lm[lm_idx])
    rejected_idx = lm_idx[rejected]
    lm_idx = lm_idx[~rejected]
    lap("vet_landmarks")
    pts_src = np.concatenate([pins_px[:, 0], src_lm[lm_idx]])
    pts_tgt = np.concatenate([pins_px[:, 1], tgt_lm[lm_idx]])
    pre, info = _prewarp(pts_src, pts_tgt, shape=(h, w), anchors=anchors, n_protected=n_pins)
    lap("prewarp_field")

    # 3.-8. flow passes: pre-warp, forward/backward flow, confidence, fill, compose
    k = _kernels()
    xy, xy_disp = pre, info["displacement"]
    if method == "landmarks":  # ablation: no flow; trust = the source has data there
        data = _remap(src_ok.astype(np.float32), pre)
        conf = np.where(tgt_ok & (data >= 0.5), np.float32(1.0), np.float32(0.0))
        fb_err = np.zeros((h, w), np.float32)
        flow = np.zeros((h, w, 2), np.float32)
        tolerances = {"photometric": float("nan"), "fb_px": float("nan")}
    for p in range(max(1, int(passes)) if method != "landmarks" else 0):
        xy, xy_disp, conf, fb_err, flow, tolerances = _flow_pass(
            src_img, tgt_img, src_ok, tgt_ok, xy, xy_disp, finest_scale=finest_scale,
            pins=pins_px[:, 1], dot_radius=dot_radius, lap=lap, suffix="" if p == 0 else f"_{p + 1}")
    source_xy = np.empty_like(xy)
    k.mask_xy(xy, np.ascontiguousarray(target.valid, dtype=bool), source_xy)

    # 9. resample the expression into the neutral's UV, keeping trusted correspondences only
    warped = warp_maps(source, source_xy, keep=conf >= min_confidence)
    lap("warp_maps")

    # 10. diagnostics
    all_idx = np.flatnonzero(lm_ok)
    lm_res = np.linalg.norm(_sample(source_xy, tgt_lm[all_idx]) - src_lm[all_idx], axis=1)
    fin = np.isfinite(lm_res)
    landmark_rms = float(np.sqrt(np.mean(lm_res[fin] ** 2))) if fin.any() else float("nan")
    used = fin & ~np.isin(all_idx, rejected_idx)
    used_rms = float(np.sqrt(np.mean(lm_res[used] ** 2))) if used.any() else float("nan")
    pin_res = (np.linalg.norm(_sample(source_xy, pins_px[:, 1]) - pins_px[:, 0], axis=1)
               if n_pins else np.zeros(0))
    sub = (slice(None, None, 4), slice(None, None, 4))  # summaries on a 1/16 subsample
    tv = np.asarray(target.valid, dtype=bool)[sub]
    cv = conf[sub][tv]
    fe = fb_err[sub][tv]
    fm = np.linalg.norm(flow[sub], axis=2)[tv]
    dropped = lm_idx[info["dropped"][info["dropped"] >= n_pins] - n_pins].tolist()
    lap("diagnostics")
    timings["total"] = round((time.perf_counter() - t_start) * 1e3, 2)
    stats = {
        "timings_ms": timings,
        "confidence": {
            "mean": float(cv.mean()) if cv.size else 0.0,
            "p10": float(np.percentile(cv, 10)) if cv.size else 0.0,
            "low_fraction": float((cv < min_confidence).mean()) if cv.size else 1.0,
            "valid_fraction": float(warped.valid[sub][tv].mean()) if cv.size else 0.0,
        },
        "tolerances": tolerances,
        "fb_error_px": {"median": float(np.median(fe)) if fe.size else 0.0,
                        "p95": float(np.percentile(fe, 95)) if fe.size else 0.0},
        "flow_px": {"mean": float(fm.mean()) if fm.size else 0.0,
                    "p95": float(np.percentile(fm, 95)) if fm.size else 0.0},
        "pins": {"count": n_pins,
                 "residual_max_px": float(np.nanmax(pin_res)) if n_pins else 0.0,
                 "residual_rms_px": float(np.sqrt(np.nanmean(pin_res**2))) if n_pins else 0.0,
                 "dropped": int(n_pins - np.count_nonzero(info["kept"] < n_pins))},
        "landmarks": {"valid": int(lm_ok.sum()), "used": int(np.count_nonzero(info["kept"] >= n_pins)),
                      "rejected": rejected_idx.tolist(), "dropped": dropped,
                      "residual_rms_px": landmark_rms, "residual_rms_used_px": used_rms},
        "triangles": int(len(info["triangles"])),
    }
    return Correspondence(source_xy=source_xy, warped=warped, confidence=conf,
                          landmark_residual_px=landmark_rms, stats=stats)
