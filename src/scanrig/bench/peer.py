"""The template-fitting peer: what scanrig's rig is compared with.

The rig's own neutral artist mesh (the *template*) is fitted to every rigidly aligned
expression scan by landmark-constrained non-rigid ICP (:func:`scanrig.bench.nricp.template_fit`),
its texture sampled from the scan by closest point.  Loading, landmarks, the unit and the rigid
alignment are the pipeline's own stage functions, used as the build uses them, so the comparison
is between the correspondence methods alone.

:func:`run_peer` fits every expression of a built rig, in worker processes
(``python -m scanrig.bench _peer ...``, :func:`peer_worker_main`) that each fit their share of
the expressions one after the other and hand their results back as ``.npz`` + ``.json`` files.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .. import align, landmarks
from ..core import InputError, ScanrigError, transform_points
from ..pipeline import expression_scale
from ..scans import find_scans, load_scan
from .nricp import sample_closest_texture, template_fit
from .score import read_rig_dir

#: A neutral landmark guides the fit only where the template has a vertex this close to it (mm).
LANDMARK_COVER_MM = 5.0

#: Texture size when the rig has no neutral texture to take it from (texels).
DEFAULT_TEXTURE_SIZE = 1024

#: Lines of a failed worker's stderr quoted in its expressions' ``error``.
ERROR_TAIL_LINES = 10

#: One BLAS thread per worker: SuperLU's supernodes call OpenBLAS, whose threads would
#: oversubscribe the cores the workers share (measured 3x slower).
WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

Log = Callable[[str], None]


def _no_log(*_) -> None:
    pass


@dataclass(frozen=True)
class _PeerSetup:
    """What every expression's fit shares.

    ``template_*`` are the rig's neutral mesh in the neutral head frame (mm): vertices (V, 3),
    faces (F, 3), UVs (V, 2), the vertex nearest each of the 68 neutral landmarks and whether
    it is within :data:`LANDMARK_COVER_MM`.  ``neutral_scale`` is the neutral scan's mm per unit,
    ``reference`` its side of the rigid alignment (prepared once, as the pipeline does), and
    ``neutral_texture`` (S, S, 3) the template's texture sampled from the neutral scan.
    """

    rig: dict
    scan_paths: dict
    neutral_scale: float
    reference: align.NeutralReference
    template_mm: np.ndarray
    template_faces: np.ndarray
    template_uv: np.ndarray
    template_landmark_idx: np.ndarray
    template_landmark_ok: np.ndarray
    texture_size: int
    neutral_texture: np.ndarray | None


def _prepare(scans_dir: Path, rig_dir: Path, neutral_name: str) -> _PeerSetup:
    """The template, the neutral scan's landmarks and alignment reference, the neutral texture."""
    rig = read_rig_dir(rig_dir)
    paths = find_scans(scans_dir)
    if neutral_name not in paths:
        raise InputError(scans_dir, f"no neutral scan {neutral_name!r}")
    neutral = load_scan(paths[neutral_name], name=neutral_name)
    lm = landmarks.detect_landmarks(neutral)
    scale = float(landmarks.estimate_mm_per_unit(lm))
    template_mm = rig["neutral"] * scale
    neutral_mm = neutral.vertices * scale
    lm_mm = np.where(lm.valid[:, None], lm.points * scale, 0.0)
    distance, nearest = cKDTree(template_mm).query(lm_mm)
    size = int(rig["neutral_texture"].shape[0]) if rig["neutral_texture"] is not None else DEFAULT_TEXTURE_SIZE
    neutral_texture, _ = sample_closest_texture(template_mm, rig["faces"], rig["uv"], neutral_mm, neutral.faces,
                                                target_uv=neutral.uv, target_texture=neutral.texture,
                                                target_vertex_colors=neutral.vertex_colors, size=size)
    reference = align.prepare_neutral(neutral_mm, neutral.faces, np.where(lm.valid[:, None], lm_mm, np.nan),
                                      lm.valid, path=neutral.path)
    return _PeerSetup(rig=rig, scan_paths=paths, neutral_scale=scale, reference=reference,
                      template_mm=template_mm, template_faces=rig["faces"], template_uv=rig["uv"],
                      template_landmark_idx=nearest.astype(np.int64),
                      template_landmark_ok=lm.valid & (distance < LANDMARK_COVER_MM),
                      texture_size=size, neutral_texture=neutral_texture)


