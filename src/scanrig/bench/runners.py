"""Builds in child processes, so each build's peak memory and wall time are its own.

:func:`run_build` starts ``python -m scanrig.bench _build ...`` (:func:`build_child_main` on the
other side), which runs one :func:`scanrig.pipeline.build` and writes its figures to a JSON
file; :func:`timing_summary` reduces the figures of repeated builds to medians.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..core import ScanrigError
from ..pipeline import build

#: Stages 2-7 recorded per expression in rig.json ``timings.per_expression`` (``refine_s``: the rigid
#: alignment's refinement from the correspondence, stage 3's second half; absent keys count 0).
EXPRESSION_STAGES = ("landmarks_s", "align_s", "unwrap_s", "correspond_s", "refine_s", "extract_s")

#: Lines of a failed child's stderr quoted in its ``error``.
ERROR_TAIL_LINES = 15


def run_build(scans: Path, out: Path, *, resolution: int, jobs: int, use_cache: bool,
              correspondence: str | None = None, timeout: float = 900.0) -> dict:
    """One :func:`scanrig.pipeline.build` in a fresh Python process.

    Parameters
    ----------
    scans, out : Path
        The scans folder and the rig folder to write.
    resolution, jobs, use_cache, correspondence
        Passed to the build (``correspondence`` None: the build's default, ``"both"``).
    timeout : float
        Seconds before the child is abandoned.

    Returns
    -------
    dict
        The child's figures (``build_s`` in-process, ``peak_rss_mb``, ``expressions``,
        ``vertices``, rig.json's ``timings`` and ``quality``), or ``error``; always
        ``process_s`` (the whole process, s), ``jobs`` and ``correspondence``.
    """
    fd, result = tempfile.mkstemp(prefix="scanrig-bench-", suffix=".json")
    os.close(fd)
    cmd = [sys.executable, "-m", "scanrig.bench", "_build", "--scans", str(scans), "--out", str(out),
           "--result", result, "--resolution", str(resolution), "--jobs", str(jobs)]
    if not use_cache:
        cmd.append("--no-cache")
    if correspondence is not None:
        cmd += ["--correspondence", correspondence]
    start = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                              env={**os.environ, "PYTHONUNBUFFERED": "1"})
        wall = time.perf_counter() - start
        data = _read_result(Path(result))
        if proc.returncode != 0 and "error" not in data:
            tail = "\n".join((proc.stderr or "").strip().splitlines()[-ERROR_TAIL_LINES:])
            data["error"] = f"build exited with status {proc.returncode}:\n{tail}"
    except subprocess.TimeoutExpired:
        wall = time.perf_counter() - start
        data = {"error": f"build timed out after {timeout:.0f} s"}
    finally:
        Path(result).unlink(missing_ok=True)
    data["process_s"] = wall
    data["jobs"] = jobs
    data["correspondence"] = correspondence or "both"
    return data


def _read_result(path: Path) -> dict:
    """The child's JSON figures; empty when it wrote none (it crashed before)."""
    try:
        return json.loads(path.read_text() or "{}")
    except (OSError, json.JSONDecodeError):
        return {}


def build_child_main(argv: list[str]) -> int:
    """``python -m scanrig.bench _build ...``: one build, its figures written as JSON to ``--result``.

    Returns 0, or 2 after a :class:`~scanrig.core.ScanrigError` (its message is the ``error``).
    """
    p = argparse.ArgumentParser(prog="scanrig.bench _build")
    p.add_argument("--scans", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--result", required=True)
    p.add_argument("--resolution", type=int, default=1024)
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--no-cache", action="store_true")
    p.add_argument("--correspondence", default="both")
    a = p.parse_args(argv)
    start = time.perf_counter()
    try:
        rig = build(a.scans, a.out, resolution=a.resolution, jobs=a.jobs, use_cache=not a.no_cache,
                    correspondence=a.correspondence)
    except ScanrigError as exc:
        Path(a.result).write_text(json.dumps({"error": str(exc)}))
        return 2
    build_s = time.perf_counter() - start
    out = {"build_s": build_s, "peak_rss_mb": _peak_rss_mb(),
           "expressions": list(rig.names), "vertices": int(len(rig.neutral)),
           "timings": rig.metadata.get("timings", {}), "quality": rig.metadata.get("quality", {})}
    Path(a.result).write_text(json.dumps(out, default=float))
    return 0


def _peak_rss_mb() -> float:
    """This process's peak resident set size (VmHWM), MB."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource  # optional: Unix only

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def timing_summary(runs: list[dict]) -> dict:
    """Medians over repeated builds (:func:`run_build` results; failed ones are left out).

    Returns
    -------
    dict
        ``runs`` (successful builds; 0 and nothing else when none), ``jobs``, ``expressions``,
        per stage over runs and expressions ``stage_median_s`` / ``stage_max_s``, the neutral's
        ``neutral_median_s``, ``load_median_s``, ``per_expression_s`` (expression -> median of
        its :data:`EXPRESSION_STAGES` sum) and their median ``per_expression_median_s``,
        ``build_median_s`` (in-process), ``rig_total_median_s`` (rig.json's total),
        ``process_median_s`` (whole process) and the largest ``peak_rss_mb``; seconds, MB.
    """
    ok = [r for r in runs if "error" not in r]
    if not ok:
        return {"runs": 0}
    per_stage: dict[str, list[float]] = {}
    per_expr_sum: dict[str, list[float]] = {}
    neutral: dict[str, list[float]] = {}
    for r in ok:
        for name, t in r["timings"].get("per_expression", {}).items():
            for k, v in t.items():
                if k.endswith("_s"):
                    per_stage.setdefault(k, []).append(float(v))
            per_expr_sum.setdefault(name, []).append(sum(float(t.get(k, 0.0)) for k in EXPRESSION_STAGES))
    for r in ok:
        for k, v in r["timings"].get("neutral", {}).items():
            neutral.setdefault(k, []).append(float(v))
    expr_medians = {n: float(np.median(v)) for n, v in per_expr_sum.items()}
    return {
        "runs": len(ok),
        "jobs": ok[0].get("jobs"),
        "expressions": len(ok[0].get("expressions", [])),
        "stage_median_s": {k: float(np.median(v)) for k, v in per_stage.items()},
        "stage_max_s": {k: float(np.max(v)) for k, v in per_stage.items()},
        "neutral_median_s": {k: float(np.median(v)) for k, v in neutral.items()},
        "load_median_s": float(np.median([r["timings"].get("load_s", 0.0) for r in ok])),
        "per_expression_s": expr_medians,
        "per_expression_median_s": float(np.median(list(expr_medians.values()))) if expr_medians else None,
        "build_median_s": float(np.median([r["build_s"] for r in ok])),
        "rig_total_median_s": float(np.median([r["timings"].get("total_s", r["build_s"]) for r in ok])),
        "process_median_s": float(np.median([r["process_s"] for r in ok])),
        "peak_rss_mb": float(max(r["peak_rss_mb"] for r in ok)),
    }
