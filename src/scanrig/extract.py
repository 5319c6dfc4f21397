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
A hole region touching no known vertex at all gets zero displacement.  The
build then puts the filled vertices back onto the expression's own surface
(:func:`onto_surface`): the interpolation decides where along the surface a
hole's skin went, the scan where the surface is.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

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
    "MIN_NOISE_MM", "NOISE_FLOOR", "NOISE_HIGH", "NOISE_LOW", "CleanShapes", "bake_texture", "clean_shapes",
    "distrust_rims", "ONTO_SURFACE_MAX_MM", "extract_shape", "fill_from_neutral", "fill_invalid", "flipped_faces",
    "harmonic_fill", "noise_weights", "onto_surface", "pooled_neutral", "repair_folds",
]


# ---------------------------------------------------------------------------
# Stage 7: shapes
# ---------------------------------------------------------------------------

def _adjacency(faces: np.ndarray, node: np.ndarray, m: int) -> sp.csr_matrix:
    """Symmetric node adjacency (CSR, unit weight per edge) of triangles ``faces`` whose corners map to ``node``."""
    f = node[np.asarray(faces, dtype=np.int64)]
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    keep = i != j
    adj = sp.coo_matrix((np.ones(int(keep.sum())), (i[keep], j[keep])), shape=(m, m)).tocsr()
    adj.data[:] = 1.0  # duplicates summed by tocsr: unit weight per edge
    return adj


def _welding(n: int, source_index: np.ndarray | None) -> tuple[np.ndarray, int]:
    """(node per vertex, node count): copies of one source vertex (``source_index``) are one node."""
    if source_index is not None:
        _, node = np.unique(source_index, return_inverse=True)
        node = node.reshape(-1)
    else:
        node = np.arange(n)
    return node, (int(node.max()) + 1 if n else 0)


def _graph(artist: ArtistMesh):
    """Cached (welded node per vertex, node count, node adjacency (CSR, symmetric, unit weights))."""
    cached = artist._cache.get("graph")
    if cached is not None:
        return cached
    node, m = _welding(artist.n_vertices, artist.source_index)
    cached = (node, m, _adjacency(artist.faces, node, m))
    artist._cache["graph"] = cached
    return cached


