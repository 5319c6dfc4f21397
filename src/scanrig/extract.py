"""Stages 6-7, extract: the artist mesh, each expression's shape and texture.

Stage 6 makes the *artist mesh* once per subject: by default the neutral
scan's face region is triangulated on the neutral map's pixel grid and
decimated (fast-simplification); or the user's own mesh is read and projected
onto the map.  Stage 7 reads every expression's artist-mesh vertex positions
from its warped position map at the vertices' map positions (paper, section
5.1) and bakes its warped colour map into the artist UV layout.

Convention
----------
* Positions are in the **head frame, millimetres** (see ARCHITECTURE.md).
* ``map_xy`` are neutral-map pixel coordinates ``(x, y) = (col, row)``, pixel
  centres at integers, row 0 at the top of the head (OpenCV convention, as in
  :mod:`scanrig.raster`).
* ``uv`` follow the OBJ convention (``v`` up, see :mod:`scanrig.scans`).  The
  default layout is the map itself: ``u = (x + 0.5) / W``, ``v = 1 - (y + 0.5) / H``,
  so :func:`scanrig.scans.uv_to_pixels` of ``uv`` at the map's size gives back
  ``map_xy``.

How a shape is read
-------------------
A shape is the artist mesh moved by the expression's *displacement*: for
vertex ``i`` at map position ``p_i``,
``shape_i = vertex_i + (P_expr(p_i) - P_neutral(p_i))`` where ``P`` are the
bilinearly sampled position maps (``P_expr`` the expression's map warped into
the neutral map, so it holds, at each neutral pixel, the expression position of
the same skin point).  For the default mesh ``vertex_i == P_neutral(p_i)``
exactly, so this is simply ``P_expr(p_i)``; for a user mesh that floats a
little off the scan it keeps the user's surface and moves it with the skin.
``P_neutral(p_i)`` is stored on the :class:`ArtistMesh` (``surface``), so
:func:`extract_shape` needs only the warped maps.

A vertex is a *hole* in an expression when any of the (non-zero-weight)
bilinear neighbours of ``p_i`` is invalid in the warped map (or, for a user
mesh, in the neutral map).  Holes get the harmonic interpolation of the
surrounding displacement on the mesh graph (a discrete Laplace equation with
the known vertices as boundary values): smooth, and by the maximum principle
never outside the range of the displacement around the hole, so no spikes.
A hole region touching no known vertex at all gets zero displacement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = [
    "ArtistMesh",
    "face_region",
    "make_artist_mesh",
    "load_artist_mesh",
    "read_obj",
    "sample_map",
    "sample_map_valid",
    "extract_shape",
    "bake_texture",
    "map_uv",
    "harmonic_fill",
    "fill_invalid",
]


@dataclass
class ArtistMesh:
    """The mesh whose topology every shape shares.

    Attributes
    ----------
    vertices : (V, 3) float64
        Neutral positions, head frame, mm.
    faces : (F, 3) int64
        Triangles (counter-clockwise seen from outside the face).
    map_xy : (V, 2) float64
        Each vertex's position in the neutral map (pixels): where shapes are read.
    uv : (V, 2) float32
        OBJ-convention texture coordinates of the artist layout (default: the
        map itself, see the module's Convention).
    own_layout : bool
        True when the user's mesh brought its own UV layout (textures are then
        baked into it by :func:`bake_texture`).
    map_shape : (int, int)
        ``(H, W)`` of the neutral map the mesh was made on.
    surface : (V, 3) float64 or None
        The neutral position map sampled at ``map_xy``; ``None`` means
        "equal to ``vertices``" (the default mesh lies on the scan).
    neutral_valid : (V,) bool or None
        Whether the neutral map has data at ``map_xy``; ``None`` means all do.
        Vertices without neutral data are holes in every expression.
    source_index : (V,) int64 or None
        For a user mesh, the OBJ vertex each vertex comes from (an OBJ vertex
        with several texture coordinates, on a UV seam, becomes several
        vertices); ``None`` means the identity.  Copies of one OBJ vertex get
        identical shapes.
    """

    vertices: np.ndarray
    faces: np.ndarray
    map_xy: np.ndarray
    uv: np.ndarray
    own_layout: bool
    map_shape: tuple[int, int] = (0, 0)
    surface: np.ndarray | None = None
    neutral_valid: np.ndarray | None = None
    source_index: np.ndarray | None = None
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    def neutral_surface(self) -> np.ndarray:
        """(V, 3) float64: the neutral map at ``map_xy``."""
        return self.vertices if self.surface is None else self.surface


# ---------------------------------------------------------------------------
# Bilinear sampling
# ---------------------------------------------------------------------------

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

    Exact float64 arithmetic (OpenCV's remap quantises the weights to 1/32
    pixel); coordinates outside the image are clamped to its border.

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


def map_uv(map_xy: np.ndarray, map_shape: tuple[int, int]) -> np.ndarray:
    """Default-layout UVs of map positions: ``u = (x+0.5)/W``, ``v = 1-(y+0.5)/H`` (float32)."""
    h, w = map_shape
    xy = np.asarray(map_xy, dtype=np.float64)
    uv = np.stack([(xy[:, 0] + 0.5) / w, 1.0 - (xy[:, 1] + 0.5) / h], axis=1)
    return np.nan_to_num(uv, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)


# ---------------------------------------------------------------------------
# Stage 6: the face region and the artist mesh
# ---------------------------------------------------------------------------

def _largest_component(mask: np.ndarray) -> np.ndarray:
    import cv2

    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=4)
    if n <= 1:
        return np.zeros_like(mask, dtype=bool)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == best


def _clean_mask(mask: np.ndarray, radius: int) -> np.ndarray:
    """Morphological opening (removes slivers thinner than ~2*radius), then the
    largest 4-connected component."""
    import cv2

    mask = mask.astype(np.uint8)
    if radius > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, k)
    return _largest_component(mask > 0)


def face_region(neutral_maps, landmarks_xy: np.ndarray, valid: np.ndarray | None = None, *,
                forehead: float = 0.6, side_margin: float = 0.12, chin_margin: float = 0.06,
                sliver_px: int | None = None) -> np.ndarray:
    """The face area of the neutral map that the default artist mesh covers.

    The area is bounded by the jaw contour (landmarks 0-16, pushed out by
    ``side_margin`` of the face width towards the ears and ``chin_margin`` of
    the face height below the chin) and a half-ellipse over the forehead whose
    top is ``forehead`` x (brow-to-chin distance) above the highest brow
    landmark.  Intersected with the valid neutral pixels, opened to remove
    slivers thinner than ``2 * sliver_px`` pixels (default: 1 % of the face
    width, at least 2 px) and reduced to its largest connected component.

    Parameters
    ----------
    neutral_maps : FaceMaps
        Neutral maps (only their size and ``valid`` are used).
    landmarks_xy : (68, 2) float
        The 68 landmarks (iBUG order) in neutral-map pixels.
    valid : (H, W) bool, optional
        Pixels allowed in the region (default ``neutral_maps.valid``).

    Returns
    -------
    (H, W) bool
    """
    import cv2

    valid = np.asarray(neutral_maps.valid if valid is None else valid, dtype=bool)
    h, w = valid.shape
    lm = np.asarray(landmarks_xy, dtype=np.float64)
    if lm.shape != (68, 2) or not np.isfinite(lm).all():
        raise ValueError(f"face_region needs 68 finite landmarks in map pixels, got shape {lm.shape}")
    jaw = lm[0:17].copy()
    brow_top = float(lm[17:27, 1].min())
    chin_y = float(lm[8, 1])
    face_h = max(chin_y - brow_top, 1.0)
    face_w = max(float(np.ptp(jaw[:, 0])), 1.0)
    centre = np.array([0.5 * (jaw[0, 0] + jaw[16, 0]), float(lm[27:31, 1].mean())])
    # Push the jaw contour out: sideways towards the ears, down below the chin.
    d = jaw - centre
    side = np.sign(d[:, 0]) * side_margin * face_w * np.clip(np.abs(d[:, 0]) / (0.5 * face_w), 0, 1)
    jaw[:, 0] += side
    jaw[:, 1] += chin_margin * face_h * np.clip(d[:, 1] / max(chin_y - centre[1], 1.0), 0, 1)
    # Forehead: half-ellipse from the right ear end of the contour over the top to the left one.
    top = brow_top - forehead * face_h
    left, right = jaw[0], jaw[16]
    cx = 0.5 * (left[0] + right[0])
    ax = 0.5 * (right[0] - left[0])
    base_y = 0.5 * (left[1] + right[1])
    t = np.linspace(0.0, np.pi, 33)[1:-1]
    arc = np.stack([cx + ax * np.cos(t), base_y - (base_y - top) * np.sin(t)], axis=1)
    poly = np.concatenate([jaw, arc], axis=0)
    mask = np.zeros((h, w), dtype=np.uint8)
    cv2.fillPoly(mask, [np.round(poly * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    region = (mask > 0) & valid
    radius = sliver_px if sliver_px is not None else max(2, int(round(0.01 * face_w)))
    return _clean_mask(region, radius)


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


def _drop_long_triangles(verts: np.ndarray, faces: np.ndarray, k: float) -> np.ndarray:
    e = np.stack([
        np.linalg.norm(verts[faces[:, 0]] - verts[faces[:, 1]], axis=1),
        np.linalg.norm(verts[faces[:, 1]] - verts[faces[:, 2]], axis=1),
        np.linalg.norm(verts[faces[:, 2]] - verts[faces[:, 0]], axis=1),
    ], axis=1)
    med = float(np.median(e)) if e.size else 0.0
    keep = e.max(axis=1) <= k * med if med > 0 else np.ones(len(faces), bool)
    return faces[keep]


def _largest_mesh_component(n_vertices: int, faces: np.ndarray) -> np.ndarray:
    """Faces of the largest edge-connected component."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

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
    import fast_simplification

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
    import scipy.sparse as sp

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
    import scipy.sparse as sp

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


