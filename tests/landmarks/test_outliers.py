"""landmarks.landmark_outliers: detector misses found among true expression motion.

The true landmark motion comes from the virtual subjects' ground truth (the built-in head's
expressions, and the ICT-FaceKit subject's 53 ARKit expressions where ../shared has it), never
from the detector being tested elsewhere.
"""

from __future__ import annotations

import numpy as np
import pytest

from scanrig.align import RIGID_LANDMARKS
from scanrig.landmarks import MAX_NEIGHBOUR_DEVIATION_MM, landmark_outliers
from scanrig.synth import get_subject

OK = np.ones(68, dtype=bool)


def _motions(subject):
    neutral = subject.vertices[subject.landmarks]
    return neutral, {n: e[subject.landmarks] for n, e in subject.expressions.items()}


@pytest.fixture(scope="module")
def builtin():
    return _motions(get_subject("builtin"))


@pytest.fixture(scope="module")
def ict(ict_dir):
    return _motions(get_subject("ict", ict_dir=ict_dir))


def _check_true_motion_is_kept(neutral, expressions):
    for name, moved in expressions.items():
        out = landmark_outliers(moved, neutral, OK, rigid=RIGID_LANDMARKS)
        assert not out.any(), (name, np.flatnonzero(out))


def test_true_motion_of_every_builtin_expression_is_kept(builtin):
    _check_true_motion_is_kept(*builtin)


@pytest.mark.shared
def test_true_motion_of_every_ict_expression_is_kept(ict):
    _check_true_motion_is_kept(*ict)


def test_five_landmarks_15_mm_off_are_found_in_every_builtin_expression(builtin):
    neutral, expressions = builtin
    rng = np.random.default_rng(7)
    false_alarms = []
    for name, moved in expressions.items():
        for _ in range(10):
            bad = rng.choice(68, size=5, replace=False)
            direction = rng.normal(size=(5, 3))
            corrupted = moved.copy()
            corrupted[bad] += 15.0 * direction / np.linalg.norm(direction, axis=1, keepdims=True)
            out = landmark_outliers(corrupted, neutral, OK, rigid=RIGID_LANDMARKS)
            assert out[bad].all(), (name, sorted(bad), np.flatnonzero(out))
            false_alarms.append(int(out.sum()) - 5)
    # good landmarks set aside with the misses (clustered misses leave their neighbours unvouched)
    assert np.mean(false_alarms) <= 1.5 and max(false_alarms) <= 6, false_alarms


def test_a_shifted_set_is_rejected_whole_and_unknown_landmarks_never_flagged(builtin):
    neutral, expressions = builtin
    moved = expressions["smile"]
    assert landmark_outliers(moved + [0.0, 12.0, 0.0], neutral, OK, rigid=RIGID_LANDMARKS).all()
    valid = OK.copy()
    valid[[30, 19]] = False
    corrupted = moved.copy()
    corrupted[19] += 40.0
    out = landmark_outliers(corrupted, neutral, valid, rigid=RIGID_LANDMARKS)
    assert not out[~valid].any() and not out.any()


def test_limit_is_between_true_motion_and_a_miss():
    assert 4.0 < MAX_NEIGHBOUR_DEVIATION_MM < 10.0
