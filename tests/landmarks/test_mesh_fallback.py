"""The MediaPipe fallback of stage 2: a scan on which dlib finds no face in any view still gets
its 68 landmarks, good enough to give the scan's unit.

Population tuning seed 102 (a holed Kinect-v1-like scan of a dark face) was such a scan until
the eye corners were bridged across the scan's holes (:func:`scanrig.landmarks.lift_to_surface`):
dlib's detections there were refused for want of eye corners on the surface.  dlib now finds it;
the fallback is tested on the same scan with dlib made to find nothing."""

from __future__ import annotations

import time

import numpy as np
import pytest

from scanrig.core import StageError
from scanrig.landmarks import (
    MESH_TO_IBUG68,
    DlibDetector,
    detect_landmarks,
    estimate_mm_per_unit,
    shape_plausibility,
    unit_name,
)
from scanrig.scans import load_scan
from scanrig.synth import draw_variation, synthesize_variation

#: Population tuning seed 102: the built-in head, dark skin, a Kinect-v1-like sensor, scans in metres.
SEED = 102


@pytest.fixture(scope="module")
def hard_scan(tmp_path_factory):
    out = tmp_path_factory.mktemp("seed102")
    synthesize_variation(out, draw_variation(SEED), expressions=["neutral"])
    return load_scan(out / "neutral.obj")


def test_the_mapping_names_68_distinct_mesh_points():
    assert MESH_TO_IBUG68.shape == (68,) and len(set(MESH_TO_IBUG68.tolist())) == 68
    assert MESH_TO_IBUG68.min() >= 0 and MESH_TO_IBUG68.max() < 468  # face points, no iris


def test_dlib_finds_this_holed_scan_now_that_eye_corners_bridge_its_holes(hard_scan):
    lm = detect_landmarks(hard_scan, detector=DlibDetector())
    assert lm.source == "dlib" and lm.valid[[36, 39, 42, 45]].all()
    assert unit_name(estimate_mm_per_unit(lm)) == "m"


@pytest.fixture
def dlib_blind(monkeypatch):
    """dlib finds no face anywhere (as on a scan its HOG detector misses)."""
    monkeypatch.setattr(DlibDetector, "detect", lambda self, image: None)
    monkeypatch.setattr(DlibDetector, "detect_fast", lambda self, image: None)


def test_mediapipe_finds_it_when_dlib_does_not_and_the_unit_follows(hard_scan, dlib_blind):
    with pytest.raises(StageError, match="no face found"):
        detect_landmarks(hard_scan, detector=DlibDetector())
    t0 = time.perf_counter()
    lm = detect_landmarks(hard_scan)
    print(f"fallback detection: {time.perf_counter() - t0:.1f} s")
    assert lm.source.startswith("mediapipe")
    assert lm.valid.sum() >= 50
    assert shape_plausibility(lm.image_points) >= 0.8
    mm = estimate_mm_per_unit(lm)
    assert unit_name(mm) == "m" and abs(mm / 1000.0 - 1) < 0.1
    # the eyes level and the nose between them in the final (frontal) view
    xy = lm.image_points
    right, left = xy[36:42].mean(0), xy[42:48].mean(0)
    iod = np.linalg.norm(left - right)
    assert abs(left[1] - right[1]) < 0.1 * iod
    assert abs(xy[30, 0] - 0.5 * (left[0] + right[0])) < 0.15 * iod
