"""Stage 7, extract: each expression's shape and texture on the artist mesh.

Stage 7 reads every expression's artist-mesh vertex positions from its warped
position map at the vertices' map positions (paper, section 5.1)
(:func:`extract_shape`, holes filled by :func:`harmonic_fill`) and bakes its
warped colour map into the artist UV layout (:func:`bake_texture`).  The
artist mesh itself is stage 6, :mod:`scanrig.artist`, whose Convention
(head frame in mm, ``map_xy`` in map pixels, OBJ-convention ``uv``) holds
here too; the bilinear sampling both stages use is :mod:`scanrig.mapsample`.
Stage 6's names, :func:`~scanrig.obj_io.read_obj` and the sampling are
re-exported here, so ``from scanrig.extract import ...`` works for all the
names in ``__all__``.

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

import cv2
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import spsolve

from .core import interpolate, rasterize, sample_map_valid
from .correspond import push_pull
from .mesh import ArtistMesh
from .scans import uv_to_pixels

__all__ = [
    "bake_texture", "fill_from_neutral", "distrust_rims", "extract_shape", "fill_invalid", "harmonic_fill",
]


# ---------------------------------------------------------------------------
# Stage 7: shapes
# ---------------------------------------------------------------------------

def _graph(artist: ArtistMesh):
    """Cached (welded node per vertex, node count, node adjacency (CSR, symmetric, unit weights))."""
    cached = artist._cache.get("graph")
    if cached is not None:
        return cached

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


def distrust_rims(valid: np.ndarray, *, min_area_px: float = 20000.0, rim_px: float = 16.0,
                  min_island_px: float = 4000.0) -> np.ndarray:
    """``valid`` without a band around its large holes.

    Near the border of a large region the expression never showed the
    neutral's skin in (outside the scan's coverage, the open mouth), the
    optical flow is extrapolated, not measured, and the warped positions it
    reads there slide by millimetres although the flow's confidence looks
    fine.  Dropping a band of ``rim_px`` pixels around holes larger than
    ``min_area_px`` lets :func:`extract_shape` fill those vertices from the
    trusted displacement further in (measured on the virtual subject's jaw
    open: p95 error 3.0 -> 1.1 mm).  Small holes (scan noise, a lash) keep
    their rims.  What is left of a valid island smaller than ``min_island_px``
    is dropped too: an island of flow in a sea of distrust (the virtual
    subject's temple in blink, 10 mm off) is a mis-match, and the harmonic
    fill of the sea around it would spread its error.  All sizes are for a
    1024-pixel map and scale with its width.

    Parameters
    ----------
    valid : (H, W) bool

    Returns
    -------
    (H, W) bool
    """

    scale = valid.shape[1] / 1024.0
    invalid = (~valid).astype(np.uint8)
    _, labels, stats, _ = cv2.connectedComponentsWithStats(invalid, connectivity=8)
    large = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] >= min_area_px * scale * scale)
    big = np.isin(labels, large) & (invalid > 0)
    r = max(1, int(round(rim_px * scale)))
    rim = cv2.dilate(big.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    kept = valid & ~rim.astype(bool)
    _, labels, stats, _ = cv2.connectedComponentsWithStats(kept.astype(np.uint8), connectivity=8)
    small = stats[:, cv2.CC_STAT_AREA] < min_island_px * scale * scale
    small[0] = False  # label 0: the distrusted pixels themselves
    return kept & ~small[labels]


def fill_from_neutral(color: np.ndarray, valid: np.ndarray, neutral_color: np.ndarray,
                      neutral_valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An expression's warped colour map with its holes filled from the neutral.

    Where the expression has no trusted data for a neutral pixel (a hole in
    the scan, skin hidden by the expression, an untrusted correspondence), the
    best estimate of that skin point's colour is the neutral's, corrected by
    the smooth colour offset between the two scans around the hole (exposure
    and white balance differ between captures), so the fill leaves no seam.

    Parameters
    ----------
    color : (H, W, 3) float32
        Warped expression colour, neutral UV.
    valid : (H, W) bool
        Where ``color`` is trusted.
    neutral_color : (H, W, 3) float32
    neutral_valid : (H, W) bool

    Returns
    -------
    color : (H, W, 3) float32
        ``color`` where valid, neutral + smooth offset elsewhere.
    valid : (H, W) bool
        ``valid | neutral_valid``: where the result holds data.
    """

    both = valid & neutral_valid
    offset = np.where(both[..., None], color - neutral_color, 0.0).astype(np.float32)
    offset = push_pull(offset, both.astype(np.float32))
    filled = np.where(valid[..., None], color, neutral_color + offset)
    return np.clip(filled, 0.0, 1.0).astype(np.float32), valid | neutral_valid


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
