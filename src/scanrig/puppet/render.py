"""Rendering a rig to images: virtual subject videos for the retargeting benchmark and tests.

:func:`render_rig` draws the rig with given weights and its blended texture
through a perspective camera placed in the face's own frame, :func:`face_axes`,
with the head turned by :func:`head_rotation`.  :mod:`scanrig.calibration`
renders the rig, :mod:`scanrig.retarget` uses its face frame;
:mod:`scanrig.puppet` re-exports the public names.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..core import as_unit_float, interpolate, rasterize, rotation_from_vector, sample_texture, to_uint8
from ..rig import Rig, face_view
from ..scans import uv_to_pixels

__all__ = ["RigRenderer", "face_axes", "head_rotation", "inter_ocular_distance", "render_rig"]


def head_rotation(yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """(3, 3) rotation of the head from facing the camera, in camera axes (x right, y down, z away).

    ``yaw`` about the vertical axis, then ``pitch`` about the horizontal one,
    then ``roll`` about the viewing axis, degrees.
    """
    return rotation_from_vector(np.radians([0.0, 0.0, roll])) @ rotation_from_vector(np.radians([pitch, 0.0, 0.0])) \
        @ rotation_from_vector(np.radians([0.0, yaw, 0.0]))


def face_axes(rig: Rig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(centre, right, up, forward) of the rig's face in its own frame (see
    :func:`scanrig.rig.face_view`), in rig units."""

    v = face_view(rig)
    k = 1000.0 / rig.mm_per_unit
    return (np.asarray(v["target"]) * k, np.asarray(v["right"]), np.asarray(v["up"]), np.asarray(v["forward"]))


def inter_ocular_distance(rig: Rig) -> float:
    """The distance between the rig's eye centres (rig units): the scale of :func:`render_rig`'s framing.

    From the rig's landmark vertices (dlib's 68: the eyes are 36-41 and 42-47), or a third of the
    neutral's extent when it has none.
    """
    lmv = rig.landmark_vertices
    if lmv is not None and (np.asarray(lmv[36:48]) >= 0).all():
        return float(np.linalg.norm(rig.neutral[lmv[42:48]].mean(0) - rig.neutral[lmv[36:42]].mean(0)))
    return float(np.linalg.norm(rig.neutral.max(0) - rig.neutral.min(0)) / 3)


