"""Build and score one virtual subject: everything the benchmark measures of it.

:func:`bench_subject` runs the steps in order, each timed into ``phase_s``:

1. ``synth``: :func:`scanrig.synth.synthesize` writes the subject's expression scans and
   exact ground truth;
2. ``cold_build``: :func:`scanrig.pipeline.build` in a child process
   (:func:`~scanrig.bench.runners.run_build`) into an empty rig folder, 2 jobs;
3. ``timed_builds``: ``runs`` more builds with ``use_cache=False`` and 1 job (clean
   per-stage times, read from rig.json);
4. ``score``: the rig against the ground truth (:mod:`scanrig.bench.score`);
5. ``template_fit``: the template-fitting peer (:mod:`scanrig.bench.peer`) on the same
   scans, scored the same way, and its rigid alignments against the exact ones;
6. ``ablations``: the build with ``correspondence="landmarks"`` (piecewise-affine pre-warp
   only) and ``"flow"`` (optical flow only), scored the same way (``"both"`` is the rig of
   step 2).
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..core import ScanrigError
from ..synth import synthesize
from .alignment import alignment_errors
from .peer import run_peer
from .runners import run_build, timing_summary
from .score import GroundTruth, load_groundtruth, score_rig, score_rig_dir
from .verdict import WALL_EXPRESSIONS

#: Scans per subject (the neutral included).  ``None``: the synth's core ten (neutral + nine expressions:
#: every expression of the builtin head).  The ICT subject has the core ten (made of its ARKit shapes)
#: and its 53 ARKit shapes under their own names (``_L``/``_R``; scanrig.synth resolves spellings).
EXPRESSIONS = {
    "quick": {"builtin": ["neutral", "jawOpen", "smile", "blink", "puff", "pucker"]},
    "full": {
        "builtin": None,
        "ict": ["neutral", "jawOpen", "smile", "blink", "puff", "pucker", "browsUp", "mouthLeft", "sneer",
                "smileBlink", "mouthFunnel", "browDown_L", "eyeSquint_R", "mouthFrown_L", "jawLeft"],
    },
}

#: The correspondence ablations built besides the rig (``correspondence="both"``).
ABLATIONS = ("landmarks", "flow")

Log = Callable[[str], None]


@contextmanager
def _phase(res: dict, name: str):
    """Time the block into ``res["phase_s"][name]`` (s)."""
    start = time.perf_counter()
    yield
    res["phase_s"][name] = time.perf_counter() - start


def gt_neutral_name(gt: GroundTruth) -> str:
    """The neutral's name in the ground truth: ``"neutral"``, else the first pose by name."""
    return "neutral" if "neutral" in gt.poses else sorted(gt.poses)[0]


def _subset(scans: Path, names: list[str], out: Path) -> Path:
    """A scans folder holding only ``names`` (hard links to the scans and their side files, else copies).

    Not symbolic links: trimesh (5.x) refuses an MTL or texture that resolves outside the OBJ's
    folder and silently loads a placeholder texture instead.
    """
    out.mkdir(parents=True, exist_ok=True)
    for n in names:
        for f in scans.glob(f"{n}.*"):  # the scan, its MTL and texture, landmark/edit files
            if f.is_file():
                dst = out / f.name
                if not dst.exists():
                    try:
                        os.link(f, dst)
                    except OSError:
                        shutil.copy2(f, dst)
    return out


