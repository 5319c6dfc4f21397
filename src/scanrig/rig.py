"""The rig: neutral artist mesh, one blendshape per expression, per-expression textures.

Convention
----------
Positions are in the **neutral scan's coordinate frame and unit** (what the
user gave us), not in the internal millimetre head frame: ``mm_per_unit``
converts.  UVs follow the OBJ convention (``v`` up, see :mod:`scanrig.scans`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Rig:
    """A blendshape rig.

    Attributes
    ----------
    names : list of str
        Expression names, in morph-target order (the neutral is not included).
    neutral : (V, 3) float32
        Neutral artist-mesh vertices.
    shapes : (K, V, 3) float32
        Vertices of each expression (absolute positions, not deltas).
    faces : (F, 3) int32
        Triangles, shared by every shape.
    uv : (V, 2) float32
        Artist UVs, shared by every shape.
    neutral_texture : (S, S, 3) float32
        Neutral texture in [0, 1] (sRGB values).
    textures : (K, S, S, 3) float32
        Each expression's texture in the same UV layout.
    unit : str
        Unit of the positions ("mm", "cm", "m", "in", or "unit" when unknown).
    mm_per_unit : float
        Millimetres per position unit.
    metadata : dict
        Everything ``rig.json`` records (quality figures, timings...).
    """

    names: list[str]
    neutral: np.ndarray
    shapes: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    neutral_texture: np.ndarray
    textures: np.ndarray
    unit: str = "mm"
    mm_per_unit: float = 1.0
    metadata: dict = field(default_factory=dict)

    @property
    def deltas(self) -> np.ndarray:
        """(K, V, 3) float32: ``shapes - neutral``, the morph-target offsets."""
        return (self.shapes - self.neutral[None]).astype(np.float32)
