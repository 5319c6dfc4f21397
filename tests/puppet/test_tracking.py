"""Landmark trackers (MediaPipe's Face Mesh, dlib), the calibrated landmark model and the
neutral's adaptation to the face in the video."""

from __future__ import annotations

import numpy as np
import pytest

from _synthrig import make_photo_rig
from scanrig.core import InputError, as_unit_float, to_uint8
from scanrig.landmarks import mediapipe_available
from scanrig.puppet import (
    DLIB68,
    MEDIAPIPE478,
    NeutralAdapter,
    PoseExpressionSolver,
    calibrate_landmarks,
    eye_frame,
    face_axes,
    make_tracker,
    render_rig,
)
from scanrig.rig import Rig


@pytest.fixture(scope="module")
def photo_rig(tmp_path_factory):
    out = tmp_path_factory.mktemp("photo")
    make_photo_rig(out, n=90, size=384, mask_size=128)
    return Rig.load(out)


@pytest.fixture(scope="module")
def mesh_calibration(photo_rig):
    return calibrate_landmarks(photo_rig, tracker="mediapipe")


def test_calibration_is_kept_and_reused_while_the_rig_is_the_same(photo_rig, tmp_path, monkeypatch):
    from dataclasses import replace

    from scanrig.puppet import render as render_module

    first = calibrate_landmarks(photo_rig, tracker="mediapipe", cache_dir=tmp_path)
    kept = list(tmp_path.glob("puppet-calibration-mediapipe478-*.npz"))
    assert len(kept) == 1

    def no_render(*args, **kwargs):
        raise AssertionError("rendered: the kept calibration was not used")

    monkeypatch.setattr(render_module.RigRenderer, "render", no_render)
    again = calibrate_landmarks(photo_rig, tracker="mediapipe", cache_dir=tmp_path)
    assert again.scheme is first.scheme
    for name in ("neutral", "deltas", "detected", "prior", "spread"):
        np.testing.assert_array_equal(getattr(again, name), getattr(first, name))
    moved = replace(photo_rig, shapes=photo_rig.shapes + np.float32(0.01))  # another rig: calibrated again
    with pytest.raises(AssertionError, match="rendered"):
        calibrate_landmarks(moved, tracker="mediapipe", cache_dir=tmp_path)
    with pytest.raises(AssertionError, match="rendered"):  # other options
        calibrate_landmarks(photo_rig, tracker="mediapipe", cache_dir=tmp_path, masks=False)
    kept[0].write_bytes(b"damaged")  # an unreadable file is a miss, not an error
    with pytest.raises(AssertionError, match="rendered"):
        calibrate_landmarks(photo_rig, tracker="mediapipe", cache_dir=tmp_path)


def _weights(rig: Rig, **named) -> np.ndarray:
    w = np.zeros(len(rig.names))
    for name, value in named.items():
        w[rig.names.index(name)] = value
    return w


def _eye_centres_px(rig: Rig, *, face_width=0.35, size=(640, 480)) -> np.ndarray:
    """Where :func:`render_rig` (near-orthographic, frontal) puts the rig's eye centres, (2, 2) px."""
    centre, right, up, fwd = face_axes(rig)
    lmv = np.asarray(rig.landmark_vertices)
    eyes = np.stack([rig.neutral[lmv[36:42]].mean(0), rig.neutral[lmv[42:48]].mean(0)])
    iod = float(np.linalg.norm(eyes[1] - eyes[0]))
    cam = (eyes - centre) @ np.stack([right, -up, -fwd]).T
    return face_width * size[0] / (2.5 * iod) * cam[:, :2] + [0.5 * size[0] - 0.5, 0.5 * size[1] - 0.5]


def test_mediapipe_is_installed_by_setup():
    # `make setup` installs it; the fallback to dlib is for installs without it
    assert mediapipe_available()
    assert type(make_tracker("auto")).__name__ == "MeshTracker"
    assert make_tracker("dlib").scheme is DLIB68


def test_an_unknown_tracker_is_an_input_error():
    with pytest.raises(InputError, match="choose from auto, mediapipe, dlib"):
        make_tracker("openface")


@pytest.mark.parametrize("kind", ["mediapipe", "dlib"])
def test_each_tracker_finds_the_eyes_where_the_render_has_them(photo_rig, kind):
    tracker = make_tracker(kind)
    image = render_rig(photo_rig, np.zeros(len(photo_rig.names)), face_width=0.35, distance_iod=1e4)
    points, detected = tracker(image)
    assert detected and points.shape == (tracker.scheme.count, 2)
    centre, iod = eye_frame(points, tracker.scheme)
    truth = _eye_centres_px(photo_rig)
    assert abs(iod / np.linalg.norm(truth[1] - truth[0]) - 1) < 0.1
    assert np.linalg.norm(centre - truth.mean(0)) < 0.1 * iod
    # tracked, not detected, on the next frame
    again, detected = tracker(image)
    assert again is not None and (not detected or tracker.scheme is DLIB68)
    tracker.close()


def test_the_mesh_calibration_is_exact_at_rest_and_reads_single_expressions(photo_rig, mesh_calibration):
    """A still face reads as no expression, and one expression as itself, through MediaPipe's
    478 points embedded on the rig's surface (no landmark vertices used)."""
    cal = mesh_calibration
    assert cal.scheme is MEDIAPIPE478 and cal.neutral.shape == (478, 3)
    assert np.isfinite(cal.neutral).all(axis=1).sum() > 400  # most points are on the rig
    tracker = make_tracker("mediapipe")
    for name in (None, "jawOpen", "mouthSmile_R"):
        truth = _weights(photo_rig, **({name: 0.8} if name else {}))
        image = render_rig(photo_rig, truth, face_width=0.35, distance_iod=1e4)
        tracker(image)
        points, _ = tracker(image)
        solver = PoseExpressionSolver(photo_rig, calibration=cal, smoothing=0.0)
        for _ in range(3):
            got, _ = solver.solve(points)
        if name is None:
            assert got.max() < 0.05
        else:
            k = photo_rig.names.index(name)
            assert abs(got[k] - 0.8) < 0.25 and int(np.argmax(got)) == k
    tracker.close()


