"""Live, guided capture (``scanrig capture --realsense``) and the online fusion behind it.

:class:`LiveFusion` takes frames as a camera delivers them: until it has a
reference it looks for a frontal face (landmarks on the newest frame; frames
that arrive meanwhile are dropped), then registers and fuses every frame in
a few milliseconds, keeping the colour of a few turned views for the
texture.  It reports the number of good frames and how full the map is, and
says it is done when the user has turned both ways and the map stops
growing (the paper: about 15 seconds per pose), or at a time limit.

:func:`capture_live` prompts for each expression in turn and writes one scan
per expression.  The camera is anything with ``intrinsics`` and a
``frames()`` iterator of ``(color RGB uint8, depth uint16)``;
:class:`scanrig.capture_realsense.RealSenseCamera` is the Intel RealSense one.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ..core import ScanrigError
from ..landmarks import DlibDetector
from .mesh import grid_mesh
from .realsense import RealSenseCamera
from .session import CaptureOptions, CaptureResult, choose_keyframes, finish_map, write_capture
from .source import ArrayFrames, Intrinsics
from .texture import Keyframe, bake_keyframe_texture
from .track import FrameReport, Reference, Tracker, check_scale, detect, frontal_angle

#: Map region whose filling measures progress: angle (degrees) and height (mm) around the eyes.
COVERAGE_THETA_DEG = 80.0
COVERAGE_H_MM = (-110.0, 70.0)


class LiveFusion:
    """Online reference search, tracking and fusion of one expression (see the module docstring)."""

    def __init__(self, intrinsics: Intrinsics, *, detector=None, options: CaptureOptions | None = None,
                 min_frames: int = 90, max_seconds: float = 20.0, side_deg: float = 15.0, fps: float = 30.0):
        if detector is None:

            detector = DlibDetector()
        self.intr = intrinsics
        self.detector = detector
        self.opt = options or CaptureOptions()
        self.min_frames, self.max_frames, self.side_deg = min_frames, int(max_seconds * fps), side_deg
        self.tracker: Tracker | None = None
        self.reports: list[FrameReport] = []
        self.poses: dict[int, np.ndarray] = {}
        self.colors: dict[int, np.ndarray] = {}
        self.g_last = self.g_prev = None
        self.last_i = self.prev_i = None
        self.n_seen = 0
        self.coverage_history: list[float] = []
        self.ref_index: int | None = None
        self.process_s = 0.0
        self.fails = 0
        self._zone: np.ndarray | None = None
        self._min: float | None = None

    @property
    def good_frames(self) -> int:
        return sum(r.status in ("reference", "used") for r in self.reports)

    def coverage(self) -> float:
        if self.tracker is None:
            return 0.0
        if self._zone is None:
            cyl = self.tracker.cyl
            theta, h = cyl.grid()
            zone = (np.abs(theta) < np.deg2rad(COVERAGE_THETA_DEG)) & (h > COVERAGE_H_MM[0]) & \
                (h < COVERAGE_H_MM[1])
            self._zone = np.flatnonzero(zone.ravel())
        if self._min is None:
            self._min = self.opt.min_views * min(self.tracker.samples_per_cell, 1.0)
        return float((self.tracker.map.count[self._zone] >= self._min).mean())

    def add(self, color: np.ndarray, depth: np.ndarray) -> dict:
        """Process one frame; returns ``{"state", "good_frames", "coverage", "done"}``."""
        t = time.perf_counter()
        i = self.n_seen
        self.n_seen += 1
        name = f"{i:06d}"
        src = ArrayFrames("live", self.intr, [color], [depth])
        if self.tracker is None:
            got = detect(self.detector, src, 0, depth)
            if got is not None and frontal_angle(got[1]) < 15.0:
                check_scale(src, 0, got[1])
                self.tracker = Tracker(self.intr, Reference(i, got[0], got[1], frontal_angle(got[1])), depth,
                                       options=self.opt)
                self.ref_index = i
                self.reports.append(FrameReport(name, "reference", None, None, 1.0, 0.0, np.eye(4)))
                self.poses[i] = self.tracker.g_ref
                self.colors[i] = color
                self.g_last, self.last_i = self.tracker.g_ref, i
            else:
                self.reports.append(FrameReport(name, "skipped", "waiting for a frontal face"))
        else:
            gap = i - self.last_i
            g_pred = self.g_last
            if self.g_prev is not None and self.last_i - self.prev_i == 1 and gap == 1:
                g_pred = self.g_last @ np.linalg.inv(self.g_prev) @ self.g_last
            rep, g = self.tracker.track(name, depth, g_pred, self.g_last, gap)
            self.fails = 0 if g is not None else self.fails + 1
            if g is None and self.fails >= self.opt.reinit_after and self.fails % 3 == 0:
                got = detect(self.detector, src, 0, depth)  # lost: re-initialise from landmarks
                if got is not None:
                    rep2, g = self.tracker.track(name, depth, self.tracker.relocalise(got[1]), self.g_last, gap,
                                                 relocalised=True)
                    if g is not None:
                        rep, rep.reason, self.fails = rep2, "re-initialised from landmarks", 0
            self.reports.append(rep)
            if g is not None:
                self.g_prev, self.prev_i, self.g_last, self.last_i = self.g_last, self.last_i, g, i
                self.poses[i] = g
                self._keep_color(i, color, rep.azimuth_deg)
        self.process_s += time.perf_counter() - t
        cov = self.coverage()
        self.coverage_history.append(cov)
        return {"state": "searching" if self.tracker is None else "tracking", "good_frames": self.good_frames,
                "coverage": cov, "done": self.done()}

    def _keep_color(self, i: int, color: np.ndarray, az: float | None) -> None:
        """Keep the colour of at most one frame per 5-degree azimuth bin (the most recent)."""
        if az is None:
            return
        b = int(np.floor(az / 5.0))
        for j in list(self.colors):
            if j != self.ref_index and self.reports[j].azimuth_deg is not None and \
                    int(np.floor(self.reports[j].azimuth_deg / 5.0)) == b:
                del self.colors[j]
        self.colors[i] = color

    def done(self) -> bool:
        if self.n_seen >= self.max_frames:
            return True
        if self.tracker is None or self.good_frames < self.min_frames:
            return False
        az = [r.azimuth_deg for r in self.reports if r.status == "used" and r.azimuth_deg is not None]
        both = bool(az) and max(az) > self.side_deg and min(az) < -self.side_deg
        hist = self.coverage_history
        settled = len(hist) > 60 and hist[-1] - hist[-61] < 0.005
        return both and settled

    def result(self, name: str) -> CaptureResult:
        if self.tracker is None:
            raise ScanrigError(f"{name}: no frontal face was seen, nothing was captured (face the camera, lit, "
                               "within about 1 m)")
        t = time.perf_counter()
        tr = self.tracker
        r_map, region, holes, coverage = finish_map(tr, self.opt)
        verts_cyl, faces, cells = grid_mesh(region, tr.cyl.positions(r_map))
        row, col = np.divmod(cells, tr.cyl.width)
        uv = np.stack([(col + 0.5) / tr.cyl.width, 1.0 - (row + 0.5) / tr.cyl.height], 1).astype(np.float32)
        reports = {k: r for k, r in enumerate(self.reports)}
        avail = {k: g for k, g in self.poses.items() if k in self.colors}
        kf = choose_keyframes(self.ref_index, avail, reports, self.opt.keyframes)
        keyframes = [Keyframe(self.reports[k].name, self.colors[k], self.poses[k], k == self.ref_index) for k in kf]
        texture, tstats = bake_keyframe_texture(tr.cyl, self.intr, r_map, region, verts_cyl, faces, keyframes,
                                       scale=self.opt.texture_scale)
        timings = {"processing_s": self.process_s, "per_frame_ms": 1000 * self.process_s / max(self.n_seen, 1),
                   "finish_s": time.perf_counter() - t}
        return CaptureResult(name=name, source="live", vertices=tr.cyl.to_ref(verts_cyl), faces=faces, uv=uv,
                             texture=texture, reference_frame=self.reports[self.ref_index].name,
                             frames=self.reports, cylinder=tr.cyl, landmarks_2d=tr.ref.landmarks_2d,
                             landmarks_3d=tr.ref.landmarks_3d, timings=timings, texture_stats=tstats,
                             coverage={**coverage, "live_coverage": round(self.coverage(), 4)}, noise_mm=tr.noise_mm)


def capture_live(out_dir: str | Path, expressions: Sequence[str] = ("neutral",), *, camera=None, detector=None,
                 options: CaptureOptions | None = None, prompt: Callable[[str], None] | None = None,
                 status: Callable[[str, dict], None] | None = None,
                 max_seconds: float = 20.0) -> dict[str, CaptureResult]:
    """``scanrig capture --realsense [--expressions a,b] -o SCANS_DIR``: guided live capture.

    For each expression: ``prompt(message)`` (default: wait for Enter), then
    frames are fused until :meth:`LiveFusion.done`, ``status(expression,
    info)`` reporting progress on every frame; the scan is written to
    ``out_dir/<expression>.obj``.

    Raises
    ------
    ScanrigError
        pyrealsense2 missing or no camera attached (when ``camera`` is None).
    """
    own = camera is None
    if own:

        camera = RealSenseCamera()
    if prompt is None:
        def prompt(msg):
            input(msg + "  [Enter] ")
    if detector is None:

        detector = DlibDetector()
    results = {}
    try:
        frames = camera.frames()
        for name in expressions:
            prompt(f"Expression '{name}': hold it, look at the camera, then slowly turn your head left and right")
            live = LiveFusion(camera.intrinsics, detector=detector, options=options, max_seconds=max_seconds)
            for color, depth in frames:
                info = live.add(color, depth)
                if status is not None:
                    status(name, info)
                if info["done"]:
                    break
            res = live.result(name)
            results[name] = write_capture(res, Path(out_dir) / f"{name}.obj")
    finally:
        if own:
            camera.close()
    return results
