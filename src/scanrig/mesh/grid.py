"""The default artist mesh's geometry: a map region triangulated on its pixel grid, then decimated on it.

:func:`scanrig.artist.make_artist_mesh` runs these steps in order:
:func:`_grid_mesh` (the region's pixels on a regular grid, two triangles a
quad), :func:`_drop_long_triangles` (depth discontinuities),
:func:`_largest_mesh_component` and :func:`_compact`,
:func:`_decimate_on_grid` (fast-simplification's quadric edge collapses
applied as vertex clusters, each represented by one of its input vertices so
that every vertex stays on a map pixel centre, with :func:`_repair_folds`
against triangles folded over in the map), :func:`_orient_outwards` and
:func:`_untangle` (folds left, moved off the grid).  They are mesh processing
that only the stage calls, kept apart so that :mod:`scanrig.artist` reads as
the stage.

Faces are (F, 3) int64 vertex indices; map positions are pixels
``(x, y) = (col, row)`` as in :mod:`scanrig.artist`.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..core import sample_map_valid


def _grid_mesh(position: np.ndarray, region: np.ndarray, stride: int):
    """Triangulate the region's pixels on a grid of ``stride`` pixels.

    Returns vertices (N, 3) float64, pixel coordinates (N, 2) int64 (x, y) and
    faces (F, 3) int64.  A quad with four vertices gives two triangles (split
    along the shorter 3D diagonal), one with three gives one triangle.
    """
    sub = region[::stride, ::stride]
    hs, ws = sub.shape
    idx = np.full((hs + 1, ws + 1), -1, dtype=np.int64)
    rows, cols = np.nonzero(sub)
    idx[rows, cols] = np.arange(len(rows))
    pix = np.stack([cols * stride, rows * stride], axis=1).astype(np.int64)
    verts = position[pix[:, 1], pix[:, 0]].astype(np.float64)

    a = idx[:-1, :-1].ravel()  # (r, c)
    b = idx[:-1, 1:].ravel()   # (r, c+1)
    c = idx[1:, :-1].ravel()   # (r+1, c)
    d = idx[1:, 1:].ravel()    # (r+1, c+1)
    pa, pb, pc, pd = a >= 0, b >= 0, c >= 0, d >= 0
    tris = []
    full = pa & pb & pc & pd
    if full.any():
        fa, fb, fc, fd = a[full], b[full], c[full], d[full]
        diag_ad = np.linalg.norm(verts[fa] - verts[fd], axis=1)
        diag_bc = np.linalg.norm(verts[fb] - verts[fc], axis=1)
        use_ad = diag_ad <= diag_bc
        # Winding (a, c, d) / (a, d, b) etc. are all the same orientation in the map.
        tris.append(np.stack([fa, fc, fd], 1)[use_ad])
        tris.append(np.stack([fa, fd, fb], 1)[use_ad])
        tris.append(np.stack([fa, fc, fb], 1)[~use_ad])
        tris.append(np.stack([fb, fc, fd], 1)[~use_ad])
    three = (pa.astype(int) + pb + pc + pd) == 3
    for m, tri in (
        (three & ~pd, (a, c, b)),
        (three & ~pc, (a, d, b)),
        (three & ~pb, (a, c, d)),
        (three & ~pa, (b, c, d)),
    ):
        if m.any():
            tris.append(np.stack([t[m] for t in tri], 1))
    faces = np.concatenate(tris, axis=0) if tris else np.zeros((0, 3), np.int64)
    return verts, pix, faces


def _drop_long_triangles(verts: np.ndarray, faces: np.ndarray, k: float,
                         exempt: np.ndarray | None = None) -> np.ndarray:
    e = np.stack([
        np.linalg.norm(verts[faces[:, 0]] - verts[faces[:, 1]], axis=1),
        np.linalg.norm(verts[faces[:, 1]] - verts[faces[:, 2]], axis=1),
        np.linalg.norm(verts[faces[:, 2]] - verts[faces[:, 0]], axis=1),
    ], axis=1)
    med = float(np.median(e)) if e.size else 0.0
    keep = e.max(axis=1) <= k * med if med > 0 else np.ones(len(faces), bool)
    if exempt is not None:
        keep |= exempt
    return faces[keep]


def _largest_mesh_component(n_vertices: int, faces: np.ndarray) -> np.ndarray:
    """Faces of the largest edge-connected component."""

    if len(faces) == 0:
        return faces
    i = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    j = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    g = sp.coo_matrix((np.ones(len(i), np.int8), (i, j)), shape=(n_vertices, n_vertices)).tocsr()
    _, labels = connected_components(g, directed=False)
    face_label = labels[faces[:, 0]]
    best = np.bincount(face_label).argmax()
    return faces[face_label == best]


def _compact(n_vertices: int, faces: np.ndarray):
    """Drop unreferenced vertices: returns (kept old indices, remapped faces)."""
    used = np.zeros(n_vertices, bool)
    used[faces.ravel()] = True
    kept = np.flatnonzero(used)
    remap = np.full(n_vertices, -1, np.int64)
    remap[kept] = np.arange(len(kept))
    return kept, remap[faces]


def _roots(n: int, collapses: np.ndarray) -> np.ndarray:
    """Union-find roots after applying ``collapses`` (i1 merged into i0) in order."""
    parent = np.arange(n, dtype=np.int64)
    if len(collapses):
        parent[collapses[:, 1]] = collapses[:, 0]
        while True:  # pointer jumping; i0 always survives its own collapse, so chains end
            nxt = parent[parent]
            if np.array_equal(nxt, parent):
                break
            parent = nxt
    return parent


def _decimate_on_grid(verts: np.ndarray, pix: np.ndarray, faces: np.ndarray, target: int):
    """Decimate with fast-simplification, keeping every vertex on an input vertex.

    The QEM edge collapses are recorded, the prefix of them that leaves
    ``target`` vertices is applied as vertex clusters, and each cluster is
    represented by its member nearest to the cluster's centroid (so vertices
    stay on the original grid points).  Where that choice folds a triangle
    over in the map (or makes it degenerate), other members of the clusters
    involved are tried (:func:`_repair_folds`).  Returns (kept input-vertex
    indices, faces into them).
    """
    import fast_simplification  # heavy: only when decimating

    n = len(verts)
    if n <= target:
        return np.arange(n), faces
    need = n - target
    face_target = max(4, int(1.9 * target))
    collapses = np.zeros((0, 2), np.int64)
    for _ in range(4):
        _, _, collapses = fast_simplification.simplify(
            verts, faces.astype(np.int32), target_count=min(face_target, len(faces) - 1),
            return_collapses=True)
        collapses = np.asarray(collapses, dtype=np.int64).reshape(-1, 2)
        if len(collapses) >= need:
            break
        face_target = max(4, int(face_target * 0.8))
    collapses = collapses[:need]
    root = _roots(n, collapses)
    new_faces = root[faces]
    good = ((new_faces[:, 0] != new_faces[:, 1]) & (new_faces[:, 1] != new_faces[:, 2])
            & (new_faces[:, 2] != new_faces[:, 0]))
    new_faces = new_faces[good]
    # Remove duplicated triangles (same vertex set) that a non-manifold collapse could make.
    key = np.sort(new_faces, axis=1)
    _, first = np.unique(key, axis=0, return_index=True)
    new_faces = new_faces[np.sort(first)]
    # Members of each cluster, nearest to the centroid first.
    clusters, cluster_of = np.unique(root, return_inverse=True)
    cluster_of = cluster_of.reshape(-1)
    counts = np.bincount(cluster_of)
    centroid = np.stack([np.bincount(cluster_of, weights=verts[:, k]) for k in range(3)], 1) / counts[:, None]
    dist = np.linalg.norm(verts - centroid[cluster_of], axis=1)
    order = np.lexsort((dist, cluster_of))
    starts = np.r_[0, np.cumsum(counts)]
    # Faces reference cluster roots; map root -> cluster.
    root_to_cluster = np.full(n, -1, np.int64)
    root_to_cluster[clusters] = np.arange(len(clusters))
    kept_c, faces_c = _compact(len(clusters), root_to_cluster[new_faces])
    members = (order, starts[kept_c], starts[kept_c + 1])
    rep = order[starts[kept_c]]
    rep = _repair_folds(pix.astype(np.float64), faces_c, rep, members)
    return rep, faces_c


def _signed_areas(xy: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = xy[faces[:, 0]], xy[faces[:, 1]], xy[faces[:, 2]]
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


def _repair_folds(pix: np.ndarray, faces: np.ndarray, rep: np.ndarray, members, passes: int = 6) -> np.ndarray:
    """Swap cluster representatives so that no triangle is folded or degenerate in the map.

    ``members = (order, begin, end)``: the candidates of output vertex ``k``
    are ``order[begin[k]:end[k]]`` (best first).  Returns the new ``rep``.
    """

    order, begin, end = members
    rep = rep.copy()
    areas = _signed_areas(pix[rep], faces)
    sign = 1.0 if (areas > 0).sum() >= (areas < 0).sum() else -1.0
    min_area = 0.05 * float(np.median(np.abs(areas)))
    bad = sign * areas <= min_area
    if not bad.any():
        return rep
    nf = len(faces)
    inc = sp.csr_matrix((np.ones(3 * nf, bool), (faces.ravel(), np.repeat(np.arange(nf), 3))),
                        shape=(len(rep), nf))
    for _ in range(passes):
        changed = False
        for v in np.unique(faces[bad]):
            fids = inc.indices[inc.indptr[v]:inc.indptr[v + 1]]
            f = faces[fids]
            cur = pix[rep[f]]  # (k, 3, 2)
            is_v = f == v
            best, best_bad = None, int((sign * _tri_areas(cur) <= min_area).sum())
            if best_bad == 0:
                continue
            for m in order[begin[v]:end[v]]:
                trial = np.where(is_v[..., None], pix[m], cur)
                nbad = int((sign * _tri_areas(trial) <= min_area).sum())
                if nbad < best_bad:
                    best, best_bad = m, nbad
                    if nbad == 0:
                        break
            if best is not None:
                rep[v] = best
                changed = True
        areas = _signed_areas(pix[rep], faces)
        bad = sign * areas <= min_area
        if not bad.any() or not changed:
            break
    return rep


def _untangle(map_xy: np.ndarray, faces: np.ndarray, valid: np.ndarray, iterations: int = 20) -> np.ndarray:
    """Move the vertices of triangles still folded over in the map to the centroid
    of their neighbours (in place), when that unfolds them and the bilinear
    taps there are valid.  Returns the mask of moved vertices."""
    moved = np.zeros(len(map_xy), bool)
    areas = _signed_areas(map_xy, faces)
    sign = 1.0 if (areas > 0).sum() >= (areas < 0).sum() else -1.0
    min_area = 0.05 * float(np.median(np.abs(areas)))
    bad = sign * areas <= min_area
    if not bad.any():
        return moved

    nf = len(faces)
    inc = sp.csr_matrix((np.ones(3 * nf, bool), (faces.ravel(), np.repeat(np.arange(nf), 3))),
                        shape=(len(map_xy), nf))
    for _ in range(iterations):
        for v in np.unique(faces[bad]):
            fids = inc.indices[inc.indptr[v]:inc.indptr[v + 1]]
            ring = np.unique(faces[fids])
            ring = ring[ring != v]
            cur = map_xy[faces[fids]]
            before = int((sign * _tri_areas(cur) <= min_area).sum())
            target = map_xy[ring].mean(axis=0)
            _, ok = sample_map_valid(np.zeros(valid.shape + (1,)), valid, target[None])
            if not ok[0]:
                continue
            trial = np.where((faces[fids] == v)[..., None], target, cur)
            if int((sign * _tri_areas(trial) <= min_area).sum()) < before:
                map_xy[v] = target
                moved[v] = True
        bad = sign * _signed_areas(map_xy, faces) <= min_area
        if not bad.any():
            break
    return moved


def _tri_areas(tri: np.ndarray) -> np.ndarray:
    """Signed areas of (k, 3, 2) triangles."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


def _orient_outwards(verts: np.ndarray, faces: np.ndarray, normals: np.ndarray | None) -> np.ndarray:
    """Flip all faces if their normals disagree with the map's normals on average."""
    if normals is None or len(faces) == 0:
        return faces
    n = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    ref = normals[faces].mean(axis=1)
    if np.einsum("ij,ij->", n, ref) < 0:
        return faces[:, ::-1].copy()
    return faces
