"""What every exporter does to a rig before writing it: check its arrays, and give unit normals."""

from __future__ import annotations

import numpy as np

from ..core import vertex_normals
from ..rig import Rig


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
