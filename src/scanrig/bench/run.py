"""The benchmark: ``scanrig bench`` / ``make bench`` / ``python -m scanrig.bench``.

For each virtual subject (``builtin``, ``ict``):

1. ``scanrig.synth.synthesize`` writes its expression scans and exact ground
   truth into a temporary folder;
2. ``scanrig.pipeline.build`` runs in a fresh subprocess (so its peak memory
   is its own): once cold (an empty rig folder, 2 jobs), then ``runs`` timed
   times with ``use_cache=False`` and 1 job (clean per-stage times, read from
   rig.json);
3. the rig is scored against the ground truth (:mod:`scanrig.bench.score`);
4. the template-fitting peer (:mod:`scanrig.bench.template_fit`) fits the
   rig's own neutral artist mesh to every rigidly aligned expression scan,
   using the pipeline's own stage functions for loading, landmarks, unit and
   alignment, and is scored by the same scorer;
5. ablations: the build with ``correspondence="landmarks"`` (piecewise-affine
   pre-warp only) and ``"flow"`` (optical flow only), scored the same way
   (``"both"`` is the rig of step 2).

Results go to ``OUT/bench.json`` (everything) and ``OUT/bench.md`` (tables),
and a verdict against the product's targets is returned (see
:data:`TARGETS`, and :data:`QUICK_FLOOR` for ``--quick``).
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from scipy.spatial import cKDTree

from .. import align, landmarks
from .._version import __version__
from ..core import (
    InputError,
    ScanrigError,
    rotation_angle_deg,
    transform_points,
    write_text,
)
from ..pipeline import build, expression_scale
from ..scans import find_scans, load_scan
from ..synth import resolve_expression_name, synthesize
from .nricp import sample_closest_texture, template_fit
from .score import load_groundtruth, read_rig_dir, score_rig, score_rig_dir

#: Stages 2-7 recorded per expression in rig.json ``timings.per_expression`` (``refine_s``: the rigid
#: alignment's refinement from the correspondence, stage 3's second half; absent keys count 0).
EXPRESSION_STAGES = ("landmarks_s", "align_s", "unwrap_s", "correspond_s", "refine_s", "extract_s")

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

#: Expressions that must meet the accuracy target, per subject (any spelling scanrig.synth accepts).
REQUIRED = ("jawOpen", "smile", "blink", "puff", "pucker")

#: The product's targets (full mode).
TARGETS = {
    "error_mean_mm": 1.0,        # per expression, mean correspondence error over the face skin
    "error_p95_mm": 3.0,         # per expression, 95th percentile
    "min_expressions": 8,        # expressions within both, including REQUIRED
    "psnr_db": 30.0,             # every expression texture vs the neutral texture, over the face
    "peer_ratio": 0.5,           # ours: mean error at most this fraction of template fitting's (on average)
    "per_expression_s": 1.0,     # median over expressions of stages 2-7, 1024x1024
    "rig_12_s": 30.0,            # a 12-expression rig, end to end
    "peak_rss_mb": 2048.0,       # peak resident memory of a build
}

#: The relaxed floor asserted by ``--quick`` (builtin subject, 5 expressions, 512x512 maps, one run):
#: half the map resolution doubles the pixel size (about 0.5 mm on the face), which the correspondence
#: error and texture resampling feel; speed is not asserted there (CI machines vary), memory is.
QUICK_FLOOR = {
    "error_mean_mm": 1.5,
    "error_p95_mm": 4.5,
    "min_expressions": 5,
    "psnr_db": 27.0,
    "peer_ratio": 0.8,
    "peer_every_expression": False,  # both methods share the rigid alignment, whose error can dominate one
    "peak_rss_mb": 2048.0,
}

ABLATIONS = ("landmarks", "flow")


# ============================================================================ machine

def machine_info() -> dict:
    """Platform, CPU model, cores, memory, Python and key library versions."""
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gb = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                mem_gb = round(int(line.split()[1]) / 1024 ** 2, 1)
    except OSError:
        pass
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count()
    versions = {}
    for mod in ("numpy", "scipy", "cv2", "trimesh", "numba"):
        try:
            versions[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001 - only informative
            pass

    return {"platform": platform.platform(), "python": platform.python_version(), "cpu": cpu, "cores": cores,
            "memory_gb": mem_gb, "scanrig": __version__, "versions": versions}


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


# ============================================================================ builds in a subprocess

def supports_correspondence() -> bool:
    """Whether ``pipeline.build`` takes the ``correspondence`` ablation switch."""

    return "correspondence" in inspect.signature(build).parameters


def _runner_main(argv: list[str]) -> int:
    """``python -m scanrig.bench.run _build ...``: one build, its figures written as JSON."""
    p = argparse.ArgumentParser(prog="scanrig.bench.run _build")
    p.add_argument("--scans", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--result", required=True)
    p.add_argument("--resolution", type=int, default=1024)
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--no-cache", action="store_true")
    p.add_argument("--correspondence", default=None)
    a = p.parse_args(argv)
    t0 = time.perf_counter()

    import_s = time.perf_counter() - t0
    kwargs = {}
    if a.correspondence is not None:
        if "correspondence" not in inspect.signature(build).parameters:
            Path(a.result).write_text(json.dumps({"error": "pipeline.build has no `correspondence` option"}))
            return 3
        kwargs["correspondence"] = a.correspondence
    t1 = time.perf_counter()
    try:
        rig = build(a.scans, a.out, resolution=a.resolution, jobs=a.jobs, use_cache=not a.no_cache, **kwargs)
    except ScanrigError as exc:
        Path(a.result).write_text(json.dumps({"error": str(exc)}))
        return 2
    build_s = time.perf_counter() - t1
    out = {"build_s": build_s, "import_s": import_s, "peak_rss_mb": _peak_rss_mb(),
           "expressions": list(rig.names), "vertices": int(len(rig.neutral)),
           "timings": rig.metadata.get("timings", {}), "quality": rig.metadata.get("quality", {})}
    Path(a.result).write_text(json.dumps(out, default=float))
    return 0


def run_build(scans: Path, out: Path, *, resolution: int, jobs: int, use_cache: bool,
              correspondence: str | None = None, timeout: float = 900.0) -> dict:
    """One ``pipeline.build`` in a fresh Python process; its figures (or ``error``)."""
    fd, result = tempfile.mkstemp(prefix="scanrig-bench-", suffix=".json")
    os.close(fd)
    cmd = [sys.executable, "-m", "scanrig.bench.run", "_build", "--scans", str(scans), "--out", str(out),
           "--result", result, "--resolution", str(resolution), "--jobs", str(jobs)]
    if not use_cache:
        cmd.append("--no-cache")
    if correspondence is not None:
        cmd += ["--correspondence", correspondence]
    t = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                              env={**os.environ, "PYTHONUNBUFFERED": "1"})
        wall = time.perf_counter() - t
        try:
            data = json.loads(Path(result).read_text() or "{}")
        except (OSError, json.JSONDecodeError):
            data = {}
        if proc.returncode != 0 and "error" not in data:
            tail = "\n".join((proc.stderr or "").strip().splitlines()[-15:])
            data["error"] = f"build exited with status {proc.returncode}:\n{tail}"
    except subprocess.TimeoutExpired:
        wall = time.perf_counter() - t
        data = {"error": f"build timed out after {timeout:.0f} s"}
    finally:
        Path(result).unlink(missing_ok=True)
    data["process_s"] = wall
    data["jobs"] = jobs
    data["correspondence"] = correspondence or "both"
    return data


def timing_summary(runs: list[dict]) -> dict:
    """Per-stage medians over timed runs (and expressions), wall times, peak memory."""
    ok = [r for r in runs if "error" not in r]
    if not ok:
        return {"runs": 0}
    per_stage: dict[str, list[float]] = {}
    per_expr_sum: dict[str, list[float]] = {}
    for r in ok:
        for name, t in r["timings"].get("per_expression", {}).items():
            for k, v in t.items():
                if k.endswith("_s"):
                    per_stage.setdefault(k, []).append(float(v))
            per_expr_sum.setdefault(name, []).append(sum(float(t.get(k, 0.0)) for k in EXPRESSION_STAGES))
    neutral: dict[str, list[float]] = {}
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


# ============================================================================ the template-fitting peer

def _peer_prepare(scans_dir: Path, rig_dir: Path, neutral_name: str) -> dict:
    """What every expression's fit shares: the template (rig neutral, head mm), the neutral scan and landmarks."""

    rig = read_rig_dir(rig_dir)
    paths = find_scans(scans_dir)
    if neutral_name not in paths:
        raise InputError(scans_dir, f"no neutral scan {neutral_name!r}")
    neutral = load_scan(paths[neutral_name], name=neutral_name)
    lm = landmarks.detect_landmarks(neutral)
    s = float(landmarks.mm_per_unit(lm))
    template_mm = rig["neutral"] * s
    n_mm = neutral.vertices * s
    lm_mm = np.where(lm.valid[:, None], lm.points * s, 0.0)
    d, idx = cKDTree(template_mm).query(lm_mm)
    size = int(rig["neutral_texture"].shape[0]) if rig["neutral_texture"] is not None else 1024
    neutral_texture, _ = sample_closest_texture(template_mm, rig["faces"], rig["uv"], n_mm, neutral.faces,
                                                target_uv=neutral.uv, target_texture=neutral.texture,
                                                target_vertex_colors=neutral.vertex_colors, size=size)

    reference = None
    if hasattr(align, "prepare_neutral"):  # the neutral's side of the alignment, once (as the pipeline does)
        reference = align.prepare_neutral(n_mm, neutral.faces, np.where(lm.valid[:, None], lm_mm, np.nan), lm.valid,
                                          path=neutral.path)
    return {"rig": rig, "paths": paths, "neutral_name": neutral_name, "neutral_scale": s, "reference": reference,
            "neutral_vertices_mm": n_mm, "neutral_faces": neutral.faces, "neutral_landmarks_mm": lm_mm,
            "neutral_valid": lm.valid, "template_mm": template_mm, "template_faces": rig["faces"],
            "template_uv": rig["uv"], "template_landmark_idx": idx.astype(np.int64),
            "template_landmark_ok": lm.valid & (d < 5.0),  # the landmarks the template covers
            "texture_size": size, "neutral_texture": neutral_texture}