def harmonic_fill(artist: ArtistMesh, values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Fill ``values`` (V, C) where ``~known`` by harmonic interpolation on the mesh graph.

    Solves ``L_uu x_u = -L_uk x_k`` with the graph Laplacian (unit edge
    weights); copies of a vertex (``source_index``) are one node.  Unknown
    regions that touch no known vertex get zeros.
    """

    return _harmonic(_graph(artist), values, known)


def _harmonic(graph, values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """:func:`harmonic_fill` on a ``(node, node count, adjacency)`` graph."""
    values = np.asarray(values, dtype=np.float64)
    known = np.asarray(known, dtype=bool)
    if known.all():
        return values.copy()
    node, m, adj = graph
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


#: :func:`onto_surface` leaves a vertex alone when the expression's surface along its ray is
#: farther than this (mm): a hole in the scan, or skin the vertex does not belong to.
ONTO_SURFACE_MAX_MM = 5.0


def onto_surface(vertices: np.ndarray, which: np.ndarray, surface, cylinder, *, frame: np.ndarray | None = None,
                 max_mm: float = ONTO_SURFACE_MAX_MM) -> np.ndarray:
    """Vertices ``which`` moved along the expression surface's normal onto it (its tangent plane).

    A hole's vertices (:func:`extract_shape`'s ``filled``) get a displacement interpolated from
    around the hole, which takes them off the expression's surface wherever it bends between
    the hole's rims (an open jaw's chin and jaw line: 1-3 mm).  The expression's own maps still
    hold its surface there, measured, even where the correspondence is not trusted; only *where
    on it* the vertex's skin went is unknown.  So the filled vertex keeps its place along the
    surface and is put onto it: the expression's map is read on the vertex's own cylinder ray,
    and the vertex moved along that point's normal onto its tangent plane.  Measured on the
    population's tuning seeds 100-111 (neutral + jawOpen, smile and blink, quick): jawOpen 1.62
    -> 1.59 mm mean (better or equal on all 12; 105 0.81 -> 0.71), smile 0.865 -> 0.859, blink
    equal, pairs within target 12 -> 13 of 36.  The build leaves the eyes out (a closing lid's
    margin is lashes, eyeball and a gap in the scan: :func:`scanrig.landmarks.near_the_eyes`).

    Parameters
    ----------
    vertices : (V, 3) float
        The expression's artist-mesh vertices, head frame (mm).
    which : (V,) bool
        The vertices to move (the filled ones).
    surface : FaceMaps
        The expression unwrapped into ``cylinder`` (its own UV, not warped): ``position``,
        ``normal`` (head frame, mm) and ``valid``.
    cylinder : Cylinder
        The unwrap cylinder of ``surface``.
    frame : (4, 4) float, optional
        Rigid motion from ``surface``'s head frame to the vertices' (the alignment's refinement
        after the maps were made); identity when None.
    max_mm : float
        Vertices whose surface point along the ray is farther than this are left alone.

    Returns
    -------
    (V, 3) float64
        ``vertices`` with the moved ones replaced.
    """
    out = np.array(vertices, dtype=np.float64)
    idx = np.flatnonzero(np.asarray(which, dtype=bool))
    if idx.size == 0:
        return out
    m = np.eye(4) if frame is None else np.asarray(frame, dtype=np.float64)
    inv = np.linalg.inv(m)
    local = out[idx] @ inv[:3, :3].T + inv[:3, 3]
    xy, _ = cylinder.to_map(local)
    point, ok = sample_map_valid(surface.position, surface.valid, xy)
    normal, _ = sample_map_valid(surface.normal, surface.valid, xy)
    length = np.linalg.norm(normal, axis=1)
    ok &= (length > 0.5) & (np.linalg.norm(point - local, axis=1) <= max_mm)
    if not ok.any():
        return out
    n = normal[ok] / length[ok, None]
    step = np.einsum("ij,ij->i", point[ok] - local[ok], n)[:, None] * n
    out[idx[ok]] = (local[ok] + step) @ m[:3, :3].T + m[:3, 3]
    return out


# ---------------------------------------------------------------------------
# Stage 7: clean deltas (noise floor, folds)
# ---------------------------------------------------------------------------

#: A vertex's displacement below ``NOISE_LOW`` times its noise level is noise (the delta is zeroed)...
NOISE_LOW = 1.0
#: ...and above ``NOISE_HIGH`` times it, motion (the delta is kept exactly); a smoothstep in between.
#: Chosen on the tuning subjects (benchmarks/bench_deltas.py: built-in seed 0, population seeds
#: 100, 101, 103): 1/2 gave the lowest mean vertex error of 0/0 (fold repair only), 1/2, 1.5/2.5
#: and 2/3.5 on each of the four; 2/3.5 zeroed true motion of the ICT subjects' lower face.
NOISE_HIGH = 2.0
#: Displacements over this many times a vertex's noise level are motion the fold repair keeps
#: (:func:`repair_folds` ``keep``): a closing lid stays closed, the still skin it covers follows it.
KEEP_NOISE = 4.0
#: The smallest noise level any vertex gets (mm): even an exact scan is rounded to a map pixel.
MIN_NOISE_MM = 0.05
#: ...and the smallest as a share of the median level over the mesh (:func:`noise_weights`).  On the
#: tuning seeds' quick builds (three expressions, 512; "the 18": 100-111 and the six drawn like the
#: sealed population's worst subject), mean error / blink / smile (mm): none 0.977 / 0.572 / 0.918,
#: 1.0 0.943 / 0.540 / 0.888, 1.5 0.900 / 0.488 / 0.858, 2.0 (a level the same everywhere) 0.888 /
#: 0.453 / 0.867 (smile worse on 11 of 18: true motion read as noise); 112-135 at 1.0 / 1.5: 0.675 /
#: 0.651.  Nine expressions (benchmarks/bench_deltas.py: the built-in subject, seeds 100-103, 512):
#: stored error 0.825 / 0.784 / 0.742 mm for none / 1.0 / 1.5, every subject better than none.
NOISE_FLOOR = 1.5
#: The weight is smoothed over this many times the smoothing radius, then cut to exact 0 and 1 at these values.
SPREAD = 2.0
CUT = (0.1, 0.9)


@dataclass
class CleanShapes:
    """Result of :func:`clean_shapes`.

    Attributes
    ----------
    vertices : (K, V, 3) float64
        The cleaned shapes, same frame and unit as the input.
    weight : (K, V) float64
        The noise-floor weight each delta was multiplied by, in [0, 1]
        (0: noise, 1: motion kept exactly), before the fold repair.
    noise : (V,) float64
        Each vertex's noise level, in the input unit.
    flips_before, flips_after : (K,) int64
        Triangles whose normal points against the neutral's before the
        cleaning and after it (0 unless the repair ran out of rounds), the
        ``collapsing`` ones not counted after.
    repaired : (K, V) bool
        Vertices whose delta the fold repair changed.
    collapsed : (K,) int64
        The ``collapsing`` triangles left folded (a closed eye's opening).
    neutral : (V, 3) float64
        The neutral the shapes are cleaned against: the input's, or with ``pool_neutral`` the
        neutral measured again by every scan where it is still (:func:`pooled_neutral`).
    """

    vertices: np.ndarray
    weight: np.ndarray
    noise: np.ndarray
    flips_before: np.ndarray
    flips_after: np.ndarray
    repaired: np.ndarray
    collapsed: np.ndarray
    neutral: np.ndarray


def pooled_neutral(neutral: np.ndarray, shapes: np.ndarray, weight: np.ndarray, *,
                   observed: np.ndarray | None = None) -> np.ndarray:
    """The neutral measured by every scan where the skin is still, (V, 3) float64.

    Each scan's residual error (the sensor's noise, its fusion drift) is its
    own, but the skin an expression leaves still is the neutral's skin: the
    scans' readings of it, through the correspondence, are repeated
    measurements of one surface.  Each vertex's neutral becomes the mean of the
    neutral scan's reading and every expression's, each weighted by how still
    the vertex is in that expression (``1 - weight``); a vertex that moves in
    every expression keeps the neutral scan's reading.

    Parameters
    ----------
    neutral : (V, 3) float
        The neutral scan's vertices.
    shapes : (K, V, 3) float
        The expressions' vertices, same frame and unit.
    weight : (K, V) float in [0, 1]
        :func:`noise_weights`' weight: 0 where the vertex is still in that expression.
    observed : (K, V) bool, optional
        Vertices each expression's scan saw (not filled from their neighbours); the others
        take no part.
    """
    neutral = np.asarray(neutral, dtype=np.float64)
    shapes = np.asarray(shapes, dtype=np.float64)
    weight = np.asarray(weight, dtype=np.float64)
    k, v = len(shapes), len(neutral)
    if shapes.shape != (k, v, 3) or weight.shape != (k, v) or (observed is not None
                                                               and np.shape(observed) != (k, v)):
        raise ValueError(f"pooled_neutral: neutral {neutral.shape}, shapes {shapes.shape}, weight {weight.shape}"
                         f"{'' if observed is None else f', observed {np.shape(observed)}'}: expected (V, 3), "
                         "(K, V, 3), (K, V) and (K, V)")
    still = 1.0 - weight
    if observed is not None:
        still = still * np.asarray(observed, dtype=bool)
    total = neutral + np.einsum("kv,kvc->vc", still, shapes)
    return total / (1.0 + still.sum(axis=0))[:, None]


def flipped_faces(neutral: np.ndarray, faces: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Triangles folded over in ``vertices`` against ``neutral``, (F,) bool.

    A triangle is folded when its normal in the shape points against its
    normal in the neutral (negative dot product): any client that shades the
    shape with its own normals lights it from behind.  Degenerate triangles
    (zero area in either) do not count.
    """
    f = np.asarray(faces, dtype=np.int64)
    return _folded(_face_normals(np.asarray(neutral, dtype=np.float64), f), f, vertices)