def _fit_expression(setup: _PeerSetup, name: str) -> dict:
    """Template-fit one expression scan with the pipeline's own loading, landmarks, unit and alignment.

    Returns
    -------
    dict
        ``vertices`` (V, 3) float32 in the neutral scan's unit and frame (the rig's), ``texture``
        (S, S, 3) or None, ``iterations``, ``target_faces``, ``landmarks_used``, ``alignment``
        (4x4 list: expression head mm -> neutral head frame), ``mm_per_unit`` (the expression
        scan's) and ``timings`` (s).
    """
    t0 = time.perf_counter()
    scan = load_scan(setup.scan_paths[name], name=name)
    t1 = time.perf_counter()
    lm = landmarks.detect_landmarks(scan)
    scale = expression_scale(landmarks.estimate_mm_per_unit(lm), setup.neutral_scale)
    t2 = time.perf_counter()
    vertices_mm = scan.vertices * scale
    lm_mm = lm.points * scale
    alignment = align.align_to_neutral(vertices_mm, scan.faces, lm_mm, lm.valid, None, None, None, None,
                                       path=scan.path, reference=setup.reference)
    target = transform_points(alignment.matrix, vertices_mm)
    target_lm = transform_points(alignment.matrix, np.where(lm.valid[:, None], lm_mm, 0.0))
    t3 = time.perf_counter()
    use = setup.template_landmark_ok & lm.valid
    fit = template_fit(setup.template_mm, setup.template_faces, target, scan.faces,
                       template_landmarks_idx=setup.template_landmark_idx[use], target_landmarks=target_lm[use],
                       template_uv=setup.template_uv, target_uv=scan.uv, target_texture=scan.texture,
                       target_vertex_colors=scan.vertex_colors, texture_size=setup.texture_size)
    t4 = time.perf_counter()
    return {"name": name, "vertices": (fit.vertices / setup.neutral_scale).astype(np.float32),
            "texture": fit.texture, "iterations": fit.iterations, "target_faces": fit.target_faces,
            "landmarks_used": int(use.sum()), "alignment": np.asarray(alignment.matrix, dtype=float).tolist(),
            "mm_per_unit": float(scale),
            "timings": {"load_s": t1 - t0, "landmarks_s": t2 - t1, "align_s": t3 - t2,
                        "nricp_s": fit.timings["nricp_s"], "decimate_s": fit.timings["decimate_s"],
                        "texture_s": fit.timings["texture_s"], "total_s": t4 - t0}}


@dataclass
class _Fits:
    """Per-expression results (:func:`_fit_expression`, or ``name`` and ``error``), the rig
    (:func:`~scanrig.bench.score.read_rig_dir`), the neutral texture and the preparation
    time (s; the median over workers)."""

    results: dict
    rig: dict
    neutral_texture: np.ndarray | None
    prepare_s: float | None


def _fit_in_turn(scans_dir: Path, rig_dir: Path, names: list[str] | None, neutral_name: str, log: Log) -> _Fits:
    """Fit ``names`` (None: every expression of the rig) one after the other, in this process."""
    t0 = time.perf_counter()
    setup = _prepare(scans_dir, rig_dir, neutral_name)
    prepare_s = time.perf_counter() - t0
    results = {}
    for n in [n for n in (names or setup.rig["names"]) if n in setup.scan_paths]:
        try:
            results[n] = _fit_expression(setup, n)
        except ScanrigError as exc:
            results[n] = {"name": n, "error": str(exc)}
        log(f"template fit {n}")
    return _Fits(results, setup.rig, setup.neutral_texture, prepare_s)