def _peer_expression(sh: dict, name: str) -> dict:
    """Template-fit one expression scan with the pipeline's own loading, landmarks, unit and alignment."""

    t0 = time.perf_counter()
    scan = load_scan(sh["paths"][name], name=name)
    t1 = time.perf_counter()
    lm = landmarks.detect_landmarks(scan)
    s = expression_scale(landmarks.mm_per_unit(lm), sh["neutral_scale"])
    t2 = time.perf_counter()
    v_mm = scan.vertices * s
    lm_mm = lm.points * s
    if sh.get("reference") is not None:
        al = align.align_to_neutral(v_mm, scan.faces, lm_mm, lm.valid, None, None, None, None, path=scan.path,
                                    reference=sh["reference"])
    else:
        al = align.align_to_neutral(v_mm, scan.faces, lm_mm, lm.valid, sh["neutral_vertices_mm"],
                                    sh["neutral_faces"], sh["neutral_landmarks_mm"], sh["neutral_valid"],
                                    path=scan.path)
    target = transform_points(al.matrix, v_mm)
    target_lm = transform_points(al.matrix, np.where(lm.valid[:, None], lm_mm, 0.0))
    t3 = time.perf_counter()
    use = sh["template_landmark_ok"] & lm.valid
    fit = template_fit(sh["template_mm"], sh["template_faces"], target, scan.faces,
                       template_landmarks_idx=sh["template_landmark_idx"][use], target_landmarks=target_lm[use],
                       template_uv=sh["template_uv"], target_uv=scan.uv, target_texture=scan.texture,
                       target_vertex_colors=scan.vertex_colors, texture_size=sh["texture_size"])
    t4 = time.perf_counter()
    return {"name": name, "vertices": (fit.vertices / sh["neutral_scale"]).astype(np.float32),
            "texture": fit.texture, "iterations": fit.iterations, "target_faces": fit.target_faces,
            "landmarks_used": int(use.sum()), "alignment": np.asarray(al.matrix, dtype=float).tolist(),
            "mm_per_unit": float(s),
            "timings": {"load_s": t1 - t0, "landmarks_s": t2 - t1, "align_s": t3 - t2,
                        "nricp_s": fit.timings["nricp_s"], "decimate_s": fit.timings["decimate_s"],
                        "texture_s": fit.timings["texture_s"], "total_s": t4 - t0}}


