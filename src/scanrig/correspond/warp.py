"""Resampling of stage 5 (correspond): maps and point sets read through a coordinate field.

:func:`warp_maps` resamples all of an expression's maps at the correspondence
(one ``cv2.remap`` of a validity-weighted stack, so invalid pixels never leak
into valid ones); ``_remap`` is the bilinear lookup of dense images through a
coordinate field, zero outside, and ``_kernels`` the numba loops, that
:mod:`.flow` and :mod:`.correspondence` share (points and clamped lookups use
:func:`scanrig.core.sample_texture`).  It is the lowest layer of the stage and
imports none of its other modules.

Convention
----------
Map pixels ``(x, y) = (column, row)``, pixel centres at integers (OpenCV
``remap`` convention, see ARCHITECTURE.md); a coordinate field is indexed by
target pixel ``[row, col]`` and holds source map coordinates ``(x, y)``.
"""

from __future__ import annotations

import threading
import types

import cv2
import numpy as np

from ..core import lazy_kernels
from ..unwrap import FaceMaps

__all__ = ["warp_maps"]


@lazy_kernels
def _kernels() -> types.SimpleNamespace:
    """Numba loops of the resampling, compiled on first use (once per process, cached on disk).

    Each fuses what would be several full-image numpy passes (each ~5-15 ms at
    1024x1024) into one: composing coordinate fields (``add_grid``,
    ``compose``), splitting a field into remap's planes, masking it to the map,
    and packing and unpacking the validity-weighted stack of :func:`warp_maps`
    (the normalised resampling).  ``nogil`` lets expressions run in parallel
    threads.
    """
    import numba  # heavy: numba compiles on first use

    jit = numba.njit(cache=True, nogil=True, fastmath=False)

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

    return types.SimpleNamespace(add_grid=add_grid, compose=compose, split_map=split_map, mask_xy=mask_xy,
                                 pack_maps=pack_maps, unpack_maps=unpack_maps)


def _remap(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear ``image`` (H, W) or (H, W, C) at ``xy`` (H', W', 2) float32 map coordinates, 0 outside.

    Zero, not the clamp or NaN of :func:`scanrig.core.sample_texture`: the
    stacks read here carry a data-weight channel, and past the border there
    is no data, so every channel reads 0 there and partly outside the weight
    falls off smoothly.  Returns (H', W') or (H', W', C), ``image``'s dtype.
    """
    out = cv2.remap(image, xy[..., 0], xy[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.reshape(xy.shape[:2] + image.shape[2:])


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
