"""``scanrig capture``: RGB-D frames of one held expression to a textured face scan (method paper, section 3).

After Hernandez et al.'s cylindrical-map face reconstruction, as the paper
uses it: the user sits in front of one consumer RGB-D sensor, holds an
expression and turns the head a little.

1. The face is found (68 landmarks) on a few early colour frames and the most
   frontal one becomes the reference (:func:`scanrig.capture_track.find_reference`).
2. The reference's depth is back-projected, segmented (depth band and the
   head cylinder's volume) and unwrapped onto a cylindrical map around the
   head's vertical axis (:mod:`scanrig.capture_fusion`).
3. Every other frame is registered to the map (ICP from the previous pose),
   rejected when it does not align (overlap, residual and jump tests, each
   reported), unwrapped and accumulated with weights by view angle and depth.
4. The map is filtered (confidence-weighted bilateral), small holes filled,
   neighbouring cells triangulated, and the mesh textured from the reference
   view and a few turned views, blended without seams
   (:mod:`scanrig.capture_texture`).
5. The scan is written as OBJ + MTL + PNG in the reference colour camera's
   frame (OpenCV: x right, y down, z forward), millimetres, with
   ``<name>.capture.json`` beside it (reference frame, frames used and
   rejected with reasons, residuals, timings).

Nothing is written until a scan is complete; in a session, nothing is written
until every expression is.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core import InputError, write_text
from ..landmarks import DlibDetector
from ..scans import write_textured_obj
from .frames import RECORDING_SUFFIXES, open_frames
from .fusion import HeadCylinder
from .mesh import bilateral, clean_region, fill_holes, grid_mesh
from .source import FrameSource
from .texture import Keyframe, bake_keyframe_texture
from .track import FrameReport, Tracker, TrackOptions, detect, find_reference

ProgressCallback = Callable[[str, int, int], None]


@dataclass
class CaptureOptions(TrackOptions):
    """Capture parameters (tracking ones from :class:`TrackOptions`)."""

    frame_step: int = 1  # fuse every k-th frame (the others are reported as skipped)
    max_frames: int | None = None  # stop after this many frames of the recording (None: all)
    reference_search: int = 30  # frames from the start searched for the reference
    keyframes: int = 5  # colour views blended into the texture (reference included)
    texture_scale: int = 2  # texels per map cell
    min_views: float = 2.0  # a map cell is part of the scan once it has the samples of this many frontal views
    bilateral_mm: float = 1.5
    bilateral_cells: float = 1.2
    max_hole_cells: int = 400
    workers: int = 2  # frame-decoding threads


@dataclass
class CaptureResult:
    """A captured scan and how it was made.

    ``vertices`` are in the reference colour camera's frame (OpenCV), mm.
    """

    name: str
    source: str
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    texture: np.ndarray
    reference_frame: str
    frames: list[FrameReport]
    cylinder: HeadCylinder
    landmarks_2d: np.ndarray
    landmarks_3d: np.ndarray
    timings: dict
    texture_stats: dict
    notes: list[str] = field(default_factory=list)
    coverage: dict = field(default_factory=dict)
    noise_mm: float = 0.0
    obj_path: Path | None = None
    json_path: Path | None = None

    @property
    def used(self) -> list[str]:
        return [f.name for f in self.frames if f.status in ("reference", "used")]

    @property
    def rejected(self) -> list[FrameReport]:
        return [f for f in self.frames if f.status == "rejected"]

    def to_json(self) -> dict:
        rms = [f.rms_mm for f in self.frames if f.status == "used" and f.rms_mm is not None]
        return {
            "scan": self.obj_path.name if self.obj_path else f"{self.name}.obj",
            "source": self.source,
            "frame": "reference colour camera, OpenCV axes (x right, y down, z forward), millimetres",
            "reference_frame": self.reference_frame,
            "frames_used": self.used,
            "frames_rejected": [{"frame": f.name, "reason": f.reason,
                                 **({"rms_mm": round(f.rms_mm, 4)} if f.rms_mm is not None else {}),
                                 **({"overlap": round(f.overlap, 4)} if f.overlap is not None else {})}
                                for f in self.rejected],
            "frames_skipped": [f.name for f in self.frames if f.status == "skipped"],
            "residual_mm": {"median": round(float(np.median(rms)), 4) if rms else None,
                            "max": round(float(np.max(rms)), 4) if rms else None,
                            "sensor_noise_estimate": round(self.noise_mm, 4)},
            "coverage": self.coverage,
            "texture": self.texture_stats,
            "mesh": {"vertices": int(len(self.vertices)), "faces": int(len(self.faces))},
            "cylinder": {"origin_mm": np.round(self.cylinder.origin, 4).tolist(),
                         "axes_columns_xyz": np.round(self.cylinder.rotation, 6).tolist(),
                         "map_size": [self.cylinder.width, self.cylinder.height],
                         "cell_mm": self.cylinder.d_h},
            "landmarks_reference_px": np.round(self.landmarks_2d, 2).tolist(),
            "timing_s": {k: round(v, 4) for k, v in self.timings.items()},
            "notes": self.notes,
            "per_frame": [f.to_json() for f in self.frames],
        }


class _Prefetch:
    """Decodes depth frames ahead of the tracker in worker threads (OpenCV releases the GIL)."""

    def __init__(self, source: FrameSource, order: Sequence[int], workers: int, ahead: int = 24):
        self.source, self.order, self.ahead = source, list(order), ahead
        self.pool = ThreadPoolExecutor(max_workers=max(1, workers))
        self.futures: dict[int, object] = {}
        self.pos = 0
        self._fill()

    def _fill(self):
        while len(self.futures) < self.ahead and self.pos < len(self.order):
            i = self.order[self.pos]
            if i not in self.futures:
                self.futures[i] = self.pool.submit(self.source.depth, i)
            self.pos += 1

    def get(self, i: int) -> np.ndarray:
        fut = self.futures.pop(i, None)
        out = fut.result() if fut is not None else self.source.depth(i)
        self._fill()
        return out

    def close(self):
        self.pool.shutdown(wait=True, cancel_futures=True)


def capture(source: FrameSource, *, name: str = "scan", options: CaptureOptions | None = None, detector=None,
            progress: ProgressCallback | None = None) -> CaptureResult:
    """Fuse a recording into a textured scan (in memory; see :func:`write_capture`).

    Raises
    ------
    InputError
        Naming the file: a frame that cannot be decoded, no face in any frame
        tried, a depth scale that contradicts the face's size, too few usable frames.
    """
    opt = options or CaptureOptions()
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    if detector is None:

        detector = DlibDetector()
    n = len(source) if opt.max_frames is None else min(len(source), opt.max_frames)
    cache: dict[int, np.ndarray] = {}

    def depth_of(i):
        if i not in cache:
            cache[i] = source.depth(i)
        return cache[i]

    ref = find_reference(source, detector, depth_of, search=min(opt.reference_search, n - 1), n_frames=n)
    timings["reference_s"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    tracker = Tracker(source.intrinsics, ref, depth_of(ref.index), options=opt)
    reports: dict[int, FrameReport] = {ref.index: FrameReport(source.names[ref.index], "reference", None, None, 1.0,
                                                             0.0, np.eye(4))}
    poses: dict[int, np.ndarray] = {ref.index: tracker.g_ref}
    step = max(1, int(opt.frame_step))
    forward = list(range(ref.index + step, n, step))
    backward = list(range(ref.index - step, -1, -step))
    in_order = set(forward) | set(backward)
    for i in range(len(source)):
        if i not in reports and i not in in_order:
            reports[i] = FrameReport(source.names[i], "skipped", f"frame_step {step}" if i < n else "max_frames")
    tracker.set_frames(len(forward) + len(backward))
    pre = _Prefetch(source, forward + backward, opt.workers)
    done = 0
    total = len(forward) + len(backward)
    try:
        for order in (forward, backward):
            g_last, g_prev, last_i, prev_i, fails = tracker.g_ref, None, ref.index, None, 0
            for i in order:
                depth = cache.pop(i) if i in cache else pre.get(i)
                gap = abs(i - last_i) // step
                g_pred = g_last
                if g_prev is not None and abs(last_i - prev_i) == step and gap == 1:
                    g_pred = g_last @ np.linalg.inv(g_prev) @ g_last
                rep, g = tracker.track(source.names[i], depth, g_pred, g_last, gap)
                lost = fails + 1 - opt.reinit_after
                if g is None and lost >= 0 and lost % 3 == 0:  # lost: re-initialise from landmarks
                    got = detect(detector, source, i, depth)
                    if got is not None:
                        rep2, g = tracker.track(source.names[i], depth, tracker.relocalise(got[1]), g_last, gap,
                                                relocalised=True)
                        rep = rep2 if g is not None else rep
                        if g is not None:
                            rep.reason = "re-initialised from landmarks"
                reports[i] = rep
                if g is not None:
                    g_prev, prev_i, g_last, last_i, fails = g_last, last_i, g, i, 0
                    poses[i] = g
                else:
                    fails += 1
                done += 1
                if progress is not None and (done % 10 == 0 or done == total):
                    progress(f"{name}: {sum(r.status == 'used' for r in reports.values()) + 1} frames fused",
                             done, total)
    finally:
        pre.close()
    timings["tracking_s"] = time.perf_counter() - t1
    for k, v in tracker.stage_s.items():
        timings[f"tracking_{k}_s"] = v
    frames = [reports[i] for i in sorted(reports)]
    n_used = sum(f.status in ("reference", "used") for f in frames)
    if n_used < 1:
        raise InputError(source.path, "no frame could be registered")
    t2 = time.perf_counter()
    cyl = tracker.cyl
    r_map, region, holes, coverage = finish_map(tracker, opt)
    q = cyl.positions(r_map)
    verts_cyl, faces, cells = grid_mesh(region, q)
    if len(faces) < 100:
        raise InputError(source.path, f"the fused scan is nearly empty ({len(faces)} triangles): the head was "
                         "not seen well enough")
    verts = cyl.to_ref(verts_cyl)
    row, col = np.divmod(cells, cyl.width)
    uv = np.stack([(col + 0.5) / cyl.width, 1.0 - (row + 0.5) / cyl.height], 1).astype(np.float32)
    timings["mesh_s"] = time.perf_counter() - t2
    t3 = time.perf_counter()
    kf_idx = choose_keyframes(ref.index, poses, reports, opt.keyframes)
    with ThreadPoolExecutor(max_workers=max(1, opt.workers)) as pool:
        colors = list(pool.map(source.color, kf_idx))
    keyframes = [Keyframe(source.names[i], c, poses[i], reference=(i == ref.index)) for i, c in zip(kf_idx, colors)]
    texture, tstats = bake_keyframe_texture(cyl, source.intrinsics, r_map, region, verts_cyl, faces, keyframes,
                                   scale=opt.texture_scale)
    timings["texture_s"] = time.perf_counter() - t3
    timings["total_s"] = time.perf_counter() - t0
    notes = list(source.notes)
    if step > 1:
        notes.append(f"every {step}th frame fused (frame_step)")
    return CaptureResult(name=name, source=str(source.path), vertices=verts, faces=faces, uv=uv, texture=texture,
                         reference_frame=source.names[ref.index], frames=frames, cylinder=cyl,
                         landmarks_2d=ref.landmarks_2d, landmarks_3d=ref.landmarks_3d, timings=timings,
                         texture_stats=tstats, notes=notes, coverage=coverage, noise_mm=tracker.noise_mm)


def finish_map(tracker: Tracker, opt: CaptureOptions):
    """Final radius map: confident cells, largest region, bilateral filter, small holes filled."""
    hm = tracker.map
    cyl = tracker.cyl
    r, wsum = hm.mean_radius()
    count = hm.count.reshape(cyl.height, cyl.width)
    pos = wsum[wsum > 0]
    n_fused = 1 + len(tracker.rms_history)
    ok = (count >= (min_samples(tracker, opt) if n_fused > 1 else 0.05)) & \
        (wsum > 0.02 * (np.percentile(pos, 90) if len(pos) else 1.0))
    region, holes = clean_region(ok, max_hole_cells=opt.max_hole_cells)
    known = region & ok
    conf = np.where(known, wsum / max(float(np.percentile(wsum[known], 90)) if known.any() else 1.0, 1e-12), 0)
    rf = bilateral(r, np.clip(conf, 1e-3, 1.0), known, sigma_cells=opt.bilateral_cells, sigma_mm=opt.bilateral_mm)
    rf = fill_holes(rf, known, holes)
    theta, _ = cyl.grid()
    cols = np.flatnonzero(region.any(0))
    coverage = {
        "cells": int(region.sum()),
        "holes_filled_cells": int(holes.sum()),
        "angle_range_deg": [round(float(np.rad2deg(theta[0, cols[0]])), 1),
                            round(float(np.rad2deg(theta[0, cols[-1]])), 1)] if len(cols) else None,
        "median_samples_per_cell": float(np.median(count[known])) if known.any() else 0.0,
    }
    return rf, region, holes, coverage


def min_samples(tracker: Tracker, opt: CaptureOptions) -> float:
    """Samples a map cell needs: ``min_views`` frontal views' worth (at most 2, at least 0.3 per fused frame)."""
    n_fused = 1 + len(tracker.rms_history)
    return min(opt.min_views * min(tracker.samples_per_cell, 1.0), 2.0, 0.3 * n_fused)