def _peer_sequential(scans_dir: Path, rig_dir: Path, names: list[str] | None, neutral_name: str, log) -> dict:
    t0 = time.perf_counter()
    sh = _peer_prepare(scans_dir, rig_dir, neutral_name)
    prep_s = time.perf_counter() - t0
    names = [n for n in (names or sh["rig"]["names"]) if n in sh["paths"]]
    results = {}
    for n in names:
        try:
            results[n] = _peer_expression(sh, n)
        except ScanrigError as exc:
            results[n] = {"name": n, "error": str(exc)}
        log(f"template fit {n}")
    return {"results": results, "neutral_texture": sh["neutral_texture"], "prepare_s": prep_s, "rig": sh["rig"]}


def _peer_worker_main(argv: list[str]) -> int:
    """``python -m scanrig.bench.run _peer ...``: fit some expressions, save them as .npz + .json."""
    p = argparse.ArgumentParser(prog="scanrig.bench.run _peer")
    p.add_argument("--scans", required=True)
    p.add_argument("--rig", required=True)
    p.add_argument("--names", required=True)
    p.add_argument("--neutral", default="neutral")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    r = _peer_sequential(Path(a.scans), Path(a.rig), a.names.split(","), a.neutral, lambda *_: None)
    arrays = {"neutral_texture": r["neutral_texture"]}
    meta = {"prepare_s": r["prepare_s"], "results": {}}
    for n, x in r["results"].items():
        meta["results"][n] = {k: v for k, v in x.items() if k not in ("vertices", "texture")}
        if "error" not in x:
            arrays[f"v_{n}"] = x["vertices"]
            if x["texture"] is not None:
                arrays[f"t_{n}"] = x["texture"]
    np.savez(a.out + ".npz", **arrays)
    Path(a.out + ".json").write_text(json.dumps(meta, default=float))
    return 0