def make_artist_mesh(neutral_maps, *, region: np.ndarray | None = None, target_vertices: int = 12000,
                     max_edge_ratio: float = 4.0, oversample: float = 6.0) -> ArtistMesh:
    """Triangulate and decimate the neutral map's face region into the artist mesh.

    The region's pixels are triangulated on a regular grid (stride chosen so
    the grid has about ``oversample`` x ``target_vertices`` points), triangles
    with an edge longer than ``max_edge_ratio`` x the median edge (depth
    discontinuities) are dropped, the largest connected piece is kept, and
    it is decimated with fast-simplification's quadric edge collapses to
    ``target_vertices`` vertices.  Every vertex stays on a map pixel centre,
    so ``vertices == neutral_maps.position[map_xy]`` exactly.

    Parameters
    ----------
    neutral_maps : FaceMaps
    region : (H, W) bool, optional
        Pixels to mesh (see :func:`face_region`); default every valid pixel
        (largest component).  Always intersected with ``neutral_maps.valid``.
    target_vertices : int

    Raises
    ------
    ValueError
        If the region has too few valid pixels to make a mesh.
    """
    position = np.asarray(neutral_maps.position)
    valid = np.asarray(neutral_maps.valid, dtype=bool)
    h, w = valid.shape
    region = _largest_component(valid) if region is None else (np.asarray(region, bool) & valid)
    n_px = int(region.sum())
    if n_px < 16 or target_vertices < 4:
        raise ValueError(f"cannot make an artist mesh: the face region has {n_px} valid pixels")
    stride = max(1, int(round(math.sqrt(n_px / (oversample * target_vertices)))))
    while stride > 1 and n_px / stride ** 2 < 0.6 * oversample * target_vertices:
        stride -= 1
    verts, pix, faces = _grid_mesh(position, region, stride)
    faces = _drop_long_triangles(verts, faces, max_edge_ratio)
    faces = _largest_mesh_component(len(verts), faces)
    kept, faces = _compact(len(verts), faces)
    verts, pix = verts[kept], pix[kept]
    if len(faces) == 0:
        raise ValueError("cannot make an artist mesh: no triangles left in the face region")
    keep, faces = _decimate_on_grid(verts, pix, faces, int(target_vertices))
    verts, pix = verts[keep], pix[keep]
    normals = getattr(neutral_maps, "normal", None)
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)[pix[:, 1], pix[:, 0]]
    faces = _orient_outwards(verts, faces, normals)
    map_xy = pix.astype(np.float64)
    moved = _untangle(map_xy, faces, valid)
    if moved.any():  # off-grid vertices: read the surface bilinearly where they now are
        verts[moved] = sample_map(position, map_xy[moved])
    # A fold left (a triangle lying back over its neighbours, typically a
    # valence-3 vertex on a collinear ring) is a duplicate sheet: drop it.
    areas = _signed_areas(map_xy, faces)
    sign = 1.0 if (areas > 0).sum() >= (areas < 0).sum() else -1.0
    if (sign * areas <= 0).any():
        faces = faces[sign * areas > 0]
        kept, faces = _compact(len(verts), faces)
        verts, map_xy = verts[kept], map_xy[kept]
    return ArtistMesh(vertices=verts, faces=faces.astype(np.int64), map_xy=map_xy,
                      uv=map_uv(map_xy, (h, w)), own_layout=False, map_shape=(h, w))


