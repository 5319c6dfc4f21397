"""Frame-by-frame tracking for ``scanrig capture``: the reference frame, then every frame registered and fused.

:func:`find_reference` detects the face (68 landmarks) on a few early colour
frames and keeps the most frontal one; its landmarks, lifted to 3D through the
depth, place the head cylinder.  :class:`Tracker` then takes the frames one
by one: a region of interest predicted from the previous pose, the head
points segmented by depth and by the cylinder's volume, point-to-plane ICP
against the map initialised from the previous pose (constant velocity), and
three tests before a frame is fused:

``overlap``   fewer than ``min_overlap`` of its points lie on the map surface;
``residual``  its point-to-plane RMS is well above the sequence's typical one;
``jump``      its pose moved more than a head can between two frames.

After a run of failures the tracker re-initialises from the landmarks of the
current frame (Kabsch on the 3D landmarks against the reference's).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..core import MOUTH_CORNERS, OUTER_EYE_CORNERS, InputError, rigid_from_points, rotation_angle_deg, transform_points
from .fusion import R_MAX_MM, R_MIN_MM, FramePoints, HeadCylinder, HeadMap, frame_points, head_axes
from .source import FrameSource, Intrinsics

#: Landmarks used to place the head and re-initialise (brows, nose, eyes: rigid, not on the silhouette).
RIGID_LANDMARKS = tuple(range(17, 48))
#: Plausible distance (mm) between the outer eye corners, to catch a wrong depth scale.
EYE_DISTANCE_RANGE_MM = (55.0, 140.0)


@dataclass
class TrackOptions:
    """Parameters of the tracking and fusion (defaults suit 640x480 sensors at 0.4-1 m)."""

    cell_mm: float = 1.0
    icp_points: int = 2000
    target_every: int = 4
    min_overlap: float = 0.5
    residual_factor: float = 1.6
    max_step_deg: float = 12.0
    max_step_mm: float = 30.0
    reinit_after: int = 4
    min_cos: float = 0.2


@dataclass
class FrameReport:
    """What happened to one frame."""

    name: str
    status: str  # reference | used | rejected | skipped
    reason: str | None = None
    rms_mm: float | None = None
    overlap: float | None = None
    azimuth_deg: float | None = None  # camera direction around the head axis (0 = the reference's front)
    pose: np.ndarray | None = None  # (4, 4) reference camera <- this frame's camera, mm

    def to_json(self) -> dict:
        d = {"frame": self.name, "status": self.status}
        if self.reason:
            d["reason"] = self.reason
        for k in ("rms_mm", "overlap", "azimuth_deg"):
            v = getattr(self, k)
            if v is not None:
                d[k] = round(float(v), 4)
        if self.pose is not None:
            d["pose_reference_from_frame"] = np.round(self.pose, 5).tolist()
        return d


@dataclass
class Reference:
    index: int
    landmarks_2d: np.ndarray  # (68, 2) px
    landmarks_3d: np.ndarray  # (68, 3) mm, reference camera (NaN without depth)
    frontal_deg: float
    tried: list[str] = field(default_factory=list)


def lift_landmarks(points2d: np.ndarray, depth_raw: np.ndarray, intr: Intrinsics, *, radius: int = 3) -> np.ndarray:
    """3D points (68, 3) mm of 2D landmarks: median valid depth in a small window (NaN where none)."""
    out = np.full((len(points2d), 3), np.nan)
    h, w = depth_raw.shape
    for k, (x, y) in enumerate(np.asarray(points2d, dtype=np.float64)):
        xi, yi = int(round(x)), int(round(y))
        win = depth_raw[max(yi - radius, 0):min(yi + radius + 1, h), max(xi - radius, 0):min(xi + radius + 1, w)]
        v = win[win > 0]
        if v.size == 0:
            continue
        z = float(np.median(v)) * intr.depth_scale * 1000.0
        out[k] = [(x - intr.cx) / intr.fx * z, (y - intr.cy) / intr.fy * z, z]
    return out


def frontal_angle(lm3d: np.ndarray) -> float:
    """How far (degrees) the face is turned from the camera: its yaw, plus a third of its pitch.

    Pitch counts less: the eye-mouth plane leans back on most faces, and a
    nod hides less of the face than a turn.
    """
    _, rot = head_axes(lm3d)
    centre = lm3d[list(OUTER_EYE_CORNERS + MOUTH_CORNERS)].mean(0)
    v = rot.T @ (-centre / np.linalg.norm(centre))  # direction to the camera, head frame
    yaw = np.rad2deg(np.arctan2(v[0], v[2]))
    pitch = np.rad2deg(np.arctan2(v[1], v[2]))
    return float(np.hypot(yaw, pitch / 3.0))


def detect(detector, source: FrameSource, i: int, depth: np.ndarray):
    """(landmarks 2D, 3D) of frame ``i`` or None when no usable face is found."""
    pts = detector.detect(source.color(i))
    if pts is None:
        return None
    pts = np.asarray(pts, dtype=np.float64)
    lm3d = lift_landmarks(pts, depth, source.intrinsics)
    key = list(OUTER_EYE_CORNERS + MOUTH_CORNERS)
    if np.isnan(lm3d[key]).any() or np.isnan(lm3d[list(RIGID_LANDMARKS)]).any(axis=1).mean() > 0.3:
        return None
    return pts, lm3d


def check_scale(source: FrameSource, i: int, lm3d: np.ndarray) -> None:
    """Raise InputError when the face's size says the depth scale is wrong."""
    eye = float(np.linalg.norm(lm3d[45] - lm3d[36]))
    lo, hi = EYE_DISTANCE_RANGE_MM
    if not lo <= eye <= hi:
        z = float(np.nanmedian(lm3d[:, 2])) / 1000.0
        where = source.path / "intrinsics.json" if source.layout in ("frames", "tum") and \
            (source.path / "intrinsics.json").is_file() else source.path
        raise InputError(where, f"depth_scale {source.intrinsics.depth_scale:g} m per unit puts the face of frame "
                         f"{source.names[i]} at {z:.3g} m with its eye corners {eye:.0f} mm apart (a face has "
                         f"~95 mm): the depth scale does not match the depth images (0.001 for millimetres)")


