"""The template-fitting peer: non-rigid ICP of the neutral artist mesh onto each expression scan.

This is how commercial systems such as FaceShift make a rig from scans: a
template (here the rig's own neutral artist mesh, so both methods share the
topology, the UV layout and the neutral) is deformed onto each rigidly aligned
expression scan by optimal-step non-rigid ICP (Amberg et al. 2007, the
algorithm of ``trimesh.registration.nricp_amberg``) with the 68 facial
landmarks as extra constraints; each texel of its texture takes the colour of
the scan's closest point to the fitted surface.

Solvers
-------
``solver="trimesh"`` calls ``trimesh.registration.nricp_amberg`` itself.
``solver="fast"`` (the default) is the same algorithm, term for term (same
normalisation by the template's centroid and bounding-box diagonal, same
per-vertex affine unknowns, edge weights, landmark and normal weighting,
stopping rule), with two changes that do not alter the result beyond
round-off: the normal equations (symmetric positive definite) are factorised
by SuperLU in symmetric mode with a minimum-degree ordering instead of its
general unsymmetric mode (~2x faster), and closest points come from
:class:`scanrig.bench.score.MeshQuery` instead of trimesh's exhaustive search
(~10x faster).  The test suite checks both solvers give the same fit.
For a 12k-vertex template about 1 s per iteration; the default schedule runs
at most 12 iterations.

Units: every position is in millimetres in one frame (the head frame);
``distance_threshold_mm`` and ``crop_margin_mm`` are millimetres.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from ..core import interpolate, rasterize, sample_texture
from ..scans import uv_to_pixels
from .score import MeshQuery

__all__ = ["DEFAULT_STEPS", "TemplateFit", "decimate", "nricp_amberg_fast", "sample_closest_texture",
           "template_fit"]

#: (stiffness ws, landmark weight wl, normal weighting wn, max iterations) per step, in the units of
#: ``trimesh.registration.nricp_amberg`` (positions normalised by the template's bounding-box
#: diagonal; edge terms weighted by 1 / edge length).  Stiffness decreases so the template first
#: follows the landmarks and the coarse shape, then the surface detail.  Chosen on a procedural head
#: with a 12k-vertex template (jaw open, smile, brows up) among seven schedules for the lowest
#: correspondence error: stiffer schedules stay off the surface, softer ones slide along it more, and
#: strong landmarks help most (the jaw's error falls from 5.0 to 3.3 mm).
DEFAULT_STEPS = (
    (0.05, 20.0, 0.5, 3),
    (0.02, 20.0, 0.5, 3),
    (0.01, 10.0, 0.5, 3),
    (0.005, 10.0, 0.5, 3),
)


@dataclass
class TemplateFit:
    """Result of :func:`template_fit`; unpacks as ``vertices, texture = template_fit(...)``.

    Attributes
    ----------
    vertices : (V, 3) float64
        The fitted template, same frame and unit as the inputs.
    texture : (S, S, 3) float32 or None
        The template's texture sampled from the target by closest point
        (None without ``template_uv`` and target colour).
    texture_mask : (S, S) bool or None
        Texels covered by the template's UV layout.
    timings : dict
        ``decimate_s``, ``nricp_s``, ``texture_s``, ``total_s``.
    iterations : int
        Non-rigid ICP iterations run.
    target_faces : int
        Triangles of the (cropped, decimated) target the template was fitted to.
    """

    vertices: np.ndarray
    texture: np.ndarray | None
    texture_mask: np.ndarray | None = None
    timings: dict = field(default_factory=dict)
    iterations: int = 0
    target_faces: int = 0

    def __iter__(self):
        return iter((self.vertices, self.texture))


# --------------------------------------------------------------------------- target preparation

def crop(vertices: np.ndarray, faces: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Keep the triangles with a corner inside the box ``[lo, hi]``; compact the vertices."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    inside = np.all((v >= lo) & (v <= hi), axis=1)
    keep = inside[f].any(axis=1)
    f = f[keep]
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


def decimate(vertices: np.ndarray, faces: np.ndarray, target_faces: int):
    """Decimate to about ``target_faces`` triangles (fast-simplification); unchanged if already smaller."""
    if len(faces) <= target_faces:
        return np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    import fast_simplification  # heavy: only when decimating

    v, f = fast_simplification.simplify(np.asarray(vertices, dtype=np.float32), np.asarray(faces, dtype=np.int32),
                                        target_reduction=1.0 - target_faces / len(faces))
    return np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)


# --------------------------------------------------------------------------- non-rigid ICP

def nricp_amberg_fast(source_vertices: np.ndarray, source_faces: np.ndarray, target_vertices: np.ndarray,
                      target_faces: np.ndarray, *, source_landmarks: np.ndarray | None = None,
                      target_positions: np.ndarray | None = None, steps=None, eps: float = 1e-4,
                      gamma: float = 1.0, distance_threshold: float = 0.1, return_stats: bool = False):
    """``trimesh.registration.nricp_amberg`` (mesh target, vertex-index landmarks), faster.

    Parameters are those of trimesh's function (``distance_threshold`` in its
    normalised units: a fraction of the template's bounding-box diagonal).

    Returns
    -------
    vertices : (V, 3) float64
        The registered template.
    iterations : int
    stats : dict, with ``return_stats``
        ``factorisations`` and ``pcg_solves``: how the normal equations were solved.
    """
    import trimesh  # heavy: trimesh (and its optional deps) on first use

    src = trimesh.Trimesh(np.asarray(source_vertices, dtype=np.float64), np.asarray(source_faces, dtype=np.int64),
                          process=False)
    centroid, scale = np.asarray(src.centroid, dtype=np.float64), float(src.scale)
    v = (np.asarray(src.vertices, dtype=np.float64) - centroid) / scale
    src = trimesh.Trimesh(v, src.faces, process=False)
    tv = (np.asarray(target_vertices, dtype=np.float64) - centroid) / scale
    tf = np.asarray(target_faces, dtype=np.int64)
    target_query = MeshQuery(tv, tf)
    target = trimesh.Trimesh(tv, tf, process=False)
    t_vertex_normals = np.asarray(target.vertex_normals, dtype=np.float64)

    nV = len(v)
    edges = np.asarray(src.edges, dtype=np.int64)  # directed edges, as trimesh (interior edges twice)
    nE = len(edges)
    lengths = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    inv_len = 1.0 / lengths
    # M (nE x nV) node-arc incidence weighted by 1/length, kron G = diag(1, 1, 1, gamma)
    rows = np.repeat(np.arange(nE), 2)
    data = np.stack([inv_len, -inv_len], axis=1).ravel()
    M = sp.csr_matrix((data, (rows, edges.ravel())), shape=(nE, nV))
    MG = sp.kron(M, sp.diags([1.0, 1.0, 1.0, gamma]), format="csr")
    MtM = (MG.T @ MG).tocsr()

    vh = np.concatenate([v, np.ones((nV, 1))], axis=1)  # rows of D (Eq. 8)
    nh = np.concatenate([np.asarray(src.vertex_normals, dtype=np.float64), np.ones((nV, 1))], axis=1)  # DN
    # block-diagonal D^T W D pattern: 16 entries per vertex
    bi = np.repeat(np.arange(nV) * 4, 16) + np.tile(np.repeat(np.arange(4), 4), nV)
    bj = np.repeat(np.arange(nV) * 4, 16) + np.tile(np.tile(np.arange(4), 4), nV)
    outer = np.einsum("vi,vj->vij", vh, vh).reshape(nV, 16)

    use_landmarks = source_landmarks is not None and target_positions is not None
    if use_landmarks:
        lm_idx = np.asarray(source_landmarks, dtype=np.int64).ravel()
        lm_pos = (np.asarray(target_positions, dtype=np.float64).reshape(-1, 3) - centroid) / scale
        lrows = np.repeat(np.arange(len(lm_idx)), 4)
        lcols = (lm_idx[:, None] * 4 + np.arange(4)).ravel()
        Dl = sp.csr_matrix((vh[lm_idx].ravel(), (lrows, lcols)), shape=(len(lm_idx), 4 * nV))
        DltDl = (Dl.T @ Dl).tocsr()
        DltUl = Dl.T @ lm_pos

    X = np.tile(np.concatenate([np.eye(3), np.zeros((1, 3))], axis=0), (nV, 1))  # (4 nV, 3)
    transformed = v.copy()
    if steps is None:
        steps = [[0.01, 10, 0.5, 10], [0.02, 5, 0.5, 10], [0.03, 2.5, 0.5, 10], [0.01, 0, 0.0, 10]]
    iterations = 0
    stats = {"factorisations": 0, "pcg_solves": 0}
    for ws, wl, wn, max_iter in steps:
        last_error = float(np.finfo(np.float32).max)
        error = float(np.finfo(np.float16).max)
        it = 0
        lu = None
        while last_error - error > eps and (max_iter is None or it < max_iter):
            nearest, dist, tri, bary = target_query.query(transformed, k=8)
            weight = np.ones(nV)
            weight[dist > distance_threshold] = 0.0
            if wn > 0:
                # as trimesh: the interpolated (unnormalised) vertex normals of the target; the source
                # "normals" are D_N X with the homogeneous 1 (so they include each vertex's translation)
                tn = np.einsum("qk,qkc->qc", bary, t_vertex_normals[tf[tri]])
                sn = np.einsum("vi,vic->vc", nh, X.reshape(nV, 4, 3))
                dot = np.clip(np.einsum("ij,ij->i", sn, tn), 0.0, 1.0)
                weight = weight * dot ** wn
            w2 = weight ** 2
            # A^T A and A^T B of Eq. 12 (A = [ws MG; W D; wl Dl], B = [0; W U; wl Ul])
            DtWD = sp.csr_matrix(((outer * w2[:, None]).ravel(), (bi, bj)), shape=(4 * nV, 4 * nV))
            normal = (ws * ws) * MtM + DtWD
            rhs = (vh[:, :, None] * (w2[:, None] * nearest)[:, None, :]).reshape(4 * nV, 3)
            if use_landmarks and wl != 0:
                normal = normal + (wl * wl) * DltDl
                rhs = rhs + (wl * wl) * DltUl
            rhs = np.asarray(rhs, dtype=np.float64)
            normal = normal.tocsr()
            X_new = None
            if it > 0 and lu is not None:
                # later iterations of a step: only the data weights changed; the step's first factorisation
                # preconditions conjugate gradients, which then converge in a few iterations to the
                # same solution (to 1e-10) at a fraction of a new factorisation's cost
                X_new = _pcg(normal, rhs, lu, X)
                stats["pcg_solves"] += X_new is not None
            if X_new is None:
                lu = sla.splu(normal.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                              options={"SymmetricMode": True})
                X_new = lu.solve(rhs)
                stats["factorisations"] += 1
            X = X_new
            transformed = np.einsum("vi,vic->vc", vh, X.reshape(nV, 4, 3))
            last_error = error
            error = float((np.linalg.norm(nearest - transformed, axis=1) * weight).mean())
            it += 1
            iterations += 1
    if return_stats:
        return transformed * scale + centroid, iterations, stats
    return transformed * scale + centroid, iterations


def _pcg(a, b: np.ndarray, lu, x0: np.ndarray, *, rtol: float = 1e-10, max_iter: int = 60) -> np.ndarray | None:
    """Solve the SPD system ``a x = b`` (three right-hand sides at once) by conjugate gradients
    preconditioned with ``lu`` (a factorisation of a nearby matrix), from ``x0``.

    Returns None when it has not converged to ``rtol`` (relative residual of every column) within
    ``max_iter`` iterations; the caller then factorises ``a`` itself.
    """
    x = np.array(x0, dtype=np.float64, copy=True)
    r = b - a @ x
    bn = np.maximum(np.linalg.norm(b, axis=0), 1e-300)
    if np.all(np.linalg.norm(r, axis=0) <= rtol * bn):
        return x
    z = lu.solve(r)
    p = z.copy()
    rz = np.einsum("ij,ij->j", r, z)
    for _ in range(max_iter):
        ap = a @ p
        pap = np.einsum("ij,ij->j", p, ap)
        alpha = np.divide(rz, pap, out=np.zeros_like(rz), where=pap > 0)
        x += p * alpha
        r -= ap * alpha
        if np.all(np.linalg.norm(r, axis=0) <= rtol * bn):
            return x
        z = lu.solve(r)
        rz_new = np.einsum("ij,ij->j", r, z)
        beta = np.divide(rz_new, rz, out=np.zeros_like(rz), where=rz > 0)
        p = z + p * beta
        rz = rz_new
    return None


# --------------------------------------------------------------------------- texture

def sample_closest_texture(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, target_vertices: np.ndarray,
                           target_faces: np.ndarray, *, target_uv: np.ndarray | None = None,
                           target_texture: np.ndarray | None = None,
                           target_vertex_colors: np.ndarray | None = None, size: int = 1024,
                           query: MeshQuery | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Texture of a mesh in its UV layout, each texel the colour of the target's closest point.

    The mesh is rasterised in UV space (:mod:`scanrig.raster`); each covered
    texel's 3D point on the mesh is projected onto the closest point of the
    target, whose colour is looked up through the target's interpolated UVs
    in its texture (or its interpolated vertex colours).

    Returns
    -------
    texture : (S, S, 3) float32 (zeros outside the layout)
    mask : (S, S) bool, covered texels
    """

    gb = rasterize(uv_to_pixels(uv, size, size), np.zeros(len(uv)), faces, width=size, height=size)
    mask = gb.mask
    points = interpolate(gb, faces, np.asarray(vertices, dtype=np.float32))[mask]
    q = query or MeshQuery(target_vertices, target_faces)
    _, _, tri, bary = q.query(points, k=8)
    corners = np.asarray(target_faces, dtype=np.int64)[tri]
    texture = np.zeros((size, size, 3), dtype=np.float32)
    if target_texture is not None and target_uv is not None:
        th, tw = target_texture.shape[:2]
        uv_pt = np.einsum("qk,qkc->qc", bary, np.asarray(target_uv, dtype=np.float64)[corners])
        texture[mask] = sample_texture(np.asarray(target_texture, dtype=np.float32), uv_to_pixels(uv_pt, tw, th))
    elif target_vertex_colors is not None:
        texture[mask] = np.einsum("qk,qkc->qc", bary, np.asarray(target_vertex_colors, dtype=np.float64)[corners])
    else:
        raise ValueError("sample_closest_texture: the target has neither a texture with UVs nor vertex colours")
    return texture, mask


