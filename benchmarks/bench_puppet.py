"""Benchmark: puppeteering speed and retargeting accuracy on videos of rigs with known weights.

Two subjects, each rendered at 640x480 with known weights and head motion over time, written as
an MP4 and run through ``scanrig puppet --video``; the recovered weights are compared with the
truth on the expressions that move landmarks (``observable``):

* ``photo``: tests/_synthrig.py's photo rig (the public-domain astronaut portrait on a height-field
  mesh, expressions moving the mesh around dlib's landmarks, per-expression textures);
* ``builtin``: a rig built by ``scanrig build`` from the built-in virtual subject's scans
  (``scanrig synth --subject builtin``, every expression but ``smileBlink``, which is ``smile``
  plus ``blink`` and so cannot be told apart from them).

Each is measured with the dense optical-flow refinement (the default), the same without the
neutral's adaptation (`--no-neutral-adaptation`: this take never rests, see ``MODES``) and with
landmarks only.

Run: .venv/bin/python benchmarks/bench_puppet.py [--frames 300] [--subject photo|builtin|both]
(prints one JSON object)
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from _synthrig import make_photo_rig  # noqa: E402
from scanrig.puppet import render_rig, run_puppet  # noqa: E402
from scanrig.rig import Rig  # noqa: E402


def make_builtin_rig(out: Path) -> None:
    """Scans of the built-in virtual subject, then the real pipeline."""
    from scanrig.pipeline import build
    from scanrig.synth import synthesize
    from scanrig.synth.builtin import builtin_subject

    subject = builtin_subject()
    names = [n for n in subject.expressions if n != "smileBlink"]
    synthesize(out / "scans", subject=subject, expressions=names, seed=0)
    build(out / "scans", out / "rig", jobs=2)


#: mode -> run_puppet options.  The take never rests (every expression rises and falls six times
#: in 10 s), so the neutral's adaptation, which learns the face at rest from the calmest frames,
#: takes mild expressions for the rest: ``dense_no_adaptation`` is the solver's regression check.
MODES = {"dense": {"dense": True}, "dense_no_adaptation": {"dense": True, "adapt_neutral": False},
         "landmarks_only": {"dense": False}}


def virtual_take(rig: Rig, frames: int, fps: float, seed: int = 1) -> np.ndarray:
    """(frames, K) weights in [0, 1]: every expression rises and falls a few times, often together."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / fps
    truth = np.zeros((frames, len(rig.names)))
    for k in range(len(rig.names)):
        for _ in range(max(2, frames // 50)):
            c, width, amp = rng.uniform(0, frames / fps), rng.uniform(0.6, 1.4), rng.uniform(0.5, 1.0)
            truth[:, k] += amp * 0.5 * (1 + np.cos(np.clip((t - c) / width, -1, 1) * np.pi)) * (np.abs(t - c) < width)
    return np.clip(truth, 0, 1)


def measure(rig_dir: Path, work: Path, frames: int, fps: float) -> dict:
    rig = Rig.load(rig_dir)
    truth = virtual_take(rig, frames, fps)
    t = np.arange(frames) / fps
    video = work / "virtual.mp4"
    out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), fps, (640, 480))
    t0 = time.perf_counter()
    for i in range(frames):
        img = render_rig(rig, truth[i], face_width=0.35, yaw=12 * np.sin(2 * np.pi * 0.25 * t[i]),
                         pitch=6 * np.sin(2 * np.pi * 0.17 * t[i] + 1), roll=4 * np.sin(2 * np.pi * 0.13 * t[i]),
                         shift=(20 * np.sin(t[i]), 10 * np.cos(0.7 * t[i])))
        out.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    out.release()
    result = {"frames": frames, "video": "640x480 mp4v", "render_s": round(time.perf_counter() - t0, 1)}
    for mode, options in MODES.items():
        t0 = time.perf_counter()
        res = run_puppet(rig_dir, video=video, **options)
        total_s = time.perf_counter() - t0
        obs = [rig.names.index(n) for n in res.observable]
        err = np.abs(res.weights[:, obs] - truth[:, obs])
        result[mode] = {
            "processing_fps": round(res.fps, 1),
            "wall_s_including_setup_and_calibration": round(total_s, 2),
            "face_detections": res.detections, "frames_without_face": res.frames_without_face,
            "mae": round(float(err.mean()), 4),
            "mae_per_expression": {n: round(float(e), 4) for n, e in zip(res.observable, err.mean(0))},
            "corr_per_expression": {n: round(float(np.corrcoef(res.weights[:, k], truth[:, k])[0, 1]), 3)
                                    for n, k in zip(res.observable, obs)},
        }
        result["observable"] = res.observable
        result["unobservable"] = [n for n in rig.names if n not in res.observable]
    return result


def main(frames: int = 300, fps: float = 30.0, subjects=("photo", "builtin")) -> dict:
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for subject in subjects:
            work = tmp / subject
            work.mkdir()
            if subject == "photo":
                make_photo_rig(work / "rig")
            else:
                make_builtin_rig(work)
            out[subject] = measure(work / "rig", work, frames, fps)
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--subject", choices=["photo", "builtin", "both"], default="both")
    a = ap.parse_args()
    print(json.dumps(main(a.frames, subjects=("photo", "builtin") if a.subject == "both" else (a.subject,)), indent=2))