def choose_keyframes(ref_index: int, poses: dict[int, np.ndarray], reports: dict[int, FrameReport],
                     k: int) -> list[int]:
    """The reference and up to ``k - 1`` fused frames spread over the camera azimuths (most extreme first)."""
    az = {i: reports[i].azimuth_deg for i in poses if i != ref_index and reports[i].azimuth_deg is not None}
    chosen = [ref_index]
    if not az or k <= 1:
        return chosen
    vals = np.array(list(az.values()))
    lo, hi = float(vals.min()), float(vals.max())
    targets = [hi, lo, 0.5 * hi, 0.5 * lo, 0.75 * hi, 0.75 * lo, 0.25 * hi, 0.25 * lo][: k - 1]
    picked_az = [0.0]
    for tgt in targets:
        i = min(az, key=lambda j: abs(az[j] - tgt))
        if i in chosen or min(abs(az[i] - a) for a in picked_az) < 6.0:
            continue
        chosen.append(i)
        picked_az.append(az[i])
    return chosen


def write_capture(result: CaptureResult, out_obj: str | Path) -> CaptureResult:
    """Write OBJ + MTL + PNG and ``<name>.capture.json`` (each file atomically)."""

    out_obj = Path(out_obj)
    t = time.perf_counter()
    write_textured_obj(out_obj, result.vertices, result.faces, result.uv, result.texture)
    result.timings["write_s"] = time.perf_counter() - t
    result.obj_path = out_obj
    result.json_path = out_obj.with_name(f"{out_obj.stem}.capture.json")
    write_text(result.json_path, json.dumps(result.to_json(), indent=1) + "\n")
    return result


