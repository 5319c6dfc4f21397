"""Closing eyes close (issue 10, item 5), scored against the virtual subject's ground truth.

Population tuning subject 101 (an ICT-FaceKit identity, RealSense-like scans in metres, baked
light, a fringe) is scanned neutral and blinking and built at 512x512.  The lids' closure is
measured on the rig's vertices nearest the truth's lid vertices
(:func:`scanrig.bench.lid_closures`).  With the detector's lid points alone the rig's lids
closed 4-6 % of the way on this subject (the truth: 77 %); with the lids refined on the maps
(:func:`scanrig.landmarks.refine_lids`) 50-58 %.  Since the map makes room below the chin for an
open jaw (:data:`scanrig.unwrap.CHIN_ROOM`), its rows are 20 % coarser, and this subject's right
eye no longer passed the neutral's first sclera test (its threshold 0.78 is under
:data:`scanrig.landmarks.MIN_THRESHOLD`, 1.0): it closed on the detector's points, 36 % (47 % of
the truth's).  Split again over the pixels lighter than the skin
(:data:`scanrig.landmarks.LIGHT_MIN_THRESHOLD`) it is refined: 52 % of the truth's, the left 69 %;
with the upper margin above the sclera that shows (:data:`scanrig.landmarks.UPPER_LID_INSET`) 66 % and
68 %.
"""

from __future__ import annotations

import numpy as np
import pytest

from scanrig.bench import lid_closures
from scanrig.bench.score import load_groundtruth, score_rig_object
from scanrig.pipeline import build
from scanrig.synth import draw_variation, synthesize_variation

pytestmark = pytest.mark.slow

SEED = 101
#: Each closing eye closes at least this share of the truth's closure (today 0.66 and 0.68; the right
#: eye 0.47 without its second sclera split, 0.52 without the inset).
MIN_SHARE = 0.55


@pytest.fixture(scope="module")
def blink_rig(tmp_path_factory, ict_dir):
    root = tmp_path_factory.mktemp("lids")
    synthesize_variation(root / "scans", draw_variation(SEED), expressions=["neutral", "blink"], ict_dir=ict_dir)
    rig = build(root / "scans", root / "rig", resolution=512, use_cache=False)
    return rig, load_groundtruth(root / "scans" / "groundtruth")


def test_the_blink_closes_the_lids(blink_rig):
    rig, gt = blink_rig
    ours, truth = lid_closures(rig, gt, "neutral")
    assert {"blink right", "blink left"} <= set(truth), truth
    for eye, t in truth.items():
        assert ours[eye] is not None and ours[eye] >= MIN_SHARE * t, (eye, ours[eye], t)


def test_and_the_face_around_them_stays_accurate(blink_rig):
    rig, gt = blink_rig
    score = score_rig_object(rig, gt)["expressions"]["blink"]["error_mm"]
    assert score["mean"] < 0.6 and score["p95"] < 1.6, score
    assert np.isfinite(score["max"])


#: Population tuning subject 684: Kinect v1 colour, glasses rims round the eyes, make-up.  Its
#: left eye's sclera stands 1.1 ring spreads above the lid (the rims and the eye shadow in the
#: skin ring widen the spread): under the second split's bound before it was lowered
#: (:data:`scanrig.landmarks.LIGHT_MIN_SEPARATION`, 1.5 -> 1.0), and that eye closed 2 % of the
#: truth's closure (today about 100 %).  Its right eye still fails the split (its threshold 0.67
#: is under :data:`scanrig.landmarks.LIGHT_MIN_THRESHOLD`) and closes 12 %: not asserted.
GLASSES_SEED = 684


def test_an_eye_behind_glasses_rims_closes(tmp_path, ict_dir):
    synthesize_variation(tmp_path / "scans", draw_variation(GLASSES_SEED), expressions=["neutral", "blink"],
                         ict_dir=ict_dir)
    rig = build(tmp_path / "scans", tmp_path / "rig", resolution=512, use_cache=False)
    ours, truth = lid_closures(rig, load_groundtruth(tmp_path / "scans" / "groundtruth"), "neutral")
    assert ours.get("blink left") is not None and ours["blink left"] >= MIN_SHARE * truth["blink left"], (ours, truth)
