"""Left/right split of symmetric expressions, at build time with the masks (:mod:`scanrig.masks`).

A symmetric expression such as a smile becomes ``smile_L`` and ``smile_R``, so
the rig can smile on one side.  :class:`Midline` is the face's plane of
symmetry from 3D landmarks; :func:`split_left_right` (and
:func:`split_texture` through :func:`side_weight_image`) divide an expression
across it with a smooth transition, so the two halves at full weight give back
the scan.  :func:`auto_split` decides which expressions to split (ARKit names,
or mirror-symmetric motion away from the midline: :func:`symmetry`,
:func:`should_split`).  Left and right are the subject's (see
:mod:`scanrig.regions`).  :mod:`scanrig.masks` re-exports these names.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..core import ARKIT_BILATERAL, ARKIT_CENTRAL, as_unit_float, interpolate, rasterize
from ..extract import fill_invalid
from ..scans import uv_to_pixels
from .regions import MIDLINE_LANDMARKS, _smoothstep

__all__ = ["ARKIT_BILATERAL", "ARKIT_CENTRAL", "Midline", "auto_split", "should_split", "side_weight_image",
           "split_left_right", "split_names", "split_texture", "symmetry"]


@dataclass(frozen=True)
class Midline:
    """The face's plane of symmetry.

    ``normal`` points to the **subject's left**; ``width`` is the half-width of
    the smooth transition across the plane (same unit as the positions).
    """

    point: np.ndarray
    normal: np.ndarray
    width: float

    @classmethod
    def from_landmarks(cls, landmarks: np.ndarray, valid: np.ndarray | None = None, *,
                       width: float | None = None) -> Midline:
        """The midline plane from 3D landmarks (68, 3) in the shapes' frame.

        The normal is the right-to-left eye direction (iBUG: 36-41 right eye,
        42-47 left eye), the plane passes through the mean of the midline
        landmarks (nose, lips' centre, chin).  ``width`` defaults to 12 % of the
        distance between the eye centres (about 8 mm).
        """
        pts = np.asarray(landmarks, dtype=np.float64).reshape(68, 3)
        ok = np.isfinite(pts).all(axis=1)
        if valid is not None:
            ok &= np.asarray(valid, dtype=bool).reshape(68)
        right = pts[36:42][ok[36:42]]
        left = pts[42:48][ok[42:48]]
        if len(right) < 2 or len(left) < 2:
            raise ValueError("midline: both eyes need at least two valid landmarks to tell left from right")
        el, er = left.mean(axis=0), right.mean(axis=0)
        iod = float(np.linalg.norm(el - er))
        normal = (el - er) / iod
        mids = [i for i in MIDLINE_LANDMARKS if ok[i]]
        point = pts[mids].mean(axis=0) if mids else 0.5 * (el + er)
        # Keep the plane between the eyes even if the midline landmarks are off-centre.
        point = point - normal * float((point - 0.5 * (el + er)) @ normal) * 0.5
        return cls(point=point, normal=normal, width=float(width if width is not None else 0.12 * iod))

    def left_weight(self, points: np.ndarray) -> np.ndarray:
        """(N,) float32 in [0, 1]: 1 on the subject's left, 0 on the right, smooth across the midline."""
        s = (np.asarray(points, dtype=np.float64) - self.point) @ self.normal
        return _smoothstep(-self.width, self.width, s).astype(np.float32)


def split_left_right(neutral: np.ndarray, shape: np.ndarray, midline: Midline) -> tuple[np.ndarray, np.ndarray]:
    """Split an expression into its left and right halves with a smooth midline.

    ``shape_L = b0 + s (b - b0)`` and ``shape_R = b0 + (1 - s)(b - b0)`` with
    ``s`` the :meth:`Midline.left_weight` of each neutral vertex, so
    ``shape_L + shape_R - b0 == shape``: the two halves at full weight give
    back the scanned expression.

    Returns
    -------
    shape_L, shape_R : (V, 3) float32
        Left (subject's left) and right halves.
    """
    neutral = np.asarray(neutral, dtype=np.float64)
    delta = np.asarray(shape, dtype=np.float64) - neutral
    s = midline.left_weight(neutral)[:, None].astype(np.float64)
    return (neutral + s * delta).astype(np.float32), (neutral + (1.0 - s) * delta).astype(np.float32)


def side_weight_image(midline: Midline, neutral: np.ndarray, faces: np.ndarray, uv: np.ndarray,
                      size: int) -> np.ndarray:
    """The left weight of :meth:`Midline.left_weight` as a (size, size) image in the texture layout.

    Rasterised through the artist UVs (works for any UV layout); texels outside
    every triangle take the nearest covered texel's value.
    """

    w = midline.left_weight(neutral).astype(np.float64)
    xy = uv_to_pixels(np.asarray(uv, np.float64), size, size)
    gb = rasterize(xy, np.zeros(len(xy)), np.asarray(faces), width=size, height=size)
    img = interpolate(gb, np.asarray(faces), w[:, None])[..., 0].astype(np.float32)
    if gb.mask.any() and not gb.mask.all():
        img = fill_invalid(img[..., None], gb.mask)[..., 0]
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def split_texture(neutral_texture: np.ndarray, texture: np.ndarray, left: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split an expression texture like its shape: ``T0 + s (T - T0)`` and ``T0 + (1 - s)(T - T0)``.

    ``left`` is :func:`side_weight_image` at the texture's size.
    """
    t0 = as_unit_float(neutral_texture)
    d = as_unit_float(texture) - t0
    s = np.asarray(left, np.float32)[..., None]
    return t0 + s * d, t0 + (1.0 - s) * d


_SIDE_SUFFIX = re.compile(r"(_L|_R|Left|Right|_left|_right|\.L|\.R)$")


def symmetry(neutral: np.ndarray, shape: np.ndarray, midline: Midline) -> dict:
    """How mirror-symmetric and how lateral an expression's motion is.

    Returns
    -------
    dict
        ``symmetry``: 1 for motion that mirrors exactly across the midline, 0
        for motion on one side only or unrelated on the two sides;
        ``central``: share of the displacement energy within twice the
        midline's transition half-width (about 16 mm) of the midline; ``left``: share of the energy on the subject's left.
    """

    neutral = np.asarray(neutral, dtype=np.float64)
    delta = np.asarray(shape, dtype=np.float64) - neutral
    n = midline.normal
    s = (neutral - midline.point) @ n
    mirrored = neutral - 2.0 * s[:, None] * n[None]
    _, j = cKDTree(neutral).query(mirrored)
    d_mirror = delta[j] - 2.0 * (delta[j] @ n)[:, None] * n[None]  # mirrored motion of the partner vertex
    energy = np.sum(delta ** 2, axis=1)
    total = float(energy.sum())
    if total <= 0:
        return {"symmetry": 1.0, "central": 1.0, "left": 0.5}
    err = float(np.sum((delta - d_mirror) ** 2))
    sym = max(0.0, 1.0 - err / (2.0 * total))
    return {"symmetry": sym, "central": float(energy[np.abs(s) < 2.0 * midline.width].sum() / total),
            "left": float(energy[s > 0].sum() / total)}


def split_names(name: str) -> tuple[str, str] | None:
    """The names of the halves of ``name`` (``smile`` -> ``smile_L``, ``smile_R``), or None if
    ``name`` already names a side."""
    if _SIDE_SUFFIX.search(name):
        return None
    return f"{name}_L", f"{name}_R"


def should_split(name: str, neutral: np.ndarray, shape: np.ndarray, midline: Midline, *,
                 min_symmetry: float = 0.6, max_central: float = 0.35) -> bool:
    """Whether to split ``name`` into left and right shapes automatically.

    ARKit's paired expressions (``mouthSmile``, ``eyeBlink``...) given without a
    side are always split; ARKit's central ones (``jawOpen``, ``mouthPucker``...)
    never; any other name is split when its motion is mirror-symmetric
    (:func:`symmetry` >= ``min_symmetry``) and mostly away from the midline
    (``central`` <= ``max_central``), as a smile is and a jaw opening is not.
    """
    if split_names(name) is None:
        return False
    if name in ARKIT_BILATERAL:
        return True
    if name in ARKIT_CENTRAL:
        return False
    st = symmetry(neutral, shape, midline)
    return st["symmetry"] >= min_symmetry and st["central"] <= max_central


def auto_split(names: list[str], neutral: np.ndarray, shapes: np.ndarray, midline: Midline, *,
               textures: np.ndarray | None = None, neutral_texture: np.ndarray | None = None,
               faces: np.ndarray | None = None, uv: np.ndarray | None = None,
               only: list[str] | None = None, never: list[str] | None = None):
    """Split the symmetric expressions of a rig into left and right halves.

    Parameters
    ----------
    names, neutral, shapes :
        The rig's expressions.
    midline : Midline
    textures, neutral_texture, faces, uv : optional
        When given, the textures are split too (through :func:`side_weight_image`).
    only : list of str, optional
        Split exactly these (no automatic choice).
    never : list of str, optional
        Never split these.

    Returns
    -------
    names : list of str
        Each split expression replaced, in place, by ``<name>_L``, ``<name>_R``.
    shapes : (K', V, 3) float32
    textures : (K', S, S, 3) float32 or None
    origin : dict
        New name -> the scanned expression it came from.
    """
    never = set(never or [])
    out_names, out_shapes, out_tex, origin = [], [], [], {}
    side_img = None
    existing = set(names)
    for k, name in enumerate(names):
        halves = split_names(name)
        if only is not None:
            do = name in only and halves is not None
        else:
            do = name not in never and should_split(name, neutral, shapes[k], midline)
        if do and halves is not None and (halves[0] in existing or halves[1] in existing):
            do = False  # the user captured the sides already
        if not do:
            out_names.append(name)
            out_shapes.append(np.asarray(shapes[k], np.float32))
            if textures is not None:
                out_tex.append(as_unit_float(textures[k]))
            origin[name] = name
            continue
        sl, sr = split_left_right(neutral, shapes[k], midline)
        out_names += list(halves)
        out_shapes += [sl, sr]
        origin[halves[0]] = origin[halves[1]] = name
        if textures is not None:
            if side_img is None:
                if faces is None or uv is None or neutral_texture is None:
                    raise ValueError("auto_split: splitting textures needs neutral_texture, faces and uv")
                side_img = side_weight_image(midline, neutral, faces, uv, int(np.asarray(textures[k]).shape[0]))
            tl, tr = split_texture(neutral_texture, textures[k], side_img)
            out_tex += [tl, tr]
    tex = np.stack(out_tex).astype(np.float32) if textures is not None and out_tex else None
    return out_names, np.stack(out_shapes).astype(np.float32), tex, origin