def run_peer(scans_dir: Path, rig_dir: Path, *, neutral_name: str = "neutral", workers: int = 2,
             log=None, timeout: float = 1800.0) -> dict:
    """The template-fitting peer on every expression of a built rig's scans.

    With ``workers > 1`` the expressions are split among that many worker
    processes (``python -m scanrig.bench.run _peer``), each fitting its share
    one after the other.

    Returns ``neutral`` (V, 3), ``shapes`` (name -> (V, 3), rig frame), ``faces``, ``uv``,
    ``neutral_texture``, ``textures``, ``errors`` and ``timings`` (per expression and medians).
    """

    log = log or (lambda *_: None)
    t0 = time.perf_counter()
    scans_dir, rig_dir = Path(scans_dir), Path(rig_dir)
    if workers <= 1:
        r = _peer_sequential(scans_dir, rig_dir, None, neutral_name, log)
        rig, results, neutral_texture, prep_s = r["rig"], r["results"], r["neutral_texture"], r["prepare_s"]
    else:
        rig = read_rig_dir(rig_dir)
        names = list(rig["names"])
        shares = [names[i::workers] for i in range(workers) if names[i::workers]]
        tmp = Path(tempfile.mkdtemp(prefix="scanrig-peer-"))
        try:
            procs = []
            for i, share in enumerate(shares):
                cmd = [sys.executable, "-m", "scanrig.bench.run", "_peer", "--scans", str(scans_dir), "--rig",
                       str(rig_dir), "--names", ",".join(share), "--neutral", neutral_name, "--out", str(tmp / f"w{i}")]
                # one BLAS thread each: SuperLU's supernodes call OpenBLAS, whose threads would
                # oversubscribe the cores shared by the workers (measured 3x slower)
                env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
                with open(tmp / f"w{i}.err", "w") as err_file:  # a file: a full pipe would stall the worker
                    procs.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err_file, env=env))
            results, neutral_texture, prep = {}, None, []
            for i, (proc, share) in enumerate(zip(procs, shares)):
                try:
                    proc.wait(timeout=max(1.0, timeout - (time.perf_counter() - t0)))
                    err = (tmp / f"w{i}.err").read_text(errors="replace")
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
                    err = f"timed out after {timeout:.0f} s"
                if proc.returncode != 0 or not (tmp / f"w{i}.json").is_file():
                    tail = "\n".join((err or "").strip().splitlines()[-10:])
                    for n in share:
                        results[n] = {"name": n, "error": f"template-fit worker failed ({proc.returncode}): {tail}"}
                    continue
                meta = json.loads((tmp / f"w{i}.json").read_text())
                prep.append(meta["prepare_s"])
                with np.load(tmp / f"w{i}.npz") as d:
                    if neutral_texture is None:
                        neutral_texture = d["neutral_texture"]
                    for n, x in meta["results"].items():
                        if "error" not in x:
                            x["vertices"] = d[f"v_{n}"]
                            x["texture"] = d[f"t_{n}"] if f"t_{n}" in d.files else None
                        results[n] = x
                        log(f"template fit {n}")
            prep_s = float(np.median(prep)) if prep else None
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    ok_res = {n: r for n, r in results.items() if "error" not in r}
    per = {n: r["timings"] for n, r in ok_res.items()}
    keys = sorted({k for t in per.values() for k in t})
    return {
        "neutral": rig["neutral"], "faces": rig["faces"], "uv": rig["uv"], "neutral_texture": neutral_texture,
        "neutral_name": neutral_name,
        "shapes": {n: r["vertices"] for n, r in ok_res.items()},
        "textures": {n: r["texture"] for n, r in ok_res.items() if r["texture"] is not None},
        "errors": {n: r["error"] for n, r in results.items() if "error" in r},
        "timings": {"prepare_s": prep_s, "wall_s": time.perf_counter() - t0, "workers": workers,
                    "per_expression": per,
                    "median_s": {k: float(np.median([t[k] for t in per.values()])) for k in keys} if per else {},
                    "iterations": {n: r["iterations"] for n, r in ok_res.items()},
                    "target_faces": {n: r["target_faces"] for n, r in ok_res.items()},
                    "landmarks_used": {n: r["landmarks_used"] for n, r in ok_res.items()}},
        "alignments": {n: (np.asarray(r["alignment"]), r["mm_per_unit"]) for n, r in ok_res.items()},
        "neutral_mm_per_unit": float(rig_scale(rig_dir)),
    }


def rig_scale(rig_dir: Path) -> float:
    """mm per unit of a rig folder (rig.json), 1 when unknown."""
    try:
        return float(json.loads((Path(rig_dir) / "rig.json").read_text()).get("mm_per_unit", 1.0))
    except (OSError, ValueError):
        return 1.0


def alignment_errors(alignments: dict, gt, neutral_name: str, neutral_scale: float, face_points_mm) -> dict:
    """Stage 3 against ground truth: each expression's rigid alignment vs the exact one.

    ``alignments``: name -> (4x4 expression head-mm -> neutral head frame, the expression's mm per unit),
    from :func:`scanrig.align.align_to_neutral`.  The exact alignment is
    ``S(s_n) pose_neutral pose_e^-1 S(1/s_e)``.  Returns name -> rotation error (deg) and the mean
    displacement (mm) the error makes at ``face_points_mm`` (head frame).
    """
    def scale(k):
        return np.diag([k, k, k, 1.0])

    out = {}
    pts = np.asarray(face_points_mm, dtype=np.float64)
    for n, (m, s_e) in alignments.items():
        if n not in gt.poses or neutral_name not in gt.poses:
            continue
        exact = scale(neutral_scale) @ gt.poses[neutral_name] @ np.linalg.inv(gt.poses[n]) @ scale(1.0 / s_e)
        d = np.asarray(m) @ np.linalg.inv(exact)
        r = d[:3, :3] / np.cbrt(np.linalg.det(d[:3, :3]))
        ang = rotation_angle_deg(r)
        moved = transform_points(d, pts)
        out[n] = {"rotation_deg": ang, "displacement_mm": float(np.linalg.norm(moved - pts, axis=1).mean())}
    return out


# ============================================================================ verdict

def _resolve(name: str, available) -> str | None:
    """``name`` among ``available`` by scanrig.synth's spelling rules (exact match without synth)."""
    try:

        return resolve_expression_name(name, available)
    except Exception:  # noqa: BLE001 - unknown name, or no synth
        return name if name in available else None


def accuracy_check(score: dict, *, mean_mm: float, p95_mm: float, min_expressions: int,
                   required=REQUIRED) -> dict:
    """Which expressions meet the accuracy target; passes with enough of them, all required ones included."""
    ex = score.get("expressions", {})
    within = [n for n, e in ex.items() if e["error_mm"]["mean"] <= mean_mm and e["error_mm"]["p95"] <= p95_mm]
    req = {r: _resolve(r, list(ex)) for r in required}
    missing = [r for r, n in req.items() if n is None]
    failing_req = [n for n in req.values() if n is not None and n not in within]
    return {"within": within, "expressions": len(ex), "required_missing": missing, "required_failing": failing_req,
            "pass": bool(len(within) >= min_expressions and not failing_req and not missing)}


