"""Stage 2's frontal view: an orthographic render of a scan, and lifting image points onto it.

:func:`scanrig.landmarks.detect_landmarks` finds 2D landmarks in a
:class:`FrontalView` (made by :func:`render_frontal`, looking along
:func:`look_rotation`) and lifts them onto the scan's surface with
:func:`lift_to_surface`; :func:`mean_normal` and the image "up" candidates
give the first views to try (the search itself is
:mod:`scanrig.frontal_search`).  This is the stage's geometry and rendering,
free of any detector and of files, so it stands on its own;
:mod:`scanrig.landmarks` re-exports every name.

Convention
----------
The frontal view is an orthographic camera.  ``FrontalView.rotation`` maps scan
coordinates to view coordinates with the OpenCV camera axes: ``x`` to the image
right, ``y`` to the image bottom, ``z`` away from the camera (so smaller ``z`` is
nearer and is the rasteriser's depth).  It is always a proper rotation and the
camera is in front of the face, so the render is never a mirror image.  Image
coordinates are ``xy = scale * (rotation @ p)[:2] + offset`` in pixels, ``x`` =
column, ``y`` = row, pixel centres at integers (see :mod:`scanrig.raster`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core import GBuffer, interpolate, rasterize, sample_texture, to_uint8
from ..scans import Scan, uv_to_pixels

__all__ = [
    "FACE_FILL",
    "FACE_FILL_RANGE",
    "HOLE_BRIDGE_FRACTION",
    "MESH_FILL",
    "FrontalView",
    "lift_to_surface",
    "look_rotation",
    "mean_normal",
    "render_frontal",
]

#: Fraction of the image the landmarks' extent fills in a refined render, and
#: the range accepted without re-rendering.
FACE_FILL = 0.6
FACE_FILL_RANGE = (0.4, 0.8)
#: Fraction of the image the whole mesh fills in a search render.
MESH_FILL = 0.95
#: A landmark on an empty pixel is lifted across the hole (onto the plane of the surface around
#: it) when the surface surrounds it within this fraction of the image width (16 px at 512: an
#: RGB-D scan's hole at a dark, shiny eye corner or nostril), on every side.
HOLE_BRIDGE_FRACTION = 1.0 / 32.0


# --------------------------------------------------------------------------------------
# Frontal view
# --------------------------------------------------------------------------------------

@dataclass
class FrontalView:
    """An orthographic render of a scan and its projection (see the module Convention).

    Attributes
    ----------
    image : (H, W, 3) uint8
        RGB render (the scan's texture or vertex colours, unlit), black background.
    gbuffer : GBuffer
        Triangle and barycentrics per pixel; ``depth`` is view ``z`` in scan units.
    rotation : (3, 3) float64
        Scan frame to view frame, a proper rotation.  Rows are the image-right,
        image-down and away-from-camera directions in the scan frame.
    scale : float
        Pixels per scan unit.
    offset : (2,) float64
        Pixel position of the scan origin's projection.
    """

    image: np.ndarray
    gbuffer: GBuffer
    rotation: np.ndarray
    scale: float
    offset: np.ndarray

    @property
    def direction(self) -> np.ndarray:
        """(3,) unit vector, scan frame: from the scene towards the camera (the face's forward)."""
        return -self.rotation[2]

    @property
    def up(self) -> np.ndarray:
        """(3,) unit vector, scan frame: the image's up."""
        return -self.rotation[1]

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.image.shape[1], self.image.shape[0]

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scan-frame points (N, 3) to image coordinates (N, 2) px and depth (N,) scan units."""
        q = np.asarray(points, dtype=np.float64) @ self.rotation.T
        return q[:, :2] * self.scale + self.offset, q[:, 2]

    def unproject(self, xy: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Image coordinates (N, 2) px and depth (N,) scan units back to scan-frame points (N, 3)."""
        xy = np.asarray(xy, dtype=np.float64)
        q = np.column_stack([(xy - self.offset) / self.scale, np.asarray(depth, dtype=np.float64)])
        return q @ self.rotation


def look_rotation(direction: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) scan -> view looking at a face whose forward is ``direction``.

    Parameters
    ----------
    direction : (3,) float
        Scan frame: from the face towards the camera.
    up : (3,) float
        Scan frame: what should point up in the image (made orthogonal to
        ``direction``; must not be parallel to it).

    Returns
    -------
    (3, 3) float64
        Rows: image right, image down, away from the camera; determinant +1.
    """
    d = _unit(direction)
    u = np.asarray(up, dtype=np.float64)
    u = u - (u @ d) * d
    if np.linalg.norm(u) < 1e-9:
        raise ValueError("view up is parallel to the view direction")
    z = -d
    y = -_unit(u)
    x = np.cross(y, z)
    return np.stack([x, y, z])


def render_frontal(scan: Scan, *, size: int = 512, view_rotation: np.ndarray | None = None,
                   frame_points: np.ndarray | None = None, fill: float | None = None) -> FrontalView:
    """Render an orthographic view of a scan.

    Parameters
    ----------
    scan : Scan
    size : int
        Width and height of the square image, px.
    view_rotation : (3, 3) float, optional
        Scan -> view rotation (see :class:`FrontalView`; must be proper).
        Default: along the scan's mean surface normal, up along
        ``normal x (+x)`` (see :mod:`scanrig.frontal_search`).
    frame_points : (M, 3) float, optional
        Scan-frame points to centre and fit in the image (default: all
        vertices).
    fill : float, optional
        Fraction of the image the framed points' larger extent spans (default
        0.95 for the whole mesh, 0.6 for ``frame_points``).

    Returns
    -------
    FrontalView
    """
    if view_rotation is None:
        direction, _ = mean_normal(scan)
        view_rotation = look_rotation(direction, _up_candidates(direction)[0])
    rot = np.asarray(view_rotation, dtype=np.float64)
    if rot.shape != (3, 3) or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
        raise ValueError("view_rotation must be a proper 3x3 rotation (a reflection would mirror the face)")
    if fill is None:
        fill = MESH_FILL if frame_points is None else FACE_FILL
    q = scan.vertices @ rot.T
    fq = q if frame_points is None else np.asarray(frame_points, dtype=np.float64).reshape(-1, 3) @ rot.T
    lo, hi = fq[:, :2].min(0), fq[:, :2].max(0)
    extent = float(max(hi - lo))
    scale = fill * size / extent if extent > 0 else 1.0
    offset = np.full(2, (size - 1) / 2.0) - scale * (lo + hi) / 2
    xy = q[:, :2] * scale + offset
    gbuffer = rasterize(xy, q[:, 2], scan.faces, width=size, height=size)
    image = to_uint8(_shade(scan, gbuffer))
    return FrontalView(image=image, gbuffer=gbuffer, rotation=rot, scale=float(scale), offset=offset)


def _shade(scan: Scan, gbuffer: GBuffer) -> np.ndarray:
    """Colour (H, W, 3) float32 of ``scan`` in ``gbuffer`` (as :func:`scanrig.scans.shade`), zeros where empty.

    Interpolates with :func:`scanrig.core.interpolate` and samples the texture at the
    (H, W, 2) image of texture coordinates (:func:`scanrig.core.sample_texture`).
    """

    if scan.has_texture:
        th, tw = scan.texture.shape[:2]
        attributes = uv_to_pixels(scan.uv, tw, th).astype(np.float32)
    else:
        attributes = np.asarray(scan.vertex_colors, dtype=np.float32)
    out = interpolate(gbuffer, scan.faces, attributes)
    if not scan.has_texture:
        return out
    color = sample_texture(scan.texture, out)
    color[gbuffer.face < 0] = 0.0
    return color


def mean_normal(scan: Scan, *, max_faces: int = 30000) -> tuple[np.ndarray, float]:
    """Area-weighted mean surface normal, each triangle's normal turned away from the centroid.

    Parameters
    ----------
    scan : Scan
    max_faces : int
        Larger meshes use every k-th triangle (speed).

    Returns
    -------
    direction : (3,) float64
        Unit vector, scan frame (``+z`` if the mean is zero).
    strength : float
        Length of the mean of unit normals, 0 (closed or flat-symmetric
        surface: no preferred side) to 1 (a flat sheet).
    """
    v = scan.vertices
    faces = scan.faces
    if len(faces) > max_faces:  # an evenly spread subset gives the same mean to well under a degree
        faces = faces[:: int(math.ceil(len(faces) / max_faces))]
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    n = np.cross(b - a, c - a)  # 2 x area, along the winding normal
    area = np.linalg.norm(n, axis=1)
    total = float(area.sum())
    if total <= 0:
        return np.array([0.0, 0.0, 1.0]), 0.0
    centres = (a + b + c) / 3
    centroid = (centres * area[:, None]).sum(0) / total
    side = np.sign(np.einsum("ij,ij->i", centres - centroid, n))
    s = (n * side[:, None]).sum(0)
    norm = float(np.linalg.norm(s))
    if norm <= 1e-12 * total:
        return np.array([0.0, 0.0, 1.0]), 0.0
    return s / norm, norm / total


def lift_to_surface(scan: Scan, view: FrontalView, xy: np.ndarray, *, bridge=(),
                    bridge_px: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lift image points onto the rendered surface.

    Each point is intersected (along the orthographic view ray) with the
    visible triangle containing it among those seen at the nearest pixel and
    its 2x2 neighbourhood, so the result lies exactly on the mesh.  A point
    of ``bridge`` on an empty pixel inside a small hole of the scan (surface
    within ``bridge_px`` on all four sides: an RGB-D sensor's hole at a dark
    eye corner) is put on the plane fitted to the depth of the surface
    around it, with ``face_ids`` -1: the detector saw a face there, and the
    eye corners are what the face's acceptance and the unit need.

    Parameters
    ----------
    scan : Scan
    view : FrontalView
        A render of ``scan``.
    xy : (N, 2) float
        Image coordinates, px (sub-pixel).
    bridge : sequence of int
        Indices of the points that may be bridged across a hole (default none).
    bridge_px : float, optional
        Largest distance, px, to the surface around a hole bridged (default
        :data:`HOLE_BRIDGE_FRACTION` of the image width).

    Returns
    -------
    points : (N, 3) float64
        Scan frame; NaN where invalid.
    valid : (N,) bool
        False where the point is outside the image, or its nearest pixel is
        empty and the point not bridged across a hole.
    face_ids : (N,) int64
        Triangle hit, ``-1`` where invalid or bridged.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    n = len(xy)
    points = np.full((n, 3), np.nan)
    valid = np.zeros(n, dtype=bool)
    face_ids = np.full(n, -1, dtype=np.int64)
    fb = view.gbuffer.face
    h, w = fb.shape
    radius = w * HOLE_BRIDGE_FRACTION if bridge_px is None else float(bridge_px)
    bridged = set(int(i) for i in bridge)
    for i, (x, y) in enumerate(xy):
        if not (np.isfinite(x) and np.isfinite(y)):
            continue
        c, r = int(np.floor(x + 0.5)), int(np.floor(y + 0.5))
        if not (0 <= r < h and 0 <= c < w):
            continue
        if fb[r, c] < 0:
            depth = _across_hole(view.gbuffer, x, y, radius) if i in bridged and radius > 0 else None
            if depth is not None:
                points[i] = view.unproject(np.array([[x, y]]), np.array([depth]))[0]
                valid[i] = True
            continue
        cands = [int(fb[r, c])]
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        for rr in (y0, y0 + 1):
            for cc in (x0, x0 + 1):
                if 0 <= rr < h and 0 <= cc < w and fb[rr, cc] >= 0 and int(fb[rr, cc]) not in cands:
                    cands.append(int(fb[rr, cc]))
        tris = scan.faces[cands]  # (K, 3)
        txy, tz = view.project(scan.vertices[tris.ravel()])
        txy, tz = txy.reshape(-1, 3, 2), tz.reshape(-1, 3)
        best, best_depth, best_bary = None, np.inf, None
        for k in range(len(cands)):
            bary = _barycentric(txy[k], np.array([x, y]))
            if bary is None:
                continue
            if bary.min() >= -1e-6:
                z = float(bary @ tz[k])
                if z < best_depth:
                    best, best_depth, best_bary = k, z, bary
        if best is None:  # on an edge between pixels of different triangles: stay on the nearest one
            bary = _barycentric(txy[0], np.array([x, y]))
            if bary is None:
                continue
            bary = np.clip(bary, 0.0, None)
            best, best_bary = 0, bary / bary.sum()
        best_bary = np.clip(best_bary, 0.0, None)
        best_bary /= best_bary.sum()
        points[i] = best_bary @ scan.vertices[tris[best]]
        valid[i] = True
        face_ids[i] = cands[best]
    return points, valid, face_ids


def _across_hole(gbuffer: GBuffer, x: float, y: float, radius: float) -> float | None:
    """Depth at empty pixel ``(x, y)`` on the plane fitted to the surface within ``radius`` px,
    or None unless that surface surrounds it (pixels in each of the four quadrants around it)."""
    h, w = gbuffer.face.shape
    r = int(math.ceil(radius))
    c0, r0 = int(round(x)), int(round(y))
    rows, cols = np.mgrid[max(r0 - r, 0):min(r0 + r + 1, h), max(c0 - r, 0):min(c0 + r + 1, w)]
    dx, dy = cols - x, rows - y
    near = (dx ** 2 + dy ** 2 <= radius ** 2) & (gbuffer.face[rows, cols] >= 0)
    if near.sum() < 12:
        return None
    dx, dy = dx[near], dy[near]
    if not all(q.any() for q in ((dx > 0) & (dy > 0), (dx < 0) & (dy > 0), (dx > 0) & (dy < 0), (dx < 0) & (dy < 0))):
        return None  # not a hole: beyond the scan's edge
    z = gbuffer.depth[rows, cols][near].astype(np.float64)
    coef, *_ = np.linalg.lstsq(np.column_stack([dx, dy, np.ones_like(dx)]), z, rcond=None)
    return float(coef[2])


def _barycentric(tri: np.ndarray, p: np.ndarray) -> np.ndarray | None:
    a, b, c = tri
    area2 = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    if abs(area2) < 1e-12:
        return None
    w0 = ((b[0] - p[0]) * (c[1] - p[1]) - (b[1] - p[1]) * (c[0] - p[0])) / area2
    w1 = ((c[0] - p[0]) * (a[1] - p[1]) - (c[1] - p[1]) * (a[0] - p[0])) / area2
    return np.array([w0, w1, 1.0 - w0 - w1])


def _up_candidates(direction: np.ndarray) -> list[np.ndarray]:
    """Image "up" directions to try for a view along ``direction``, likeliest first.

    First ``direction x (+x)`` and its opposite: in a right-handed frame whose
    ``x`` runs to the subject's left this is exactly up, whatever the
    convention (glTF/OpenGL: face +z, up +y; OpenCV camera: face -z, up -y;
    Blender: face -y, up +z).  Then the scan's +y, -y, +z, -z, +x, -x
    projected onto the image plane, skipping those nearly parallel to the
    view and duplicates (at most four in all), then the first one turned by
    45, 135, 225 and 315 degrees.
    """
    d = _unit(direction)
    ups: list[np.ndarray] = []
    eye = np.eye(3)
    natural = np.cross(d, eye[0])
    for axis in (natural, -natural, eye[1], -eye[1], eye[2], -eye[2], eye[0], -eye[0]):
        p = axis - (axis @ d) * d
        if np.linalg.norm(p) < 0.35:
            continue
        p = _unit(p)
        if any(p @ q > math.cos(math.radians(20)) for q in ups):
            continue
        ups.append(p)
        if len(ups) == 4:
            break
    first, side = ups[0], np.cross(d, ups[0])
    for k in range(4):
        a = math.radians(45 + 90 * k)
        p = math.cos(a) * first + math.sin(a) * side
        if all(p @ q < math.cos(math.radians(20)) for q in ups):
            ups.append(p)
    return ups


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)
