"""Stage 6, the artist mesh: the mesh whose topology every shape shares.

Made once per subject: by default the neutral scan's face region
(:func:`face_region`) is triangulated on the neutral map's pixel grid and
decimated (fast-simplification) by :func:`make_artist_mesh`, whose grid and
decimation steps are in :mod:`scanrig.gridmesh`; or the user's own mesh is
read (:func:`scanrig.obj_io.read_obj`) and projected onto the map by
:func:`load_artist_mesh`.  Stage 7 (:mod:`scanrig.extract`) reads every
expression's shape and texture through it; :mod:`scanrig.extract` re-exports
this module's names.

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
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..core import InputError, read_obj, sample_map, sample_map_valid
from .grid import (
    _compact,
    _decimate_on_grid,
    _drop_long_triangles,
    _grid_mesh,
    _largest_mesh_component,
    _orient_outwards,
    _signed_areas,
    _untangle,
)

__all__ = ["ArtistMesh", "face_region", "load_artist_mesh", "make_artist_mesh", "map_uv"]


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

    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=4)
    if n <= 1:
        return np.zeros_like(mask, dtype=bool)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == best


def _clean_mask(mask: np.ndarray, radius: int) -> np.ndarray:
    """Morphological opening (removes slivers thinner than ~2*radius), then the
    largest 4-connected component."""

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


def make_artist_mesh(neutral_maps, *, region: np.ndarray | None = None, target_vertices: int = 12000,
                     max_edge_ratio: float = 4.0, oversample: float = 6.0,
                     bridge: np.ndarray | None = None) -> ArtistMesh:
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
    bridge : (H, W) bool, optional
        Pixels of filled holes (:func:`scanrig.holes.fill_neutral_holes`):
        triangles touching them are kept however long their edges, since a
        membrane over a hole (lid to eyeball) is steep by nature.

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
    exempt = None
    if bridge is not None and np.any(bridge):

        # a grid triangle may span a sliver without a vertex in it: grow the bridge by a grid step
        k = 2 * stride + 1
        near = cv2.dilate(np.asarray(bridge, np.uint8), np.ones((k, k), np.uint8)).astype(bool)
        exempt = near[pix[faces][..., 1], pix[faces][..., 0]].any(axis=1)
    faces = _drop_long_triangles(verts, faces, max_edge_ratio, exempt)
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
