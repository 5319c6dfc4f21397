"""Bilinear sampling of images and maps at sub-pixel positions: one fast sampler, one exact.

Positions are image pixels ``(x, y) = (col, row)``, pixel centres at integers
(OpenCV convention, as in :mod:`.raster`).  There are two samplers because
stages want two different things from a lookup:

* :func:`sample_texture` is ``cv2.remap``: float32 and fast (OpenCV 4 also
  quantises its weights to 1/32 pixel; 5 does not).  It reads colours out of
  textures and photos (shading a render, unwrapping, baking, the virtual
  sensor), region masks at artist UVs, and correspondence fields at
  landmarks.
* :func:`sample_map` and :func:`sample_map_valid` are exact float64
  arithmetic.  They read geometry: the neutral surface under an artist vertex
  (:mod:`scanrig.mesh`) and an expression's warped position map at the artist
  vertices (:mod:`scanrig.extract`), where a vertex must follow its map
  position smoothly and identically with every OpenCV, and
  :func:`sample_map_valid` also says whether every neighbour a sample uses
  has data, which a remap cannot.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["sample_map", "sample_map_valid", "sample_texture"]

#: ``cv2.remap`` refuses maps and images with ``SHRT_MAX`` (32767) or more rows or columns.
_REMAP_MAX_SIDE = 32766
#: Points given as a flat list are laid out for ``cv2.remap`` in rows at most this long.
_POINTS_PER_ROW = 4096
#: ``cv2.remap`` border arguments of each ``outside`` mode (one NaN per channel of OpenCV's 4-value scalar).
_OUTSIDE = {
    "clamp": {"borderMode": cv2.BORDER_REPLICATE},
    "nan": {"borderMode": cv2.BORDER_CONSTANT, "borderValue": (np.nan,) * 4},
}


def sample_texture(image: np.ndarray, xy: np.ndarray, *, outside: str = "clamp") -> np.ndarray:
    """Bilinearly sample an image at sub-pixel positions (``cv2.remap``).

    Parameters
    ----------
    image : (H, W) or (H, W, C) array
        Any channel count; converted to float32.
    xy : (..., 2) float
        Image pixel coordinates ``(x, y) = (col, row)``, pixel centres at
        integers.  An (H', W', 2) coordinate image with sides under 32767 is
        remapped as it is, in one call; any other layout (a flat list of
        points, beyond remap's 32767 columns) is laid out in rows first.
        Results are the same either way, pixel by pixel.
    outside : {"clamp", "nan"}
        ``"clamp"`` replicates the border (a position outside reads the
        nearest edge pixel).  ``"nan"`` gives NaN in every channel wherever
        the 2x2 bilinear footprint is not wholly inside the image: ``x < 0``
        or ``x >= W - 1`` (OpenCV reads the right-hand neighbour even at
        weight 0, so the last column itself is out), likewise ``y``; OpenCV
        4 tests the position rounded to 1/32 pixel.  Use it where a value
        read past the border would be wrong rather than merely imprecise
        (correspondence fields).

    Returns
    -------
    float32, shape ``xy.shape[:-1]`` for an (H, W) image, ``xy.shape[:-1] + (C,)`` otherwise
        For exact float64 values whatever the OpenCV version, use
        :func:`sample_map`.
    """
    if outside not in _OUTSIDE:
        raise ValueError(f"outside must be one of {sorted(_OUTSIDE)}, got {outside!r}")
    image = np.ascontiguousarray(image, dtype=np.float32)
    xy = np.asarray(xy, dtype=np.float32)
    if xy.shape[-1:] != (2,):
        raise ValueError(f"xy must have shape (..., 2), got {xy.shape}")
    channels = image.shape[2:]
    out_shape = xy.shape[:-1] + channels
    if xy.size == 0:
        return np.zeros(out_shape, dtype=np.float32)
    if xy.ndim == 3 and max(xy.shape[:2]) <= _REMAP_MAX_SIDE:
        map_x, map_y = np.ascontiguousarray(xy[..., 0]), np.ascontiguousarray(xy[..., 1])
    else:
        points = xy.reshape(-1, 2)
        row = min(len(points), _POINTS_PER_ROW)
        padded = np.zeros((-(-len(points) // row) * row, 2), np.float32)
        padded[: len(points)] = points
        rows = padded.reshape(-1, row, 2)
        map_x, map_y = rows[..., 0], rows[..., 1]
    out = cv2.remap(image, map_x, map_y, interpolation=cv2.INTER_LINEAR, **_OUTSIDE[outside])
    n_points = int(np.prod(xy.shape[:-1]))
    return out.reshape((-1,) + channels)[:n_points].reshape(out_shape)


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

    Exact float64 arithmetic (OpenCV 4's remap, :func:`sample_texture`,
    quantises the weights to 1/32 pixel); coordinates outside the image are
    clamped to its border.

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
