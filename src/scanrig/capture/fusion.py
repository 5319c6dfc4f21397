"""Depth fusion for ``scanrig capture``: the cylindrical head map, frame registration, filtering, meshing.

After Hernandez et al. (cylindrical-map face reconstruction from one RGB-D
sensor): the head is parameterised by a cylinder around its vertical axis,
fixed in the reference frame's camera.  Every depth sample becomes a radius
``r`` at map cell ``(theta, h)``; each registered frame adds its samples with
a weight (view angle and depth), so the map converges to the weighted mean
surface.

Registration (:meth:`HeadMap.register`) is point-to-plane ICP against the
current map with *cylindrical projective association*: a source point is
compared with the map surface at its own ``(theta, h)`` cell, along that
cell's normal.  No k-d tree is needed, each iteration is a few vectorised
operations on ~4000 points, and the target gets more complete (ear to ear)
and less noisy as frames are fused.

Frames
------
Cylinder frame (``HeadCylinder.rotation`` columns, in the reference camera):
``x`` towards the subject's left, ``y`` up, ``z`` out of the face; origin on
the head axis at eye level.  ``theta = atan2(x, z)`` (0 at the front, positive
towards the subject's left), ``h = y``.  Map column ``c`` has its centre at
``theta_min + (c + 0.5) * d_theta`` (columns grow from the subject's right to
left, so the map reads like a frontal photo), row ``r`` at
``h_max - (r + 0.5) * d_h`` (row 0 at the top).  All lengths in millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..align import landmark_frame
from ..core import MOUTH_CORNERS, OUTER_EYE_CORNERS, rotate_points, rotation_from_vector
from .kernels import kernels
from .source import Intrinsics

#: Map extent: angle either side of the front (degrees), height above / below eye level (mm).
THETA_MAX_DEG = 118.0
H_TOP_MM = 125.0
H_BOTTOM_MM = -155.0
#: Radius range (mm) of head points from the head axis (segmentation).
R_MIN_MM, R_MAX_MM = 25.0, 175.0


@dataclass(frozen=True)
class HeadCylinder:
    """The cylinder of the head map (see the module docstring for the frame)."""

    origin: np.ndarray  # (3,) reference camera, mm
    rotation: np.ndarray  # (3, 3) columns = cylinder x, y, z in the reference camera
    d_theta: float  # rad per column
    d_h: float  # mm per row
    theta_min: float
    h_max: float
    width: int
    height: int

    @classmethod
    def from_axes(cls, origin: np.ndarray, rotation: np.ndarray, *, cell_mm: float = 1.0,
                  radius_mm: float = 90.0) -> HeadCylinder:
        d_theta = cell_mm / radius_mm
        t = np.deg2rad(THETA_MAX_DEG)
        width = int(np.ceil(2 * t / d_theta))
        height = int(np.ceil((H_TOP_MM - H_BOTTOM_MM) / cell_mm))
        return cls(np.asarray(origin, np.float64), np.asarray(rotation, np.float64), d_theta, cell_mm, -t,
                   H_TOP_MM, width, height)

    @property
    def from_ref(self) -> np.ndarray:
        """(4, 4) cylinder frame <- reference camera."""
        m = np.eye(4)
        m[:3, :3] = self.rotation.T
        m[:3, 3] = -self.rotation.T @ self.origin
        return m

    def to_ref(self, q: np.ndarray) -> np.ndarray:
        """Cylinder-frame points (N, 3) to the reference camera (mm)."""
        return rotate_points(self.rotation, q) + self.origin

    def cell_coords(self, q: np.ndarray):
        """(col, row, r) float arrays of cylinder-frame points (N, 3); pixel centres at integers."""
        theta = np.arctan2(q[:, 0], q[:, 2])
        col = (theta - self.theta_min) / self.d_theta - 0.5
        row = (self.h_max - q[:, 1]) / self.d_h - 0.5
        return col, row, np.hypot(q[:, 0], q[:, 2])

    def grid(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) theta and h of the cell centres."""
        theta = self.theta_min + (np.arange(self.width) + 0.5) * self.d_theta
        h = self.h_max - (np.arange(self.height) + 0.5) * self.d_h
        return np.broadcast_to(theta, (self.height, self.width)), np.broadcast_to(h[:, None], (self.height, self.width))

    def positions(self, r: np.ndarray, col: np.ndarray | None = None, row: np.ndarray | None = None) -> np.ndarray:
        """Cylinder-frame points (..., 3) of radius ``r`` at cells (default: the whole map)."""
        if col is None:
            theta, h = self.grid()
        else:
            theta = self.theta_min + (np.asarray(col) + 0.5) * self.d_theta
            h = self.h_max - (np.asarray(row) + 0.5) * self.d_h
        return np.stack([r * np.sin(theta), np.broadcast_to(h, np.shape(r)), r * np.cos(theta)], -1)


