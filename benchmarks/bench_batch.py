"""``scanrig batch`` on this machine: N subjects x 12 expressions, with 1 and with 2 Dask workers.

Each subject is the ICT-FaceKit virtual subject (``../shared``) drawn with its own seed
(identity mix, head poses, noise), 12 expressions plus the neutral, written by
:func:`scanrig.synth.synthesize`.  The batch runs twice from an empty output (no cache), on a
``LocalCluster`` of 1 and then of 2 worker processes (one thread each), and reports:

* wall time of each run;
* compute time per task, by kind (neutral / expression / write), from Dask's task stream;
* scheduling overhead per task: ``(wall x workers - sum of task compute) / tasks`` on the
  1-worker run (start-up of the cluster included, so it is an upper bound);
* a **projection** (not a measurement) for 8 and 32 workers, of this batch and of a 100-subject
  one (the measured subjects repeated): every subject's neutral must finish before its
  expressions and its writer after them, so with W workers the wall time is about
  ``max(total compute / W, longest subject chain) + overhead x tasks / W``, with the tasks'
  1-worker compute times (each worker on a core of its own; ``compute_slowdown_2_workers`` is
  how much slower the tasks ran when 2 workers shared this machine's 2 cores).

Usage::

    python benchmarks/bench_batch.py --subjects 3 --out bench-results
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from scanrig.batch import run_batch
from scanrig.synth import synthesize

EXPRESSIONS = ["neutral", "jawOpen", "mouthSmile_L", "eyeBlink_L", "browInnerUp", "mouthPucker", "cheekPuff",
               "mouthLeft", "noseSneer_L", "mouthFunnel", "browDown_L", "eyeWide_L", "mouthRollLower"]


def ict_dir() -> Path:
    here = Path(__file__).resolve().parents[1]
    shared = Path(os.environ.get("SCANRIG_SHARED_DIR", here.parent / "shared"))
    path = Path(os.environ.get("SCANRIG_ICT_DIR", shared / "data" / "ict-facekit"))
    if not (path / "ict_facekit.npz").is_file():
        sys.exit(f"error: ICT-FaceKit data not found at {path} (set SCANRIG_SHARED_DIR)")
    return path


def projection(task_seconds: dict, overhead_s: float, workers: int, *, scale: float = 1.0) -> float:
    """Projected wall time (s) on ``workers`` workers of a batch ``scale`` times the measured one
    (the same subjects, repeated); see the module docstring."""
    total = sum(sum(v) for v in task_seconds.values()) * scale
    tasks = sum(len(v) for v in task_seconds.values()) * scale
    chain = (np.mean(task_seconds["neutral"]) + max(task_seconds["expression"]) + np.mean(task_seconds["write"]))
    return float(max(total / workers, chain) + overhead_s * tasks / workers)


def summarise(runs: dict, subjects: int, resolution: int) -> dict:
    """The report from the two runs: overhead per task, speed-up, projections for 8 and 32 workers
    of this batch and of a 100-subject one."""
    one = runs[1]
    overhead = max(0.0, (one["wall_s"] - one["compute_s"]) / one["tasks"])
    return {
        "subjects": subjects, "expressions": len(EXPRESSIONS) - 1, "resolution": resolution,
        "cpus": os.cpu_count(), "runs": runs, "overhead_per_task_s": round(overhead, 3),
        "speedup_2_workers": round(one["wall_s"] / runs[2]["wall_s"], 2),
        "compute_slowdown_2_workers": round(runs[2]["compute_s"] / one["compute_s"], 2),
        "projection_s": {f"{n} subjects": {w: round(projection(one["task_seconds"], overhead, w, scale=n / subjects), 1)
                                            for w in (8, 32)} for n in (subjects, 100)},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--subjects", type=int, default=3)
    ap.add_argument("--resolution", type=int, default=1024)
    ap.add_argument("--out", type=Path, default=Path("bench-results"))
    ap.add_argument("--reuse", action="store_true", help="recompute the figures from OUT/batch.json's runs")
    args = ap.parse_args(argv)
    if args.reuse:  # the figures again from the runs of a previous bench (no batch is run)
        previous = json.loads((args.out / "batch.json").read_text())
        runs = {int(k): v for k, v in previous["runs"].items()}
        report = summarise(runs, previous["subjects"], previous["resolution"])
        (args.out / "batch.json").write_text(json.dumps(report, indent=1))
        print(json.dumps({k: v for k, v in report.items() if k != "runs"}, indent=1))
        return 0
    work = args.out / "batch-work"
    subjects_dir = work / "subjects"
    for s in range(args.subjects):
        folder = subjects_dir / f"subject{s}"
        if not (folder / "neutral.obj").is_file():
            synthesize(folder, subject="ict", expressions=EXPRESSIONS, seed=s, ict_dir=ict_dir())
    runs = {}
    for workers in (1, 2):
        out = work / f"out-{workers}"
        shutil.rmtree(out, ignore_errors=True)
        t = time.perf_counter()
        summary = run_batch(subjects_dir, out, local=workers, resolution=args.resolution, use_cache=False)
        wall = time.perf_counter() - t
        ts = summary.task_seconds
        compute = sum(sum(v) for v in ts.values())
        runs[workers] = {
            "wall_s": round(wall, 2), "tasks": summary.tasks, "compute_s": round(compute, 2),
            "status": {s.subject: s.status for s in summary.subjects},
            "median_task_s": {k: round(float(np.median(v)), 3) for k, v in ts.items() if v},
            "task_seconds": ts,
        }
        print(f"{workers} worker(s): {wall:.1f} s wall, {compute:.1f} s of task compute, {summary.tasks} tasks, "
              f"{runs[workers]['status']}", flush=True)
    report = summarise(runs, args.subjects, args.resolution)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "batch.json").write_text(json.dumps(report, indent=1))
    print(json.dumps({k: v for k, v in report.items() if k != "runs"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
