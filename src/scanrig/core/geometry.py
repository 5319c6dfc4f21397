"""Small rigid-geometry and mesh helpers shared by the stages.

Points are rows ``(..., 3)``; rigid motions are (4, 4) matrices acting on
column vectors (``p' = R p + t``); rotations are proper (``det R = +1``).
Triangles are wound counter-clockwise seen from the front (the OBJ/glTF
convention), which the vertex normals follow.
"""

from __future__ import annotations

import numpy as np

__all__ = ["cross_rows", "rigid_from_points", "rotate_points", "rotation_angle_deg", "rotation_from_vector", "transform_points",
           "vertex_normals"]


def rotate_points(rotation: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``points @ rotation.T`` for points (..., 3).

    Written per component: a BLAS matmul with an (N, 3) operand is slow and its
    threads contend with the pipeline's own (about 10x slower on two busy cores).
    """
    r = np.asarray(rotation, dtype=np.float64)
    p = np.asarray(points)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    return np.stack([r[0, 0] * x + r[0, 1] * y + r[0, 2] * z, r[1, 0] * x + r[1, 1] * y + r[1, 2] * z,
                     r[2, 0] * x + r[2, 1] * y + r[2, 2] * z], axis=-1)


def transform_points(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) rigid/affine ``matrix`` to points (..., 3), float64; NaNs stay NaN."""
    m = np.asarray(matrix, dtype=np.float64)
    return rotate_points(m[:3, :3], np.asarray(points, dtype=np.float64)) + m[:3, 3]


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """Angle of a (3, 3) rotation matrix, degrees in [0, 180] (from its trace)."""
    r = np.asarray(rotation, dtype=np.float64)
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


def rigid_from_points(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rigid motion (Kabsch) taking ``src`` (K, 3) onto ``dst`` (K, 3).

    Returns the (4, 4) matrix ``M`` minimising ``sum w_k |R src_k + t - dst_k|^2``
    with ``R`` a proper rotation (``det R = +1``: a reflection is never
    returned).  Rows with a NaN in either array, or zero weight, are ignored.

    Raises
    ------
    ValueError
        Fewer than 3 usable points, or all of them on one line.
    """
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if src.shape != dst.shape:
        raise ValueError(f"rigid_from_points: shapes differ ({src.shape} vs {dst.shape})")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    ok = np.isfinite(src).all(1) & np.isfinite(dst).all(1) & np.isfinite(w) & (w > 0)
    src, dst, w = src[ok], dst[ok], w[ok]
    if len(src) < 3:
        raise ValueError(f"rigid_from_points: need at least 3 points, got {len(src)}")
    w = w / w.sum()
    cs = w @ src
    cd = w @ dst
    a = src - cs
    b = dst - cd
    sv = np.linalg.svd(a * np.sqrt(w)[:, None], compute_uv=False)
    if sv[1] <= 1e-9 * max(sv[0], 1e-300):
        raise ValueError("rigid_from_points: the points are collinear, the rotation is undetermined")
    h = (a * w[:, None]).T @ b
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = cd - r @ cs
    return m


def rotation_from_vector(w: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of the axis-angle vector ``w`` (3,) (radians; Rodrigues' formula)."""
    a = float(np.linalg.norm(w))
    if a < 1e-15:
        return np.eye(3)
    k = w / a
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * (kx @ kx)


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (M, 3) arrays (np.cross is several times slower)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, vertex_mask: np.ndarray | None = None, *,
                   smooth: int = 0) -> np.ndarray:
    """Area-weighted unit vertex normals (N, 3) float64 (zero for unused vertices).

    With ``vertex_mask`` only the faces touching a masked vertex are used, so
    the masked vertices get exact normals at a fraction of the cost.
    ``smooth`` extra passes average the normals over one more ring of
    triangles each (a noisy scan's 1-ring normals are too rough for
    point-to-plane ICP; two passes average over ~3 vertex spacings).
    The orientation follows the faces' winding (counter-clockwise = front).
    """
    v_all = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    used = None
    if vertex_mask is not None:  # work on the region's vertices only
        vm = np.asarray(vertex_mask, dtype=bool)
        f = f[vm[f[:, 0]] | vm[f[:, 1]] | vm[f[:, 2]]]
        touched = np.zeros(len(v_all), dtype=bool)
        touched[f.ravel()] = True
        used = np.flatnonzero(touched)
        remap = np.empty(len(v_all), dtype=np.int64)
        remap[used] = np.arange(len(used))
        f = remap[f]
        v = v_all[used]
    else:
        v = v_all
    fn = cross_rows(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    area = np.sqrt(np.einsum("ij,ij->i", fn, fn))
    flat = f.ravel()
    n = np.empty((len(v), 3))
    for it in range(smooth + 1):
        if it:
            fn = (n[f[:, 0]] + n[f[:, 1]] + n[f[:, 2]]) * area[:, None]
        for c in range(3):
            n[:, c] = np.bincount(flat, weights=np.repeat(fn[:, c], 3), minlength=len(v))
        norm = np.sqrt(np.einsum("ij,ij->i", n, n))
        norm[norm == 0] = np.inf
        n /= norm[:, None]
    if used is None:
        return n
    out = np.zeros((len(v_all), 3))
    out[used] = n
    return out