# --------------------------------------------------------------------------- the peer

def template_fit(template_vertices: np.ndarray, template_faces: np.ndarray, target_vertices: np.ndarray,
                 target_faces: np.ndarray, *, template_landmarks_idx: np.ndarray | None = None,
                 target_landmarks: np.ndarray | None = None, template_uv: np.ndarray | None = None,
                 target_uv: np.ndarray | None = None, target_texture: np.ndarray | None = None,
                 target_vertex_colors: np.ndarray | None = None, texture_size: int = 1024, steps=DEFAULT_STEPS,
                 distance_threshold_mm: float = 10.0, max_target_faces: int = 25000,
                 crop_margin_mm: float = 25.0, solver: str = "fast", eps: float = 1e-4) -> TemplateFit:
    """Deform a template onto a target scan by landmark-constrained non-rigid ICP; sample its texture.

    Parameters
    ----------
    template_vertices, template_faces : (V, 3), (F, 3)
        The template (the rig's neutral artist mesh), millimetres, head frame.
    target_vertices, target_faces : (N, 3), (G, 3)
        The expression scan, rigidly aligned into the same frame, millimetres.
    template_landmarks_idx : (K,) int, optional
        Template vertex of each landmark constraint.
    target_landmarks : (K, 3), optional
        Where those vertices must go (the expression's landmarks, aligned).
    template_uv : (V, 2), optional
        The template's UVs (OBJ convention); with the target's colour
        (``target_uv`` + ``target_texture`` or ``target_vertex_colors``)
        a ``texture_size`` texture is sampled.
    steps : sequence of (ws, wl, wn, max_iter)
        Schedule, see :data:`DEFAULT_STEPS`.
    distance_threshold_mm : float
        Closest points farther than this do not pull the template.
    max_target_faces : int
        The target (first cropped to the template's bounding box grown by
        ``crop_margin_mm``) is decimated to about this many triangles for the
        fit; the texture is sampled from the full target.
    solver : "fast" or "trimesh"
        See the module docstring.

    Returns
    -------
    TemplateFit
        Unpacks as ``(fitted_vertices, texture)``.
    """
    t0 = time.perf_counter()
    tv = np.asarray(template_vertices, dtype=np.float64)
    tf = np.asarray(template_faces, dtype=np.int64)
    gv = np.asarray(target_vertices, dtype=np.float64)
    gf = np.asarray(target_faces, dtype=np.int64)
    lo, hi = tv.min(axis=0) - crop_margin_mm, tv.max(axis=0) + crop_margin_mm
    cv, cf = crop(gv, gf, lo, hi)
    if len(cf) == 0:
        raise ValueError("template_fit: the target has no triangle near the template (not aligned?)")
    dv, df = decimate(cv, cf, max_target_faces)
    t1 = time.perf_counter()

    lm_idx = lm_pos = None
    if template_landmarks_idx is not None and target_landmarks is not None:
        lm_idx = np.asarray(template_landmarks_idx, dtype=np.int64).ravel()
        lm_pos = np.asarray(target_landmarks, dtype=np.float64).reshape(-1, 3)
        ok = np.isfinite(lm_pos).all(axis=1) & (lm_idx >= 0)
        lm_idx, lm_pos = lm_idx[ok], lm_pos[ok]
        if len(lm_idx) == 0:
            lm_idx = lm_pos = None
    import trimesh  # heavy: trimesh (and its optional deps) on first use

    scale = float(trimesh.Trimesh(tv, tf, process=False).scale)
    threshold = distance_threshold_mm / scale
    if solver == "fast":
        fitted, iterations = nricp_amberg_fast(tv, tf, dv, df, source_landmarks=lm_idx, target_positions=lm_pos,
                                               steps=[list(s) for s in steps], eps=eps, distance_threshold=threshold)
    elif solver == "trimesh":
        from trimesh.registration import nricp_amberg  # heavy: trimesh (and its optional deps) on first use

        records = nricp_amberg(trimesh.Trimesh(tv.copy(), tf, process=False), trimesh.Trimesh(dv, df, process=False),
                               source_landmarks=lm_idx, target_positions=lm_pos, steps=[list(s) for s in steps],
                               eps=eps, distance_threshold=threshold, return_records=True)
        fitted, iterations = np.asarray(records[-1], dtype=np.float64), len(records) - 1
    else:
        raise ValueError(f"template_fit: unknown solver {solver!r} (fast or trimesh)")
    t2 = time.perf_counter()

    texture = mask = None
    if template_uv is not None and (target_texture is not None or target_vertex_colors is not None):
        texture, mask = sample_closest_texture(fitted, tf, template_uv, gv, gf, target_uv=target_uv,
                                               target_texture=target_texture,
                                               target_vertex_colors=target_vertex_colors, size=texture_size)
    t3 = time.perf_counter()
    return TemplateFit(vertices=fitted, texture=texture, texture_mask=mask,
                       timings={"decimate_s": t1 - t0, "nricp_s": t2 - t1, "texture_s": t3 - t2, "total_s": t3 - t0},
                       iterations=int(iterations), target_faces=int(len(df)))
