"""The webcam video of a subject acting known weights (``scanrig.synth.webcam``): the truth is where the image shows it.

The puppeteering benchmark (``benchmarks/bench_puppet_subject.py``) scores a solver against these
truths, so the renderer must put each weight into the image: a frame with jawOpen = 1 shows the
chin lower than the neutral frame, by as many pixels as the projected geometry says, and dlib
(independently of the projection) sees the same.  A few frames at 320x240: a few seconds.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from scanrig.landmarks import DlibDetector
from scanrig.synth import blend_subject, draw_variation, expression_schedule, head_motion, make_subject, \
    write_webcam_video
from scanrig.synth.builtin import builtin_subject
from scanrig.synth.webcam import PITCH_DEG, ROLL_DEG, SHIFT_MM, YAW_DEG

NAMES = ["jawOpen", "smile", "blink", "browsUp", "puff", "pucker", "mouthLeft", "sneer"]
CHIN = 8


def test_schedule_has_rests_singles_pairs_and_triples():
    w, segments = expression_schedule(NAMES + ["surprise"], 150, seed=3)
    assert w.shape == (150, 9) and w.dtype == np.float64
    assert w.min() >= 0.0 and w.max() <= 1.0
    assert not w[0].any() and not w[-1].any()  # the take starts and ends at rest
    acting = (w > 0.05).sum(1)
    assert {0, 1, 2, 3} <= set(acting.tolist())
    k = {n: i for i, n in enumerate(NAMES)}
    assert ((w[:, k["browsUp"]] > 0.3) & (w[:, k["jawOpen"]] > 0.3)).any()
    assert ((w[:, k["smile"]] > 0.3) & (w[:, k["blink"]] > 0.3)).any()
    assert (w[:, :8].max(0) >= 0.5).all()  # every core expression acts, at a peak of at least 0.55
    assert not w[:, 8].any()  # a name outside the program never acts
    assert segments[0]["start"] == 0 and segments[-1]["stop"] == 150
    assert all(a["stop"] == b["start"] for a, b in zip(segments, segments[1:]))
    # a name missing from the rig is dropped from its segments
    w2, seg2 = expression_schedule(["jawOpen", "smile"], 150, seed=3)
    assert w2.shape == (150, 2) and all(set(s["active"]) <= {"jawOpen", "smile"} for s in seg2)


def test_head_motion_stays_within_the_amplitudes():
    angles, shift = head_motion(300, 30.0, seed=1)
    assert angles.shape == (300, 3) and shift.shape == (300, 3)
    limits = np.array([YAW_DEG, PITCH_DEG, ROLL_DEG])
    assert (np.abs(angles) <= limits + 1e-9).all() and (np.abs(shift) <= np.array(SHIFT_MM) + 1e-9).all()
    assert np.abs(angles[:, 0]).max() > 0.5 * YAW_DEG  # it does turn
    still = head_motion(10, 30.0, seed=1, scale=0.0)
    assert not still[0].any() and not still[1].any()


def test_blend_is_the_linear_sum_of_the_subject_offsets():
    s = builtin_subject()
    neutral = s.expressions["neutral"]
    assert np.array_equal(blend_subject(s, ["jawOpen", "smile"], [0, 0]), neutral)
    assert np.allclose(blend_subject(s, ["jawOpen"], [1.0]), s.expression("jawOpen"))
    both = blend_subject(s, ["jawOpen", "blink"], [0.5, 1.0])
    assert np.allclose(both - neutral, 0.5 * (s.expression("jawOpen") - neutral) + (s.expression("blink") - neutral))
    with pytest.raises(ValueError):
        blend_subject(s, ["jawOpen"], [1.0, 0.0])


@pytest.mark.parametrize("which", ["builtin", "ict"])
def test_jaw_open_frame_shows_the_chin_lower(which, request, tmp_path):
    if which == "ict":
        subject = make_subject(draw_variation(103), ict_dir=request.getfixturevalue("ict_dir"))
    else:
        subject = builtin_subject()
    w = np.zeros((3, len(NAMES)))
    w[1, NAMES.index("jawOpen")] = 1.0
    video = tmp_path / "take.mp4"
    take = write_webcam_video(subject, NAMES, w, video, seed=5, width=320, height=240, motion=0.0,
                              lighting_change=False)
    assert take.weights.shape == (3, len(NAMES)) and take.landmarks_px.shape == (3, 68, 2)
    assert take.poses.shape == (3, 4, 4) and 55.0 <= take.hfov_deg <= 65.0
    assert np.isclose(take.fx, 160.0 / np.tan(np.radians(take.hfov_deg) / 2))

    cap = cv2.VideoCapture(str(video))
    frames = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    cap.release()
    assert len(frames) == 3 and frames[0].shape == (240, 320, 3)

    # the geometry: the chin drops in the image, and comes back
    drop = take.landmarks_px[1, CHIN, 1] - take.landmarks_px[0, CHIN, 1]
    assert drop > 5.0, drop  # pixels at 320x240 (~20-30 mm at 0.5 m)
    assert np.allclose(take.landmarks_px[2], take.landmarks_px[0])

    # the image: dlib finds the face where the projection put it, and sees the chin drop
    det = DlibDetector()
    found = [det.detect(f) for f in frames]
    assert all(p is not None for p in found)
    for i in (0, 2):
        err = np.linalg.norm(found[i] - take.landmarks_px[i], axis=1)
        assert np.median(err) < 4.0, err  # px: where the truth says the face is
    seen = found[1][CHIN, 1] - found[0][CHIN, 1]
    assert seen > 0.5 * drop, (seen, drop)
    # the rest of the face stays put (the upper face does not move in jawOpen)
    upper = list(range(17, 48))
    assert np.median(np.abs(found[1][upper] - found[0][upper])) < 2.0
