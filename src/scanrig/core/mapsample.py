"""Bilinear sampling of the cylindrical maps at sub-pixel map positions.

Shared by stage 6 (:mod:`scanrig.artist`, :mod:`scanrig.gridmesh`: the
neutral surface under an artist vertex, and whether the map has data there)
and stage 7 (:mod:`scanrig.extract`: an expression's warped position map at
the artist vertices), so it is a module of its own rather than part of
either stage.  Positions are map pixels ``(x, y) = (col, row)``, pixel centres
at integers (OpenCV convention, as in :mod:`scanrig.raster`).
:mod:`scanrig.extract` re-exports both functions.
"""

from __future__ import annotations

import numpy as np

__all__ = ["sample_map", "sample_map_valid"]

def _bilinear_taps(xy: np.ndarray, height: int, width: int):
    """Flat indices (V, 4) of the 4 neighbours, their weights (V, 4) and
    whether each tap lies inside the image (V, 4).  Taps are clamped to the
    image so the indices are always usable."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    x, y = xy[:, 0], xy[:, 1]
    finite = np.isfinite(x) & np.isfinite(y)
    x = np.where(finite, x, -10.0)
    y = np.where(finite, y, -10.0)
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    xs = np.stack([x0, x0 + 1, x0, x0 + 1], axis=1)
    ys = np.stack([y0, y0, y0 + 1, y0 + 1], axis=1)
    w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    inside = (xs >= 0) & (xs < width) & (ys >= 0) & (ys < height) & finite[:, None]
    idx = np.clip(ys, 0, height - 1) * width + np.clip(xs, 0, width - 1)
    return idx, w, inside


def sample_map(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinearly sample an (H, W, C) (or (H, W)) map at pixel coordinates ``xy`` (V, 2).

    Exact float64 arithmetic (OpenCV's remap quantises the weights to 1/32
    pixel); coordinates outside the image are clamped to its border.

    Returns
    -------
    (V, C) (or (V,)) float64
    """
    image = np.asarray(image)
    h, w = image.shape[:2]
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    xc = np.clip(xy[:, 0], 0.0, w - 1.0)
    yc = np.clip(xy[:, 1], 0.0, h - 1.0)
    idx, wt, _ = _bilinear_taps(np.stack([xc, yc], axis=1), h, w)
    flat = image.reshape(h * w, -1)
    out = np.einsum("vk,vkc->vc", wt, flat[idx].astype(np.float64))
    return out[:, 0] if image.ndim == 2 else out


def sample_map_valid(image: np.ndarray, valid: np.ndarray, xy: np.ndarray, *,
                     eps: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Validity-aware bilinear sampling.

    A sample is good when every bilinear neighbour with a weight above ``eps``
    is inside the image and ``valid``; a point exactly on a pixel centre thus
    needs only that pixel.  Bad samples are returned as zeros.

    Returns
    -------
    values : (V, C) (or (V,)) float64
    ok : (V,) bool
    """
    image = np.asarray(image)
    h, w = image.shape[:2]
    idx, wt, inside = _bilinear_taps(xy, h, w)
    tap_ok = np.asarray(valid, dtype=bool).reshape(-1)[idx] & inside
    ok = np.all(tap_ok | (wt <= eps), axis=1)
    wt = np.where(ok[:, None] & (wt > eps), wt, 0.0)
    flat = image.reshape(h * w, -1)
    out = np.einsum("vk,vkc->vc", wt, flat[idx].astype(np.float64))
    return (out[:, 0] if image.ndim == 2 else out), ok