def verdict(subjects: dict, *, quick: bool) -> dict:
    """Each target: value, threshold, pass (per subject where it applies)."""
    th = QUICK_FLOOR if quick else TARGETS
    out: dict = {}
    for sub, res in subjects.items():
        if "error" in res:
            out[f"{sub}: benchmark ran"] = {"value": res["error"], "threshold": "no error", "pass": False}
            continue
        score = res.get("score", {})
        acc = accuracy_check(score, mean_mm=th["error_mean_mm"], p95_mm=th["error_p95_mm"],
                             min_expressions=th["min_expressions"])
        out[f"{sub}: accuracy (mean <= {th['error_mean_mm']} mm and p95 <= {th['error_p95_mm']} mm)"] = {
            "value": f"{len(acc['within'])}/{acc['expressions']} expressions"
                     + (f"; failing required: {', '.join(acc['required_failing'])}" if acc["required_failing"] else "")
                     + (f"; required not in the set: {', '.join(acc['required_missing'])}"
                        if acc["required_missing"] else ""),
            "threshold": f">= {th['min_expressions']} incl. {', '.join(REQUIRED)}", "pass": acc["pass"]}
        psnr = score.get("summary", {}).get("psnr_min_db")
        out[f"{sub}: texture PSNR vs neutral (worst expression)"] = {
            "value": None if psnr is None else round(psnr, 2), "threshold": f">= {th['psnr_db']} dB",
            "pass": bool(psnr is not None and psnr >= th["psnr_db"])}
        peer = res.get("peer_score", {})
        if peer.get("expressions"):
            ours_e = score["expressions"]
            common = [n for n in peer["expressions"] if n in ours_e]
            ours = np.mean([ours_e[n]["error_mm"]["mean"] for n in common])
            theirs = np.mean([peer["expressions"][n]["error_mm"]["mean"] for n in common])
            wins = sum(ours_e[n]["error_mm"]["mean"] < peer["expressions"][n]["error_mm"]["mean"] for n in common)
            ratio = float(ours / theirs) if theirs > 0 else float("inf")
            every = th.get("peer_every_expression", True)
            out[f"{sub}: better than template fitting (mean error ratio, ours/theirs)"] = {
                "value": f"{ratio:.2f} ({ours:.2f} vs {theirs:.2f} mm; lower on {wins}/{len(common)})",
                "threshold": f"<= {th['peer_ratio']}" + (" and lower on every expression" if every else ""),
                "pass": bool(ratio <= th["peer_ratio"] and (wins == len(common) or not every))}
        else:
            out[f"{sub}: better than template fitting"] = {"value": res.get("peer_error", "not run"),
                                                           "threshold": "peer scored", "pass": False}
        tim = res.get("timing", {})
        if tim.get("peak_rss_mb") is not None:
            peak = max(tim["peak_rss_mb"], res.get("cold", {}).get("peak_rss_mb", 0.0))
            out[f"{sub}: peak memory of a build"] = {"value": f"{peak:.0f} MB", "threshold": f"< {th['peak_rss_mb']:.0f} MB",
                                                     "pass": bool(peak < th["peak_rss_mb"])}
        if not quick and tim.get("per_expression_median_s") is not None:
            v = tim["per_expression_median_s"]
            out[f"{sub}: stages 2-7 per expression (median, {res['resolution']}x{res['resolution']})"] = {
                "value": f"{v:.2f} s", "threshold": f"< {th['per_expression_s']} s",
                "pass": bool(v < th["per_expression_s"])}
        if not quick:
            n = res.get("cold", {}).get("expressions")
            wall = res.get("cold", {}).get("process_s")
            if n and wall is not None and len(n) >= 12:
                out[f"{sub}: {len(n)}-expression rig end to end (2 jobs)"] = {
                    "value": f"{wall:.1f} s", "threshold": f"< {th['rig_12_s']} s (for 12)",
                    "pass": bool(wall < th["rig_12_s"])}
    return out


# ============================================================================ report

def _f(x, nd=2):
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "-"
    return f"{x:.{nd}f}"