# ---------------------------------------------------------------------------
# Stage 6 (alternative): the user's artist mesh
# ---------------------------------------------------------------------------

def read_obj(path: str | Path):
    """Read a Wavefront OBJ's geometry and texture coordinates, keeping vertex order.

    Polygons are fan-triangulated; ``v/vt/vn``, ``v//vn``, ``v/vt`` and
    negative (relative) indices are understood; everything else is ignored.

    Returns
    -------
    vertices : (N, 3) float64
    faces : (F, 3) int64
        Indices into ``vertices``.
    texcoords : (T, 2) float64 or None
    face_tex : (F, 3) int64 or None
        Indices into ``texcoords`` per corner (``None`` if no face has any).

    Raises
    ------
    InputError
        Missing or unreadable file, malformed lines, indices out of range,
        some faces with texture coordinates and some without.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "artist mesh file not found")
    try:
        text = path.read_text(errors="replace")
    except OSError as exc:
        raise InputError(path, f"cannot be read ({exc})") from exc
    verts: list[list[float]] = []
    tex: list[list[float]] = []
    faces: list[tuple[int, int, int]] = []
    ftex: list[tuple[int, int, int]] = []
    n_with_tex = n_without_tex = 0
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        tag = parts[0]
        try:
            if tag == "v":
                verts.append([float(parts[1]), float(parts[2]), float(parts[3])])
            elif tag == "vt":
                tex.append([float(parts[1]), float(parts[2]) if len(parts) > 2 else 0.0])
            elif tag == "f":
                corners = parts[1:]
                if len(corners) < 3:
                    raise ValueError("a face needs at least 3 corners")
                vi, ti = [], []
                for corner in corners:
                    fields = corner.split("/")
                    v = int(fields[0])
                    vi.append(v - 1 if v > 0 else len(verts) + v)
                    if len(fields) > 1 and fields[1]:
                        t = int(fields[1])
                        ti.append(t - 1 if t > 0 else len(tex) + t)
                if ti and len(ti) != len(vi):
                    raise ValueError("some corners of the face have texture coordinates and some not")
                if ti:
                    n_with_tex += 1
                else:
                    n_without_tex += 1
                for k in range(1, len(vi) - 1):
                    faces.append((vi[0], vi[k], vi[k + 1]))
                    if ti:
                        ftex.append((ti[0], ti[k], ti[k + 1]))
        except (ValueError, IndexError) as exc:
            raise InputError(path, f"line {lineno}: cannot parse {raw.strip()[:60]!r} ({exc})") from exc
    if not verts:
        raise InputError(path, "has no vertices ('v' lines): not a mesh")
    if not faces:
        raise InputError(path, "has no faces ('f' lines): an artist mesh must be a triangle/polygon mesh")
    if n_with_tex and n_without_tex:
        raise InputError(path, f"{n_without_tex} faces have no texture coordinates while {n_with_tex} have: "
                         "give every face UVs, or none")
    vertices = np.asarray(verts, dtype=np.float64)
    face_arr = np.asarray(faces, dtype=np.int64)
    if face_arr.min() < 0 or face_arr.max() >= len(vertices):
        raise InputError(path, "a face refers to a vertex that does not exist")
    if not np.isfinite(vertices).all():
        raise InputError(path, "vertices with NaN or infinite coordinates")
    texcoords = face_tex = None
    if n_with_tex:
        texcoords = np.asarray(tex, dtype=np.float64).reshape(-1, 2)
        face_tex = np.asarray(ftex, dtype=np.int64)
        if len(texcoords) == 0 or face_tex.min() < 0 or face_tex.max() >= len(texcoords):
            raise InputError(path, "a face refers to a texture coordinate ('vt') that does not exist")
        if not np.isfinite(texcoords).all():
            raise InputError(path, "texture coordinates with NaN or infinite values")
    return vertices, face_arr, texcoords, face_tex


def _split_seams(n_vertices: int, faces: np.ndarray, face_tex: np.ndarray):
    """One vertex per distinct (OBJ vertex, texture coordinate) pair.

    Keeps the OBJ vertex order (copies of a vertex follow it); an OBJ without
    seams maps to itself.  Returns (source index per vertex, uv index per
    vertex (-1 for unreferenced vertices), faces).
    """
    pairs = np.stack([faces.ravel(), face_tex.ravel()], axis=1)
    uniq, inverse = np.unique(pairs, axis=0, return_inverse=True)  # sorted by vertex, then vt
    inverse = inverse.reshape(-1)
    referenced = np.zeros(n_vertices, bool)
    referenced[uniq[:, 0]] = True
    # Unreferenced OBJ vertices are kept (with no UV) so the order survives.
    extra = np.flatnonzero(~referenced)
    allpairs = np.concatenate([uniq, np.stack([extra, np.full(len(extra), -1)], 1)], axis=0)
    order = np.lexsort((np.arange(len(allpairs)), allpairs[:, 0]))
    rank = np.empty(len(allpairs), np.int64)
    rank[order] = np.arange(len(allpairs))
    new_faces = rank[inverse].reshape(-1, 3)
    return allpairs[order, 0], allpairs[order, 1], new_faces


def load_artist_mesh(path: str | Path, *, cylinder, neutral_maps, mm_per_unit: float,
                     max_offset_mm: float = 5.0, min_coverage: float = 0.5) -> ArtistMesh:
    """Read the user's artist mesh (OBJ in the neutral scan's frame and unit).

    The vertices are scaled to head-frame millimetres (x ``mm_per_unit``) and
    projected onto the neutral map (``cylinder.to_map``) for ``map_xy``.  If
    the OBJ has texture coordinates they are kept (``own_layout=True``;
    vertices on UV seams are split, see :func:`read_obj` and
    ``ArtistMesh.source_index``); otherwise the UVs are the map's.

    Raises
    ------
    InputError
        Naming the file: missing, unreadable, no faces, or not lying on the
        neutral scan (fewer than ``min_coverage`` of its vertices over the
        neutral map's data, or more than 5 % of those farther than
        ``max_offset_mm`` from the scanned surface), which usually means the
        wrong frame or unit.
    """
    path = Path(path)
    raw_vertices, faces, texcoords, face_tex = read_obj(path)
    if texcoords is not None:
        source, tex_index, faces = _split_seams(len(raw_vertices), faces, face_tex)
        uv = np.where(tex_index[:, None] >= 0, texcoords[np.maximum(tex_index, 0)], 0.0).astype(np.float32)
        own = True
        if np.array_equal(source, np.arange(len(raw_vertices))):
            source = None
    else:
        source, uv, own = None, None, False
    vertices = raw_vertices[source] if source is not None else raw_vertices
    vertices = vertices * float(mm_per_unit)
    valid = np.asarray(neutral_maps.valid, dtype=bool)
    h, w = valid.shape
    map_xy, _ = cylinder.to_map(vertices)
    map_xy = np.asarray(map_xy, dtype=np.float64).reshape(-1, 2)
    surface, ok = sample_map_valid(neutral_maps.position, valid, map_xy)
    referenced = np.zeros(len(vertices), bool)
    referenced[faces.ravel()] = True
    n_ref = int(referenced.sum())
    covered = ok & referenced
    coverage = covered.sum() / max(n_ref, 1)
    if coverage < min_coverage:
        raise InputError(path, f"only {100 * coverage:.0f}% of the artist mesh's vertices lie over the neutral "
                         f"scan's face (at least {100 * min_coverage:.0f}% must): is the mesh in the neutral scan's "
                         f"frame and unit ({mm_per_unit:g} mm per unit)?")
    offset = np.linalg.norm(vertices - surface, axis=1)[covered]
    far = offset > max_offset_mm
    if far.mean() > 0.05:
        raise InputError(path, f"{100 * far.mean():.0f}% of the artist mesh's vertices over the scan are more than "
                         f"{max_offset_mm:g} mm off the neutral scan's surface (median {np.median(offset):.1f} mm, "
                         f"max {offset.max():.1f} mm): is the mesh in the neutral scan's frame and unit "
                         f"({mm_per_unit:g} mm per unit)?")
    # Where the neutral map has no data the vertex's own position stands in
    # (its displacement is unknown and is filled in every expression).
    surface = np.where(ok[:, None], surface, vertices)
    if uv is None:
        uv = map_uv(map_xy, (h, w))
    return ArtistMesh(vertices=vertices, faces=faces.astype(np.int64), map_xy=map_xy, uv=uv, own_layout=own,
                      map_shape=(h, w), surface=surface, neutral_valid=ok & np.isfinite(map_xy).all(axis=1),
                      source_index=source)


# ---------------------------------------------------------------------------
# Stage 7: shapes
# ---------------------------------------------------------------------------

def _graph(artist: ArtistMesh):
    """Cached (welded node per vertex, node count, node adjacency (CSR, symmetric, unit weights))."""
    cached = artist._cache.get("graph")
    if cached is not None:
        return cached
    import scipy.sparse as sp

    n = artist.n_vertices
    if artist.source_index is not None:
        _, node = np.unique(artist.source_index, return_inverse=True)
        node = node.reshape(-1)
    else:
        node = np.arange(n)
    m = int(node.max()) + 1 if n else 0
    f = node[np.asarray(artist.faces)]
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    keep = i != j
    adj = sp.coo_matrix((np.ones(int(keep.sum())), (i[keep], j[keep])), shape=(m, m)).tocsr()
    adj.data[:] = 1.0  # duplicates summed by tocsr: unit weight per edge
    cached = (node, m, adj)
    artist._cache["graph"] = cached
    return cached


def harmonic_fill(artist: ArtistMesh, values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Fill ``values`` (V, C) where ``~known`` by harmonic interpolation on the mesh graph.

    Solves ``L_uu x_u = -L_uk x_k`` with the graph Laplacian (unit edge
    weights); copies of a vertex (``source_index``) are one node.  Unknown
    regions that touch no known vertex get zeros.
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components
    from scipy.sparse.linalg import spsolve

    values = np.asarray(values, dtype=np.float64)
    known = np.asarray(known, dtype=bool)
    if known.all():
        return values.copy()
    node, m, adj = _graph(artist)
    # A node is known if any of its copies is (copies sample the same map point anyway).
    node_known = np.zeros(m, bool)
    np.logical_or.at(node_known, node, known)
    node_val = np.zeros((m, values.shape[1]))
    node_val[node[known]] = values[known]
    unknown = np.flatnonzero(~node_known)
    kn = np.flatnonzero(node_known)
    if len(kn) == 0:
        return np.zeros_like(values)
    a_uu = adj[unknown][:, unknown]
    a_uk = adj[unknown][:, kn]
    # Unknown components with no known neighbour stay zero.
    ncomp, comp = connected_components(a_uu, directed=False)
    touches = np.zeros(ncomp, bool)
    touches[comp[np.asarray(a_uk.sum(axis=1)).ravel() > 0]] = True
    solvable = touches[comp]
    if solvable.any():
        s = np.flatnonzero(solvable)
        a_ss = a_uu[s][:, s]
        deg = np.asarray(adj[unknown[s]].sum(axis=1)).ravel()
        lap = sp.diags(deg) - a_ss
        rhs = a_uk[s] @ node_val[kn]
        sol = spsolve(lap.tocsc(), rhs)
        node_val[unknown[s]] = np.asarray(sol).reshape(len(s), -1)
    out = node_val[node]
    out[known] = values[known]
    return out


def extract_shape(artist: ArtistMesh, warped) -> tuple[np.ndarray, np.ndarray]:
    """One expression's artist-mesh vertices from its warped maps.

    Parameters
    ----------
    artist : ArtistMesh
    warped : FaceMaps
        The expression's maps warped into the neutral map (``position`` in
        head-frame mm, ``valid``).

    Returns
    -------
    vertices : (V, 3) float64
        Head frame, mm.
    filled : (V,) bool
        Vertices that were holes (no data) and were filled from the
        surrounding displacement (see the module docstring).
    """
    pos, ok = sample_map_valid(warped.position, warped.valid, artist.map_xy)
    if artist.neutral_valid is not None:
        ok &= artist.neutral_valid
    disp = pos - artist.neutral_surface()
    if not ok.all():
        disp = harmonic_fill(artist, np.where(ok[:, None], disp, 0.0), ok)
    return artist.vertices + disp, ~ok


# ---------------------------------------------------------------------------
# Stage 7: textures
# ---------------------------------------------------------------------------

def _fill_lookup(covered: np.ndarray) -> np.ndarray:
    """For every pixel, the flat index of the nearest covered pixel (approximate L2)."""
    import cv2

    h, w = covered.shape
    flat_cov = np.flatnonzero(covered.ravel())
    if len(flat_cov) == 0:
        return np.arange(h * w)
    src = (~covered).astype(np.uint8)
    _, labels = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    return flat_cov[labels.ravel() - 1]


def _layout_lookup(artist: ArtistMesh, size: int, dilate: int):
    """Cached per-texel neutral-map coordinates of the artist layout at ``size``.

    Returns (map_x, map_y) float32 (size, size) for cv2.remap, and a (size,
    size) bool mask of texels that get colour (covered + ``dilate`` band).
    """
    key = ("layout", size, dilate)
    cached = artist._cache.get(key)
    if cached is not None:
        return cached
    import cv2

    from .raster import interpolate, rasterize
    from .scans import uv_to_pixels

    tex_xy = uv_to_pixels(artist.uv, size, size)
    gb = rasterize(tex_xy, np.zeros(len(tex_xy)), artist.faces, width=size, height=size)
    covered = gb.mask
    lookup = interpolate(gb, artist.faces, artist.map_xy.astype(np.float64))  # (S, S, 2)
    nearest = _fill_lookup(covered)
    flat = lookup.reshape(-1, 2)
    filled = flat[nearest].reshape(size, size, 2)
    if dilate > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate + 1, 2 * dilate + 1))
        band = cv2.dilate(covered.astype(np.uint8), k) > 0
    else:
        band = covered
    cached = (np.ascontiguousarray(filled[..., 0]), np.ascontiguousarray(filled[..., 1]), band)
    artist._cache[key] = cached
    return cached


def fill_invalid(image: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Copy of ``image`` with every invalid pixel set to its nearest valid pixel's value."""
    valid = np.asarray(valid, dtype=bool)
    if valid.all() or not valid.any():
        return np.array(image, dtype=np.float32, copy=True)
    h, w = valid.shape
    nearest = _fill_lookup(valid)
    flat = np.asarray(image, dtype=np.float32).reshape(h * w, -1)
    return flat[nearest].reshape(image.shape)


