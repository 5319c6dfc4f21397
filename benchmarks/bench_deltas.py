"""Clean deltas, before and after: motion outside each target's region, folded triangles, accuracy.

For each subject (the built-in demo subject, and population subjects drawn from seeds:
``--seeds`` of the tuning set while developing, ``--sealed`` for the report) the scans are
synthesised, a rig is built with the deltas as extracted (``clean_deltas=False``), then again
with them cleaned (the default; every expression comes from the first build's cache, so only
the assembly reruns), and both are measured:

* ``outside``: share of the vertices outside an expression's own region (its mask is 0 there)
  that move more than 0.1 mm, in the stored shape (``shapes/*.obj``, unmasked) and in the
  exported target (masks applied: ``rig.glb``, ``scanrig export``);
* ``folds``: triangles whose normal points against the neutral's, per target, stored and exported;
* ``error``: the benchmark's vertex error against ground truth (mean and p95, mm), of the stored
  shapes (what ``make bench`` scores) and of the exported targets.

Usage::

    python benchmarks/bench_deltas.py --builtin --seeds 100 101 --out bench-results
    python benchmarks/bench_deltas.py --builtin --sealed 4 --out bench-results
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from scanrig.bench.population import SEALED_SEEDS, TUNING_SEEDS
from scanrig.bench.score import load_groundtruth, score_rig
from scanrig.bench.subject import gt_neutral_name
from scanrig.extract import flipped_faces
from scanrig.pipeline import build
from scanrig.rig import Rig
from scanrig.synth import synthesize
from scanrig.synth.population import draw_variation, synthesize_variation

MOVE_MM = 0.1


def measure(rig: Rig, gt, neutral_name: str) -> dict:
    """Per expression: outside shares, folds and errors of the stored and the exported targets."""
    mm = rig.mm_per_unit
    stored = {n: rig.shapes[k].astype(np.float64) for k, n in enumerate(rig.names)}
    exported = {n: rig.evaluate({n: 1.0}).astype(np.float64) for n in rig.names}
    kw = dict(neutral_name=neutral_name, faces=rig.faces, uv=rig.uv)
    err_stored = score_rig(rig.neutral, stored, gt, **kw)["expressions"]
    err_exported = score_rig(rig.neutral, exported, gt, **kw)["expressions"]
    out = {}
    for k, n in enumerate(rig.names):
        m = rig.masks.vertex[k] if rig.masks is not None else np.ones(len(rig.neutral))
        outside = m == 0.0
        row = {}
        for label, shape in (("stored", stored[n]), ("exported", exported[n])):
            move = np.linalg.norm(shape - rig.neutral, axis=1) * mm > MOVE_MM
            row[f"outside_{label}"] = float(move[outside].mean()) if outside.any() else 0.0
            row[f"folds_{label}"] = int(flipped_faces(rig.neutral, rig.faces, shape).sum())
        row["outside_share"] = float(outside.mean())
        for label, e in (("stored", err_stored[n]), ("exported", err_exported[n])):
            row[f"error_{label}_mean_mm"] = e["error_mm"]["mean"]
            row[f"error_{label}_p95_mm"] = e["error_mm"]["p95"]
        out[n] = row
    return out


def run_subject(name: str, scans: Path, rig_dir: Path, resolution: int) -> dict:
    gt = load_groundtruth(scans / "groundtruth")
    neutral_name = gt_neutral_name(gt)
    res = {}
    for label, clean in (("before", False), ("after", True)):
        t = time.perf_counter()
        rig = build(scans, rig_dir, resolution=resolution, jobs=2, clean_deltas=clean, neutral=neutral_name)
        res[f"{label}_build_s"] = round(time.perf_counter() - t, 2)
        res[label] = measure(Rig.load(rig_dir), gt, neutral_name)
        print(f"{name} {label}: built in {res[f'{label}_build_s']} s", flush=True)
    res["failed"] = sorted(rig.metadata.get("failed", {}))
    return res


def summarise(subjects: dict) -> dict:
    rows = []
    for s, r in subjects.items():
        for when in ("before", "after"):
            for n, row in r.get(when, {}).items():
                rows.append({"subject": s, "when": when, "expression": n, **row})
    out = {}
    for when in ("before", "after"):
        sel = [x for x in rows if x["when"] == when]
        if not sel:
            continue

        def worst(key):
            x = max(sel, key=lambda r: r[key])
            return {"value": x[key], "subject": x["subject"], "expression": x["expression"]}

        out[when] = {
            "targets": len(sel),
            "outside_stored_mean": float(np.mean([x["outside_stored"] for x in sel])),
            "outside_exported_max": worst("outside_exported"),
            "folds_stored_max": worst("folds_stored"),
            "folds_exported_max": worst("folds_exported"),
            "folds_stored_total": int(sum(x["folds_stored"] for x in sel)),
            "folds_exported_total": int(sum(x["folds_exported"] for x in sel)),
            "error_stored_mean_mm": float(np.mean([x["error_stored_mean_mm"] for x in sel])),
            "error_exported_mean_mm": float(np.mean([x["error_exported_mean_mm"] for x in sel])),
            "error_stored_p95_worst": worst("error_stored_p95_mm"),
            "error_exported_p95_worst": worst("error_exported_p95_mm"),
            "error_exported_mean_worst": worst("error_exported_mean_mm"),
        }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--builtin", action="store_true", help="include the built-in subject (seed 0, 9 expressions)")
    ap.add_argument("--seeds", type=int, nargs="*", default=[], help="population seeds (tuning set: 100-111)")
    ap.add_argument("--sealed", type=int, default=0, help="the first N sealed seeds (reporting only)")
    ap.add_argument("--resolution", type=int, default=1024)
    ap.add_argument("--out", type=Path, default=Path("bench-results"))
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (default OUT/deltas-work)")
    args = ap.parse_args(argv)
    work = args.work or args.out / "deltas-work"
    seeds = list(args.seeds) + list(SEALED_SEEDS[:args.sealed])
    for s in args.seeds:
        if s not in TUNING_SEEDS:
            print(f"note: seed {s} is not a tuning seed", file=sys.stderr)
    subjects = {}
    jobs = ([("builtin-0", None)] if args.builtin else []) + [(f"seed-{s}", s) for s in seeds]
    for name, seed in jobs:
        folder = work / name
        scans = folder / "scans"
        if not (scans / "groundtruth").is_dir():
            if seed is None:
                synthesize(scans, subject="builtin", seed=0)
            else:
                synthesize_variation(scans, draw_variation(seed))
        try:
            subjects[name] = run_subject(name, scans, folder / "rig", args.resolution)
        except Exception as exc:  # noqa: BLE001 - one subject's failure must not cost the others
            subjects[name] = {"error": f"{type(exc).__name__}: {exc}"}
            print(f"{name}: {subjects[name]['error']}", flush=True)
    report = {"subjects": subjects, "summary": summarise(subjects), "seeds": seeds, "builtin": args.builtin,
              "sealed": args.sealed, "resolution": args.resolution}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "deltas.json").write_text(json.dumps(report, indent=1))
    print(json.dumps(report["summary"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