def markdown(report: dict) -> str:
    """bench.md: verdict, per-subject accuracy and texture tables, ablations, timings, machine."""
    m = report["machine"]
    lines = [f"# scanrig benchmark ({'quick' if report['quick'] else 'full'})", "",
             f"Machine: {m['cpu']}, {m['cores']} cores, {m['memory_gb']} GB; {m['platform']}; Python {m['python']}; "
             f"scanrig {m['scanrig']}.  Total bench time {report['total_s']:.0f} s.", "",
             "## Verdict", "", "| target | value | threshold | pass |", "|---|---|---|---|"]
    for k, v in report["verdict"].items():
        lines.append(f"| {k} | {v['value']} | {v['threshold']} | {'yes' if v['pass'] else '**NO**'} |")
    lines.append("")
    lines.append(f"**{'PASSED' if report['passed'] else 'FAILED'}**")
    for sub, res in report["subjects"].items():
        lines += ["", f"## Subject `{sub}`", ""]
        if "error" in res:
            lines += [f"Not run: {res['error']}", ""]
            continue
        sc, pe = res.get("score", {}), res.get("peer_score", {})
        lines += [f"{len(sc.get('expressions', {}))} expressions, maps {res['resolution']}x{res['resolution']}, "
                  f"{sc.get('vertices', 0)} rig vertices of which {sc.get('scored', 0)} scored (face skin); "
                  f"synthesised in {res.get('synth_s', 0):.1f} s.", "",
                  "### Correspondence error (mm) over the face skin: ours vs template fitting", "",
                  "| expression | motion mean | motion p95 | ours mean | median | p95 | max | surface | "
                  "rigid part (deg / mm) | after rigid | ICP alignment vs truth (deg / mm) | template mean | p95 | max | "
                  "surface |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for n, e in sc.get("expressions", {}).items():
            p = pe.get("expressions", {}).get(n)
            row = [n, _f(e["motion_mm"]["mean"]), _f(e["motion_mm"]["p95"]), _f(e["error_mm"]["mean"]),
                   _f(e["error_mm"]["median"]), _f(e["error_mm"]["p95"]), _f(e["error_mm"]["max"]),
                   _f(e["surface_mm"]["mean"])]
            rg = e.get("rigid")
            row += [f"{rg['rotation_deg']:.2f} / {rg['displacement_mm']:.2f}" if rg else "-",
                    _f(e.get("error_after_rigid_mm", {}).get("mean"))]
            al = res.get("alignment", {}).get(n)
            row += [f"{al['rotation_deg']:.2f} / {al['displacement_mm']:.2f}" if al else "-"]
            row += ([_f(p["error_mm"]["mean"]), _f(p["error_mm"]["p95"]), _f(p["error_mm"]["max"]),
                     _f(p["surface_mm"]["mean"])] if p else ["-"] * 4)
            lines.append("| " + " | ".join(row) + " |")
        lines += ["", "`surface`: mean distance of the shape's vertices to the true expression surface.  "
                  "`rigid part`: the rigid transform that best takes the rig's static skin (true motion "
                  "< 0.2 mm) onto its true position, i.e. the rigid-alignment error (rotation, and the mean "
                  "displacement it makes over the face); `after rigid`: the mean error once it is removed.  "
                  "`ICP alignment vs truth`: `align.align_to_neutral` (stage 3, as the template-fitting peer "
                  "uses it, on the neutral scan's mesh) against the exact alignment from the synth poses: "
                  "rotation error and mean displacement over the face; the build refines this alignment "
                  "from its texture correspondence (`align_refine`), the peer does not.", "",
                  "### Texture drift vs the neutral texture over the face", "",
                  "| expression | ours PSNR (dB) | ours MAD (1/255) | template PSNR (dB) | template MAD (1/255) |",
                  "|---|---|---|---|---|"]
        for n, e in sc.get("expressions", {}).items():
            p = pe.get("expressions", {}).get(n, {})
            t, pt = e.get("texture", {}), p.get("texture", {})
            lines.append(f"| {n} | {_f(t.get('psnr_db'), 1)} | {_f(t.get('mad', np.nan) * 255, 2)} | "
                         f"{_f(pt.get('psnr_db'), 1)} | {_f(pt.get('mad', np.nan) * 255, 2)} |")
        lines += ["", "### Ablations", "",
                  "| correspondence | mean error (mm) | worst mean | worst p95 | worst PSNR (dB) | build (s) |",
                  "|---|---|---|---|---|---|"]
        rows = [("both (the rig)", sc.get("summary", {}), res.get("cold", {}).get("process_s"))]
        rows += [(k, a.get("score", {}).get("summary", {}), a.get("build", {}).get("process_s"))
                 for k, a in res.get("ablations", {}).items() if "score" in a]
        rows += [("template fitting", pe.get("summary", {}), res.get("peer_timing", {}).get("wall_s"))]
        for label, s, t in rows:
            lines.append(f"| {label} | {_f(s.get('error_mean_mm'))} | {_f(s.get('error_mean_worst_mm'))} | "
                         f"{_f(s.get('error_p95_worst_mm'))} | {_f(s.get('psnr_min_db'), 1)} | {_f(t, 1)} |")
        for k, a in res.get("ablations", {}).items():
            if "score" not in a:
                lines.append(f"| {k} | not run: {a.get('error', '?')} | | | | |")
        tim = res.get("timing", {})
        nr, nj = tim.get("runs", 0), tim.get("jobs", 1)
        lines += ["", f"### Speed ({f'median of {nr} runs' if nr > 1 else 'one run'}, {nj} job{'s' if nj != 1 else ''}"
                  f"{', no cache' if res.get('timed_runs') else ', the cold build'})", "",
                  "| stage | median (s) | max (s) |", "|---|---|---|"]
        for k, v in tim.get("neutral_median_s", {}).items():
            lines.append(f"| neutral: {k[:-2]} | {_f(v, 3)} | |")
        for k in EXPRESSION_STAGES:
            if k in tim.get("stage_median_s", {}):
                lines.append(f"| per expression: {k[:-2]} | {_f(tim['stage_median_s'][k], 3)} | "
                             f"{_f(tim['stage_max_s'][k], 3)} |")
        cold = res.get("cold", {})
        lines += ["", "| figure | value |", "|---|---|",
                  f"| stages 2-7 per expression, median over expressions | {_f(tim.get('per_expression_median_s'), 3)} s |",
                  f"| rig build, {tim.get('expressions', 0)} expressions, 1 job (in-process / whole process) | "
                  f"{_f(tim.get('build_median_s'), 1)} s / {_f(tim.get('process_median_s'), 1)} s |",
                  f"| first (cold) build, {len(cold.get('expressions', []))} expressions, 2 jobs (in-process / "
                  f"whole process) | {_f(cold.get('build_s'), 1)} s / {_f(cold.get('process_s'), 1)} s |",
                  f"| peak memory of a build (VmHWM) | {_f(max(tim.get('peak_rss_mb', 0), cold.get('peak_rss_mb', 0)), 0)} MB |"]
        pt = res.get("peer_timing", {})
        if pt:
            md = pt.get("median_s", {})
            lines += [f"| template fitting per expression, median (landmarks / align / non-rigid ICP / texture) | "
                      f"{_f(md.get('total_s'), 2)} s ({_f(md.get('landmarks_s'), 2)} / {_f(md.get('align_s'), 2)} / "
                      f"{_f(md.get('nricp_s'), 2)} / {_f(md.get('texture_s'), 2)}) |",
                      f"| template fitting, all expressions ({pt.get('workers', 1)} worker processes) | "
                      f"{_f(pt.get('wall_s'), 1)} s |"]
        ph = res.get("phase_s", {})
        lines += ["", "Bench time by phase: " + ", ".join(f"{k.replace('_', ' ')} {v:.0f} s" for k, v in ph.items())
                  + "."]
    lines += ["", "## Method", "",
              "Ground truth from `scanrig synth`: each rig vertex is projected onto the neutral subject mesh "
              "(through the neutral scan's exact pose); the same skin point (triangle + barycentric) on each "
              "expression of the subject is its true position.  Error = distance from the rig's vertex, in mm, "
              "over the vertices on face skin.  Texture drift: PSNR/MAD of each expression texture against "
              "the neutral texture over the face texels.  Template fitting: the rig's own neutral mesh deformed "
              "onto each rigidly aligned expression scan by landmark-constrained non-rigid ICP (Amberg et al. "
              "2007, as `trimesh.registration.nricp_amberg`), texture by closest point.  See benchmarks/README.md.",
              ""]
    return "\n".join(lines)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if np.isfinite(v) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, Path):
        return str(x)
    return x