def bake_texture(artist: ArtistMesh, color_map: np.ndarray, *, size: int = 1024,
                 valid: np.ndarray | None = None, dilate: int = 16) -> np.ndarray:
    """One texture in the artist UV layout from a colour map in the neutral map.

    * Default layout (the map itself): ``color_map`` resampled to
      ``size x size`` (bilinear, or area averaging when shrinking).
    * Own layout: the artist mesh is rasterised in its UV space
      (:mod:`scanrig.raster`), each texel's neutral-map position is
      interpolated from ``map_xy`` and ``color_map`` is sampled there; texels
      up to ``dilate`` texels outside the UV islands copy their nearest island
      texel (no dark seams at coarse mip levels), the rest are black.  The
      lookup is computed once per mesh and size and cached on ``artist``.

    Parameters
    ----------
    color_map : (H, W, 3) float32 in [0, 1]
    valid : (H, W) bool, optional
        Where ``color_map`` has data; invalid pixels are first filled from the
        nearest valid one (so holes and region borders do not bleed black).

    Returns
    -------
    (size, size, 3) float32
    """
    import cv2

    color = np.asarray(color_map, dtype=np.float32)
    if valid is not None:
        color = fill_invalid(color, valid)
    if not artist.own_layout:
        h, w = color.shape[:2]
        if (h, w) == (size, size):
            return np.array(color, dtype=np.float32, copy=True)
        interp = cv2.INTER_AREA if size < min(h, w) else cv2.INTER_LINEAR
        return cv2.resize(np.ascontiguousarray(color), (size, size), interpolation=interp).astype(np.float32)
    mx, my, band = _layout_lookup(artist, int(size), int(dilate))
    out = cv2.remap(np.ascontiguousarray(color), mx, my, interpolation=cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE).reshape(size, size, -1)
    out[~band] = 0.0
    return out.astype(np.float32, copy=False)
