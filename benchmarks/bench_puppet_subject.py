"""Benchmark: puppeteering on webcam videos of the *subject*, not of the rig (issue 11, item 1).

``benchmarks/bench_puppet.py`` renders its test video from the rig itself, so the solver explains
its own model.  Here, for each virtual subject of the population benchmark
(:func:`scanrig.synth.draw_variation`; tuning seeds by default, ``--sealed`` for the sealed ones):

1. the subject's scans of the core expressions are synthesised
   (:func:`scanrig.synth.synthesize_variation`: the subject's sensor, unit, poses, fringe) and a rig
   is built from them (:func:`scanrig.pipeline.build`, 2 jobs, 1024x1024 maps or ``--resolution``);
2. a webcam video of the **subject** is rendered (:func:`scanrig.synth.write_webcam_video`): per frame
   the subject's own mesh and albedo with geometry ``neutral + sum_k w_k (expression_k - neutral)``
   over the rig's expressions, known weights from :func:`scanrig.synth.expression_schedule` (rests,
   each expression alone, pairs and triples at once: browsUp + jawOpen, smile + blink, ...), head
   motion (yaw +-12, pitch +-6, roll +-4 degrees, +-30/15/40 mm), a pinhole camera whose focal
   length the solver is not told (55-65 degrees horizontal field of view, 640x480), a moving key
   light that changes direction, strength and colour mid-video, a lagging auto-exposure with drift,
   lens blur, read and shot noise, JPEG (the webcam's MJPEG) and MP4 (``mp4v``) compression;
3. :func:`scanrig.puppet.run_puppet` runs on the video with the rig, once per ``--modes`` entry:
   ``dense`` (the default: optical-flow refinement and rest baseline), ``landmarks_only``
   (``--landmarks-only``) and ``dense_no_rest`` (``--no-rest-baseline``), and its weights are
   compared with the truth.

Expressions: neutral, jawOpen, smile, blink, browsUp, puff, pucker, mouthLeft, sneer, and
``surprise`` when the subject has one (none of today's bases has: the ICT-FaceKit shapes and the
built-in head have no surprise).  ``smileBlink`` is left out: on these subjects it *is* smile +
blink (ICT: the sum of the same four ICT shapes; built-in: made so), so a rig holding all three
cannot tell a smile + blink from a smileBlink and any split between them is right; the truth
would be ambiguous.  ``--held-out NAMES`` adds subject expressions to the scans and the rig that
never act in the video (their recovered weight is pure false firing).

Metrics, per rig expression over all frames (weights in [0, 1]):

* ``mae``: mean |recovered - truth|; ``mae_zeros``: the same for an answer of all zeros (the
  baseline a solver must beat: the mean true weight);
* ``r``: Pearson correlation of recovered and true (None for an expression that never acts);
* ``false_firing``: mean recovered weight on the frames whose truth is 0 (``false_firing_p95``: its 95th
  percentile there);
* ``gain``: least-squares slope of recovered against truth (with an intercept; 1 = right size, < 1 =
  the solver gives too little of it, e.g. because another expression took its share);
* per subject: the mean of these over the expressions (all; those the landmarks can see:
  ``observable``; those that act in the video: ``moving``; the held-out ones that never do:
  ``static``, whose MAE is their false firing), the worst expressions, processing frames/s (``PuppetResult.fps``: the per-frame
  work, excluding reading the video), and ``startup_s``: from calling ``run_puppet`` to the first
  frame's weights (loading the rig, the landmark calibration renders, opening the video, the first
  frame's face detection and solve) on a first start, and ``startup_warm_s`` on a second start of the
  same rig, whose landmark calibration ``run_puppet`` kept in ``RIG_DIR/.cache``.  The worst subject is
  the one with the largest mean ``mae``.
* ``lag``: the delay (frames) at which the MAE would be least, and that MAE: the smoothing's
  delay, a diagnostic only (every other figure compares frame i with frame i).

Subjects: ``--subjects N`` takes the set's seeds in order and measures the first N whose rig
builds; a seed whose scans or rig cannot be made (the build's failure, issue 10, not the
puppet's) is listed under ``skipped`` with its error.  A failure after the rig is built is a
result and counts.

Run::

    .venv/bin/python benchmarks/bench_puppet_subject.py [--subjects 3] [--frames 300] [--sealed]
        [--resolution 1024|512] [--modes dense,landmarks_only] [--out bench-results] [--work DIR]

Prints one JSON object and writes ``OUT/puppet_subject.json`` and ``OUT/puppet_subject.md``.
``--work DIR`` keeps the scans, rigs, videos and truths there, and a rerun reuses them (the
scans when their ``synth.json`` lists the same expressions, the build through its cache).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from scanrig.bench.machine import machine_info
from scanrig.bench.population import SEALED_SEEDS, TUNING_SEEDS
from scanrig.core import canonical_name
from scanrig.pipeline import build
from scanrig.puppet import run_puppet
from scanrig.rig import Rig
from scanrig.synth import draw_variation, expression_schedule, make_subject, synthesize_variation, write_webcam_video

#: The core expressions scanned per subject (``smileBlink`` left out: see the module docstring).
CORE = ("neutral", "jawOpen", "smile", "blink", "browsUp", "puff", "pucker", "mouthLeft", "sneer")
#: Combination expressions kept when the subject has them (the issue: surprise takes browsUp + jawOpen).
OPTIONAL = ("surprise",)
#: mode -> run_puppet options: the default (flow refinement, rest baseline), landmarks only, and
#: the default without the rest baseline (:class:`scanrig.puppet.RestBaseline`'s before / after).
MODES = {"dense": {"dense": True}, "landmarks_only": {"dense": False},
         "dense_no_rest": {"dense": True, "rest_baseline": False},
         "dense_dlib": {"dense": True, "tracker": "dlib"}, "landmarks_only_dlib": {"dense": False, "tracker": "dlib"}}
FPS = 30.0
#: A true weight at or below this counts as "not acting" (false firing is measured there).
ZERO = 1e-6


class NoRig(Exception):
    """The subject's scans or rig could not be made (the build's problem, issue 10: the subject is skipped)."""


def _log(text: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)


def subject_expressions(subject, held_out=()) -> tuple[list[str], list[str]]:
    """The expressions scanned for ``subject`` (:data:`CORE`, the :data:`OPTIONAL` ones it has,
    then ``held_out``) and the held-out ones among them (canonical names).

    A held-out expression the subject does not have is left out (the built-in head has only the
    core set): the subject is still measured, on fewer static columns.
    """
    have = set(subject.expressions)
    names = [n for n in CORE if n in have] + [n for n in OPTIONAL if n in have]
    held = []
    for n in held_out:
        try:
            canonical = subject.select([n])[0]
        except KeyError:
            continue
        if canonical not in names:
            names.append(canonical)
            held.append(canonical)
    return names, held


def prepare(seed: int, work: Path, *, resolution: int, held_out=(), ict_dir=None) -> dict:
    """Scans and rig of one population subject in ``work`` (reused when already there)."""
    variation = draw_variation(seed)
    subject = make_subject(variation, ict_dir=ict_dir)
    names, held = subject_expressions(subject, held_out)
    scans, rig_dir = work / "scans", work / "rig"
    info = {"seed": seed, "variation": variation.to_dict(), "scanned": names, "held_out": held}
    synth_json = scans / "synth.json"
    t0 = time.perf_counter()
    info["scans_reused"] = synth_json.exists() and json.loads(synth_json.read_text()).get("expressions") == names
    if not info["scans_reused"]:
        _log(f"seed {seed}: synthesising {len(names)} scans ({variation.base}, {variation.sensor})")
        synthesize_variation(scans, variation, expressions=names, ict_dir=ict_dir)
    info["synth_s"] = round(time.perf_counter() - t0, 1)
    t0 = time.perf_counter()
    _log(f"seed {seed}: building the rig at {resolution}x{resolution}")
    build(scans, rig_dir, jobs=2, resolution=resolution)
    info["build_s"] = round(time.perf_counter() - t0, 1)  # a rerun in --work: mostly from the build's cache
    rig = Rig.load(rig_dir, textures=False)
    info["rig_expressions"] = list(rig.names)
    info["failed"] = sorted(rig.metadata.get("failed", {}))
    return dict(info=info, subject=subject, rig_dir=rig_dir, rig_names=list(rig.names))


def _r(x, nd: int = 4):
    return None if x is None or not np.isfinite(x) else round(float(x), nd)


def weight_metrics(truth: np.ndarray, recovered: np.ndarray, names, observable=None) -> dict:
    """The module docstring's metrics of ``recovered`` against ``truth`` (both (N, K), columns ``names``)."""
    truth = np.asarray(truth, np.float64)
    rec = np.asarray(recovered, np.float64)
    per = {}
    for k, name in enumerate(names):
        t, r = truth[:, k], rec[:, k]
        zero = t <= ZERO
        var = float(t.var())
        row = {
            "mae": _r(np.abs(r - t).mean()),
            "mae_zeros": _r(np.abs(t).mean()),
            "r": _r(np.corrcoef(t, r)[0, 1]) if var > 0 and r.std() > 0 else None,
            "false_firing": _r(r[zero].mean()) if zero.any() else None,
            "false_firing_p95": _r(np.percentile(r[zero], 95)) if zero.any() else None,
            "gain": _r(((t - t.mean()) * (r - r.mean())).mean() / var, 3) if var > 0 else None,
            "acts": bool((~zero).any()),
        }
        if observable is not None:
            row["observable"] = name in observable
        per[name] = row

    def mean_of(key, keep):
        vals = [per[n][key] for n in names if keep(n) and per[n][key] is not None]
        return _r(np.mean(vals)) if vals else None

    out = {"expressions": per}
    for label, keep in (("all", lambda n: True),
                        ("observable", lambda n: observable is None or n in observable),
                        ("moving", lambda n: per[n]["acts"]), ("static", lambda n: not per[n]["acts"])):
        out[label] = {"mae": mean_of("mae", keep), "mae_zeros": mean_of("mae_zeros", keep),
                      "r": mean_of("r", keep), "false_firing": mean_of("false_firing", keep),
                      "gain": mean_of("gain", keep)}
    ranked = sorted((n for n in names if per[n]["mae"] is not None), key=lambda n: -per[n]["mae"])
    out["worst"] = [{"expression": n, "mae": per[n]["mae"], "mae_zeros": per[n]["mae_zeros"]} for n in ranked[:3]]
    absent = [n for n in names if not per[n]["acts"]]
    out["absent_from_video"] = {n: per[n]["false_firing"] for n in absent}
    return out