def test_the_neutral_follows_a_face_that_differs_from_the_rig_at_rest(photo_rig):
    """The person's rest face is the rig's neutral moved a little (here: the mouth corners a
    little out, the brows a little lower).  Without adaptation the still face reads as a smile
    and the brows raised read as less than they are; with it, rest reads as rest after the
    warm-up and each expression keeps its weight."""
    rig = photo_rig
    fps, n = 30.0, 300
    truth = np.zeros((n, len(rig.names)))
    k_jaw, k_brow = rig.names.index("jawOpen"), rig.names.index("browInnerUp")
    truth[150:200, k_jaw] = 0.7
    truth[230:280, k_brow] = 0.7
    iod = PoseExpressionSolver(rig).iod
    lmv = np.asarray(rig.landmark_vertices)
    _, right, up, _ = face_axes(rig)
    bias = np.zeros((68, 3))
    bias[48] -= 0.04 * iod * right  # the mouth corners out
    bias[54] += 0.04 * iod * right
    bias[17:27] -= 0.04 * iod * up  # the brows lower
    ref = PoseExpressionSolver(rig, smoothing=0.0)
    ref.solve(_project_frontal(rig, rig.neutral[lmv]))
    runs = {}
    for adapt in (False, True):
        solver = PoseExpressionSolver(rig, smoothing=0.0, sparsity=0.0)  # the adaptation alone
        adapter = NeutralAdapter(solver, warmup=1.0)
        out = []
        for i in range(n):
            pts = ref.pose.project(rig.evaluate(truth[i])[lmv] + bias)
            w, _ = solver.solve(pts)
            if adapt:
                adapter(pts, i / fps)
            out.append(w)
        runs[adapt] = np.stack(out)
    rest = slice(90, 150)  # after the warm-up, before the jaw opens
    assert runs[False][rest].max() > 0.1  # the mismatch reads as an expression
    assert runs[False][240:280, k_brow].mean() < 0.6  # and hides part of another
    assert runs[True][rest].max() < 0.05
    for k, frames in ((k_jaw, slice(160, 200)), (k_brow, slice(240, 280))):
        assert abs(runs[True][frames, k].mean() - 0.7) < 0.1
        assert np.delete(runs[True][frames], k, axis=1).max() < 0.1


def _project_frontal(rig: Rig, points: np.ndarray, *, face_width=0.35, size=(640, 480)) -> np.ndarray:
    centre, right, up, fwd = face_axes(rig)
    lmv = np.asarray(rig.landmark_vertices)
    iod = float(np.linalg.norm(rig.neutral[lmv[42:48]].mean(0) - rig.neutral[lmv[36:42]].mean(0)))
    cam = (points - centre) @ np.stack([right, -up, -fwd]).T
    return face_width * size[0] / (2.5 * iod) * cam[:, :2] + [0.5 * size[0] - 0.5, 0.5 * size[1] - 0.5]


@pytest.mark.parametrize("penalty", [True, False])
def test_a_combination_expression_does_not_steal_its_parts_weight(photo_rig, penalty, monkeypatch):
    """A rig holding browInnerUp, jawOpen and surprise (= the two together): a face doing
    browInnerUp + jawOpen is read as the two parts, not as surprise."""
    import dataclasses

    from scanrig.puppet import solver as solver_module

    rig = photo_rig
    k_brow, k_jaw = rig.names.index("browInnerUp"), rig.names.index("jawOpen")
    both = rig.shapes[k_brow] + rig.shapes[k_jaw] - rig.neutral
    tex = to_uint8(as_unit_float(rig.textures[k_brow]) + as_unit_float(rig.textures[k_jaw])
                   - as_unit_float(rig.neutral_texture))
    with_surprise = dataclasses.replace(rig, names=[*rig.names, "surprise"], masks=None,
                                        shapes=np.concatenate([rig.shapes, both[None]]),
                                        textures=np.concatenate([rig.textures, tex[None]]))
    if not penalty:
        monkeypatch.setattr(solver_module, "COMBINATION_PENALTY", 0.0)
    solver = PoseExpressionSolver(with_surprise, masks=False, smoothing=0.0)
    k_surprise = with_surprise.names.index("surprise")
    assert solver.combination[np.flatnonzero(solver.observable).tolist().index(k_surprise)] > 0.95
    lmv = np.asarray(rig.landmark_vertices)
    truth = _weights(rig, browInnerUp=0.7, jawOpen=0.7)
    points = _project_frontal(rig, rig.evaluate(truth, masks=False)[lmv])
    for _ in range(5):
        got, _ = solver.solve(points)
    if penalty:
        assert got[k_surprise] < 0.05
        assert abs(got[k_brow] - 0.7) < 0.12 and abs(got[k_jaw] - 0.7) < 0.12
    else:  # the test's own check: without the penalty surprise takes a share of the parts' weight
        assert got[k_surprise] > 0.1


def test_the_adaptation_can_be_turned_off(photo_rig):
    from scanrig.puppet import VideoPuppeteer

    assert VideoPuppeteer(photo_rig, dense=False).adapter is not None
    assert VideoPuppeteer(photo_rig, dense=False, adapt_neutral=False).adapter is None
