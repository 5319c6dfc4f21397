"""Landmarks are evidence, not the judge: five landmarks 15 mm off do not spoil an expression.

The built-in virtual subject's smile and jawOpen scans at 512x512.  The smile's landmarks are
given by hand (``smile.landmarks.json``, which always wins over detection), copied from the
detector with five of them moved 15 mm in random directions.  The rig is scored against the
subject's exact ground truth, against a build with the detector's own landmarks.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from scanrig.bench.score import score_rig_object
from scanrig.landmarks import detect_landmarks, landmarks_to_json, manual_landmarks_path
from scanrig.pipeline import build
from scanrig.scans import load_scan
from scanrig.synth import synthesize

pytestmark = pytest.mark.slow

#: The five landmarks moved: a nose-bridge point (rigid, used by the alignment), an upper lid, a
#: mouth corner, the lower lip's middle and the chin.
CORRUPTED = (28, 37, 48, 57, 8)
OFF_MM = 15.0


@pytest.fixture(scope="module")
def rigs(tmp_path_factory):
    root = tmp_path_factory.mktemp("evidence")
    clean, bad = root / "clean", root / "bad"
    synthesize(clean, subject="builtin", expressions=["neutral", "smile", "jawOpen"], seed=1)
    synthesize(bad, subject="builtin", expressions=["neutral", "smile", "jawOpen"], seed=1)
    scan = load_scan(bad / "smile.obj", name="smile")
    lm = detect_landmarks(scan)
    rng = np.random.default_rng(3)
    direction = rng.normal(size=(len(CORRUPTED), 3))
    points = lm.points.copy()
    points[list(CORRUPTED)] += OFF_MM * direction / np.linalg.norm(direction, axis=1, keepdims=True)  # scans in mm
    lm.points = points
    manual_landmarks_path(bad / "smile.obj").write_text(landmarks_to_json(lm))
    return ((clean, build(clean, root / "rig-clean", resolution=512, jobs=2)),
            (bad, build(bad, root / "rig-bad", resolution=512, jobs=2)))


def test_the_corrupted_landmarks_are_set_aside(rigs):
    _, (bad, rig) = rigs
    quality = rig.metadata["quality"]["smile"]
    assert quality["landmarks"] == "manual"
    assert set(CORRUPTED) <= set(quality["landmarks_rejected"]), quality["landmarks_rejected"]
    assert len(quality["landmarks_rejected"]) <= len(CORRUPTED) + 3
    assert json.loads((bad.parent / "rig-bad" / "rig.json").read_text())["quality"]["smile"]["landmarks_rejected"]


def test_the_rig_stays_within_the_accuracy_targets(rigs):
    (clean, rig_clean), (bad, rig_bad) = rigs
    good = score_rig_object(rig_clean, clean)["expressions"]["smile"]["error_mm"]
    spoilt = score_rig_object(rig_bad, bad)["expressions"]["smile"]["error_mm"]
    assert spoilt["mean"] <= 0.7 and spoilt["p95"] <= 2.0, spoilt
    assert spoilt["mean"] <= good["mean"] + 0.1 and spoilt["p95"] <= good["p95"] + 0.3, (good, spoilt)
