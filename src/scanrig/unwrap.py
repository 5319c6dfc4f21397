"""Stage 4, unwrap: cylindrical ear-to-ear maps of every aligned scan.

One cylinder is fitted to the neutral (:func:`fit_cylinder`) and every scan,
already aligned into the head frame, is rasterised into it (:func:`unwrap`):
per map pixel the position (head frame, mm), colour, normal and validity of
the surface the pixel's ray meets.  The maps are stored as 32-bit float
OpenEXR images (:func:`write_maps`, :func:`read_maps`; paper, section 4.1).
The neutral's map defines the rig's UV space.

Convention
----------
The cylinder's local frame (:attr:`Cylinder.rotation` columns): ``x`` towards
the subject's **left** ear (the viewer's right in a frontal photo), ``y`` up
along the head axis, ``z`` out of the face; a right-handed frame.  A point
with local coordinates ``(xl, yl, zl)`` has

* ``theta = atan2(xl, zl)`` -- 0 straight ahead, positive towards the subject's
  left; the map column grows with theta, so the map looks like a frontal photo
  (not mirrored);
* ``h = yl`` -- height along the axis (mm); row 0 is the top;
* ``radius = hypot(xl, zl)`` (mm).

Map pixel coordinates follow :mod:`scanrig.raster` (pixel centres at integers):
``col = (theta - t0) / (t1 - t0) * W - 0.5`` and
``row = (h1 - h) / (h1 - h0) * H - 0.5`` with ``theta_range = (t0, t1)`` and
``height_range = (h0, h1)``.

Visibility: each pixel shows the **outermost** surface along its ray from the
axis (largest radius: the visible skin; a mouth interior behind closed lips is
hidden, and shows only when the jaw opens).  Triangles straddling the seam
behind the head and triangles seen edge-on or from behind are dropped.  Each
valid pixel's position is the exact intersection of its ray (through the
pixel centre) with the triangle the rasteriser found there, so re-projecting
a map position lands on its own pixel centre.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .align import landmark_frame
from .core import (
    BROWS,
    CHIN,
    LEFT_EYE,
    MOUTH_AND_CHIN,
    RIGHT_EYE,
    GBuffer,
    InputError,
    StageError,
    atomic_path,
    lazy_kernels,
    rasterize,
    sample_texture,
)
from .scans import Scan, uv_to_pixels

#: Channel names of a map file, in :class:`FaceMaps` order.
POSITION_CHANNELS = ("P.X", "P.Y", "P.Z")
COLOR_CHANNELS = ("R", "G", "B")
NORMAL_CHANNELS = ("N.X", "N.Y", "N.Z")
VALID_CHANNEL = "A"
#: Header attribute identifying a scanrig map file, and its format version.
MAP_TAG_KEY = "scanrigMaps"
MAP_TAG = "facemaps/1"


#: Landmarks whose mean is the top of the head's axis: "between the brows"
#: (inner brow ends and the nasion, all on the midline).
AXIS_TOP = (21, 22, 27)
#: Landmarks whose mean is the bottom of the axis: the chin and the lower lip's
#: centre.  Midline points only: the nasion-chin line is within a few degrees
#: of the head's vertical (Downs' facial angle, ~88 deg to the Frankfurt
#: plane), whereas the means of all brow and mouth landmarks lean back by
#: ~7 deg (lateral brows lie far behind the mouth's corners).
AXIS_BOTTOM = (8, 57)


# --------------------------------------------------------------------------- the cylinder

@dataclass(frozen=True, eq=False)
class Cylinder:
    """The cylindrical projection shared by every map of a rig.

    Attributes
    ----------
    origin : (3,) float64
        A point on the axis, head frame (mm), behind the face at eye level.
    rotation : (3, 3) float64
        Columns: local ``x`` (towards the subject's left ear), ``y`` (up, the
        axis), ``z`` (out of the face).  A proper rotation.
    theta_range : (float, float)
        Angles (rad) spanned by the map columns, from the subject's right to left.
    height_range : (float, float)
        Heights (mm, along the axis from ``origin``) spanned by the rows:
        ``(bottom, top)``; row 0 is at the top.
    resolution : int
        The maps are ``resolution x resolution`` pixels.
    """

    origin: np.ndarray
    rotation: np.ndarray
    theta_range: tuple[float, float]
    height_range: tuple[float, float]
    resolution: int

    def __post_init__(self):
        origin = np.asarray(self.origin, dtype=np.float64).reshape(3)
        rot = np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)
        if not (np.isfinite(origin).all() and np.isfinite(rot).all()):
            raise ValueError("Cylinder: origin and rotation must be finite")
        if np.abs(rot.T @ rot - np.eye(3)).max() > 1e-6 or np.linalg.det(rot) < 0:
            raise ValueError("Cylinder: rotation must be a proper rotation (orthonormal, det +1)")
        t0, t1 = (float(t) for t in self.theta_range)
        h0, h1 = (float(h) for h in self.height_range)
        if not (-math.pi <= t0 < t1 <= math.pi):
            raise ValueError(f"Cylinder: theta_range {self.theta_range} must be increasing within [-pi, pi]")
        if not h0 < h1:
            raise ValueError(f"Cylinder: height_range {self.height_range} must be (bottom, top), bottom < top")
        if int(self.resolution) < 2:
            raise ValueError("Cylinder: resolution must be at least 2")
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "rotation", rot)
        object.__setattr__(self, "theta_range", (t0, t1))
        object.__setattr__(self, "height_range", (h0, h1))
        object.__setattr__(self, "resolution", int(self.resolution))

    def __eq__(self, other):
        if not isinstance(other, Cylinder):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    def __hash__(self):
        return hash(self.to_json())

    # -- projections
    def local(self, points: np.ndarray) -> np.ndarray:
        """Head-frame points (..., 3) in the cylinder's local frame."""
        return (np.asarray(points, dtype=np.float64) - self.origin) @ self.rotation

    def to_map(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Head-frame points (..., 3) -> map pixel ``xy`` (..., 2) and radius (...,) in mm."""
        q = self.local(points)
        theta = np.arctan2(q[..., 0], q[..., 2])
        radius = np.hypot(q[..., 0], q[..., 2])
        (t0, t1), (h0, h1), n = self.theta_range, self.height_range, self.resolution
        col = (theta - t0) / (t1 - t0) * n - 0.5
        row = (h1 - q[..., 1]) / (h1 - h0) * n - 0.5
        return np.stack([col, row], axis=-1), radius

    def from_map(self, xy: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """Map pixel ``xy`` (..., 2) and radius (...,) mm -> head-frame points (..., 3)."""
        xy = np.asarray(xy, dtype=np.float64)
        radius = np.asarray(radius, dtype=np.float64)
        theta = self.column_theta(xy[..., 0])
        h = self.row_height(xy[..., 1])
        local = np.stack([radius * np.sin(theta), h * np.ones_like(radius), radius * np.cos(theta)], axis=-1)
        return local @ self.rotation.T + self.origin

    def column_theta(self, col) -> np.ndarray:
        """Angle (rad) of (fractional) map column(s)."""
        t0, t1 = self.theta_range
        return t0 + (np.asarray(col, dtype=np.float64) + 0.5) / self.resolution * (t1 - t0)

    def row_height(self, row) -> np.ndarray:
        """Height (mm along the axis) of (fractional) map row(s)."""
        h0, h1 = self.height_range
        return h1 - (np.asarray(row, dtype=np.float64) + 0.5) / self.resolution * (h1 - h0)

    @property
    def axis(self) -> np.ndarray:
        """(3,) unit up direction of the axis, head frame."""
        return self.rotation[:, 1].copy()

    def pixel_size_mm(self, radius: float) -> tuple[float, float]:
        """(width, height) of one map pixel in mm on a surface at ``radius``."""
        (t0, t1), (h0, h1) = self.theta_range, self.height_range
        return radius * (t1 - t0) / self.resolution, (h1 - h0) / self.resolution

    # -- serialisation
    def to_dict(self) -> dict:
        """JSON-able description (rig.json, the cache)."""
        return {"origin": [float(v) for v in self.origin],
                "rotation": [[float(v) for v in row] for row in self.rotation],
                "theta_range": [float(v) for v in self.theta_range],
                "height_range": [float(v) for v in self.height_range],
                "resolution": int(self.resolution)}

    @classmethod
    def from_dict(cls, d: dict) -> Cylinder:
        """Inverse of :meth:`to_dict` (exact: floats survive JSON round trips)."""
        try:
            return cls(origin=np.asarray(d["origin"], dtype=np.float64),
                       rotation=np.asarray(d["rotation"], dtype=np.float64),
                       theta_range=tuple(d["theta_range"]), height_range=tuple(d["height_range"]),
                       resolution=int(d["resolution"]))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"not a cylinder description ({type(exc).__name__}: {exc})") from None

    def to_json(self) -> str:
        return json.dumps(self.to_dict())


#: The map reaches this many outer eye-corner distances below the neutral's chin (an open jaw's
#: chin drops 0.45-0.47 of it), and so much of the neck at most.
CHIN_ROOM = 0.6
#: The chin's height below the mouth's lowest landmark when no chin landmark is known, in outer
#: eye-corner distances (0.31-0.38 on the tuning subjects).
CHIN_BELOW_MOUTH = 0.35


def fit_cylinder(vertices_mm: np.ndarray, landmarks_mm: np.ndarray, valid: np.ndarray | None, *,
                 resolution: int = 1024, path: str | Path | None = None, margin: float = 0.03,
                 max_half_angle_deg: float = 120.0, depth_factor: float = 0.9) -> Cylinder:
    """Fit the unwrap cylinder to the neutral scan (head frame, mm).

    * Axis (``y``): from the chin and lower lip (:data:`AXIS_BOTTOM`; all of
      the mouth and chin if those are missing) to between the brows
      (:data:`AXIS_TOP`; the brows, then the eyes, if missing), kept exactly;
      ``z`` (the face normal) is ``left x up``, ``x = y x z`` the eye line
      orthogonalised (left = right eye -> left eye).
    * Origin: at eye level, ``depth_factor`` times the face's half width
      (half the jaw-line width 0-16, else 0.8x the outer eye-corner
      distance) behind the eyes -- about the head's centre, so rays from the
      axis meet the face nearly perpendicularly.
    * Ranges: the neutral's extent (0.1-99.9 percentiles) with a ``margin``
      fraction on each side, heights capped at ``eyes + 1.3 s`` (``s`` the
      outer eye-corner distance, ~90 mm: up to the crown) and angles at
      ``+-max_half_angle_deg``; the angle range is symmetric, so the face's
      centre line is the map's middle column.  The heights always reach
      :data:`CHIN_ROOM` ``* s`` below the chin, whatever the neutral's own
      extent: a scan seen from the front ends at the chin, and an open jaw's
      chin drops below it (0.45-0.47 s in the ICT-FaceKit jawOpen of the
      tuning subjects), which a map cut at the neutral's chin cannot hold.
      Without a chin landmark the chin is taken :data:`CHIN_BELOW_MOUTH`
      ``* s`` below the mouth's lowest landmark.

    Raises
    ------
    StageError
        Naming ``path`` when the landmarks cannot define the axis.
    """
    v = np.asarray(vertices_mm, dtype=np.float64)
    lm = np.asarray(landmarks_mm, dtype=np.float64).reshape(68, 3)
    ok = np.isfinite(lm).all(axis=1)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool).reshape(68)
    upper = next((list(ix) for ix in (AXIS_TOP, BROWS, RIGHT_EYE + LEFT_EYE) if ok[list(ix)].any()), None)
    lower = next((list(ix) for ix in (AXIS_BOTTOM, MOUTH_AND_CHIN) if ok[list(ix)].any()), None)
    if upper is None or lower is None:
        raise StageError(path, "cannot fit the unwrap cylinder: landmarks above the eyes and on the mouth or "
                         "chin are needed to find the head's axis")
    try:
        eyes, rot, s = landmark_frame(lm, ok, upper=upper, lower=lower, priority="up")
    except ValueError as exc:
        raise StageError(path, f"cannot fit the unwrap cylinder: {exc}") from None
    half_width = 0.5 * float(np.linalg.norm(lm[16] - lm[0])) if ok[0] and ok[16] else 0.8 * s
    if not 0.3 * s < half_width < 2.0 * s:
        half_width = 0.8 * s
    origin = eyes - depth_factor * half_width * rot[:, 2]
    q = (v - origin) @ rot
    radius = np.hypot(q[:, 0], q[:, 2])
    h = q[:, 1]
    near = radius > 0.25 * half_width
    lm_h = (lm - origin) @ rot[:, 1]
    chin = [i for i in CHIN if ok[i]]
    mouth = [i for i in MOUTH_AND_CHIN if ok[i]]
    h_chin = (float(lm_h[chin].min()) if chin else
              float(lm_h[mouth].min()) - CHIN_BELOW_MOUTH * s if mouth else -1.2 * s)
    h_top = 1.3 * s
    hv = h[near]
    if len(hv) < 3:
        raise StageError(path, "cannot fit the unwrap cylinder: the scan has no surface around the face's axis")
    lo, hi = np.percentile(hv, [0.1, 99.9])
    pad = margin * (hi - lo)
    h0, h1 = h_chin - CHIN_ROOM * s, min(hi + pad, h_top)
    if not h1 > h0:
        raise StageError(path, "cannot fit the unwrap cylinder: the scan does not span the face's height")
    band = near & (h >= h0) & (h <= h1)
    if band.sum() < 3:
        raise StageError(path, "cannot fit the unwrap cylinder: no surface between the chin and the forehead")
    theta = np.arctan2(q[band, 0], q[band, 2])
    t_lo, t_hi = np.percentile(theta, [0.1, 99.9])
    half = max(abs(t_lo), abs(t_hi))
    half = min(half + margin * 2 * half, math.radians(max_half_angle_deg))
    return Cylinder(origin=origin, rotation=rot, theta_range=(-half, half), height_range=(h0, h1),
                    resolution=resolution)


# --------------------------------------------------------------------------- unwrap

@dataclass
class FaceMaps:
    """Cylindrical maps of one scan (all (H, W, ...) with H = W = resolution).

    Attributes
    ----------
    position : (H, W, 3) float32
        Surface point seen at each pixel, head frame, mm (0 where invalid).
    color : (H, W, 3) float32
        Colour in [0, 1] (sRGB values, 0 where invalid).
    normal : (H, W, 3) float32
        Unit surface normal, head frame, pointing out of the head (0 where invalid).
    valid : (H, W) bool
        Pixels where the scan's surface was seen.
    """

    position: np.ndarray
    color: np.ndarray
    normal: np.ndarray
    valid: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.valid.shape)


@lazy_kernels
def _exact_kernel():
    """numba kernel: per covered pixel, intersect the pixel's ray with its triangle.

    The rasteriser's barycentrics are linear in map space, which is not the
    surface's parametrisation (theta is an angle): the point they give is on the
    triangle but re-projects up to ~0.01 px off the pixel centre.  Intersecting
    the ray from the axis through the pixel centre with the triangle's plane
    gives the exact point and barycentrics; positions and normals are
    interpolated with them in the same pass, with one more per-vertex attribute
    ``attr`` (texture pixel coordinates or vertex colours) into ``out``: about
    15x faster than three ``raster.interpolate`` calls on a 1024x1024 map
    (its einsum and fancy indexing dominate otherwise).
    """
    import numba  # heavy: numba compiles on first use

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def kernel(face, bary, faces, vloc, vhead, vnorm, attr, sin_c, cos_c, h_r, pos, nrm, out):
        height, width = face.shape
        for row in range(height):
            oy = h_r[row]
            for col in range(width):
                fid = face[row, col]
                if fid < 0:
                    continue
                i0, i1, i2 = faces[fid, 0], faces[fid, 1], faces[fid, 2]
                dx, dz = sin_c[col], cos_c[col]
                e1x = vloc[i1, 0] - vloc[i0, 0]
                e1y = vloc[i1, 1] - vloc[i0, 1]
                e1z = vloc[i1, 2] - vloc[i0, 2]
                e2x = vloc[i2, 0] - vloc[i0, 0]
                e2y = vloc[i2, 1] - vloc[i0, 1]
                e2z = vloc[i2, 2] - vloc[i0, 2]
                # Moller-Trumbore, ray origin (0, oy, 0), direction (dx, 0, dz)
                px = -dz * e2y
                py = dz * e2x - dx * e2z
                pz = dx * e2y
                det = e1x * px + e1y * py + e1z * pz
                scale = (abs(e1x) + abs(e1y) + abs(e1z)) * (abs(e2x) + abs(e2y) + abs(e2z))
                if abs(det) > 1e-12 * scale:
                    inv = 1.0 / det
                    tx = -vloc[i0, 0]
                    ty = oy - vloc[i0, 1]
                    tz = -vloc[i0, 2]
                    u = (tx * px + ty * py + tz * pz) * inv
                    qx = ty * e1z - tz * e1y
                    qz = tx * e1y - ty * e1x
                    v = (dx * qx + dz * qz) * inv  # the ray is horizontal (dy = 0): no q_y term
                    w1, w2 = u, v
                    w0 = 1.0 - u - v
                else:
                    w0, w1, w2 = float(bary[row, col, 0]), float(bary[row, col, 1]), float(bary[row, col, 2])
                bary[row, col, 0] = w0
                bary[row, col, 1] = w1
                bary[row, col, 2] = w2
                for c in range(3):
                    pos[row, col, c] = w0 * vhead[i0, c] + w1 * vhead[i1, c] + w2 * vhead[i2, c]
                nx = w0 * vnorm[i0, 0] + w1 * vnorm[i1, 0] + w2 * vnorm[i2, 0]
                ny = w0 * vnorm[i0, 1] + w1 * vnorm[i1, 1] + w2 * vnorm[i2, 1]
                nz = w0 * vnorm[i0, 2] + w1 * vnorm[i1, 2] + w2 * vnorm[i2, 2]
                for c in range(attr.shape[1]):
                    out[row, col, c] = w0 * attr[i0, c] + w1 * attr[i1, c] + w2 * attr[i2, c]
                nn = math.sqrt(nx * nx + ny * ny + nz * nz)
                if nn > 0.0:
                    nrm[row, col, 0] = nx / nn
                    nrm[row, col, 1] = ny / nn
                    nrm[row, col, 2] = nz / nn

    return kernel


@lazy_kernels
def _face_kernel():
    """numba kernel: per-face facing cosine and seam test, and vertex normals, in one pass."""
    import numba  # heavy: numba compiles on first use

    @numba.njit(cache=True, nogil=True, error_model="numpy")
    def kernel(vloc, theta, faces, cosine, seam, vnorm):
        total = 0.0
        for fid in range(faces.shape[0]):
            i0, i1, i2 = faces[fid, 0], faces[fid, 1], faces[fid, 2]
            t0, t1, t2 = theta[i0], theta[i1], theta[i2]
            seam[fid] = max(t0, t1, t2) - min(t0, t1, t2) > math.pi
            ax, ay, az = vloc[i0, 0], vloc[i0, 1], vloc[i0, 2]
            e1x, e1y, e1z = vloc[i1, 0] - ax, vloc[i1, 1] - ay, vloc[i1, 2] - az
            e2x, e2y, e2z = vloc[i2, 0] - ax, vloc[i2, 1] - ay, vloc[i2, 2] - az
            nx = e1y * e2z - e1z * e2y
            ny = e1z * e2x - e1x * e2z
            nz = e1x * e2y - e1y * e2x
            for i in (i0, i1, i2):
                vnorm[i, 0] += nx
                vnorm[i, 1] += ny
                vnorm[i, 2] += nz
            cx = (ax + vloc[i1, 0] + vloc[i2, 0]) / 3.0
            cz = (az + vloc[i1, 2] + vloc[i2, 2]) / 3.0
            rn = math.sqrt(cx * cx + cz * cz)
            area2 = math.sqrt(nx * nx + ny * ny + nz * nz)
            if rn > 0.0 and area2 > 0.0:
                d = (nx * cx + nz * cz) / rn
                cosine[fid] = d / area2
                if not seam[fid]:
                    total += d
            else:
                cosine[fid] = 0.0
                seam[fid] = True
        for i in range(vnorm.shape[0]):
            nn = math.sqrt(vnorm[i, 0] ** 2 + vnorm[i, 1] ** 2 + vnorm[i, 2] ** 2)
            if nn > 0.0:
                vnorm[i, 0] /= nn
                vnorm[i, 1] /= nn
                vnorm[i, 2] /= nn
        return total

    return kernel


def _prepare(vloc: np.ndarray, faces: np.ndarray, min_facing: float):
    theta = np.arctan2(vloc[:, 0], vloc[:, 2])
    cosine = np.empty(len(faces))
    seam = np.empty(len(faces), dtype=np.bool_)
    vnorm = np.zeros((len(vloc), 3))
    total = _face_kernel()(vloc, theta, faces, cosine, seam, vnorm)
    sign = 1.0 if total >= 0 else -1.0
    keep = (sign * cosine > min_facing) & ~seam
    return keep, sign, vnorm * sign, theta


def visible_faces(vertices_mm: np.ndarray, faces: np.ndarray, cylinder: Cylinder, *,
                  min_facing: float = 0.05) -> tuple[np.ndarray, float]:
    """Triangles worth rasterising into the cylinder, and the winding sign.

    Returns ``(keep, sign)``: ``keep`` (F,) bool drops triangles straddling the
    seam behind the head (angle span over pi) and triangles seen edge-on or
    from behind from the axis (cosine between the outward face normal and the
    radial direction at the centroid below ``min_facing``); ``sign`` is +1 when
    the mesh's counter-clockwise faces point out of the head, -1 when its
    winding is inverted (decided by area over the whole mesh), so normals can
    be oriented outwards either way.
    """
    vloc = np.ascontiguousarray(cylinder.local(vertices_mm))
    keep, sign, _, _ = _prepare(vloc, np.ascontiguousarray(faces, dtype=np.int64), min_facing)
    return keep, sign


def unwrap(scan: Scan, vertices_mm: np.ndarray, cylinder: Cylinder, *, min_facing: float = 0.05) -> FaceMaps:
    """Rasterise an aligned scan into the cylinder's maps.

    See :func:`unwrap_with_gbuffer` (which also returns the G-buffer).
    """
    return unwrap_with_gbuffer(scan, vertices_mm, cylinder, min_facing=min_facing)[0]


def unwrap_with_gbuffer(scan: Scan, vertices_mm: np.ndarray, cylinder: Cylinder, *,
                        min_facing: float = 0.05) -> tuple[FaceMaps, GBuffer]:
    """Rasterise an aligned scan into the cylinder's maps; also return the G-buffer.

    Parameters
    ----------
    scan : Scan
        The scan (its faces, UVs and texture or vertex colours are used).
    vertices_mm : (N, 3)
        The scan's vertices already aligned into the head frame (mm).
    cylinder : Cylinder
    min_facing : float
        Cosine below which a triangle is seen too edge-on to be kept.

    Returns
    -------
    maps : FaceMaps
        ``resolution x resolution`` maps.  Colour is what
        :func:`scanrig.scans.shade` gives on ``gbuffer`` (texture through the
        interpolated UVs, bilinear, else interpolated vertex colours),
        computed in the same pass as the positions for speed.
    gbuffer : raster.GBuffer
        Triangle seen at each pixel and its **exact** barycentrics (the ray
        through the pixel centre meets the triangle there; they can lie a
        hair outside [0, 1] at triangle edges); ``depth`` is minus the
        radius, as rasterised.
    """
    v = np.ascontiguousarray(vertices_mm, dtype=np.float64)  # contiguous: one compiled kernel signature
    faces = np.ascontiguousarray(scan.faces, dtype=np.int64)
    if v.shape != (len(scan.vertices), 3):
        raise ValueError(f"unwrap: vertices_mm has shape {v.shape}, the scan has {len(scan.vertices)} vertices")
    n = cylinder.resolution
    (t0, t1), (h0, h1) = cylinder.theta_range, cylinder.height_range
    vloc = np.ascontiguousarray(cylinder.local(v))
    keep, _, vnorm, theta = _prepare(vloc, faces, min_facing)
    vnorm = vnorm @ cylinder.rotation.T  # back to the head frame
    xy = np.stack([(theta - t0) / (t1 - t0) * n - 0.5, (h1 - vloc[:, 1]) / (h1 - h0) * n - 0.5], axis=1)
    radius = np.hypot(vloc[:, 0], vloc[:, 2])
    gb = rasterize(xy, -radius, faces, width=n, height=n, face_mask=keep)
    theta_c = cylinder.column_theta(np.arange(n))
    h_r = cylinder.row_height(np.arange(n))
    position = np.zeros((n, n, 3), dtype=np.float32)
    normal = np.zeros((n, n, 3), dtype=np.float32)
    if scan.has_texture:
        th, tw = scan.texture.shape[:2]
        attr = uv_to_pixels(scan.uv, tw, th)
    elif scan.vertex_colors is not None:
        attr = np.asarray(scan.vertex_colors, dtype=np.float64)
    else:
        attr = np.full((len(v), 3), 0.5)
    interp = np.zeros((n, n, attr.shape[1]), dtype=np.float32)
    # gb.bary is refined in place to the exact barycentrics
    _exact_kernel()(gb.face, gb.bary, faces, vloc, v, vnorm, np.ascontiguousarray(attr, dtype=np.float64),
                    np.sin(theta_c), np.cos(theta_c), h_r, position, normal, interp)
    valid = gb.face >= 0
    if scan.has_texture:
        color = sample_texture(scan.texture, interp)
        color[~valid] = 0.0
    else:
        color = np.clip(interp, 0.0, 1.0)
    return FaceMaps(position=position, color=color, normal=normal, valid=valid), gb


# --------------------------------------------------------------------------- EXR I/O

def _check_maps(maps: FaceMaps) -> tuple[int, int]:
    valid = np.asarray(maps.valid)
    if valid.ndim != 2:
        raise ValueError(f"FaceMaps.valid must be (H, W), got {valid.shape}")
    h, w = valid.shape
    for name in ("position", "color", "normal"):
        arr = np.asarray(getattr(maps, name))
        if arr.shape != (h, w, 3):
            raise ValueError(f"FaceMaps.{name} must be ({h}, {w}, 3), got {arr.shape}")
    return h, w


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    rows = np.flatnonzero(mask.any(axis=1))
    if len(rows) == 0:
        return 0, 0, 0, 0
    cols = np.flatnonzero(mask.any(axis=0))
    return int(rows[0]), int(rows[-1]), int(cols[0]), int(cols[-1])


def _outside_nonzero(arr: np.ndarray, y0: int, y1: int, x0: int, x1: int) -> bool:
    """Whether ``arr`` (H, W, C) holds a non-zero value outside rows y0..y1, columns x0..x1.

    Compared as bit patterns, so a ``-0.0`` counts as non-zero (round trips stay bit-exact).
    """
    arr = arr.view(np.uint32)
    return bool(arr[:y0].any() or arr[y1 + 1:].any() or arr[y0:y1 + 1, :x0].any()
                or arr[y0:y1 + 1, x1 + 1:].any())


def write_maps(path: str | Path, maps: FaceMaps) -> None:
    """Write ``maps`` as one losslessly compressed OpenEXR file, atomically.

    Channels ``P.X P.Y P.Z`` (position, mm) are 32-bit float: half floats
    would quantise a head's coordinates to 0.06 mm steps.  ``R G B``
    (colour, 0-1) and ``N.X N.Y N.Z`` (unit normal) are half float: their
    rounding (at most 2.4e-4, a sixteenth of an 8-bit level, 0.014 degrees)
    is below anything a texture or a shading can show.  ``A`` (validity,
    0/1) is half float.  RLE compression (lossless, in every OpenEXR reader
    since the format's first version), and the data window cropped to the
    pixels that hold anything (the display window is the full map): a
    1024x1024 face map takes 14-16 MB instead of 37 MB uncompressed in 32
    bits, written in 0.12 s and read in 0.16 s.  ZIP saves 9 % of the bytes
    (the float32 positions hardly compress) for 2.5 times the writing time
    (0.30 s, which a 62-expression build pays 62 times) and twice the
    reading.  A header attribute
    ``scanrigMaps = "facemaps/1"`` tags the file.  Round trips through
    :func:`read_maps` are bit-exact for position and validity, and exact to
    float16 rounding for colour and normal.
    """
    import OpenEXR  # heavy: OpenEXR, only for EXR files

    h, w = _check_maps(maps)
    valid = np.asarray(maps.valid, dtype=bool)
    arrays = [np.asarray(maps.position, dtype=np.float32), np.asarray(maps.color, dtype=np.float32),
              np.asarray(maps.normal, dtype=np.float32)]
    y0, y1, x0, x1 = _bbox(valid)
    if any(_outside_nonzero(arr, y0, y1, x0, x1) for arr in arrays):  # not zero where invalid: keep it all
        y0, y1, x0, x1 = 0, h - 1, 0, w - 1
    crop = (slice(y0, y1 + 1), slice(x0, x1 + 1))
    channels = {}
    for names, arr, dtype in zip((POSITION_CHANNELS, COLOR_CHANNELS, NORMAL_CHANNELS), arrays,
                                 (np.float32, np.float16, np.float16)):
        for k, name in enumerate(names):
            channels[name] = np.ascontiguousarray(arr[crop + (k,)], dtype=dtype)
    channels[VALID_CHANNEL] = np.ascontiguousarray(valid[crop]).astype(np.float16)
    header = {"compression": OpenEXR.RLE_COMPRESSION, "type": OpenEXR.scanlineimage,
              "dataWindow": (np.array([x0, y0], dtype=np.int32), np.array([x1, y1], dtype=np.int32)),
              "displayWindow": (np.array([0, 0], dtype=np.int32), np.array([w - 1, h - 1], dtype=np.int32)),
              MAP_TAG_KEY: MAP_TAG}
    with atomic_path(path) as tmp:
        # OpenEXR replaces the arrays in the dict it is given by Channel objects: the dict is ours
        OpenEXR.File(header, channels).write(str(tmp))


_EXR_MAGIC = b"\x76\x2f\x31\x01"
#: Larger maps than this (pixels a side) are a damaged header, not a face (read_maps).
_MAX_MAP_SIZE = 16384


def read_maps(path: str | Path) -> FaceMaps:
    """Read a map file written by :func:`write_maps`.

    Raises
    ------
    InputError
        Naming ``path`` when it is missing, not an OpenEXR file, damaged or
        truncated (OpenEXR cannot read its pixels; valid pixels that are not
        finite), or not a scanrig map (missing channels, wrong tag, an
        implausible size).

    Notes
    -----
    On a damaged file the OpenEXR library itself prints its diagnosis to
    stderr before the InputError is raised; that cannot be switched off from
    Python.
    """
    import OpenEXR  # heavy: OpenEXR, only for EXR files

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "map file not found")
    try:
        with open(path, "rb") as fh:
            magic = fh.read(4)
    except OSError as exc:
        raise InputError(path, f"cannot be read ({exc.strerror or exc})") from None
    if magic != _EXR_MAGIC:
        raise InputError(path, "not an OpenEXR file (it does not start with the OpenEXR signature)")
    try:
        f = OpenEXR.File(str(path), separate_channels=True)
        header = f.header()
        chans = f.channels()
    except Exception as exc:  # the binding raises plain RuntimeError/IOError, UnicodeDecodeError...
        raise InputError(path, f"damaged or truncated OpenEXR file, OpenEXR cannot read it "
                         f"({type(exc).__name__}: {str(exc)[:200]}): write the maps again") from None
    tag = header.get(MAP_TAG_KEY)
    if tag is not None and (not isinstance(tag, str) or tag != MAP_TAG):
        raise InputError(path, f"scanrig map of an unsupported format {tag!r} (expected {MAP_TAG!r}): "
                         "rebuild the rig's maps")
    needed = POSITION_CHANNELS + COLOR_CHANNELS + NORMAL_CHANNELS + (VALID_CHANNEL,)
    missing = [c for c in needed if c not in chans]
    if missing:
        raise InputError(path, f"not a scanrig map: channel(s) {', '.join(missing)} missing "
                         f"(found {', '.join(sorted(chans)) or 'none'})")
    try:
        (dx0, dy0), (dx1, dy1) = (np.asarray(a).tolist() for a in header["dataWindow"])
        (wx0, wy0), (wx1, wy1) = (np.asarray(a).tolist() for a in header["displayWindow"])
    except (KeyError, TypeError, ValueError):
        raise InputError(path, "not a scanrig map: no data/display window in the header") from None
    h, w = wy1 - wy0 + 1, wx1 - wx0 + 1
    if not (wx0 <= dx0 <= dx1 <= wx1 and wy0 <= dy0 <= dy1 <= wy1):
        raise InputError(path, "not a scanrig map: its data window lies outside the display window")
    if not (2 <= h <= _MAX_MAP_SIZE and 2 <= w <= _MAX_MAP_SIZE):
        raise InputError(path, f"not a scanrig map: it is {w}x{h} pixels (maps are 2 to "
                         f"{_MAX_MAP_SIZE} pixels a side): the file is damaged")
    crop = (slice(dy0 - wy0, dy1 - wy0 + 1), slice(dx0 - wx0, dx1 - wx0 + 1))

    def stack(names):
        out = np.zeros((h, w, len(names)), dtype=np.float32)
        for k, name in enumerate(names):
            px = np.asarray(chans[name].pixels)
            if px.shape != (dy1 - dy0 + 1, dx1 - dx0 + 1) or px.dtype.kind != "f":
                raise InputError(path, f"not a scanrig map: channel {name} has shape {px.shape}, type {px.dtype}")
            out[crop + (k,)] = px
        return out

    position = stack(POSITION_CHANNELS)
    color = stack(COLOR_CHANNELS)
    normal = stack(NORMAL_CHANNELS)
    valid = stack((VALID_CHANNEL,))[..., 0] > 0.5
    bad = int((~np.isfinite(np.concatenate([position, color, normal], axis=-1)[valid])).any(axis=1).sum())
    if bad:
        raise InputError(path, f"damaged: {bad} valid pixels have NaN or infinite values")
    return FaceMaps(position=position, color=color, normal=normal, valid=valid)