def capture_frames(frames_dir: str | Path, out_obj: str | Path, *, options: CaptureOptions | None = None,
                   detector=None, progress: ProgressCallback | None = None) -> CaptureResult:
    """``scanrig capture FRAMES -o SCANS_DIR/<expression>.obj``: one recording to one scan.

    ``frames_dir`` is a frames folder, a TUM RGB-D folder or a RealSense
    ``.bag``; the scan is named after ``out_obj``'s stem.

    Raises
    ------
    InputError
        Naming the file at fault; nothing is written.
    """
    out_obj = Path(out_obj)
    if out_obj.suffix.lower() != ".obj":
        raise InputError(out_obj, "the output scan must be an .obj file")
    source = open_frames(frames_dir)
    result = capture(source, name=out_obj.stem, options=options, detector=detector, progress=progress)
    return write_capture(result, out_obj)


def find_recordings(session_dir: str | Path) -> dict[str, Path]:
    """Expression name -> recording (sub-folder or ``.bag``) of a session folder."""
    session_dir = Path(session_dir)
    if not session_dir.is_dir():
        raise InputError(session_dir, "session folder not found")
    found = {}
    for p in sorted(session_dir.iterdir()):
        if p.is_dir() and ((p / "color").is_dir() or (p / "rgb.txt").is_file() or (p / "intrinsics.json").is_file()):
            found[p.name] = p
        elif p.is_file() and p.suffix.lower() in RECORDING_SUFFIXES:
            found[p.stem] = p
    if not found:
        raise InputError(session_dir, "holds no recordings (one frames folder per expression, named after it: "
                         "neutral/, smile/, ...)")
    return found