def bench_subject(subject: str, work: Path, *, quick: bool, runs: int, log: Log, peer_workers: int = 2) -> dict:
    """Everything measured for one subject (the steps of the module docstring).

    Parameters
    ----------
    subject : "builtin" or "ict"
        The virtual subject (:func:`scanrig.synth.synthesize`).
    work : Path
        Scratch folder; the subject's scans and rigs go to ``work/<subject>/``.
    quick : bool
        The CI size: :data:`EXPRESSIONS` ``"quick"`` and 512x512 maps (else ``"full"``, 1024x1024).
    runs : int
        Timed builds after the cold one; 0: the cold build's figures stand in.
    log : callable
        Called with a progress line per step.
    peer_workers : int
        Worker processes of the template-fitting peer.

    Returns
    -------
    dict
        ``subject``, ``resolution``, ``phase_s`` (step -> s), ``synth_s``, ``cold`` and
        ``timed_runs`` (:func:`~scanrig.bench.runners.run_build` figures), ``timing``
        (:func:`~scanrig.bench.runners.timing_summary`), ``quality`` and ``scored_rig`` (the rig
        scored), ``score``, ``peer_score``, ``peer_timing``, ``alignment`` (or ``peer_error``;
        ``peer_errors`` per expression), ``ablations``; ``error`` when a build failed (the
        steps after it are not run).
    """
    mode = "quick" if quick else "full"
    resolution = 512 if quick else 1024
    scans = work / subject / "scans"
    res: dict = {"subject": subject, "resolution": resolution, "phase_s": {}}
    with _phase(res, "synth"):
        log(f"{subject}: synthesising scans")
        start = time.perf_counter()
        synthesized = synthesize(scans, subject=subject, expressions=EXPRESSIONS[mode].get(subject), seed=0,
                                 unit="cm" if subject == "ict" else "mm")
        res["synth_s"] = time.perf_counter() - start
    gt = load_groundtruth(scans / "groundtruth")
    neutral_name = gt_neutral_name(gt)
    expr_names = [n for n in synthesized.expressions if n != neutral_name]

    # The cold build gives the end-to-end wall time: with more expressions than the target's 12 (and
    # timed runs to take the full rig from) it builds exactly 12, so the target is measured, not scaled.
    cold_scans = scans
    if runs > 0 and len(expr_names) > WALL_EXPRESSIONS:
        cold_scans = _subset(scans, [neutral_name, *expr_names[:WALL_EXPRESSIONS]], work / subject / "scans-12")
    with _phase(res, "cold_build"):
        log(f"{subject}: cold build (2 jobs, {len(expr_names) if cold_scans is scans else WALL_EXPRESSIONS} "
            "expressions)")
        res["cold"] = run_build(cold_scans, work / subject / "rig", resolution=resolution, jobs=2, use_cache=True)
    if "error" in res["cold"]:
        res["error"] = f"the build failed: {res['cold']['error']}"
        return res

    with _phase(res, "timed_builds"):
        timed = _timed_builds(subject, scans, work / subject / "rig-timed", resolution=resolution, runs=runs,
                              log=log)
        res["timed_runs"] = [{k: v for k, v in r.items() if k != "quality"} for r in timed]
        res["timing"] = timing_summary(timed or [res["cold"]])  # --quick (runs=0): speed is not asserted there
    # the rig that is scored: every expression (the cold rig, or a timed run's when the cold one is the subset)
    ok_timed = [r for r in timed if "error" not in r]
    if cold_scans is scans:
        rig_dir, res["quality"] = work / subject / "rig", res["cold"].get("quality", {})
    elif ok_timed:
        rig_dir, res["quality"] = work / subject / "rig-timed", ok_timed[-1].get("quality", {})
    else:
        res["error"] = f"the timed builds failed: {timed[-1].get('error')}"
        return res
    res["scored_rig"] = rig_dir.name

    with _phase(res, "score"):
        log(f"{subject}: scoring the rig")
        res["score"] = score_rig_dir(rig_dir, gt)
    with _phase(res, "template_fit"):
        log(f"{subject}: template fitting ({peer_workers} workers)")
        res.update(_template_fitting(scans, rig_dir, gt, neutral_name=neutral_name, workers=peer_workers, log=log))
    with _phase(res, "ablations"):
        res["ablations"] = _ablations(subject, scans, work / subject, gt, resolution=resolution, log=log)
    return res


def _timed_builds(subject: str, scans: Path, rig_dir: Path, *, resolution: int, runs: int, log: Log) -> list[dict]:
    """``runs`` builds of every scan, 1 job, no cache: :func:`~scanrig.bench.runners.run_build` figures."""
    timed = []
    for i in range(runs):
        log(f"{subject}: timed build {i + 1}/{runs} (1 job, no cache)")
        timed.append(run_build(scans, rig_dir, resolution=resolution, jobs=1, use_cache=False))
    return timed


def _template_fitting(scans: Path, rig_dir: Path, gt: GroundTruth, *, neutral_name: str, workers: int,
                      log: Log) -> dict:
    """The peer fitted and scored: ``peer_score``, ``peer_timing``, ``alignment`` (its rigid
    alignments vs the exact ones) and ``peer_errors``; or ``peer_error`` when it could not run."""
    out = {}
    try:
        peer = run_peer(scans, rig_dir, neutral_name=neutral_name, workers=workers, log=log)
        out["peer_score"] = score_rig(peer["neutral"], peer["shapes"], gt, neutral_name=peer["neutral_name"],
                                      faces=peer["faces"], uv=peer["uv"], neutral_texture=peer["neutral_texture"],
                                      textures=peer["textures"])
        out["peer_timing"] = peer["timings"]
        out["alignment"] = alignment_errors(peer["alignments"], gt, neutral_name, peer["neutral_mm_per_unit"],
                                            np.asarray(peer["neutral"]) * peer["neutral_mm_per_unit"])
        if peer["errors"]:
            out["peer_errors"] = peer["errors"]
    except (ScanrigError, ValueError) as exc:
        out["peer_error"] = str(exc)
    return out


def _ablations(subject: str, scans: Path, subject_dir: Path, gt: GroundTruth, *, resolution: int,
               log: Log) -> dict:
    """Each of :data:`ABLATIONS` built (2 jobs, no cache) into ``subject_dir/rig-<mode>`` and scored.

    Returns mode -> ``build`` (its figures, without ``quality``) and ``score``, or ``error``.
    """
    out = {}
    for mode in ABLATIONS:
        log(f"{subject}: ablation correspondence={mode}")
        rig_dir = subject_dir / f"rig-{mode}"
        b = run_build(scans, rig_dir, resolution=resolution, jobs=2, use_cache=False, correspondence=mode)
        entry = {"build": {k: v for k, v in b.items() if k != "quality"}}
        if "error" in b:
            entry["error"] = b["error"]
        else:
            entry["score"] = score_rig_dir(rig_dir, gt)
        out[mode] = entry
    return out
