"""What every exporter does to a rig before writing it: check its arrays, bake the masks in (or
not), name the targets, and give unit normals."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..core import vertex_normals
from ..rig import Rig
from .names import name_table


def check_rig(rig: Rig) -> None:
    """Raise ValueError unless ``rig``'s arrays agree in shape and are finite."""
    v = len(rig.neutral)
    k = len(rig.names)
    if rig.shapes.shape != (k, v, 3):
        raise ValueError(f"rig.shapes has shape {rig.shapes.shape}, expected {(k, v, 3)}")
    if rig.uv.shape != (v, 2):
        raise ValueError(f"rig.uv has shape {rig.uv.shape}, expected {(v, 2)}")
    if len(rig.textures) != k:
        raise ValueError(f"rig.textures has {len(rig.textures)} images for {k} expressions")
    if len(set(rig.names)) != k or "neutral" in rig.names:
        raise ValueError("expression names must be unique and not 'neutral'")
    faces = np.asarray(rig.faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or (faces.size and (faces.min() < 0 or faces.max() >= v)):
        raise ValueError("rig.faces must be (F, 3) indices into the vertices")
    if not (np.isfinite(rig.neutral).all() and np.isfinite(rig.shapes).all()):
        raise ValueError("rig positions contain NaN or infinite values")


def export_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) float32, as glTF and USD want them.

    A vertex with no (non-degenerate) triangle gets ``(0, 0, 1)``, so every
    normal is unit length (glTF requires it); renormalised in float32.
    """
    n = vertex_normals(vertices, faces)
    n[~(np.einsum("ij,ij->i", n, n) > 0.25)] = (0.0, 0.0, 1.0)
    n = n.astype(np.float32)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def prepared_rig(rig: Rig, *, masked: bool, names: str = "scan") -> tuple[Rig, dict]:
    """The rig an exporter writes, and what to record about it in the file's metadata.

    Parameters
    ----------
    rig : Rig
    masked : bool
        True: every target's delta is ``Rig.evaluate({name: 1}) - neutral`` (the
        region masks applied, what the viewer, :meth:`Rig.evaluate` and
        recordings play) and each expression texture is ``T0 + M_k (T_k - T0)``
        (:meth:`Rig.baked`).  False: the raw, unmasked deltas and textures.  A
        rig without masks is the same either way.
    names : {"scan", "arkit"}
        Target names: the rig's own, or Apple ARKit's (:func:`.names.arkit_names`).

    Returns
    -------
    rig : Rig
        Masks baked in (or not), expressions renamed; ``masks`` is None.  Baked textures
        are a sequence that bakes each one when it is read (:meth:`Rig.baked_texture`):
        an exporter writing them one after the other holds one, not K.
    info : dict
        ``{"deltas": "masked" | "raw", "names": names, "sourceNames": [...]}``
        (``sourceNames``: the rig's own name of each target, same order).
        ``"masked"``: every target equals ``Rig.evaluate({name: 1})`` with the
        masks on, which a rig without masks (or one already :meth:`Rig.baked`)
        also is; ``"raw"``: the unmasked deltas of a rig that has masks.
    """
    check_rig(rig)
    table = name_table(rig.names, names)
    out = rig.baked(masks=masked, textures=False)
    if masked and rig.masks is not None and rig.neutral_texture.size:
        out.textures = _BakedTextures(rig)
    out.masks = None
    out.names = list(table.exported)
    # "masked" means "equal to Rig.evaluate with masks on": also true of a rig without masks (or baked already).
    info = {"deltas": "raw" if (not masked and rig.masks is not None) else "masked", "names": names,
            "sourceNames": list(table.source)}
    return out, info


class _BakedTextures(Sequence):
    """``rig``'s K textures with the masks baked in, each computed when read (not kept)."""

    def __init__(self, rig: Rig):
        self._rig = rig

    def __len__(self) -> int:
        return len(self._rig.names)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self[i] for i in range(*k.indices(len(self)))]
        if not -len(self) <= k < len(self):
            raise IndexError(k)
        return self._rig.baked_texture(k % len(self))