def best_lag(truth: np.ndarray, recovered: np.ndarray, lags=range(-3, 7)) -> dict:
    """The delay (frames; + = the recovered weights come late) at which the mean MAE is least, and that MAE:
    a diagnostic of the tracker's smoothing, not a correction (every other figure is at lag 0)."""
    n = len(truth)
    maes = {}
    for lag in lags:
        if abs(lag) < n:
            t, r = (truth[:n - lag], recovered[lag:]) if lag >= 0 else (truth[-lag:], recovered[:n + lag])
            maes[lag] = float(np.abs(r - t).mean())
    lag = min(maes, key=maes.get)
    return {"frames": int(lag), "mae": _r(maes[lag])}


def _first_frame_s(rig_dir: Path, video: Path, **options):
    """``run_puppet`` on ``video``: (its result, seconds to the first frame's weights, wall seconds)."""
    first = []
    t0 = time.perf_counter()

    def on_frame(index, _time, _weights):
        if not first:
            first.append(time.perf_counter() - t0)

    res = run_puppet(rig_dir, video=video, on_frame=on_frame, **options)
    return res, (first[0] if first else None), time.perf_counter() - t0


def run_mode(rig_dir: Path, video: Path, truth: np.ndarray, names, **options) -> dict:
    """One ``run_puppet`` on ``video``: speed, start-up and :func:`weight_metrics`.

    ``startup_s`` is a first start on this rig (its kept landmark calibration removed first);
    ``startup_warm_s`` a second start (2 frames), with the calibration kept by the first.
    """
    for kept in (Path(rig_dir) / ".cache").glob("puppet-calibration-*.npz"):
        kept.unlink()
    res, startup, wall = _first_frame_s(rig_dir, video, **options)
    _, warm, _ = _first_frame_s(rig_dir, video, max_frames=2, **options)
    n = min(res.frames, len(truth))
    out = {"frames": res.frames, "processing_fps": _r(res.fps, 1), "startup_s": _r(startup, 2),
           "startup_warm_s": _r(warm, 2),
           "wall_s": _r(wall, 2), "face_detections": res.detections, "frames_without_face": res.frames_without_face,
           "observable": list(res.observable)}
    if res.frames != len(truth):
        out["frame_count_mismatch"] = [res.frames, len(truth)]
    out.update(weight_metrics(truth[:n], res.weights[:n], names, observable=res.observable))
    out["lag"] = best_lag(truth[:n], res.weights[:n])
    out["recovered"] = res.weights[:n]
    return out