class RigRenderer:
    """Many renders of one rig (:meth:`render`), its textures reduced once.

    ``texture_size``: the textures are reduced to this many texels across (the face spans about
    a third of the texture's width, so 512 is enough for a face of 200-300 px) and each
    expression's masked texture offset ``M_k (T_k - T0)`` is made once, on its first use:
    a render then costs its rasterisation and one weighted sum at the reduced size, instead
    of a blend of the full-size textures (22 ms at 1024 x 1024 for a few expressions).  None
    keeps the full size (what :func:`render_rig` does).
    """

    def __init__(self, rig: Rig, *, masks: bool = True, texture_size: int | None = 512):
        if rig.neutral_texture.size == 0:
            raise ValueError("rendering the rig needs its textures: load it with textures")
        self.rig, self.masks = rig, bool(masks)
        full = rig.neutral_texture.shape[0]
        self.size = full if texture_size is None else min(int(texture_size), full)
        self.t0 = self._reduce(as_unit_float(rig.neutral_texture))
        self._offsets: dict[int, np.ndarray] = {}
        self.uv_px = uv_to_pixels(rig.uv, self.size, self.size)

    def _reduce(self, image: np.ndarray) -> np.ndarray:
        if image.shape[0] == self.size:
            return image
        return cv2.resize(image, (self.size, self.size), interpolation=cv2.INTER_AREA)

    def _offset(self, k: int) -> np.ndarray:
        if k not in self._offsets:
            rig = self.rig
            d = as_unit_float(rig.textures[k]) - as_unit_float(rig.neutral_texture)
            if self.masks and rig.masks is not None:
                d *= rig.texture_mask(k)[..., None]
            self._offsets[k] = self._reduce(d)
        return self._offsets[k]

    def texture(self, weights) -> np.ndarray:
        """The blended texture at the reduced size, (S, S, 3) float32 in [0, 1]."""
        w = self.rig.weight_vector(weights)
        out = self.t0.copy()
        for k in np.flatnonzero(w > 0):
            out += w[k] * self._offset(int(k))
        return np.clip(out, 0.0, 1.0, out=out)

    def render(self, weights, *, size: tuple[int, int] = (640, 480), yaw: float = 0.0, pitch: float = 0.0,
               roll: float = 0.0, shift: tuple[float, float] = (0.0, 0.0), face_width: float = 0.45,
               distance_iod: float = 10.0, background: float = 0.45) -> np.ndarray:
        """A perspective render of the rig with ``weights``, (H, W, 3) uint8 RGB (see :func:`render_rig`)."""
        rig = self.rig
        w_img, h_img = size
        verts = rig.evaluate(weights, masks=self.masks).astype(np.float64)
        centre, right, up, fwd = face_axes(rig)
        base = np.stack([right, -up, -fwd])  # rig -> camera axes (x right, y down, z into the scene)
        rot = head_rotation(yaw, pitch, roll)
        iod = inter_ocular_distance(rig)
        cam = (verts - centre) @ (rot @ base).T
        dist = distance_iod * iod
        z = cam[:, 2] + dist
        f = face_width * w_img / (2.5 * iod) * dist
        xy = np.stack([f * cam[:, 0] / z + 0.5 * w_img - 0.5 + shift[0],
                       f * cam[:, 1] / z + 0.5 * h_img - 0.5 + shift[1]], 1)
        out = np.full((h_img, w_img, 3), to_uint8(np.float32(background)), np.uint8)
        # only the rig's bounding box is rasterised and textured (the face is a fraction of the
        # frame): an integer shift keeps every pixel centre where it was, so the pixels are the same
        drawn = xy[np.isfinite(xy).all(axis=1)]  # the rasteriser skips triangles with a non-finite corner
        if len(drawn) == 0:
            return out
        lo = np.clip(np.floor(drawn.min(axis=0)).astype(int) - 1, 0, [w_img, h_img])
        hi = np.clip(np.ceil(drawn.max(axis=0)).astype(int) + 2, 0, [w_img, h_img])
        if np.any(hi <= lo):
            return out
        gb = rasterize(xy - lo, z, rig.faces, width=int(hi[0] - lo[0]), height=int(hi[1] - lo[1]))
        uvp = interpolate(gb, rig.faces, self.uv_px)
        img = sample_texture(self.texture(weights), uvp)
        img[~gb.mask] = background
        out[lo[1]:hi[1], lo[0]:hi[0]] = to_uint8(img)
        return out


def render_rig(rig: Rig, weights, *, size: tuple[int, int] = (640, 480), yaw: float = 0.0, pitch: float = 0.0,
               roll: float = 0.0, shift: tuple[float, float] = (0.0, 0.0), face_width: float = 0.45,
               distance_iod: float = 10.0, background: float = 0.45, masks: bool = True) -> np.ndarray:
    """A perspective render of the rig with ``weights`` and its blended texture, (H, W, 3) uint8 RGB.

    The head turns by ``yaw``/``pitch``/``roll`` degrees from facing the camera
    and moves by ``shift`` pixels; ``face_width`` is the width of the face (2.5
    inter-ocular distances) as a fraction of the image width, ``distance_iod``
    the camera distance in inter-ocular distances (10: about 63 cm).  Full-size
    textures; for many renders of one rig, :class:`RigRenderer`.
    """
    return RigRenderer(rig, masks=masks, texture_size=None).render(
        weights, size=size, yaw=yaw, pitch=pitch, roll=roll, shift=shift, face_width=face_width,
        distance_iod=distance_iod, background=background)
