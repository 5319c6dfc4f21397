"""Benchmark of the correspondence editor: a damaged correspondence fixed by hand, scored against the truth.

A virtual subject (``scanrig.synth``, built-in head, neutral + jawOpen, with exact ground truth) is
damaged the way a bad landmark detection damages it: a ``jawOpen.landmarks.json`` whose lower-lip
and lower inner-lip landmarks (55-59, 64-67) sit on the upper lip, as if the mouth were closed, so
the landmark pre-warp drags the lower lip and chin up.  It is then fixed through
:class:`scanrig.editor.EditorSession`, the API the page calls, the way a user would do it in the
page: twelve pins from the neutral's mouth corners, lower lip, chin and jaw line to where they are on
the expression (the points an undamaged detection finds, standing in for the user's
clicks), and one occlusion mask painted over the open mouth's interior on the expression.

Reported (``--json`` for machine-readable output): the correspondence error against the ground truth
(``scanrig.bench.score_rig``, mm, mean and p95 over the scored face vertices) of the undamaged
expression, the damaged one and the fixed one, as the editor extracts them (before the build's
rig-wide delta cleaning), then of the rig a plain ``scanrig build`` makes from the saved edits files;
the median re-solve time of the edits (wall clock, each edit re-solved as the page does), and the
median time of a page update over HTTP (an edit posted and re-solved, the three changed images and
the 3D preview's vertices fetched).

Usage::

    .venv/bin/python benchmarks/bench_editor.py [--resolution 1024] [--work DIR] [--json]
"""

from __future__ import annotations

import argparse
import http.client
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from scanrig.bench import score_rig, score_rig_dir
from scanrig.editor import EditorServer, EditorSession, empty_edits
from scanrig.pipeline import build
from scanrig.synth import synthesize

NAME = "jawOpen"
LOWER_LIP = [55, 56, 57, 58, 59, 64, 65, 66, 67]  # outer lower lip, inner lower lip (iBUG 68, 0-based)
UPPER_OF = {55: 53, 56: 52, 57: 51, 58: 50, 59: 49, 64: 62, 65: 62, 66: 62, 67: 62}  # their upper-lip partners
PIN_POINTS = [48, 54, 55, 56, 57, 58, 59, 6, 7, 8, 9, 10]  # mouth corners, the lower lip, chin and jaw
OUTER_LIPS = list(range(48, 60))


def _score(session: EditorSession, gt: Path, shape_mm: np.ndarray) -> dict:
    s = session.neutral.mm_per_unit
    res = score_rig(session.neutral.artist.vertices / s, {NAME: shape_mm / s}, gt, neutral_name="neutral")
    e = res["expressions"][NAME]["error_mm"]
    return {"mean_mm": round(e["mean"], 3), "p95_mm": round(e["p95"], 3), "max_mm": round(e["max"], 2)}


def _http(server: EditorServer, path: str, body: bytes | None = None) -> bytes:
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=120)
    headers = {"Host": f"127.0.0.1:{server.port}", **({"Content-Type": "application/json"} if body else {})}
    conn.request("POST" if body is not None else "GET", path, body=body, headers=headers)
    r = conn.getresponse()
    data = r.read()
    conn.close()
    if r.status != 200:
        raise RuntimeError(f"{path}: HTTP {r.status}: {data[:200]!r}")
    return data


def _as_list(xy: np.ndarray) -> list:
    return [[float(x), float(y)] if np.isfinite([x, y]).all() else None for x, y in xy]


def _uv(xy, w: int, h: int) -> list[float]:
    return [float(np.clip((xy[0] + 0.5) / w, 0, 1)), float(np.clip((xy[1] + 0.5) / h, 0, 1))]