# ============================================================================ the benchmark

def _synthesize(subject: str, out: Path, expressions, *, unit: str) -> tuple[float, list[str]]:
    """Synthesise the scans; (seconds, scan names in the synth's order)."""

    t = time.perf_counter()
    result = synthesize(out, subject=subject, expressions=expressions, seed=0, unit=unit)
    return time.perf_counter() - t, list(result.expressions)


#: The end-to-end wall-time target is for a rig of this many expressions.
WALL_EXPRESSIONS = 12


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


def bench_subject(subject: str, work: Path, *, quick: bool, runs: int, log, peer_workers: int = 2) -> dict:
    """Everything measured for one subject (see the module docstring)."""

    mode = "quick" if quick else "full"
    resolution = 512 if quick else 1024
    names = EXPRESSIONS[mode].get(subject)
    scans = work / subject / "scans"
    res: dict = {"subject": subject, "resolution": resolution, "phase_s": {}}
    t = time.perf_counter()
    log(f"{subject}: synthesising scans")
    res["synth_s"], scan_names = _synthesize(subject, scans, names, unit="cm" if subject == "ict" else "mm")
    res["phase_s"]["synth"] = time.perf_counter() - t
    gt = load_groundtruth(scans / "groundtruth")
    neutral_name = gt_neutral_name(gt)
    expr_names = [n for n in scan_names if n != neutral_name]

    # The cold build gives the end-to-end wall time: with more expressions than the target's 12 (and
    # timed runs to take the full rig from) it builds exactly 12, so the target is measured, not scaled.
    cold_scans = scans
    if runs > 0 and len(expr_names) > WALL_EXPRESSIONS:
        cold_scans = _subset(scans, [neutral_name, *expr_names[:WALL_EXPRESSIONS]], work / subject / "scans-12")
    t = time.perf_counter()
    log(f"{subject}: cold build (2 jobs, {len(expr_names) if cold_scans is scans else WALL_EXPRESSIONS} expressions)")
    res["cold"] = run_build(cold_scans, work / subject / "rig", resolution=resolution, jobs=2, use_cache=True)
    res["phase_s"]["cold_build"] = time.perf_counter() - t
    if "error" in res["cold"]:
        res["error"] = f"the build failed: {res['cold']['error']}"
        return res
    timed = []
    t = time.perf_counter()
    for i in range(runs):
        log(f"{subject}: timed build {i + 1}/{runs} (1 job, no cache)")
        timed.append(run_build(scans, work / subject / "rig-timed", resolution=resolution, jobs=1, use_cache=False))
    ok_timed = [r for r in timed if "error" not in r]
    res["timed_runs"] = [{k: v for k, v in r.items() if k != "quality"} for r in timed]
    # --quick (runs=0): the cold build's figures stand in (speed is not asserted there)
    res["timing"] = timing_summary(timed or [res["cold"]])
    res["phase_s"]["timed_builds"] = time.perf_counter() - t
    # the rig that is scored: every expression (the cold rig, or a timed run's when the cold one is the subset)
    if cold_scans is scans:
        rig_dir, res["quality"] = work / subject / "rig", res["cold"].get("quality", {})
    elif ok_timed:
        rig_dir, res["quality"] = work / subject / "rig-timed", ok_timed[-1].get("quality", {})
    else:
        res["error"] = f"the timed builds failed: {timed[-1].get('error')}"
        return res
    res["scored_rig"] = rig_dir.name

    t = time.perf_counter()
    log(f"{subject}: scoring the rig")
    res["score"] = score_rig_dir(rig_dir, gt)
    res["phase_s"]["score"] = time.perf_counter() - t

    t = time.perf_counter()
    log(f"{subject}: template fitting ({peer_workers} workers)")
    try:
        peer = run_peer(scans, rig_dir, neutral_name=neutral_name, workers=peer_workers, log=log)
        res["peer_score"] = score_rig(peer["neutral"], peer["shapes"], gt, neutral_name=peer["neutral_name"],
                                      faces=peer["faces"], uv=peer["uv"], neutral_texture=peer["neutral_texture"],
                                      textures=peer["textures"])
        res["peer_timing"] = peer["timings"]
        res["alignment"] = alignment_errors(peer["alignments"], gt, neutral_name, peer["neutral_mm_per_unit"],
                                            np.asarray(peer["neutral"]) * peer["neutral_mm_per_unit"])
        if peer["errors"]:
            res["peer_errors"] = peer["errors"]
    except (ScanrigError, ValueError) as exc:
        res["peer_error"] = str(exc)
    res["phase_s"]["template_fit"] = time.perf_counter() - t

    t = time.perf_counter()
    res["ablations"] = {}
    if supports_correspondence():
        for mode_name in ABLATIONS:
            log(f"{subject}: ablation correspondence={mode_name}")
            out = work / subject / f"rig-{mode_name}"
            b = run_build(scans, out, resolution=resolution, jobs=2, use_cache=False, correspondence=mode_name)
            entry = {"build": {k: v for k, v in b.items() if k != "quality"}}
            if "error" in b:
                entry["error"] = b["error"]
            else:
                entry["score"] = score_rig_dir(out, gt)
            res["ablations"][mode_name] = entry
    else:
        for mode_name in ABLATIONS:
            res["ablations"][mode_name] = {"error": "pipeline.build has no `correspondence` option yet"}
    res["phase_s"]["ablations"] = time.perf_counter() - t
    return res