def bench_subject(seed: int, work: Path, *, frames: int, resolution: int, modes, held_out=(), ict_dir=None) -> dict:
    """Everything measured for one subject (steps 1-3 of the module docstring)."""
    try:
        prep = prepare(seed, work, resolution=resolution, held_out=held_out, ict_dir=ict_dir)
    except Exception as exc:
        raise NoRig(f"{type(exc).__name__}: {exc}") from exc
    res = dict(prep["info"])
    names = prep["rig_names"]
    program_names = [n for n in names if n not in res["held_out"]]
    truth_acting, segments = expression_schedule(program_names, frames, seed=seed)
    truth = np.zeros((frames, len(names)))
    for j, n in enumerate(program_names):
        truth[:, names.index(n)] = truth_acting[:, j]
    video = work / "subject.mp4"
    _log(f"seed {seed}: rendering {frames} frames of the subject")
    t0 = time.perf_counter()
    take = write_webcam_video(prep["subject"], names, truth, video, fps=FPS, seed=seed)
    res["video"] = {"frames": frames, "size": [take.width, take.height], "fps": FPS, "codec": "mp4v after JPEG",
                    "hfov_deg": round(take.hfov_deg, 2), "focal_px": round(take.fx, 1),
                    "lighting_change_frame": take.change_frame, "render_s": round(time.perf_counter() - t0, 1),
                    "exposure_range": [round(float(take.exposure.min()), 3), round(float(take.exposure.max()), 3)],
                    "segments": segments}
    recovered = {}
    for mode in modes:
        _log(f"seed {seed}: run_puppet ({mode})")
        out = run_mode(prep["rig_dir"], video, truth, names, **MODES[mode])
        recovered[mode] = out.pop("recovered")
        res[mode] = out
        _log(f"seed {seed}: {mode}: MAE {out['all']['mae']} (zeros {out['all']['mae_zeros']}), "
             f"{out['processing_fps']} frames/s")
    np.savez_compressed(work / "truth.npz", names=np.array(names), truth=truth, poses=take.poses,
                        landmarks_px=take.landmarks_px, exposure=take.exposure,
                        **{f"recovered_{m}": w for m, w in recovered.items()})
    return res