def run(resolution: int, work: Path) -> dict:
    scans = work / "scans"
    if not scans.is_dir():
        synthesize(scans, subject="builtin", expressions=["neutral", NAME], seed=0)
    (scans / f"{NAME}.edits.json").unlink(missing_ok=True)
    (scans / f"{NAME}.landmarks.json").unlink(missing_ok=True)
    gt = scans / "groundtruth"
    cache = work / "editor-cache"
    out: dict = {"resolution": resolution, "subject": "builtin seed 0", "expression": NAME}

    # 1. undamaged: the expression as detected, no edits; its landmarks stand in for the user's clicks
    with EditorSession(scans, resolution=resolution, work_dir=cache) as clean:
        h, w = clean.shape
        true_xy = clean.prepared(NAME)[1].copy()
        out["undamaged"] = _score(clean, gt, clean.solve(NAME).shape_mm)
        # the damage: the lower lip's landmarks moved onto the upper lip, saved as the landmarks file
        damaged = true_xy.copy()
        for i, j in UPPER_OF.items():
            damaged[i] = true_xy[j] + [0.0, 2.0 * w / 1024]
        clean.apply(NAME, landmarks_xy=_as_list(damaged))
        clean.save(NAME)
    moved = np.linalg.norm(damaged - true_xy, axis=1)[LOWER_LIP]
    out["damage"] = {"landmarks_moved": LOWER_LIP, "moved_px_median": round(float(np.nanmedian(moved)), 1)}

    # 2. the damaged expression, then the fix through the session API, timing each re-solve
    with EditorSession(scans, resolution=resolution, work_dir=cache) as s:
        t0 = time.perf_counter()
        before = s.solve(NAME)
        out["first_solve_s"] = round(time.perf_counter() - t0, 3)  # landmarks, alignment, unwrap + re-solve
        out["damaged"] = _score(s, gt, before.shape_mm)
        times = []

        def step(**change):
            t = time.perf_counter()
            s.apply(NAME, **change)
            s.solve(NAME)
            times.append(time.perf_counter() - t)

        edits = empty_edits()
        nxy = s.neutral.landmarks_xy
        for i in PIN_POINTS:  # the pins, one edit each as in the page
            edits["pins"].append({"source": _uv(true_xy[i], w, h), "target": _uv(nxy[i], w, h)})
            step(edits=json.loads(json.dumps(edits)))
        out["pins_only"] = _score(s, gt, s.solve(NAME).shape_mm)
        mouth = true_xy[OUTER_LIPS]  # the mouth interior on the expression, painted once: inside the lips
        mouth = mouth[np.isfinite(mouth).all(axis=1)]
        centre = mouth.mean(axis=0)
        edits["occlusion"]["source"].append([_uv(centre + 0.6 * (p - centre), w, h) for p in mouth])
        step(edits=json.loads(json.dumps(edits)))
        fixed = s.solve(NAME)
        out["fixed"] = _score(s, gt, fixed.shape_mm)
        out["edits"] = {"pins": len(edits["pins"]), "masks": 1,
                        "pin_residual_max_px": round(fixed.stats["pins"]["residual_max_px"], 2)}
        for _ in range(3):  # a few more re-solves of the same kind (undo, redo)
            t = time.perf_counter()
            s.undo(NAME)
            s.solve(NAME)
            times.append(time.perf_counter() - t)
            t = time.perf_counter()
            s.redo(NAME)
            s.solve(NAME)
            times.append(time.perf_counter() - t)
        out["resolve_s"] = {"median": round(float(np.median(times)), 3), "max": round(float(np.max(times)), 3),
                            "count": len(times)}
        # what the page waits for: the edit posted, re-solved, the three changed images and the
        # 3D preview's vertices fetched (the browser's drawing is not timed)
        with EditorServer(s) as srv:
            page = []
            for action in ["undo", "redo"] * 3:
                t = time.perf_counter()
                _http(srv, f"/api/expr/{NAME}/{action}", b"{}")
                for kind in ("warped.png", "confidence.png", "filled.png", "shape.bin"):
                    _http(srv, f"/api/expr/{NAME}/{kind}")
                page.append(time.perf_counter() - t)
        out["page_update_s"] = {"median": round(float(np.median(page)), 3), "max": round(float(np.max(page)), 3)}
        s.save(NAME)

    # 3. a plain build from the files the editor saved
    rig_dir = work / "rig"
    t = time.perf_counter()
    build(scans, rig_dir, resolution=resolution, use_cache=False)
    out["build_s"] = round(time.perf_counter() - t, 1)
    e = score_rig_dir(rig_dir, gt)["expressions"][NAME]["error_mm"]
    out["rebuilt_rig"] = {"mean_mm": round(e["mean"], 3), "p95_mm": round(e["p95"], 3), "max_mm": round(e["max"], 2)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--resolution", type=int, default=1024, help="map side of the editor and the build (px)")
    ap.add_argument("--work", type=Path, help="working folder (kept); default a temporary one (removed)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="scanrig-bench-editor-"))
    try:
        out = run(args.resolution, work)
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    if args.json:
        print(json.dumps(out, indent=1))
        return
    print(f"editor benchmark: {out['subject']}, {out['expression']}, {out['resolution']} px maps")
    dmg = out["damage"]
    print(f"  damage: lower-lip landmarks {dmg['landmarks_moved']} moved by {dmg['moved_px_median']} px"
          " (median) onto the upper lip")
    for key, label in (("undamaged", "undamaged, no edits"), ("damaged", "damaged"),
                       ("pins_only", f"+ {len(PIN_POINTS)} pins"), ("fixed", "+ 1 mask: fixed (editor)"),
                       ("rebuilt_rig", "rig rebuilt from the saved edits")):
        r = out[key]
        print(f"  {label:34s} error mean {r['mean_mm']:.3f} mm, p95 {r['p95_mm']:.3f} mm, max {r['max_mm']:.2f} mm")
    ed = out["edits"]
    print(f"  edits: {ed['pins']} pins, {ed['masks']} mask "
          f"(pin residual max {ed['pin_residual_max_px']} px)")
    r = out["resolve_s"]
    print(f"  re-solve: median {r['median']:.3f} s, max {r['max']:.3f} s over {r['count']}; first solve "
          f"{out['first_solve_s']:.2f} s; plain build {out['build_s']} s")
    r = out["page_update_s"]
    print(f"  page update (edit posted, re-solved, 3 images and the 3D preview fetched over HTTP): median {r['median']:.3f} s, "
          f"max {r['max']:.3f} s")


if __name__ == "__main__":
    main()