def find_reference(source: FrameSource, detector, depth_of, *, search: int = 30, good_deg: float = 15.0,
                   n_frames: int | None = None) -> Reference:
    """The most frontal of a few early frames with a detectable face.

    ``depth_of(i)`` returns frame ``i``'s raw depth.  Frames 0, 10, 20 ... up
    to ``search`` are tried first, then frames spread over the whole
    recording (its first ``n_frames``) if none of those shows a frontal face.

    Raises
    ------
    InputError
        No face in any frame tried, or a face whose size contradicts the depth scale.
    """
    n = len(source) if n_frames is None else min(n_frames, len(source))
    first = list(range(0, min(n, search + 1), 10))
    spread = [int(i) for i in np.linspace(0, n - 1, min(n, 8)).round() if int(i) not in first]
    tried, best = [], None
    for group in (first, spread):
        for i in group:
            tried.append(source.names[i])
            got = detect(detector, source, i, depth_of(i))
            if got is None:
                continue
            ang = frontal_angle(got[1])
            if best is None or ang < best.frontal_deg:
                best = Reference(i, got[0], got[1], ang)
            if ang < 0.5 * good_deg:
                break
        if best is not None and best.frontal_deg < good_deg:
            break
    if best is None:
        where = source.color_path(0).parent if source.layout in ("frames", "tum") else source.path
        raise InputError(where, f"no face found in any of the {len(tried)} colour frames tried "
                         f"({', '.join(tried[:6])}{', ...' if len(tried) > 6 else ''}): the user must face the "
                         "camera at the start of the capture, lit, within about 1 m")
    check_scale(source, best.index, best.landmarks_3d)
    best.tried = tried
    return best