def head_axes(lm3d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cylinder origin and rotation from 3D landmarks (68, 3) in the reference camera (mm).

    The face frame of :func:`scanrig.align.landmark_frame` on the outer eye
    corners and the mouth corners: ``x`` along the outer eye corners (subject's
    right to left), ``y`` from the mouth to the eyes, ``z = x cross y`` out of the
    face; the axis passes 0.8 outer-eye distances (~76 mm) behind the eye
    corners' midpoint.
    """
    eyes, rot, eye_dist = landmark_frame(lm3d, None, eyes=((OUTER_EYE_CORNERS[0],), (OUTER_EYE_CORNERS[1],)),
                                         upper=OUTER_EYE_CORNERS, lower=MOUTH_CORNERS)
    return eyes - 0.8 * eye_dist * rot[:, 2], rot


# --------------------------------------------------------------------------------------
# Frames: depth to points
# --------------------------------------------------------------------------------------

@dataclass
class FramePoints:
    """Head points of one depth frame (camera frame, mm)."""

    points: np.ndarray  # (M, 3) float64
    cos: np.ndarray  # (M,) |cos| of the angle between the surface normal and the viewing ray
    pixels: np.ndarray  # (M, 2) int (x, y) image pixel of each point


def frame_points(depth_raw: np.ndarray, intr: Intrinsics, roi: tuple[int, int, int, int],
                 z_range: tuple[float, float], *, stride: int = 1) -> FramePoints:
    """Back-project the depth pixels of a region of interest, dropping depth edges.

    Parameters
    ----------
    depth_raw : (H, W) uint16
    roi : (x0, y0, x1, y1)
        Pixel box, clipped to the image.
    z_range : (near, far) mm
        Depth band of the head (the background is outside it).
    stride : int
        Use every ``stride``-th pixel in x and y (for sensors that see the
        head with many more pixels than the map has cells).
    """

    if stride > 1:
        s = int(stride)
        small = Intrinsics(-(-intr.width // s), -(-intr.height // s), intr.fx / s, intr.fy / s, intr.cx / s,
                           intr.cy / s, intr.depth_scale)
        fp = frame_points(depth_raw[::s, ::s], small, tuple(v / s for v in roi), z_range)
        return FramePoints(fp.points, fp.cos, fp.pixels * s)
    x0, y0, x1, y1 = (int(v) for v in roi)
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(x1, intr.width), min(y1, intr.height)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return FramePoints(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2), np.int64))
    crop = np.ascontiguousarray(depth_raw[y0:y1, x0:x1])
    scale = intr.depth_scale * 1000.0
    z = crop.astype(np.float32) * np.float32(scale)
    m = ((z > z_range[0]) & (z < z_range[1])).astype(np.float32)
    # smoothed depth (normalised convolution) for the normals
    zs = cv2.GaussianBlur(z * m, (0, 0), 2.0) / np.maximum(cv2.GaussianBlur(m, (0, 0), 2.0), 1e-6)
    n_max = crop.size
    pts = np.empty((n_max, 3))
    cos = np.empty(n_max)
    px = np.empty((n_max, 2), np.int64)
    n = kernels().backproject(crop, zs, x0, y0, intr.fx, intr.fy, intr.cx, intr.cy, scale,
                                 float(z_range[0]), float(z_range[1]), pts, cos, px)
    return FramePoints(pts[:n], cos[:n], px[:n])


# --------------------------------------------------------------------------------------
# The head map
# --------------------------------------------------------------------------------------

@dataclass
class RegistrationStats:
    rms_mm: float  # point-to-plane RMS of the inliers
    overlap: float  # inliers / source points
    iterations: int
    n_points: int


class HeadMap:
    """Weighted cylindrical depth map of the head and its registration target."""

    def __init__(self, cylinder: HeadCylinder):
        self.cyl = cylinder
        n = cylinder.height * cylinder.width
        self.wsum = np.zeros(n)
        self.rsum = np.zeros(n)
        self.count = np.zeros(n)
        self.t_valid = np.zeros(n, dtype=bool)
        self.t_r = np.zeros(n)
        self.t_pts = np.zeros((n, 3))
        self.t_nrm = np.zeros((n, 3))
        self.t_weight = np.zeros(n)
        self._sample: np.ndarray | None = None

    # ---------------------------------------------------------------- fusion
    def fuse_frame(self, fp: FramePoints, g: np.ndarray, *, min_cos: float, gate_mm: float = 6.0) -> int:
        """Fuse a frame's points at pose ``g`` (cylinder <- camera): head points only, weight
        cos^2 * (600 mm / z)^4 (view angle, and depth noise growing with z^2)."""

        c = self.cyl
        return int(kernels().fuse(fp.points, fp.cos, np.ascontiguousarray(g, np.float64), min_cos, c.h_max,
                                     c.h_max - c.height * c.d_h, R_MIN_MM, R_MAX_MM, c.theta_min, c.d_theta,
                                     c.h_max, c.d_h, c.width, c.height, self.t_valid, self.t_r, self.t_weight,
                                     gate_mm, 3.0, self.wsum, self.rsum, self.count))

    def mean_radius(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) mean radius and total weight."""
        h, w = self.cyl.height, self.cyl.width
        wsum = self.wsum.reshape(h, w)
        r = np.where(wsum > 0, self.rsum.reshape(h, w) / np.maximum(wsum, 1e-12), 0.0)
        return r, wsum

    def update_target(self, *, sigma_cells: float = 1.2, min_weight: float = 0.15) -> None:
        """Rebuild the registration target: the smoothed mean surface and its normals."""

        c = self.cyl
        h, w = c.height, c.width
        ws = self.wsum.reshape(h, w).astype(np.float32)
        rs = self.rsum.reshape(h, w).astype(np.float32)
        wb = cv2.GaussianBlur(ws, (0, 0), sigma_cells)
        rb = cv2.GaussianBlur(rs, (0, 0), sigma_cells)
        pos = wb.ravel()[::7]
        pos = pos[pos > 0]
        ref = float(np.median(pos)) if len(pos) else 1.0
        valid = (wb > min_weight * ref) & (cv2.dilate(ws, np.ones((3, 3), np.uint8)) > 0)

        kernels().target(wb.astype(np.float64), rb.astype(np.float64), valid, c.theta_min, c.d_theta, c.h_max,
                            c.d_h, self.t_valid, self.t_r, self.t_pts, self.t_nrm)
        self.t_weight = self.count.copy()
        self._sample = None

    # ---------------------------------------------------------------- registration
    def register(self, src: np.ndarray, init: np.ndarray, *, iterations: int = 20, inlier_mm: float = 4.0,
                 search: float = 2.0) -> tuple[np.ndarray, RegistrationStats]:
        """Point-to-plane ICP of camera points ``src`` (N, 3) to the map.

        Parameters
        ----------
        src : (N, 3) mm, the frame's camera
        init : (4, 4) initial cylinder <- camera
        inlier_mm : float
            Final inlier distance.
        search : float
            The first iteration's search distance, in units of ``inlier_mm``
            (shrinks to 1 over the first iterations; larger for poor initial poses).

        Returns
        -------
        (4, 4) cylinder <- camera, RegistrationStats
        """

        icp = kernels().icp
        c = self.cyl
        src = np.ascontiguousarray(src, np.float64)
        rot = np.ascontiguousarray(init[:3, :3], np.float64)
        t = np.ascontiguousarray(init[:3, 3], np.float64)
        hm = np.zeros((6, 6))
        g = np.zeros(6)
        args = (c.theta_min, c.d_theta, c.h_max, c.d_h, c.width, c.height, self.t_valid, self.t_pts, self.t_nrm)
        it = 0
        for it in range(1, iterations + 1):
            thr = inlier_mm * max(1.0, search * 0.65 ** (it - 1))
            n_in, _, _ = icp(src, rot, t, *args, thr, 0.5 * inlier_mm, hm, g)
            if n_in < 30:
                break
            x = -np.linalg.solve(hm + np.eye(6) * 1e-6, g)
            dr = rotation_from_vector(x[:3])
            rot = np.ascontiguousarray(dr @ rot)
            t = dr @ t + x[3:]
            if np.linalg.norm(x[:3]) < 1e-4 and np.linalg.norm(x[3:]) < 1e-2 and thr <= inlier_mm:
                break
        n_in, se2, _ = icp(src, rot, t, *args, inlier_mm, 0.5 * inlier_mm, hm, g)
        rms = float(np.sqrt(se2 / n_in)) if n_in else float("inf")
        m = np.eye(4)
        m[:3, :3] = rot
        m[:3, 3] = t
        return m, RegistrationStats(rms, n_in / max(len(src), 1), it, len(src))

    def sample_target(self, n: int = 600) -> np.ndarray:
        """Up to ``n`` target points (cylinder frame), evenly spread, for bounding boxes (cached
        until the target changes)."""
        if self._sample is None:
            idx = np.flatnonzero(self.t_valid)
            self._sample = self.t_pts[idx[:: max(1, len(idx) // n)]] if len(idx) else np.zeros((0, 3))
        return self._sample
