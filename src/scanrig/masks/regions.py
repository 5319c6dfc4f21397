"""Face regions of the blendshape masks (:mod:`scanrig.masks`), in the texture's UV space.

The masks of :mod:`scanrig.masks` are sums of these regions.  Four soft
regions are made from the 68 landmarks by :func:`make_region_masks`: ``upper``
(forehead, brows), ``eye_L`` and ``eye_R`` (the subject's left and right eye
with their lids) and ``lower`` (nose to chin, cheeks).  They form a
**partition of unity**: at every texel the four values sum to 1, with a smooth
fall-off (a few millimetres) between regions.  A mask made of several regions
is their sum, so an expression that uses all four is not masked at all
(equation 1).  The landmark index sets defined here also serve the left/right
split of :mod:`scanrig.symmetry`.

Sides
-----
Left and right are the **subject's**, decided from the landmarks (iBUG order:
36-41 is the right eye, 42-47 the left), never from an axis of the file frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core import BROWS
from ..scans import uv_to_pixels

__all__ = ["MIDLINE_LANDMARKS", "REGIONS", "FaceFrame2D", "make_region_masks", "region_values"]

#: Region names, in the order of :attr:`MaskSet.regions` (and of the RGBA channels the viewer packs).
REGIONS = ("upper", "eye_L", "eye_R", "lower")

_RIGHT_EYE = slice(36, 42)
_LEFT_EYE = slice(42, 48)
_RIGHT_BROW = slice(17, 22)
_LEFT_BROW = slice(22, 27)
#: Landmarks on the face's midline (nose bridge and tip, philtrum, lips' centre, chin).
MIDLINE_LANDMARKS = (27, 28, 29, 30, 33, 51, 57, 62, 66, 8)


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@dataclass(frozen=True)
class FaceFrame2D:
    """The face's layout in an image, from landmarks (pixel coordinates).

    ``axis`` is the unit vector from the subject's right eye to the left eye,
    ``up`` the unit vector towards the brows, ``iod`` the distance between the
    eye centres, in pixels.
    """

    eye_r: np.ndarray
    eye_l: np.ndarray
    axis: np.ndarray
    up: np.ndarray
    iod: float
    eye_half_width: float
    eye_half_height: float
    brow_height: float

    @classmethod
    def from_landmarks(cls, points: np.ndarray, valid: np.ndarray | None = None) -> FaceFrame2D:
        pts = np.asarray(points, dtype=np.float64).reshape(68, 2)
        ok = np.isfinite(pts).all(axis=1)
        if valid is not None:
            ok &= np.asarray(valid, dtype=bool).reshape(68)

        def centre(sl: slice) -> np.ndarray | None:
            idx = np.arange(68)[sl][ok[sl]]
            return pts[idx].mean(axis=0) if len(idx) >= 2 else None

        er, el = centre(_RIGHT_EYE), centre(_LEFT_EYE)
        mid_idx = [i for i in MIDLINE_LANDMARKS if ok[i]]
        if er is None and el is None:
            raise ValueError("landmarks: neither eye has two valid points; cannot place the face regions")
        if er is None or el is None:
            # Mirror the known eye through the midline (nose and mouth landmarks).
            if len(mid_idx) < 2:
                raise ValueError("landmarks: one eye and the midline are missing; cannot place the face regions")
            m = pts[mid_idx]
            c = m.mean(axis=0)
            d = np.linalg.svd(m - c)[2][0]  # midline direction
            known = er if er is not None else el
            off = known - c
            mirrored = c + 2 * d * (off @ d) - off
            er, el = (known, mirrored) if er is not None else (mirrored, known)
        iod = float(np.linalg.norm(el - er))
        if not iod > 0:
            raise ValueError("landmarks: the two eye centres coincide")
        axis = (el - er) / iod
        up = np.array([axis[1], -axis[0]])  # image y grows downwards: +90 degrees on screen
        brows = np.array(BROWS)[ok[list(BROWS)]]
        mc = 0.5 * (er + el)
        if len(brows):
            if float(np.mean((pts[brows] - mc) @ up)) < 0:
                up = -up  # a layout flipped vertically: trust the brows
            brow_h = float(np.mean((pts[brows] - mc) @ up))
        else:
            brow_h = 0.33 * iod
        widths = []
        for sl in (_RIGHT_EYE, _LEFT_EYE):
            corners = [i for i in (sl.start, sl.start + 3) if ok[i]]
            if len(corners) == 2:
                widths.append(abs(float((pts[corners[1]] - pts[corners[0]]) @ axis)))
        eye_w = float(np.median(widths)) if widths else 0.45 * iod
        eye_w = float(np.clip(eye_w, 0.3 * iod, 0.7 * iod))
        brow_h = float(np.clip(brow_h, 0.15 * iod, 0.7 * iod))
        return cls(eye_r=er, eye_l=el, axis=axis, up=up, iod=iod, eye_half_width=0.5 * eye_w,
                   eye_half_height=0.2 * iod, brow_height=brow_h)


def region_values(frame: FaceFrame2D, xy: np.ndarray, *, falloff: float = 0.35) -> np.ndarray:
    """Soft region membership of image points, (R, N) float32 summing to 1 over R.

    Parameters
    ----------
    frame : FaceFrame2D
    xy : (N, 2) float
        Points in the same pixel coordinates as the landmarks.
    falloff : float
        Width of the transitions, relative to the eye region's radius.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    # Eye regions: ellipses around the eyes, raised slightly (the upper lid travels furthest),
    # wide enough for the lids and crow's feet, reaching up to just below the brows.
    a = frame.eye_half_width + 0.3 * frame.iod
    b = 0.85 * frame.brow_height + 0.04 * frame.iod
    eyes = []
    for c in (frame.eye_l, frame.eye_r):
        d = xy - (c + frame.up * 0.08 * frame.brow_height)
        r = np.sqrt(((d @ frame.axis) / a) ** 2 + ((d @ frame.up) / b) ** 2)
        eyes.append(1.0 - _smoothstep(1.0 - falloff, 1.0 + falloff, r))
    e_l, e_r = eyes
    total = e_l + e_r
    over = total > 1.0
    e_l = np.where(over, e_l / np.maximum(total, 1e-12), e_l)
    e_r = np.where(over, e_r / np.maximum(total, 1e-12), e_r)
    rest = 1.0 - e_l - e_r
    # Upper face: above a line between the eyes and the brows.
    h = (xy - 0.5 * (frame.eye_l + frame.eye_r)) @ frame.up
    h0 = 0.5 * frame.brow_height
    w = 0.12 * frame.iod
    up = _smoothstep(h0 - w, h0 + w, h)
    out = np.stack([rest * up, e_l, e_r, rest * (1.0 - up)])
    return out.astype(np.float32)