def peer_worker_main(argv: list[str]) -> int:
    """``python -m scanrig.bench _peer ...``: fit some expressions, save them as ``OUT.npz`` + ``OUT.json``.

    The ``.npz`` holds ``neutral_texture`` and, per fitted expression ``n``, ``v_n`` (its
    vertices) and ``t_n`` (its texture, when it has one); the ``.json`` ``prepare_s`` and
    ``results`` (everything else of each result, or its ``error``).
    """
    p = argparse.ArgumentParser(prog="scanrig.bench _peer")
    p.add_argument("--scans", required=True)
    p.add_argument("--rig", required=True)
    p.add_argument("--names", required=True)
    p.add_argument("--neutral", default="neutral")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    fits = _fit_in_turn(Path(a.scans), Path(a.rig), a.names.split(","), a.neutral, _no_log)
    arrays = {"neutral_texture": fits.neutral_texture}
    meta = {"prepare_s": fits.prepare_s, "results": {}}
    for n, x in fits.results.items():
        meta["results"][n] = {k: v for k, v in x.items() if k not in ("vertices", "texture")}
        if "error" not in x:
            arrays[f"v_{n}"] = x["vertices"]
            if x["texture"] is not None:
                arrays[f"t_{n}"] = x["texture"]
    np.savez(a.out + ".npz", **arrays)
    Path(a.out + ".json").write_text(json.dumps(meta, default=float))
    return 0


def _fit_in_workers(scans_dir: Path, rig_dir: Path, neutral_name: str, *, workers: int, started: float,
                    timeout: float, log: Log) -> _Fits:
    """Split the rig's expressions among ``workers`` processes (:func:`peer_worker_main`).

    Every expression a worker leaves unfitted (it failed, or was still running ``timeout``
    seconds after ``started``, a :func:`time.perf_counter` time) gets an ``error``.
    """
    rig = read_rig_dir(rig_dir)
    names = list(rig["names"])
    shares = [names[i::workers] for i in range(workers) if names[i::workers]]
    tmp = Path(tempfile.mkdtemp(prefix="scanrig-peer-"))
    try:
        procs = []
        for i, share in enumerate(shares):
            cmd = [sys.executable, "-m", "scanrig.bench", "_peer", "--scans", str(scans_dir), "--rig", str(rig_dir),
                   "--names", ",".join(share), "--neutral", neutral_name, "--out", str(tmp / f"w{i}")]
            with open(tmp / f"w{i}.err", "w") as err_file:  # a file: a full pipe would stall the worker
                procs.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err_file,
                                              env={**os.environ, **WORKER_ENV}))
        results, neutral_texture, prepare_s = {}, None, []
        for i, (proc, share) in enumerate(zip(procs, shares)):
            try:
                proc.wait(timeout=max(1.0, timeout - (time.perf_counter() - started)))
                err = (tmp / f"w{i}.err").read_text(errors="replace")
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                err = f"timed out after {timeout:.0f} s"
            if proc.returncode != 0 or not (tmp / f"w{i}.json").is_file():
                tail = "\n".join((err or "").strip().splitlines()[-ERROR_TAIL_LINES:])
                for n in share:
                    results[n] = {"name": n, "error": f"template-fit worker failed ({proc.returncode}): {tail}"}
                continue
            meta = json.loads((tmp / f"w{i}.json").read_text())
            prepare_s.append(meta["prepare_s"])
            with np.load(tmp / f"w{i}.npz") as arrays:
                if neutral_texture is None:
                    neutral_texture = arrays["neutral_texture"]
                for n, x in meta["results"].items():
                    if "error" not in x:
                        x["vertices"] = arrays[f"v_{n}"]
                        x["texture"] = arrays[f"t_{n}"] if f"t_{n}" in arrays.files else None
                    results[n] = x
                    log(f"template fit {n}")
        return _Fits(results, rig, neutral_texture, float(np.median(prepare_s)) if prepare_s else None)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def run_peer(scans_dir: Path, rig_dir: Path, *, neutral_name: str = "neutral", workers: int = 2,
             log: Log | None = None, timeout: float = 1800.0) -> dict:
    """The template-fitting peer on every expression of a built rig's scans.

    Parameters
    ----------
    scans_dir, rig_dir : Path
        The scans the rig was built from, and the rig folder (its neutral mesh is the template).
    neutral_name : str
        The neutral scan's name.
    workers : int
        Worker processes sharing the expressions; 1 or fewer: fit in this process.
    log : callable, optional
        Called with a progress line per fitted expression.
    timeout : float
        Seconds for the whole fit; workers still running then are killed.

    Returns
    -------
    dict
        ``neutral`` (V, 3), ``faces``, ``uv``, ``neutral_texture``, ``neutral_name``, ``shapes``
        (name -> (V, 3), rig frame and unit), ``textures``, ``errors`` (name -> message),
        ``timings`` (per expression, medians, the fits' iterations, target sizes and landmarks),
        ``alignments`` (name -> (4x4 expression head mm -> neutral head frame, the expression's
        mm per unit)) and ``neutral_mm_per_unit`` (the rig's).
    """
    log = log or _no_log
    started = time.perf_counter()
    scans_dir, rig_dir = Path(scans_dir), Path(rig_dir)
    if workers <= 1:
        fits = _fit_in_turn(scans_dir, rig_dir, None, neutral_name, log)
    else:
        fits = _fit_in_workers(scans_dir, rig_dir, neutral_name, workers=workers, started=started, timeout=timeout,
                               log=log)
    return _peer_summary(fits, rig_dir, neutral_name=neutral_name, workers=workers,
                         wall_s=time.perf_counter() - started)