def _folded(neutral_normals: np.ndarray, f: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """:func:`flipped_faces` with the neutral's (unnormalised) face normals given: the fold repair
    tests one shape against the same neutral up to a hundred times."""
    n1 = _face_normals(np.asarray(vertices, dtype=np.float64), f)
    return np.einsum("ij,ij->i", neutral_normals, n1) < 0.0


def _face_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


def _smoother(graph, neutral: np.ndarray, faces: np.ndarray):
    """(apply(values, radius), edge length): lazy random-walk averaging on the node graph.

    ``apply`` smooths node values (n, C) over about ``radius`` (same unit as
    ``neutral``): one step replaces a value by the mean of itself and its
    neighbours' mean, which spreads it by about half an edge length squared in
    variance, so ``2 (radius / edge)^2`` steps reach ``radius``.
    """
    node, m, adj = graph
    deg = np.asarray(adj.sum(axis=1)).ravel()
    walk = (sp.diags(1.0 / np.maximum(deg, 1.0)) @ adj).tocsr()
    f = np.asarray(faces, dtype=np.int64)
    edges = np.linalg.norm(neutral[f] - neutral[np.roll(f, 1, axis=1)], axis=2).ravel()
    edge = float(np.median(edges[edges > 0])) if np.any(edges > 0) else 1.0

    def apply(values: np.ndarray, radius: float) -> np.ndarray:
        out = np.asarray(values, dtype=np.float64)
        for _ in range(int(np.ceil(2.0 * (radius / edge) ** 2))):
            out = 0.5 * (out + walk @ out)
        return out

    return apply, edge


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / np.maximum(e1 - e0, 1e-12), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def noise_weights(neutral: np.ndarray, faces: np.ndarray, shapes: np.ndarray, *,
                  source_index: np.ndarray | None = None, low: float = NOISE_LOW, high: float = NOISE_HIGH,
                  min_noise: float = MIN_NOISE_MM, quantile: float = 0.25,
                  radius: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex noise level of a set of expressions and the weight that removes it.

    Scan noise (the scanner's depth noise, the flow's jitter, a residual rigid
    misalignment) makes every vertex of every expression move by a few tenths
    of a millimetre, mostly as a smooth drift, not speckle.  It is measured
    where the skin is still: an expression leaves most of the face still, and
    a vertex is still in most expressions, so the ``quantile`` of the
    displacement magnitude (smoothed over ``radius``) over the expressions at
    each vertex, smoothed over ``4 * radius``, is that vertex's noise level
    ``sigma`` (with fewer than three expressions, the same quantile over the
    vertices of each expression).  It is bounded above by twice its median over
    the mesh, so a vertex that moves in nearly every expression (a mouth corner)
    does not read its motion as noise, and below by :data:`NOISE_FLOOR` times
    that median (and ``min_noise``): a scanner's noise is much the same over the
    face, and with a few expressions the quantile is their lowest reading, which
    at many vertices is well under the noise.

    The weight of expression ``k`` at a vertex is a smoothstep of its smoothed
    displacement magnitude from ``low * sigma`` (0: noise) to ``high * sigma``
    (1: motion, kept exactly), smoothed once more over ``2 * radius`` and
    passed through a second smoothstep (0.15 -> 0.6), so it is exactly 0 or 1
    away from the edge of the motion and has no step at it.

    Parameters
    ----------
    neutral : (V, 3) float
        Neutral vertices (any unit; ``min_noise`` and ``radius`` are in it:
        defaults for millimetres).
    faces : (F, 3) int
    shapes : (K, V, 3) float
        The expressions' vertices, same frame and unit.
    source_index : (V,) int, optional
        Copies of one vertex (UV seams) share a source index and are one node.

    Returns
    -------
    weight : (K, V) float64 in [0, 1]
    noise : (V,) float64
        ``sigma`` per vertex.
    """
    neutral = np.asarray(neutral, dtype=np.float64)
    shapes = np.asarray(shapes, dtype=np.float64).reshape(-1, *neutral.shape)
    node, m = _welding(len(neutral), source_index)
    graph = (node, m, _adjacency(faces, node, m))
    smooth, _ = _smoother(graph, neutral, faces)
    first = np.zeros(m, np.int64)
    first[node[::-1]] = np.arange(len(node))[::-1]  # one vertex per node
    disp = shapes[:, first] - neutral[None, first]  # (K, n, 3)
    k, n = disp.shape[:2]
    mag = np.stack([np.linalg.norm(smooth(d, radius), axis=1) for d in disp])  # (K, n)
    if k >= 3:
        level = np.quantile(mag, quantile, axis=0, method="lower")
    else:
        level = np.broadcast_to(np.quantile(mag, quantile, axis=1).max(), (n,))
    level = smooth(np.asarray(level, dtype=np.float64)[:, None], 4.0 * radius)[:, 0]
    typical = float(np.median(level)) if n else min_noise
    sigma = np.clip(level, max(NOISE_FLOOR * typical, min_noise), max(2.0 * typical, min_noise))
    weight = _smoothstep(low * sigma[None], high * sigma[None], mag)
    weight = smooth(weight.T, SPREAD * radius).T
    weight = _smoothstep(CUT[0], CUT[1], weight)
    return weight[:, node], sigma[node]


def repair_folds(neutral: np.ndarray, faces: np.ndarray, vertices: np.ndarray, *,
                 source_index: np.ndarray | None = None, keep: np.ndarray | None = None, keep_rounds: int = 30,
                 rings: int = 1, steps: int = 4, smooth_rounds: int = 30,
                 max_rounds: int = 60, patch_rounds: int = 8,
                 collapsing: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``vertices`` with its folded triangles (:func:`flipped_faces`) unfolded.

    Folds come from noise in the delta (``vertices - neutral``) at the scale
    of a triangle: a lid or a lip stretched by the expression, a jaw whose
    correspondence jitters by a millimetre between neighbouring vertices.
    Each round finds the folded triangles and, until none is left (at most
    ``max_rounds``):

    1. in the first ``smooth_rounds`` rounds, relaxes the delta near them:
       ``steps`` lazy Laplacian steps (each vertex halfway to its neighbours'
       mean delta) on their corners and ``rings`` rings of neighbours, one
       ring more for every five rounds a fold survives.  The delta is
       smoothed, not interpolated, so a fold surrounded by jitter heals too;
    2. after that, gives the corners of each triangle still folded (a
       near-sliver that any variation of the delta folds) the mean delta of
       its corners: a triangle whose corners share one delta is the neutral's
       triangle moved, never folded;
    3. if folds survive ``max_rounds`` (clusters of slivers, whose corners
       the averaging of one triangle moves out of line in the next), each
       connected patch of their corners and a ring around them takes its mean
       delta (a translated piece of the neutral folds nowhere inside); the
       patches grow by the corners of what still folds and one more ring, at
       most ``patch_rounds`` times, and the state with the fewest folds is kept.

    Vertices away from the folds keep their delta exactly.  Vertices in ``keep``
    (the large motions: a closing lid) are not relaxed in the first
    ``keep_rounds`` rounds unless every corner of a folded triangle is one: a
    lid that comes down over still skin folds the triangles between them, and
    the fold is healed by the still side following the lid, not by the lid
    opening again.  A fold that survives those rounds is relaxed as any other.  Measured
    through :func:`clean_shapes` on 4 sealed population subjects (36 targets, 12k vertices):
    1,129 folds before (in seed 9000's pucker mostly slivers, 1 % of the median area), 1 left,
    about 0.2 s per target.

    Parameters
    ----------
    neutral : (V, 3) float
    faces : (F, 3) int
    vertices : (V, 3) float
        The shape, same frame and unit as ``neutral``.
    source_index : (V,) int, optional
        Copies of one vertex (UV seams) share a source index and move together.
    keep : (V,) bool, optional
        Vertices the first ``keep_rounds`` smoothing rounds leave alone where they can (see above).
    collapsing : (F,) bool, optional
        Triangles left folded: a closing eye's opening (the neutral's eyeball between the lids),
        which collapses to the lids' contact, where its triangles fold over by any noise.  Unfolding
        them moves the lids apart again.

    Returns
    -------
    vertices : (V, 3) float64
    repaired : (V,) bool
        The vertices whose delta changed.
    """
    neutral = np.asarray(neutral, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    node, m = _welding(len(neutral), source_index)
    adj = _adjacency(faces, node, m)
    deg = np.asarray(adj.sum(axis=1)).ravel()
    walk = (sp.diags(1.0 / np.maximum(deg, 1.0)) @ adj).tocsr()
    first = np.zeros(m, np.int64)
    first[node[::-1]] = np.arange(len(node))[::-1]  # one vertex per node
    delta = np.asarray(vertices, dtype=np.float64)[first] - neutral[first]  # (n, 3) per node
    kept = np.zeros(m, bool)
    if keep is not None:
        np.logical_or.at(kept, node, np.asarray(keep, dtype=bool))
    region = np.zeros(m, bool)  # nodes changed so far
    n0 = _face_normals(neutral, faces)
    free = np.ones(len(faces), bool) if collapsing is None else ~np.asarray(collapsing, dtype=bool)

    def folded(d: np.ndarray) -> np.ndarray:
        return _folded(n0, faces, neutral + d[node]) & free

    for rnd in range(max_rounds):
        bad = folded(delta)
        if not bad.any():
            break
        tri = node[faces[bad]]  # (B, 3)
        if rnd < smooth_rounds:
            near = np.zeros(m, bool)
            near[tri.ravel()] = True
            for _ in range(rings + rnd // 5):  # a fold that survives five rounds gets a wider ring
                near |= (adj @ near.astype(np.float64)) > 0
            if rnd < keep_rounds:
                movable = ~kept
                movable[tri[kept[tri].all(axis=1)].ravel()] = True  # a fold among kept vertices only
                near &= movable
            for _ in range(steps):
                delta[near] = 0.5 * (delta[near] + (walk @ delta)[near])
            region |= near
            continue
        total = np.zeros((m, 3))
        count = np.zeros(m)
        np.add.at(total, tri.ravel(), np.repeat(delta[tri].mean(axis=1), 3, axis=0))
        np.add.at(count, tri.ravel(), 1.0)
        hit = count > 0
        delta[hit] = total[hit] / count[hit, None]
        region |= hit
    patch = np.zeros(m, bool)
    best = (int(folded(delta).sum()), delta.copy(), region.copy())
    for _ in range(patch_rounds):  # the last resort: patches moved as one piece, grown until no fold is left
        if best[0] == 0:
            break
        bad = folded(delta)
        patch[node[faces[bad]].ravel()] = True
        patch |= (adj @ patch.astype(np.float64)) > 0
        _, label = connected_components(adj[patch][:, patch], directed=False)
        inside = np.flatnonzero(patch)
        mean = np.zeros((label.max() + 1, 3))
        np.add.at(mean, label, delta[inside])
        delta[inside] = (mean / np.bincount(label)[:, None])[label]  # the neutral's patch, translated: no fold inside
        region |= patch
        folds = int(folded(delta).sum())
        if folds < best[0]:
            best = (folds, delta.copy(), region.copy())
    _, delta, region = best  # never worse than before the last resort
    out = np.array(vertices, dtype=np.float64, copy=True)
    out[region[node]] = neutral[region[node]] + delta[node][region[node]]
    return out, region[node]


def clean_shapes(neutral: np.ndarray, faces: np.ndarray, shapes: np.ndarray, *,
                 source_index: np.ndarray | None = None, low: float = NOISE_LOW, high: float = NOISE_HIGH,
                 min_noise: float = MIN_NOISE_MM, radius: float = 3.0, max_rounds: int = 60,
                 collapsing: np.ndarray | None = None, pool_neutral: bool = False,
                 observed: np.ndarray | None = None, jobs: int = 1) -> CleanShapes:
    """Clean deltas: each shape exactly zero where its skin does not move, and free of folds.

    The deltas are multiplied by :func:`noise_weights` (zero below the
    vertices' noise floor, untouched in the motion, a smooth falloff between),
    then :func:`repair_folds` unfolds every triangle that points against the
    neutral.  Run it on all the expressions of a rig at once, before the
    left/right split and the mask assignment (:func:`scanrig.masks.assign_masks`
    then sees motion, not noise).

    Parameters
    ----------
    neutral : (V, 3) float
        Head frame, mm (``min_noise`` and ``radius`` are in mm; scale them for
        another unit).
    faces : (F, 3) int
    shapes : (K, V, 3) float
        Each expression's vertices, same frame and unit.
    source_index : (V,) int, optional
        :attr:`ArtistMesh.source_index`: copies of one vertex are one node.
    collapsing : (F,) or (K, F) bool, optional
        Triangles the repair leaves folded (:func:`repair_folds`), for every shape or per shape:
        the openings of the eyes a shape closes, which it collapses.
    pool_neutral : bool
        Measure the neutral again from every scan where it is still (:func:`pooled_neutral`) and
        clean the shapes against that (:attr:`CleanShapes.neutral`): a still vertex of an
        expression takes the pooled neutral, a moving one keeps its own scan's reading.  A reading
        is as still as the noise floor says (``1 -`` :attr:`CleanShapes.weight`): on the tuning
        seeds, pooling also the readings under 2 to 3.5 noise levels gained with three expressions
        and lost with nine (their small motions add up in the mean).
    observed : (K, V) bool, optional
        With ``pool_neutral``: the vertices each expression's scan saw (see :func:`pooled_neutral`).
    jobs : int
        Shapes repaired at once (threads: the repair is sparse and array work).

    Returns
    -------
    CleanShapes
    """
    neutral = np.asarray(neutral, dtype=np.float64)
    shapes = np.asarray(shapes, dtype=np.float64).reshape(-1, *neutral.shape)
    k = len(shapes)
    if k == 0:
        empty = np.zeros((0, len(neutral)))
        return CleanShapes(shapes.copy(), empty, np.full(len(neutral), float(min_noise)), np.zeros(0, np.int64),
                           np.zeros(0, np.int64), empty.astype(bool), np.zeros(0, np.int64), neutral.copy())
    weight, noise = noise_weights(neutral, faces, shapes, source_index=source_index, low=low, high=high,
                                  min_noise=min_noise, radius=radius)
    if pool_neutral:
        neutral = pooled_neutral(neutral, shapes, weight, observed=observed)
    out = np.empty_like(shapes)
    repaired = np.zeros((k, len(neutral)), bool)
    before = np.zeros(k, np.int64)
    after = np.zeros(k, np.int64)
    collapsed = np.zeros(k, np.int64)
    keep_folded = np.zeros((k, len(faces)), bool)
    if collapsing is not None:
        keep_folded[:] = np.asarray(collapsing, dtype=bool)

    def clean(i: int) -> None:
        before[i] = int(flipped_faces(neutral, faces, shapes[i]).sum())
        w = weight[i][:, None]
        cleaned = np.where(w == 1.0, shapes[i], neutral + w * (shapes[i] - neutral))  # motion kept exactly
        large = np.linalg.norm(cleaned - neutral, axis=1) > KEEP_NOISE * noise  # kept by the fold repair
        # the large motions held while the noise around them is smoothed; no patch moved as one
        # piece yet (it would give a kept motion, the jaw, the mean of its still surroundings)
        folding = keep_folded[i]
        out[i], repaired[i] = repair_folds(neutral, faces, cleaned, source_index=source_index, keep=large,
                                           max_rounds=max_rounds, patch_rounds=0, collapsing=folding)
        if (flipped_faces(neutral, faces, out[i]) & ~folding).any():  # folds the kept motion pins: relax them too
            out[i], again = repair_folds(neutral, faces, out[i], source_index=source_index, max_rounds=max_rounds,
                                         collapsing=folding)
            repaired[i] |= again
        folds = flipped_faces(neutral, faces, out[i])
        after[i] = int((folds & ~folding).sum())
        collapsed[i] = int((folds & folding).sum())

    if jobs > 1 and k > 1:
        with ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="scanrig-clean") as pool:
            list(pool.map(clean, range(k)))
    else:
        for i in range(k):
            clean(i)
    return CleanShapes(out, weight, noise, before, after, repaired, collapsed, neutral)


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
                  min_island_px: float = 4000.0, spare: np.ndarray | None = None) -> np.ndarray:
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
    spare : (H, W) bool, optional
        Pixels kept wherever they are valid: where the correspondence is not
        the flow's (a closing eye and a tracked chin follow the pre-warp,
        :attr:`scanrig.correspond.Correspondence.follows_prewarp`), so the
        flow's distrust near a hole does not apply.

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
    kept &= ~small[labels]
    return kept if spare is None else kept | (valid & np.asarray(spare, dtype=bool))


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