def make_region_masks(landmarks_uv: np.ndarray, valid: np.ndarray | None = None, *, size: int = 512,
                      falloff: float = 0.35) -> dict[str, np.ndarray]:
    """Soft face-region masks in the texture's UV layout.

    Parameters
    ----------
    landmarks_uv : (68, 2) float
        The neutral's landmarks in OBJ-convention UV (``u`` right, ``v`` up);
        NaN rows are ignored.
    valid : (68,) bool, optional
        Landmarks to use (default: every finite one).
    size : int
        Side of the mask images.
    falloff : float
        Transition width relative to the eye regions' radius.

    Returns
    -------
    dict
        ``{"upper", "eye_L", "eye_R", "lower"}`` -> (size, size) float32 in
        [0, 1], row 0 at ``v = 1`` (like the textures); the four sum to 1 at
        every texel.

    Raises
    ------
    ValueError
        If the eyes cannot be located from the valid landmarks.
    """

    lm = np.asarray(landmarks_uv, dtype=np.float64).reshape(68, 2)
    xy_lm = uv_to_pixels(lm, size, size)
    frame = FaceFrame2D.from_landmarks(xy_lm, valid)
    ys, xs = np.mgrid[0:size, 0:size]
    grid = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    vals = region_values(frame, grid, falloff=falloff).reshape(len(REGIONS), size, size)
    return {name: vals[i] for i, name in enumerate(REGIONS)}