def gt_neutral_name(gt) -> str:
    return "neutral" if "neutral" in gt.poses else sorted(gt.poses)[0]


def run_bench(out: str | Path, *, quick: bool = False, subject: str = "all", runs: int = 3, console=None,
              keep: bool = False, work_dir: str | Path | None = None) -> dict:
    """Run the benchmark; write ``out/bench.json`` and ``out/bench.md``; return the summary.

    Parameters
    ----------
    out : path
        Folder for the results (created).
    quick : bool
        CI size: the builtin subject, 5 expressions, 512x512 maps, one build; asserts
        :data:`QUICK_FLOOR` instead of :data:`TARGETS`.
    subject : "builtin", "ict" or "all"
        ``--quick`` always uses the builtin subject.
    runs : int
        Timed repetitions of the build (medians reported); none in quick mode, where
        the cold build's figures are reported.
    console : rich Console, optional
        Progress lines go there (stderr by default).
    keep : bool
        Keep the scans and rigs (in ``out/work``) instead of a temporary folder.

    Returns
    -------
    dict
        ``verdict`` (target -> value, threshold, pass), ``passed``, ``files``, ``total_s``.
    """
    if console is None:

        console = Console(stderr=True)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if subject not in ("builtin", "ict", "all"):
        raise InputError(None, f"--subject {subject!r}: choose builtin, ict or all")
    subjects = ["builtin"] if quick else (["builtin", "ict"] if subject == "all" else [subject])
    runs = 0 if quick else max(1, int(runs))
    t0 = time.perf_counter()

    def log(msg: str) -> None:
        console.print(f"bench [{time.perf_counter() - t0:6.1f} s] {msg}", highlight=False)

    tmp = None
    if work_dir is not None:
        work = Path(work_dir)
    elif keep:
        work = out / "work"
    else:
        tmp = tempfile.mkdtemp(prefix="scanrig-bench-")
        work = Path(tmp)
    results = {}
    try:
        for sub in subjects:
            try:
                results[sub] = bench_subject(sub, work, quick=quick, runs=runs, log=log)
            except (ScanrigError, ValueError) as exc:
                results[sub] = {"subject": sub, "error": f"{type(exc).__name__}: {exc}"}
                log(f"{sub}: {exc}")
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    v = verdict(results, quick=quick)
    report = {"quick": quick, "machine": machine_info(), "subjects": results, "verdict": v,
              "passed": bool(v) and all(x["pass"] for x in v.values()), "total_s": time.perf_counter() - t0,
              "targets": QUICK_FLOOR if quick else TARGETS}

    write_text(out / "bench.json", json.dumps(_jsonable(report), indent=1))
    write_text(out / "bench.md", markdown(report))
    log(f"done in {report['total_s']:.0f} s: {out / 'bench.md'} ({'passed' if report['passed'] else 'FAILED'})")
    for k, x in v.items():
        console.print(f"  {'PASS' if x['pass'] else 'FAIL'}  {k}: {x['value']} ({x['threshold']})", highlight=False)
    return {"verdict": v, "passed": report["passed"], "total_s": report["total_s"],
            "files": [str(out / "bench.json"), str(out / "bench.md")]}


def main(argv: list[str] | None = None) -> int:
    """``python -m scanrig.bench [--quick] [--subject S] [--runs N] [--out DIR]``."""
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "_build":
        return _runner_main(argv[1:])
    if argv and argv[0] == "_peer":
        return _peer_worker_main(argv[1:])
    p = argparse.ArgumentParser(prog="python -m scanrig.bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="bench-results", help="folder for bench.json and bench.md")
    p.add_argument("--quick", action="store_true", help="small and fast (CI)")
    p.add_argument("--subject", default="all", help="builtin, ict or all")
    p.add_argument("--runs", type=int, default=3, help="timed repetitions of the build")
    p.add_argument("--keep", action="store_true", help="keep scans and rigs in OUT/work")
    a = p.parse_args(argv)
    try:
        summary = run_bench(a.out, quick=a.quick, subject=a.subject, runs=a.runs, keep=a.keep)
    except ScanrigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(_jsonable(summary["verdict"]), indent=2))
    return 0 if summary["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
