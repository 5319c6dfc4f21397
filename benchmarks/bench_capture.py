"""Benchmark of ``scanrig capture``: time for a 300-frame expression at 640x480, and the live frame rate.

Records (once, cached in ``--frames-dir``) the built-in subject's neutral
with the virtual sensor, then:

* runs ``capture_frames`` on it ``--runs`` times in one process and prints
  each run's wall time and phases (the first run includes loading dlib's
  models and numba's cached kernels, the later ones are what a session of
  expressions pays per expression);
* replays the frames from memory through :class:`scanrig.capture_live.LiveFusion`
  (what the live mode runs per camera frame) and prints the per-frame time
  and the frame rate it sustains;
* prints the accuracy of the fused scan against the true surface.

Usage::

    .venv/bin/python benchmarks/bench_capture.py [--sensor kinect1] [--frames 300] [--runs 3]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sensor", default="kinect1", choices=["kinect1", "realsense", "structure"])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--workers", type=int, default=None, help="frame-decoding threads (default: the capture's)")
    ap.add_argument("--frames-dir", type=Path, default=Path(tempfile.gettempdir()) / "scanrig-bench-capture")
    args = ap.parse_args()

    import numpy as np

    from scanrig.capture import CaptureOptions, LiveFusion, capture, capture_frames, open_frames
    from scanrig.landmarks import DlibDetector
    from scanrig.synth import builtin, sensor, sensor_score

    # the cache is keyed by the virtual sensor's source, so a changed noise model re-records
    key = hashlib.sha1(Path(sensor.__file__).read_bytes()).hexdigest()[:8]
    frames = args.frames_dir / f"{args.sensor}-{args.frames}-{key}"
    if not (frames / "groundtruth.json").is_file():
        t = time.perf_counter()
        sensor.render_frames(builtin.builtin_subject(), "neutral", frames, sensor=args.sensor, n_frames=args.frames,
                             seed=1, wrong_pose_frames=(args.frames // 3,))
        print(f"recorded {args.frames} frames ({args.sensor}) in {time.perf_counter() - t:.1f} s -> {frames}")
    truth = sensor.load_truth(frames)
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} (other processes slow this "
          "down)")
    opt = CaptureOptions() if args.workers is None else CaptureOptions(workers=args.workers)
    det = DlibDetector()
    with tempfile.TemporaryDirectory() as out:
        for k in range(args.runs):
            t, c = time.perf_counter(), time.process_time()
            res = capture_frames(frames, Path(out) / "neutral.obj", detector=det, options=opt)
            wall, cpu = time.perf_counter() - t, time.process_time() - c
            phases = ", ".join(f"{a[:-2]} {b:.2f}" for a, b in res.timings.items() if a != "total_s")
            print(f"run {k + 1}: {wall:.2f} s wall ({cpu:.2f} s CPU) for {len(res.frames)} frames "
                  f"({len(res.used)} fused, {len(res.rejected)} rejected) [{phases}]")
    err = sensor_score.surface_error(res.vertices, truth, truth.frame_names.index(res.reference_frame))
    print(f"accuracy: {err['rms_mm']:.3f} mm RMS over the face skin, {err['aligned_rms_mm']:.3f} mm after rigid "
          f"alignment ({err['n']} vertices, coverage {err['coverage']:.1%}); rejected "
          f"{[f.name for f in res.rejected]}, truly wrong {[truth.frame_names[i] for i in np.flatnonzero(truth.wrong)]}"
          )
    single = capture(open_frames(frames), name="single", detector=det, options=CaptureOptions(max_frames=1))
    e1 = sensor_score.surface_error(single.vertices, truth, truth.frame_names.index(single.reference_frame))
    print(f"single frame (the reference alone): {e1['rms_mm']:.3f} mm RMS, {e1['aligned_rms_mm']:.3f} mm aligned, "
          f"coverage {e1['coverage']:.1%}")

    # live: per-frame processing of in-memory frames
    src = open_frames(frames)
    colors = [src.color(i) for i in range(len(src))]
    depths = [src.depth(i) for i in range(len(src))]
    live = LiveFusion(src.intrinsics, detector=det, options=opt, max_seconds=1e9)
    times = []
    for c, d in zip(colors, depths):
        t = time.perf_counter()
        live.add(c, d)
        times.append(time.perf_counter() - t)
    times = np.array(times) * 1000
    track = times[1:] if live.ref_index == 0 else times
    t = time.perf_counter()
    res_live = live.result("neutral")
    fin = time.perf_counter() - t
    print(f"live: {np.median(track):.1f} ms median / {np.percentile(track, 95):.1f} ms p95 per frame "
          f"(reference search {times[0]:.0f} ms) -> sustains {1000 / np.percentile(track, 95):.0f} fps; "
          f"finishing the scan {fin:.2f} s; {live.good_frames} good frames, coverage {live.coverage():.0%}")
    err = sensor_score.surface_error(res_live.vertices, truth, truth.frame_names.index(src.names[live.ref_index]))
    print(f"live accuracy: {err['rms_mm']:.3f} mm RMS")


if __name__ == "__main__":
    main()