def summarize(subjects: list[dict], modes) -> dict:
    """Per mode: the worst subject (largest mean MAE) and the means over subjects."""
    out = {}
    for mode in modes:
        ok = [s for s in subjects if mode in s]
        if not ok:
            continue
        worst = max(ok, key=lambda s: s[mode]["all"]["mae"])
        out[mode] = {
            "worst_subject": {"seed": worst["seed"], "mae": worst[mode]["all"]["mae"],
                              "mae_zeros": worst[mode]["all"]["mae_zeros"], "worst": worst[mode]["worst"]},
            "mean_over_subjects": {k: _r(np.mean([s[mode]["all"][k] for s in ok if s[mode]["all"][k] is not None]))
                                   for k in ("mae", "mae_zeros", "r", "false_firing", "gain")},
            "moving_mae": [s[mode]["moving"]["mae"] for s in ok],
            "static_mae": [s[mode]["static"]["mae"] for s in ok],
            "processing_fps": [min(s[mode]["processing_fps"] for s in ok), max(s[mode]["processing_fps"] for s in ok)],
            "startup_s": [min(s[mode]["startup_s"] for s in ok), max(s[mode]["startup_s"] for s in ok)],
            "startup_warm_s": [min(s[mode]["startup_warm_s"] for s in ok), max(s[mode]["startup_warm_s"] for s in ok)],
        }
    return out