def capture_session(session_dir: str | Path, out_dir: str | Path, *, expressions: Sequence[str] | None = None,
                    options: CaptureOptions | None = None, detector=None,
                    progress: ProgressCallback | None = None) -> dict[str, CaptureResult]:
    """``scanrig capture --session SESSION_DIR -o SCANS_DIR``: every expression of a session.

    All recordings are opened and checked first, then captured; the scans are
    written only when every expression succeeded, so a bad input leaves
    ``out_dir`` untouched.
    """
    recordings = find_recordings(session_dir)
    if expressions is not None:
        missing = [e for e in expressions if e not in recordings]
        if missing:
            raise InputError(Path(session_dir) / missing[0], f"no recording for expression {missing[0]!r} "
                             f"(found: {', '.join(recordings)})")
        recordings = {e: recordings[e] for e in expressions}
    sources = {name: open_frames(path) for name, path in recordings.items()}
    if detector is None:

        detector = DlibDetector()
    results = {}
    for k, (name, src) in enumerate(sources.items()):
        if progress is not None:
            progress(f"capturing {name}", k, len(sources))
        results[name] = capture(src, name=name, options=options, detector=detector)
    out_dir = Path(out_dir)
    for name, res in results.items():
        write_capture(res, out_dir / f"{name}.obj")
    if progress is not None:
        progress("done", len(sources), len(sources))
    return results

