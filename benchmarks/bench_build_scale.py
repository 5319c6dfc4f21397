"""``scanrig build`` at scale: the ICT-FaceKit subject with every expression (62 and the neutral).

The scans are made once by ``scanrig synth OUT --subject ict --expressions all --seed 3`` (the
ICT-FaceKit data from ``../shared``); then ``scanrig build OUT -o RIG --jobs 2`` runs from an
empty rig folder, as a user runs it, in its own process.  Reported:

* wall time of the build command (interpreter start-up and imports included);
* its peak resident memory (``ru_maxrss`` of the build process: one process, its threads
  share it);
* expressions built and failed (from ``rig.json``), and the build's own timings: the neutral's,
  the median per expression of each stage, and the writing of the rig.

The issue's targets: every expression built (or a partial rig naming those that fail), in at most
90 s, under 3 GB.

Usage::

    python benchmarks/bench_build_scale.py --out bench-results
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

TARGET_S = 90.0
TARGET_GB = 3.0


def timed_run(cmd: list[str], *, env: dict, log: Path) -> tuple[float, float, int]:
    """Run ``cmd`` with its output in ``log``: (wall seconds, peak resident GB, exit status)."""
    with open(log, "w") as out:
        t = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t
    proc.returncode = os.waitstatus_to_exitcode(status)
    return wall, usage.ru_maxrss / 1024.0 ** 2, proc.returncode  # ru_maxrss is in kB on Linux


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("bench-results"))
    args = ap.parse_args(argv)
    scanrig = str(Path(sys.executable).with_name("scanrig"))
    env = dict(os.environ)  # the ICT-FaceKit data: $SCANRIG_ICT_DIR or ../shared (synth names it when missing)
    work = args.out / "build-scale"
    scans, rig_dir = work / f"ict-all-seed{args.seed}", work / "rig"
    work.mkdir(parents=True, exist_ok=True)
    if not (scans / "neutral.obj").is_file():
        made = subprocess.run([scanrig, "synth", str(scans), "--subject", "ict", "--expressions", "all",
                               "--seed", str(args.seed)], env=env)
        if made.returncode:
            return made.returncode
    shutil.rmtree(rig_dir, ignore_errors=True)
    wall, peak_gb, status = timed_run([scanrig, "build", str(scans), "-o", str(rig_dir), "--jobs", str(args.jobs)],
                                      env=env, log=work / "build.log")
    manifest = json.loads((rig_dir / "rig.json").read_text()) if (rig_dir / "rig.json").is_file() else {}
    timings = manifest.get("timings", {})
    per_expression = timings.get("per_expression", {})
    stages = ("load_s", "landmarks_s", "align_s", "unwrap_s", "correspond_s", "refine_s", "extract_s")
    report = {
        "command": f"scanrig build {scans.name} -o RIG --jobs {args.jobs}", "cpus": os.cpu_count(),
        "exit_status": status, "wall_s": round(wall, 1), "peak_memory_gb": round(peak_gb, 2),
        "expressions_built": len(manifest.get("expressions", [])), "failed": manifest.get("failed", {}),
        "neutral_s": timings.get("neutral", {}),
        "median_per_expression_s": {k: round(float(np.median([t[k] for t in per_expression.values() if k in t])), 3)
                                    for k in stages if per_expression},
        "targets": {"wall_s": TARGET_S, "peak_memory_gb": TARGET_GB},
        "met": bool(status in (0, 3) and wall <= TARGET_S and peak_gb < TARGET_GB),
    }
    (args.out / "build_scale.json").write_text(json.dumps(report, indent=1))
    print(json.dumps(report, indent=1))
    return 0 if status in (0, 3) else 1


if __name__ == "__main__":
    sys.exit(main())