def _traits(v: dict) -> str:
    t = [v["base"], v["sensor"], f"skin {v['skin_tone']:.2f}"]
    t += [name for name in ("glasses", "makeup") if v[name]]
    if v["stubble"]:
        t.append("stubble")
    if v["light"]:
        t.append("light")
    if v["fringe"]:
        t.append("fringe")
    return ", ".join(t)


def markdown(doc: dict) -> str:
    """``puppet_subject.md``: one row per subject and mode, then per expression for each subject."""
    lines = ["# Puppeteering on videos of the subject (`benchmarks/bench_puppet_subject.py`)", "",
             f"{doc['settings']['frames']} frames, 640x480, {doc['settings']['seed_set']} seeds, "
             f"rig maps {doc['settings']['resolution']}x{doc['settings']['resolution']}. "
             "MAE over every rig expression; zeros = the MAE of an all-zeros answer; lag in frames.", "",
             "| seed | subject | mode | MAE | moving / static | zeros | r | false firing | gain | worst (MAE) | lag "
             "| frames/s | start-up s (first / again) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in doc["subjects"]:
        if "error" in s:
            lines.append(f"| {s['seed']} | error: {s['error']} | | | | | | | | | | | |")
            continue
        for mode in doc["settings"]["modes"]:
            m = s[mode]
            worst = ", ".join(f"{w['expression']} {w['mae']:.3f}" for w in m["worst"][:2])
            lines.append(f"| {s['seed']} | {_traits(s['variation'])} | {mode} | {m['all']['mae']:.3f} | "
                         f"{m['moving']['mae']} / {m['static']['mae']} | {m['all']['mae_zeros']:.3f} | {m['all']['r']} | {m['all']['false_firing']} | "
                         f"{m['all']['gain']} | {worst} | {m['lag']['frames']} | {m['processing_fps']} | "
                         f"{m['startup_s']} / {m['startup_warm_s']} |")
    for skip in doc.get("skipped", []):
        lines += ["", f"Skipped (no rig could be built): seed {skip['seed']}: {skip['error'][:160]}"]
    for mode, summary in doc["summary"].items():
        w = summary["worst_subject"]
        lines += ["", f"Worst subject ({mode}): seed {w['seed']}, MAE {w['mae']} against {w['mae_zeros']} for zeros."]
    for s in doc["subjects"]:
        if "error" in s:
            continue
        mode = doc["settings"]["modes"][0]
        lines += ["", f"## Seed {s['seed']} ({mode}): per expression", "",
                  "| expression | MAE | zeros | r | false firing (mean / p95) | gain | observable |",
                  "|---|---|---|---|---|---|---|"]
        for name, e in s[mode]["expressions"].items():
            lines.append(f"| {name} | {e['mae']} | {e['mae_zeros']} | {e['r']} | {e['false_firing']} / "
                         f"{e['false_firing_p95']} | {e['gain']} | {'yes' if e.get('observable') else 'no'} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--subjects", type=int, default=3,
                    help="subjects to measure (default 3): the set's seeds in order, skipping those without a rig")
    ap.add_argument("--seeds", type=int, nargs="*", help="exactly these seeds instead")
    ap.add_argument("--sealed", action="store_true", help="the sealed seeds (reporting only)")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--resolution", type=int, choices=(512, 1024), default=1024)
    ap.add_argument("--modes", default="dense,landmarks_only")
    ap.add_argument("--held-out", default="", help="comma-separated subject expressions in the rig, never acted")
    ap.add_argument("--out", type=Path, default=Path("bench-results"))
    ap.add_argument("--work", type=Path, help="keep (and reuse) scans, rigs and videos here")
    ap.add_argument("--ict-dir", type=Path, help="ICT-FaceKit folder (default $SCANRIG_ICT_DIR or ../shared)")
    a = ap.parse_args(argv)
    modes = [m for m in a.modes.split(",") if m]
    for m in modes:
        if m not in MODES:
            ap.error(f"unknown mode {m!r}; choose from {', '.join(MODES)}")
    held_out = tuple(n for n in a.held_out.split(",") if n)
    pool = a.seeds or list(SEALED_SEEDS if a.sealed else TUNING_SEEDS)
    want = len(a.seeds) if a.seeds else a.subjects
    doc = {"what": "puppeteering on webcam videos of the subject (ground truth weights), issue 11 item 1",
           "settings": {"frames": a.frames, "fps": FPS, "resolution": a.resolution, "modes": modes,
                        "seed_set": "sealed" if a.sealed else ("given" if a.seeds else "tuning"),
                        "held_out": list(held_out)},
           "machine": machine_info(), "subjects": [], "skipped": []}
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        root = a.work or Path(tmp)
        for seed in pool:
            if len(doc["subjects"]) >= want:
                break
            work = root / f"subject-{seed}"
            work.mkdir(parents=True, exist_ok=True)
            try:
                doc["subjects"].append(bench_subject(seed, work, frames=a.frames, resolution=a.resolution,
                                                     modes=modes, held_out=held_out, ict_dir=a.ict_dir))
            except NoRig as exc:  # no rig to drive: skipped, and the next seed of the set taken
                _log(f"seed {seed}: skipped, no rig: {exc}")
                doc["skipped"].append({"seed": seed, "error": str(exc)})
            except Exception as exc:  # the puppet (or the video) failed on a built rig: a result, reported
                _log(f"seed {seed}: failed: {exc!r}")
                doc["subjects"].append({"seed": seed, "error": repr(exc)})
    doc["settings"]["seeds"] = [s["seed"] for s in doc["subjects"]]
    measured = {canonical_name(n) for s in doc["subjects"] for n in s.get("held_out", [])}
    unknown = [n for n in held_out if canonical_name(n) not in measured]
    if unknown:  # a misspelt name must not pass for an expression that never fired
        doc["settings"]["held_out_on_no_subject"] = unknown
        _log(f"warning: --held-out {', '.join(unknown)}: no subject has it, so it was measured on none")
    doc["summary"] = summarize([s for s in doc["subjects"] if "error" not in s], modes)
    doc["total_s"] = round(time.perf_counter() - t_start, 1)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "puppet_subject.json").write_text(json.dumps(doc, indent=1) + "\n")
    (a.out / "puppet_subject.md").write_text(markdown(doc))
    print(json.dumps(doc, indent=1))
    return doc


if __name__ == "__main__":
    main()