class Tracker:
    """Registers and fuses frames into a :class:`HeadMap` (see the module docstring)."""

    def __init__(self, intr: Intrinsics, ref: Reference, ref_depth: np.ndarray, *,
                 options: TrackOptions | None = None):
        self.intr = intr
        self.opt = options or TrackOptions()
        lm = ref.landmarks_3d
        origin, rot = head_axes(lm)
        self.cyl = HeadCylinder.from_axes(origin, rot, cell_mm=self.opt.cell_mm)
        self.map = HeadMap(self.cyl)
        self.ref = ref
        self.g_ref = self.cyl.from_ref
        pts = ref.landmarks_2d
        x0, y0 = pts.min(0)
        x1, y1 = pts.max(0)
        bw, bh = x1 - x0, y1 - y0
        roi = (x0 - 0.9 * bw, y0 - 1.1 * bh, x1 + 0.9 * bw, y1 + 0.7 * bh)
        zf = float(np.nanmedian(lm[:, 2]))
        fp = frame_points(ref_depth, intr, roi, (zf - 200.0, zf + 260.0))
        q, _, keep = self._head(fp, self.g_ref)
        self.map.fuse_frame(fp, self.g_ref, min_cos=self.opt.min_cos)
        self.map.update_target()
        # sensor noise from the reference against its own smoothed map
        col, row, r = self.cyl.cell_coords(q)
        idx = np.clip(np.rint(row).astype(int), 0, self.cyl.height - 1) * self.cyl.width + \
            np.clip(np.rint(col).astype(int), 0, self.cyl.width - 1)
        ok = self.map.t_valid[idx]
        d = r[ok] - self.map.t_r[idx[ok]]
        self.noise_mm = float(1.4826 * np.median(np.abs(d - np.median(d)))) if ok.sum() > 100 else 1.5
        self.inlier_mm = float(np.clip(3.0 * self.noise_mm, 3.0, 8.0))
        self.rms_history: list[float] = []
        self.accepted_since_update = 0
        #: Seconds spent per stage of :meth:`track` (segmenting, ICP, fusing, target updates).
        self.stage_s = {"segment": 0.0, "register": 0.0, "fuse": 0.0, "target": 0.0}
        self.n_ref_points = int(keep.sum())
        #: Pixel stride of the frames after the reference (see :meth:`set_frames`).
        self.stride = 1

    def set_frames(self, n_frames: int) -> None:
        """Plan for ``n_frames`` frames: with many frames of a sensor that sees the head with several
        pixels per map cell, every other pixel (in x and y) is plenty, and 4x cheaper."""
        per_cell = self.samples_per_cell
        self.stride = 2 if n_frames >= 100 and per_cell > 1.2 else 1

    @property
    def samples_per_cell(self) -> float:
        """Depth samples one frame puts in a map cell it sees frontally (at the stride in use)."""
        footprint = float(np.nanmedian(self.ref.landmarks_3d[:, 2])) / self.intr.fx  # mm per pixel on the face
        return (self.opt.cell_mm / footprint) ** 2 / getattr(self, "stride", 1) ** 2

    # --------------------------------------------------------------- helpers
    def _head(self, fp: FramePoints, g: np.ndarray, margin_mm: float = 0.0):
        """Cylinder-frame points, fusion weights and mask of the head points of a frame at pose ``g``."""
        q = transform_points(g, fp.points)
        r = np.hypot(q[:, 0], q[:, 2])
        c = self.cyl
        h_top, h_bot = c.h_max, c.h_max - c.height * c.d_h
        keep = (q[:, 1] < h_top + margin_mm) & (q[:, 1] > h_bot - margin_mm) & (r > R_MIN_MM) & \
            (r < R_MAX_MM + margin_mm) & (fp.cos > self.opt.min_cos)
        z = fp.points[keep, 2]
        w = fp.cos[keep] ** 2 * (600.0 / z) ** 4
        return q[keep], w, keep

    def predict_roi(self, g: np.ndarray) -> tuple[tuple[float, float, float, float], tuple[float, float]]:
        pts = transform_points(np.linalg.inv(g), self.map.sample_target())
        xy = self.intr.project(pts)
        (x0, y0), (x1, y1) = xy.min(0), xy.max(0)
        m = 0.25 * max(x1 - x0, y1 - y0) + 10
        return (x0 - m, y0 - m, x1 + m, y1 + m), (float(pts[:, 2].min()) - 80.0, float(pts[:, 2].max()) + 80.0)

    def _azimuth(self, g: np.ndarray) -> float:
        c = g[:3, 3]
        return float(np.rad2deg(np.arctan2(c[0], c[2])))

    # --------------------------------------------------------------- one frame
    def track(self, name: str, depth_raw: np.ndarray, g_pred: np.ndarray, g_last: np.ndarray | None, gap: int,
              *, relocalised: bool = False) -> tuple[FrameReport, np.ndarray | None]:
        """Register one frame from a predicted pose; fuse it when it passes the tests.

        Returns the report and the frame's pose (cylinder <- camera) when accepted.
        """
        t0 = time.perf_counter()
        roi, zr = self.predict_roi(g_pred)
        fp = frame_points(depth_raw, self.intr, roi, zr, stride=self.stride)
        step = max(1, len(fp.points) // (2 * self.opt.icp_points))
        sub = FramePoints(fp.points[::step], fp.cos[::step], fp.pixels[::step])
        _, _, keep = self._head(sub, g_pred, margin_mm=40.0)
        src = sub.points[keep]
        if len(src) < 200:
            return FrameReport(name, "rejected", "too few head points in the depth image"), None
        src = src[:: max(1, len(src) // self.opt.icp_points)]
        t1 = time.perf_counter()
        g, st = self.map.register(src, g_pred, inlier_mm=self.inlier_mm,
                                  search=4.0 if (relocalised or gap > 1) else 2.0)
        t2 = time.perf_counter()
        self.stage_s["segment"] += t1 - t0
        self.stage_s["register"] += t2 - t1
        rep = FrameReport(name, "rejected", None, st.rms_mm, st.overlap, self._azimuth(g),
                          np.linalg.inv(self.g_ref) @ g)
        typical = float(np.median(self.rms_history[-30:])) if len(self.rms_history) >= 3 else \
            max(self.noise_mm, 1.0)
        if st.overlap < self.opt.min_overlap:
            rep.reason = f"overlap {st.overlap:.0%} < {self.opt.min_overlap:.0%} after registration"
        elif st.rms_mm > self.opt.residual_factor * typical + 0.2:
            rep.reason = f"residual {st.rms_mm:.2f} mm > {self.opt.residual_factor * typical + 0.2:.2f} mm"
        elif g_last is not None and not relocalised:
            # head motion between the two frames: rotation, and displacement of the head centre
            d = np.linalg.inv(g_last) @ g
            ang = rotation_angle_deg(d[:3, :3])
            tr = float(np.linalg.norm(np.linalg.inv(g)[:3, 3] - np.linalg.inv(g_last)[:3, 3]))
            k = min(gap, 10)
            if ang > self.opt.max_step_deg * k or tr > self.opt.max_step_mm * k:
                rep.reason = f"jump of {ang:.1f} deg / {tr:.0f} mm from the last fused frame"
        if rep.reason is not None:
            return rep, None
        self.map.fuse_frame(fp, g, min_cos=self.opt.min_cos)
        t3 = time.perf_counter()
        self.rms_history.append(st.rms_mm)
        self.accepted_since_update += 1
        if self.accepted_since_update >= self.opt.target_every:
            self.map.update_target()
            self.accepted_since_update = 0
        self.stage_s["fuse"] += t3 - t2
        self.stage_s["target"] += time.perf_counter() - t3
        rep.status = "used"
        return rep, g

    def relocalise(self, lm3d: np.ndarray) -> np.ndarray:
        """Initial cylinder <- camera pose from a frame's 3D landmarks (Kabsch against the reference's)."""
        idx = [k for k in RIGID_LANDMARKS if np.isfinite(lm3d[k]).all() and np.isfinite(self.ref.landmarks_3d[k]).all()]
        t = rigid_from_points(lm3d[idx], self.ref.landmarks_3d[idx])
        return self.g_ref @ t
