"""The population benchmark: rigs of many virtual subjects drawn from seeds, scored against truth.

Two subjects looked at while tuning say little about a new user's face.  Here each subject is
drawn from a seed by :func:`scanrig.synth.draw_variation` (an ICT-FaceKit identity mix or the
built-in head, head scale, skin tone, glasses, stubble, make-up, baked light, sensor, unit,
head poses, a fringe over the forehead), and for each one:

1. ``synth``: :func:`scanrig.synth.synthesize_variation` writes the fused expression scans and
   the exact ground truth;
2. ``build``: :func:`scanrig.pipeline.build` in a child process (2 jobs; a failing expression is
   left out and reported, never the subject's whole rig);
3. ``score``: every built expression against the ground truth (:mod:`scanrig.bench.score`):
   correspondence error, the rigid alignment the build applied against the true poses (the
   issue's bound; the rig's residual rigid motion on the static skin, which mixes in the
   correspondence's error, is kept as a diagnostic), and the lids' closure in closing-eye
   expressions;
4. ``template_fit``: the template-fitting peer on the same scans, scored the same way.

**Seeds.**  :data:`TUNING_SEEDS` may be looked at while tuning; :data:`SEALED_SEEDS` are for
reporting only (``--sealed``), and no threshold is set by looking at them.  A subject that fails
is reported with its error and the run goes on.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..core import ScanrigError, transform_points
from ..rig import Rig
from ..synth import draw_variation, synthesize_variation
from .peer import run_peer
from .runners import EXPRESSION_STAGES, run_build
from .score import GroundTruth, load_groundtruth, score_rig, score_rig_dir
from .subject import gt_neutral_name

Log = Callable[[str], None]

#: Subjects that may be looked at while tuning.
TUNING_SEEDS = tuple(range(100, 112))
#: Subjects for reporting only: never looked at while tuning (``scanrig bench --population N --sealed``).
SEALED_SEEDS = tuple(range(9000, 9012))
#: Expressions per subject (the neutral included); None: the synth's core ten.
EXPRESSIONS = {"quick": ["neutral", "jawOpen", "smile", "blink"], "full": None}
#: Upper and lower lid landmarks facing each other, per eye (the subject's right, then left).
LID_PAIRS = {"right": ((37, 41), (38, 40)), "left": ((43, 47), (44, 46))}
#: An eye whose true closure in an expression is at least this is a closing eye (the figure is
#: taken over those; the other eye of a one-eyed blink stays open).
CLOSING_EYE = 0.5
#: The rig's vertex standing for a true lid vertex must be within this (mm, in the neutral).
LID_VERTEX_MM = 3.0

#: The issue's targets for the population (name -> (threshold, description)).
TARGETS = {
    "pairs_within": 0.9,  # share of (subject, expression) pairs with mean <= 0.7 and p95 <= 2.0 mm
    "pair_mean_mm": 0.7,
    "pair_p95_mm": 2.0,
    "worst_pair_mean_mm": 1.5,
    "peer_ratio": 3.0,  # template fitting's overall mean / ours
    "lid_closure": 0.9,
    "rotation_deg": 0.2,
    "displacement_mm": 0.3,
    "stage_median_s": 1.0,
}


def population_seeds(n: int, *, sealed: bool) -> list[int]:
    """The first ``n`` seeds of the sealed or the tuning set (extended past its end by counting on)."""
    base = SEALED_SEEDS if sealed else TUNING_SEEDS
    return [base[i] if i < len(base) else base[-1] + 1 + i - len(base) for i in range(int(n))]


def lid_closure(neutral: np.ndarray, shape: np.ndarray, landmark_vertices, eye: str) -> float | None:
    """How much of the neutral's opening of ``eye`` ("right" or "left") is closed in ``shape``
    (1 = closed, 0 = as open as the neutral), or None when its lid vertices are unknown.

    The opening is the mean distance between facing upper and lower lid vertices
    (:data:`LID_PAIRS` at ``landmark_vertices``, (68,) vertex indices, -1 where unknown).
    """
    if landmark_vertices is None:
        return None
    lmv = np.asarray(landmark_vertices)
    pairs = [(lmv[a], lmv[b]) for a, b in LID_PAIRS[eye] if lmv[a] >= 0 and lmv[b] >= 0]
    if not pairs:
        return None
    up, lo = np.array(pairs).T
    opening = float(np.linalg.norm(neutral[up] - neutral[lo], axis=1).mean())
    closed = float(np.linalg.norm(shape[up] - shape[lo], axis=1).mean())
    return 1.0 - closed / opening if opening > 0 else None


def bench_member(seed: int, work: Path, *, quick: bool, peer: bool, log: Log) -> dict:
    """Everything measured for one population subject (the steps of the module docstring)."""
    variation = draw_variation(seed)
    folder = work / f"subject-{seed}"
    res: dict = {"seed": seed, "variation": variation.to_dict(), "phase_s": {}}
    start = time.perf_counter()
    log(f"seed {seed}: synthesising ({_describe(variation.to_dict())})")
    synthesize_variation(folder / "scans", variation, expressions=EXPRESSIONS["quick" if quick else "full"])
    res["phase_s"]["synth"] = time.perf_counter() - start
    gt = load_groundtruth(folder / "scans" / "groundtruth")
    neutral_name = gt_neutral_name(gt)

    start = time.perf_counter()
    log(f"seed {seed}: building")
    build = run_build(folder / "scans", folder / "rig", resolution=512 if quick else 1024, jobs=2, use_cache=False)
    res["phase_s"]["build"] = time.perf_counter() - start
    res["build"] = {k: v for k, v in build.items() if k != "quality"}
    if "error" in build:
        res["error"] = f"the build failed: {build['error']}"
        return res
    rig = Rig.load(folder / "rig")
    res["failed"] = rig.metadata.get("failed", {})
    per_expr = rig.metadata.get("timings", {}).get("per_expression", {})
    stage_sums = [sum(t.get(k, 0.0) for k in EXPRESSION_STAGES) for t in per_expr.values()]
    res["stage_median_s"] = float(np.median(stage_sums)) if stage_sums else None
    res["landmark_median_s"] = (float(np.median([t.get("landmarks_s", 0.0) for t in per_expr.values()]))
                                if per_expr else None)

    start = time.perf_counter()
    log(f"seed {seed}: scoring")
    res["score"] = score_rig_dir(folder / "rig", gt)
    res["lid_closure"], res["true_lid_closure"] = lid_closures(rig, gt, neutral_name)
    res["phase_s"]["score"] = time.perf_counter() - start
    if peer:
        start = time.perf_counter()
        log(f"seed {seed}: template fitting")
        res.update(_peer(folder / "scans", folder / "rig", gt, neutral_name=neutral_name, log=log))
        res["phase_s"]["template_fit"] = time.perf_counter() - start
    return res


def lid_closures(rig: Rig, gt: GroundTruth, neutral_name: str) -> tuple[dict, dict]:
    """Per expression and closing eye (``"<name> <eye>"``): the rig's lid closure and the truth's.

    The rig's is measured on its vertices nearest the truth's lid vertices (in the neutral), not
    on the rig's own landmark vertices: where the build's detector put the lids must not decide
    where the figure is taken.  An eye whose nearest rig vertex is more than
    :data:`LID_VERTEX_MM` off (a hole of the rig there) gets None.
    """
    ours, truth = {}, {}
    rig_neutral = transform_points(np.linalg.inv(gt.poses[neutral_name]), rig.neutral)  # canonical mm
    lid_points = sorted({i for pairs in LID_PAIRS.values() for pair in pairs for i in pair})
    nearest = np.full(len(gt.landmarks), -1, np.int64)
    dist, idx = cKDTree(rig_neutral).query(gt.vertices[gt.landmarks[lid_points]])
    nearest[lid_points] = np.where(dist <= LID_VERTEX_MM, idx, -1)
    for n in rig.names:
        shape = transform_points(np.linalg.inv(gt.poses[neutral_name]), rig.shapes[rig.names.index(n)])
        for eye in LID_PAIRS:
            t = lid_closure(gt.vertices, gt.positions(n, neutral_name), gt.landmarks, eye)
            if t is not None and t >= CLOSING_EYE:
                truth[f"{n} {eye}"] = t
                ours[f"{n} {eye}"] = lid_closure(rig_neutral, shape, nearest, eye)
    return ours, truth


def _peer(scans: Path, rig_dir: Path, gt: GroundTruth, *, neutral_name: str, log: Log) -> dict:
    try:
        fit = run_peer(scans, rig_dir, neutral_name=neutral_name, workers=2, log=log)
        return {"peer_score": score_rig(fit["neutral"], fit["shapes"], gt, neutral_name=fit["neutral_name"],
                                        faces=fit["faces"], uv=fit["uv"], neutral_texture=fit["neutral_texture"],
                                        textures=fit["textures"])}
    except (ScanrigError, ValueError) as exc:
        return {"peer_error": str(exc)}


def _describe(v: dict) -> str:
    extras = [k for k in ("glasses", "makeup") if v.get(k)] + (["stubble"] if v.get("stubble") else []) + \
        (["light"] if v.get("light") else []) + (["fringe"] if v.get("fringe") else [])
    return f"{v.get('base')}, {v.get('sensor')}, {v.get('unit')}" + (", " + ", ".join(extras) if extras else "")


def run_population(work: Path, *, seeds: list[int], quick: bool, peer: bool, log: Log) -> dict:
    """Every subject of ``seeds`` (:func:`bench_member`; a subject that fails is reported and skipped)."""
    subjects = {}
    for seed in seeds:
        try:
            subjects[seed] = bench_member(seed, work, quick=quick, peer=peer, log=log)
        except (ScanrigError, ValueError, OSError) as exc:
            subjects[seed] = {"seed": seed, "error": f"{type(exc).__name__}: {exc}"}
            log(f"seed {seed}: {exc}")
    return {"seeds": list(seeds), "subjects": subjects, "summary": summarize_population(subjects)}


def summarize_population(subjects: dict) -> dict:
    """The population's figures: per (subject, expression) pairs, the worst subject and pair, the
    peer ratio, lid closure, alignment and speed, each against :data:`TARGETS`."""
    pairs, peer_means, ours_means, closures, rot, disp, stage = [], [], [], [], [], [], []
    static_rot, static_disp = [], []
    built = failed = 0
    for seed, s in subjects.items():
        if "score" not in s:
            continue
        failed += len(s.get("failed", {}))
        for name, e in s["score"]["expressions"].items():
            built += 1
            pairs.append((seed, name, e["error_mm"]["mean"], e["error_mm"]["p95"]))
            aligned = e.get("alignment") or {}
            if aligned:
                rot.append(aligned["rotation_deg"])
                disp.append(aligned["displacement_mm"])
            rigid = e.get("rigid") or {}
            if rigid:
                static_rot.append(rigid["rotation_deg"])
                static_disp.append(rigid["displacement_mm"])
            ours_means.append(e["error_mm"]["mean"])
            pe = (s.get("peer_score") or {}).get("expressions", {}).get(name)
            if pe:
                peer_means.append(pe["error_mm"]["mean"])
        for name, c in s.get("lid_closure", {}).items():
            truth = s.get("true_lid_closure", {}).get(name)
            if c is not None:
                closures.append(c / truth if truth else c)
        if s.get("stage_median_s") is not None:
            stage.append(s["stage_median_s"])
    if not pairs:
        return {"subjects": len(subjects), "built_pairs": 0}
    within = [p for p in pairs if p[2] <= TARGETS["pair_mean_mm"] and p[3] <= TARGETS["pair_p95_mm"]]
    worst = max(pairs, key=lambda p: p[2])
    by_subject = {}
    for seed, _, mean, p95 in pairs:
        by_subject.setdefault(seed, []).append((mean, p95))
    subject_means = {seed: float(np.mean([m for m, _ in v])) for seed, v in by_subject.items()}
    worst_subject = max(subject_means, key=subject_means.get)
    by_expression: dict[str, list] = {}
    for seed, name, mean, p95 in pairs:
        by_expression.setdefault(name, []).append((seed, mean, p95))
    out = {
        "subjects": len(subjects),
        "subjects_failed": [seed for seed, s in subjects.items() if "error" in s],
        "built_pairs": built,
        "failed_pairs": failed,
        "pairs_within": len(within) / len(pairs),
        "mean_mm": float(np.mean(ours_means)),
        "median_subject_mean_mm": float(np.median(list(subject_means.values()))),
        "worst_subject": {"seed": worst_subject, "mean_mm": subject_means[worst_subject]},
        "worst_pair": {"seed": worst[0], "expression": worst[1], "mean_mm": worst[2], "p95_mm": worst[3]},
        "rotation_deg_max": float(max(rot)) if rot else None,
        "displacement_mm_max": float(max(disp)) if disp else None,
        "static_rigid_rotation_deg_max": float(max(static_rot)) if static_rot else None,
        "static_rigid_displacement_mm_max": float(max(static_disp)) if static_disp else None,
        "lid_closure_min": float(min(closures)) if closures else None,
        "lid_closure_median": float(np.median(closures)) if closures else None,
        "stage_median_s_max": float(max(stage)) if stage else None,
        "stage_median_s_median": float(np.median(stage)) if stage else None,
        "per_expression": {name: _expression_figures(v) for name, v in sorted(by_expression.items())},
    }
    if peer_means:
        out["peer_mean_mm"] = float(np.mean(peer_means))
        out["peer_ratio"] = out["peer_mean_mm"] / out["mean_mm"] if out["mean_mm"] > 0 else None
    out["verdict"] = _verdict(out)
    return out


def _expression_figures(rows: list) -> dict:
    """One expression over the subjects, from ``(seed, mean, p95)`` rows: the mean of their means
    and p95s, the share within the pair targets, and the worst subject."""
    seeds, means, p95s = zip(*rows)
    within = [m <= TARGETS["pair_mean_mm"] and p <= TARGETS["pair_p95_mm"] for m, p in zip(means, p95s)]
    worst = int(np.argmax(means))
    return {"subjects": len(rows), "mean_mm": float(np.mean(means)), "p95_mm": float(np.mean(p95s)),
            "within": float(np.mean(within)),
            "worst": {"seed": seeds[worst], "mean_mm": float(means[worst]), "p95_mm": float(p95s[worst])}}


def _verdict(s: dict) -> dict:
    t = TARGETS

    def check(value, ok):
        return {"value": value, "pass": bool(ok) if value is not None else False}

    return {
        "every expression built": check(f"{len(s['subjects_failed'])} subjects and {s['failed_pairs']} expressions "
                                        "failed", s["failed_pairs"] == 0 and not s["subjects_failed"]),
        f">= {t['pairs_within']:.0%} pairs mean <= {t['pair_mean_mm']} and p95 <= {t['pair_p95_mm']} mm":
            check(round(s["pairs_within"], 3), s["pairs_within"] >= t["pairs_within"]),
        f"worst pair mean <= {t['worst_pair_mean_mm']} mm":
            check(round(s["worst_pair"]["mean_mm"], 3), s["worst_pair"]["mean_mm"] <= t["worst_pair_mean_mm"]),
        f"template fitting's mean >= {t['peer_ratio']}x ours":
            check(s.get("peer_ratio") and round(s["peer_ratio"], 2), (s.get("peer_ratio") or 0) >= t["peer_ratio"]),
        f"lid closure >= {t['lid_closure']:.0%} of the truth's":
            check(s["lid_closure_min"] and round(s["lid_closure_min"], 3),
                  (s["lid_closure_min"] or 0) >= t["lid_closure"]),
        f"alignment rotation vs the true pose <= {t['rotation_deg']} deg":
            check(s["rotation_deg_max"] and round(s["rotation_deg_max"], 3),
                  (s["rotation_deg_max"] or np.inf) <= t["rotation_deg"]),
        f"alignment displacement vs the true pose <= {t['displacement_mm']} mm":
            check(s["displacement_mm_max"] and round(s["displacement_mm_max"], 3),
                  (s["displacement_mm_max"] or np.inf) <= t["displacement_mm"]),
        f"stages 2-7 median < {t['stage_median_s']} s per expression, every subject":
            check(s["stage_median_s_max"] and round(s["stage_median_s_max"], 3),
                  (s["stage_median_s_max"] or np.inf) < t["stage_median_s"]),
    }


def _worst_motion(expressions: dict, key: str) -> tuple[float, float]:
    """The largest ``rotation_deg`` and ``displacement_mm`` of ``expressions[*][key]`` (0 where absent)."""
    found = [e.get(key) or {} for e in expressions.values()]
    return (max((r.get("rotation_deg", 0.0) for r in found), default=0.0),
            max((r.get("displacement_mm", 0.0) for r in found), default=0.0))


def population_markdown(report: dict) -> str:
    """``population.md``: the verdict, then one row per subject and the worst pairs."""
    s = report["summary"]
    lines = [f"# scanrig population benchmark ({'sealed' if report.get('sealed') else 'tuning'} seeds "
             f"{report['seeds'][0]}..{report['seeds'][-1]}, {'quick' if report.get('quick') else 'full'})", ""]
    if s.get("built_pairs"):
        lines += [f"{s['subjects']} subjects, {s['built_pairs']} expressions built ({s['failed_pairs']} failed); "
                  f"mean error {s['mean_mm']:.2f} mm (median subject {s['median_subject_mean_mm']:.2f} mm, worst "
                  f"subject seed {s['worst_subject']['seed']} {s['worst_subject']['mean_mm']:.2f} mm; worst pair "
                  f"seed {s['worst_pair']['seed']} {s['worst_pair']['expression']} "
                  f"{s['worst_pair']['mean_mm']:.2f} / p95 {s['worst_pair']['p95_mm']:.2f} mm)"
                  + (f"; template fitting {s['peer_mean_mm']:.2f} mm" if "peer_mean_mm" in s else "") + ".", "",
                  "| target | value | pass |", "|---|---|---|"]
        lines += [f"| {k} | {v['value']} | {'yes' if v['pass'] else '**no**'} |" for k, v in s["verdict"].items()]
        lines += ["", "| expression | subjects | mean (mm) | p95, mean over subjects (mm) | within target | "
                  "worst subject (mean / p95 mm) |", "|---|---|---|---|---|---|"]
        lines += [f"| {n} | {e['subjects']} | {e['mean_mm']:.2f} | {e['p95_mm']:.2f} | {e['within']:.0%} | "
                  f"{e['worst']['seed']} ({e['worst']['mean_mm']:.2f} / {e['worst']['p95_mm']:.2f}) |"
                  for n, e in s.get("per_expression", {}).items()]
    lines += ["", "| seed | subject | mean (mm) | worst expression (mean / p95 mm) | template fitting (mm) | "
              "lid closure | alignment rot (deg) / disp (mm), worst | static skin's rigid part, worst | "
              "stages 2-7 median (s) | failed |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for seed, sub in report["subjects"].items():
        if "score" not in sub:
            lines.append(f"| {seed} | {_describe(sub.get('variation', {}))} | - | {sub.get('error', '-')} | | | | | | |")
            continue
        ex = sub["score"]["expressions"]
        worst = max(ex, key=lambda n: ex[n]["error_mm"]["mean"])
        mean = np.mean([e["error_mm"]["mean"] for e in ex.values()])
        peer = sub.get("peer_score", {}).get("summary", {}).get("error_mean_mm")
        closure = ", ".join(f"{n} {c:.0%}" for n, c in sub.get("lid_closure", {}).items() if c is not None) or "-"
        rot, disp = _worst_motion(ex, "alignment")
        static_rot, static_disp = _worst_motion(ex, "rigid")
        failed = ", ".join(sub.get("failed", {})) or "-"
        lines.append(f"| {seed} | {_describe(sub['variation'])} | {mean:.2f} | {worst} "
                     f"{ex[worst]['error_mm']['mean']:.2f} / {ex[worst]['error_mm']['p95']:.2f} | "
                     f"{peer if peer is None else f'{peer:.2f}'} | {closure} | {rot:.2f} / {disp:.2f} | "
                     f"{static_rot:.2f} / {static_disp:.2f} | "
                     f"{sub.get('stage_median_s') or 0:.2f} | {failed} |")
    return "\n".join(lines) + "\n"