def _peer_summary(fits: _Fits, rig_dir: Path, *, neutral_name: str, workers: int, wall_s: float) -> dict:
    """:func:`run_peer`'s result from the fits (see there)."""
    rig = fits.rig
    ok = {n: r for n, r in fits.results.items() if "error" not in r}
    per = {n: r["timings"] for n, r in ok.items()}
    keys = sorted({k for t in per.values() for k in t})
    return {
        "neutral": rig["neutral"], "faces": rig["faces"], "uv": rig["uv"], "neutral_texture": fits.neutral_texture,
        "neutral_name": neutral_name,
        "shapes": {n: r["vertices"] for n, r in ok.items()},
        "textures": {n: r["texture"] for n, r in ok.items() if r["texture"] is not None},
        "errors": {n: r["error"] for n, r in fits.results.items() if "error" in r},
        "timings": {"prepare_s": fits.prepare_s, "wall_s": wall_s, "workers": workers,
                    "per_expression": per,
                    "median_s": {k: float(np.median([t[k] for t in per.values()])) for k in keys} if per else {},
                    "iterations": {n: r["iterations"] for n, r in ok.items()},
                    "target_faces": {n: r["target_faces"] for n, r in ok.items()},
                    "landmarks_used": {n: r["landmarks_used"] for n, r in ok.items()}},
        "alignments": {n: (np.asarray(r["alignment"]), r["mm_per_unit"]) for n, r in ok.items()},
        "neutral_mm_per_unit": rig_scale(rig_dir),
    }


def rig_scale(rig_dir: Path) -> float:
    """Millimetres per unit of a rig folder (its rig.json ``mm_per_unit``), 1 when unknown."""
    try:
        return float(json.loads((Path(rig_dir) / "rig.json").read_text()).get("mm_per_unit", 1.0))
    except (OSError, ValueError):
        return 1.0
