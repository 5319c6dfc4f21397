"""Puppeteering: weights files and live streams mapped by name, recordings (validated glTF +
CSV, played in the viewer), and retargeting a video of the rig itself."""

from __future__ import annotations

import csv
import dataclasses
import json
import socket
import threading
import time

import cv2
import numpy as np
import pytest

from _synthrig import make_grid_rig, make_photo_rig
from scanrig import puppet
from scanrig.export import validate_glb
from scanrig.puppet import LiveSource, WeightFileSource, box_qp, render_rig, run_puppet
from scanrig.rig import Rig


@pytest.fixture(scope="module")
def grid_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("grid")
    make_grid_rig(out, n=41, size=64, mask_size=64)
    return out


def test_box_qp_matches_a_reference_solver():
    from scipy.optimize import lsq_linear

    rng = np.random.default_rng(3)
    for _ in range(20):
        a = rng.normal(size=(40, 12))
        b = rng.normal(size=40) * 3
        ref = lsq_linear(a, b, bounds=(0, 1), method="bvls").x
        got = box_qp(a.T @ a, a.T @ b)
        np.testing.assert_allclose(got, ref, atol=1e-6)


def test_weights_csv_mapped_by_name_and_recorded(grid_dir, tmp_path):
    # a Live Link Face style CSV: Timecode, BlendShapeCount, capitalised ARKit names
    src = tmp_path / "take.csv"
    rows = ["Timecode,BlendShapeCount,EyeBlinkLeft,MouthSmileLeft,MouthSmileRight,JawOpen,HeadYaw"]
    for i in range(30):
        rows.append(f"00:00:01:{i:02d}.000,61,{i / 29:.4f},0.2,0.6,{1 - i / 29:.4f},0.1")
    src.write_text("\n".join(rows) + "\n")
    mapping = tmp_path / "map.json"
    mapping.write_text(json.dumps({"HeadYaw": None}))
    res = run_puppet(grid_dir, weights=src, record=tmp_path / "out", mapping=mapping)
    rig_names = json.loads((grid_dir / "rig.json").read_text())["expressions"]
    assert res.frames == 30
    with open(tmp_path / "out.csv") as f:
        table = list(csv.reader(f))
    assert table[0] == ["frame", "time", *rig_names]
    assert len(table) == 31
    got = np.array([[float(x) for x in r[2:]] for r in table[1:]])
    assert got.min() >= 0 and got.max() <= 1
    col = {n: i for i, n in enumerate(rig_names)}
    np.testing.assert_allclose(got[:, col["eyeBlink_L"]], np.arange(30) / 29, atol=1e-4)
    np.testing.assert_allclose(got[:, col["jawOpen"]], 1 - np.arange(30) / 29, atol=1e-4)
    # the rig has one unsplit mouthSmile: it gets the mean of the two sides
    np.testing.assert_allclose(got[:, col["mouthSmile"]], 0.4, atol=1e-4)
    times = np.array([float(r[1]) for r in table[1:]])
    np.testing.assert_allclose(np.diff(times), 1 / 60, atol=1e-6)  # Live Link timecode frames at 60 fps
    report = validate_glb(tmp_path / "out.glb")
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]
    from pygltflib import GLTF2

    g = GLTF2().load(str(tmp_path / "out.glb"))
    assert len(g.animations) == 1 and g.animations[0].channels[0].target.path == "weights"
    assert g.accessors[g.animations[0].samplers[0].output].count == 30 * len(rig_names)


def test_weights_json_and_mapping_file(grid_dir, tmp_path):
    src = tmp_path / "w.json"
    src.write_text(json.dumps({"fps": 10, "frames": [{"weights": {"smile": 0.5, "blink": 1.0}},
                                                      {"weights": {"smile": 1.0}}]}))
    m = tmp_path / "map.csv"
    m.write_text("source,target,scale\nsmile,mouthSmile,1\nblink,eyeBlink_L,0.5\n")
    res = run_puppet(grid_dir, weights=src, mapping=m)
    names = res.names
    np.testing.assert_allclose(res.times, [0, 0.1])
    assert res.weights[0, names.index("mouthSmile")] == pytest.approx(0.5)
    assert res.weights[0, names.index("eyeBlink_L")] == pytest.approx(0.5)
    assert res.weights[1, names.index("eyeBlink_L")] == 0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"smile": "noSuchExpression"}))
    with pytest.raises(Exception, match="noSuchExpression"):
        run_puppet(grid_dir, weights=src, mapping=bad)


def test_weight_file_source_yields_the_files_frames_in_order(grid_dir, tmp_path):
    names = json.loads((grid_dir / "rig.json").read_text())["expressions"]
    src = tmp_path / "w.json"
    times = [0.5, 0.6, 0.75, 1.5]
    src.write_text(json.dumps({"frames": [{"time": t, "weights": {"jawOpen": k / 4}} for k, t in enumerate(times)]}))
    with WeightFileSource(src, names) as source:
        frames = list(source)
        assert source.recorded
        got = np.stack([source.weights(f) for f in frames])
    assert [f.index for f in frames] == [0, 1, 2, 3]
    np.testing.assert_allclose([f.time for f in frames], np.subtract(times, 0.5))  # from the first frame
    assert not any(f.idle for f in frames)
    np.testing.assert_allclose(got[:, names.index("jawOpen")], [0, 0.25, 0.5, 0.75])
    assert not np.delete(got, names.index("jawOpen"), axis=1).any()


def test_live_source_yields_messages_in_arrival_order_and_idles_between(grid_dir):
    names = json.loads((grid_dir / "rig.json").read_text())["expressions"]
    with LiveSource(0, names, poll_seconds=0.05) as source:
        assert not source.recorded
        frames = iter(source)
        first_idle = next(frames)
        assert first_idle.idle and (first_idle.index, first_idle.time) == (0, 0.0)  # nothing yet
        source.listener.feed(json.dumps({"weights": {"jawOpen": 0.5}}))
        time.sleep(0.05)
        source.listener.feed(json.dumps({"values": [0.25, 2.0]}))
        first, second, idle = next(frames), next(frames), next(frames)
        assert (first.index, first.time, second.index) == (0, 0.0, 1)
        assert 0.05 <= second.time < 5 and idle.idle and idle.index == 2 and idle.time >= second.time
        np.testing.assert_allclose(source.weights(first), np.eye(len(names))[names.index("jawOpen")] * 0.5)
        np.testing.assert_allclose(source.weights(second)[:3], [0.25, 1.0, 0.0])  # rig order, clamped


def test_stopping_is_the_same_for_every_source(grid_dir, tmp_path):
    """The one loop stops a weights file and a video (same frame rate) at the same frames."""
    names = json.loads((grid_dir / "rig.json").read_text())["expressions"]
    weights = tmp_path / "w.json"
    weights.write_text(json.dumps({"fps": 10, "frames": [{"jawOpen": k / 10} for k in range(10)]}))
    video = _write_video(tmp_path / "blank.mp4", [np.full((120, 160, 3), 128, np.uint8)] * 10, 10.0, size=(160, 120))
    sources = {"weights": dict(weights=weights), "video": dict(video=video, calibrate=False, dense=False)}
    for limits, frames in ((dict(max_frames=3), 3), (dict(duration=0.25), 3), (dict(max_frames=20), 10)):
        for kind, source in sources.items():
            res = run_puppet(grid_dir, **source, **limits)
            assert res.frames == frames, (kind, limits)
            np.testing.assert_allclose(res.times, np.arange(frames) / 10, err_msg=kind)
            assert res.weights.shape == (frames, len(names))
    for kind, source in sources.items():
        polls = []
        res = run_puppet(grid_dir, **source, stop=lambda: polls.append(1) or len(polls) > 4)
        assert res.frames == 4 and len(polls) == 5, kind  # polled before each frame, the last one ends it
        seen = []
        run_puppet(grid_dir, **source, max_frames=2, on_frame=lambda i, t, w: seen.append((i, t)))
        assert seen == [(0, 0.0), (1, 0.1)], kind


def test_unsplit_source_drives_both_halves():
    nm = puppet.NameMap(["mouthSmile", "eyeBlinkLeft", "TongueOut"], ["mouthSmile_L", "mouthSmile_R", "eyeBlink_L"])
    np.testing.assert_allclose(nm.apply([0.7, 0.2, 1.0]), [0.7, 0.7, 0.2])
    assert nm.unused == ["TongueOut"]


def test_live_link_packets_round_trip():
    pkt = puppet.live_link_packet({"JawOpen": 0.25, "EyeBlinkRight": 0.75}, frame=120, fps=60)
    subject, seconds, values = puppet.parse_live_link(pkt)
    assert subject == "scanrig" and seconds == pytest.approx(2.0)
    assert values["JawOpen"] == pytest.approx(0.25) and values["EyeBlinkRight"] == pytest.approx(0.75)
    assert len(values) == 61
    assert puppet.parse_live_link(b"{not a packet}") is None
    assert puppet.parse_live_link(pkt[:-3]) is None


def test_live_stream_udp_and_websocket(grid_dir, tmp_path):
    from scanrig.viewer import websocket as ws

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    result = {}

    def run():
        result["res"] = run_puppet(grid_dir, listen=port, max_frames=4, record=tmp_path / "live", duration=20)

    th = threading.Thread(target=run)
    th.start()
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    deadline = time.time() + 10
    client = None
    while client is None and time.time() < deadline:
        try:
            client = ws.connect(f"ws://127.0.0.1:{port}/")
        except OSError:
            time.sleep(0.1)
    assert client is not None, "the WebSocket side of --listen did not come up"
    sender.sendto(puppet.live_link_packet({"JawOpen": 0.5}), ("127.0.0.1", port))
    time.sleep(0.2)
    sender.sendto(json.dumps({"weights": {"eyeBlink_L": 0.3}}).encode(), ("127.0.0.1", port))
    time.sleep(0.2)
    client.send_text(json.dumps({"type": "weights", "weights": {"mouthSmile": 0.9}}))
    time.sleep(0.2)
    client.send_text(json.dumps({"leaky": 1.0}))
    th.join(timeout=30)
    client.close()
    sender.close()
    res = result["res"]
    n = res.names
    assert res.frames == 4
    assert res.weights[0, n.index("jawOpen")] == pytest.approx(0.5)
    assert res.weights[1, n.index("eyeBlink_L")] == pytest.approx(0.3)
    assert res.weights[2, n.index("mouthSmile")] == pytest.approx(0.9)
    assert res.weights[3, n.index("leaky")] == pytest.approx(1.0)
    assert (tmp_path / "live.csv").is_file() and (tmp_path / "live.glb").is_file()


def test_recording_plays_in_the_viewer(grid_dir, tmp_path):
    from _browser import launch, open_viewer, sync_playwright
    from scanrig.viewer import ViewerServer

    src = tmp_path / "w.json"
    frames = [{"time": i / 10, "weights": {"jawOpen": i / 10}} for i in range(11)]
    src.write_text(json.dumps({"frames": frames}))
    run_puppet(grid_dir, weights=src, record=tmp_path / "rec")
    with ViewerServer(tmp_path / "rec.glb") as srv, sync_playwright() as p:
        browser = launch(p)
        page, log = open_viewer(browser, srv.url)
        info = page.evaluate("({anim: window.scanrig.hasAnimation, d: window.scanrig.clipDuration, n: window.scanrig.names})")
        assert info["anim"] and info["d"] == pytest.approx(1.0, abs=1e-3)
        k = info["n"].index("jawOpen")
        page.evaluate("window.scanrig.seek(0.55)")
        assert page.evaluate("window.scanrig.getWeights()")[k] == pytest.approx(0.55, abs=0.01)
        assert log.errors == []
        browser.close()


@pytest.fixture(scope="module")
def photo_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("photo")
    make_photo_rig(out, n=90, size=384, mask_size=128)
    return out


def _virtual_take(rig: Rig, n: int, fps: float, seed: int = 1, *, rest: int = 0):
    """``rest`` frames of the neutral, then ``n`` frames in which every expression rises and
    falls twice (often together)."""
    rng = np.random.default_rng(seed)
    t = np.arange(rest + n) / fps
    w = np.zeros((rest + n, len(rig.names)))
    for k in range(len(rig.names)):
        for _ in range(2):
            c, width, amp = rest / fps + rng.uniform(0, n / fps), rng.uniform(0.5, 1.2), rng.uniform(0.5, 1.0)
            w[:, k] += amp * 0.5 * (1 + np.cos(np.clip((t - c) / width, -1, 1) * np.pi)) * (np.abs(t - c) < width)
    w = np.clip(w, 0, 1)
    frames = []
    for i in range(rest + n):
        frames.append(render_rig(rig, w[i], face_width=0.35, yaw=10 * np.sin(2 * np.pi * 0.25 * t[i]),
                                 pitch=5 * np.sin(2 * np.pi * 0.17 * t[i] + 1), roll=3 * np.sin(2 * np.pi * 0.13 * t[i])))
    return w, frames


def _write_video(path, frames, fps, *, size=(640, 480)):
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    for f in frames:
        out.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    out.release()
    return path


def test_retargeting_a_video_of_the_rig_itself(photo_dir, tmp_path):
    rig = Rig.load(photo_dir)
    fps = 30.0
    # the take starts at rest, as the README asks of a user (the neutral's adaptation to the face
    # in the video, NeutralAdapter, learns the face at rest from the calmest frames)
    truth, frames = _virtual_take(rig, 60, fps, rest=30)
    video = _write_video(tmp_path / "take.mp4", frames, fps)
    res = run_puppet(photo_dir, video=video)
    assert res.frames == 90 and res.frames_without_face == 0
    assert res.detections <= 3  # tracked, not detected, frame to frame
    assert "cheekPuff" not in res.observable  # moves the cheeks out of the face plane only
    # the take's camera (render_rig's framing: 896 px at 640 px wide), found from a webcam's 554 (measured: 839)
    assert abs(np.log(res.focal_px / 896.0)) < 0.15
    obs = [rig.names.index(n) for n in res.observable]
    err = np.abs(res.weights[30:, obs] - truth[30:, obs])  # scored on the 60 frames that act
    print(f"retargeting MAE {err.mean():.3f} over {res.observable}, {res.fps:.0f} frames/s")
    assert err.mean() < 0.1  # the target (the 300-frame benchmark: 0.05)
    assert err.mean(axis=0).max() < 0.2  # no expression left behind
    corr = [np.corrcoef(res.weights[30:, k], truth[30:, k])[0, 1] for k in obs]
    assert min(corr) > 0.8
    # the flow refinement is what gets there: landmarks alone follow blinks and puckers part-way
    alone = run_puppet(photo_dir, video=video, dense=False)
    err_alone = np.abs(alone.weights[30:, obs] - truth[30:, obs]).mean()
    assert err.mean() < 0.8 * err_alone
    assert alone.focal_px is None  # without the flow, each frame's perspective is its own


def test_tracking_ahead_on_a_worker_gives_the_same_weights(photo_dir, tmp_path, monkeypatch):
    """A video source tracks the next frame on a worker thread while this one is solved
    (MediaPipe needs nothing from the solve); the weights are those of tracking in turn."""
    rig = Rig.load(photo_dir)
    _, frames = _virtual_take(rig, 24, 30.0, seed=4, rest=6)
    video = _write_video(tmp_path / "ahead.mp4", frames, 30.0)

    def weights(ahead: bool):
        with puppet.VideoSource(rig, video=video) as source:
            assert source.puppeteer.tracks_ahead
            if not ahead:
                monkeypatch.setattr(type(source.puppeteer), "tracks_ahead", property(lambda self: False))
            track, threads = source.puppeteer.track, []

            def spied(image):
                threads.append(threading.current_thread().name)
                return track(image)

            source.puppeteer.track = spied
            rows = [source.weights(frame) for frame in source]
            monkeypatch.undo()
            return np.stack(rows), source.puppeteer.tracker.frames, threads

    ahead, tracked_ahead, threads = weights(True)
    assert len(threads) == 30 and all(t.startswith("scanrig-track") for t in threads), threads[:3]
    in_turn, tracked_in_turn, threads = weights(False)
    assert threads == []  # tracked inside process(), in turn
    assert len(ahead) == len(in_turn) == 30 and tracked_ahead == tracked_in_turn == 30
    np.testing.assert_array_equal(ahead, in_turn)
    assert np.abs(ahead).max() > 0.1  # the take acts: the comparison is not of zeros


def test_render_draws_the_face_box_only_with_the_same_pixels_as_the_whole_frame(photo_dir):
    """:class:`RigRenderer` rasterises only the rig's bounding box: every pixel equals a
    rasterisation of the whole frame, the face near, past and across the frame's edges, and with
    a vertex that is not finite (its triangles are skipped, not the whole face)."""
    from scanrig.core import interpolate, rasterize, sample_texture, to_uint8
    from scanrig.puppet import RigRenderer, face_axes, head_rotation, inter_ocular_distance

    rig = Rig.load(photo_dir)
    renderer = RigRenderer(rig, texture_size=256)
    weights = np.zeros(len(rig.names))
    weights[rig.names.index("jawOpen")] = 0.7
    size = (320, 240)
    centre, right, up, fwd = face_axes(rig)
    iod = inter_ocular_distance(rig)
    broken = np.array(rig.neutral, copy=True)
    broken[len(broken) // 2] = np.nan
    for yaw, shift, face_width, bad in ((8.0, (0.0, 0.0), 0.45, False), (-15.0, (140.0, -20.0), 0.45, False),
                                        (0.0, (0.0, 30.0), 1.6, False), (5.0, (0.0, 0.0), 0.45, True)):
        if bad:
            rig = dataclasses.replace(rig, neutral=broken)
            renderer = RigRenderer(rig, texture_size=256)
        got = renderer.render(weights, size=size, yaw=yaw, shift=shift, face_width=face_width)
        cam = (rig.evaluate(weights).astype(np.float64) - centre) @ (head_rotation(yaw) @ np.stack([right, -up, -fwd])).T
        z = cam[:, 2] + 10.0 * iod
        f = face_width * size[0] / (2.5 * iod) * 10.0 * iod
        xy = np.stack([f * cam[:, 0] / z + 0.5 * size[0] - 0.5 + shift[0], f * cam[:, 1] / z + 0.5 * size[1] - 0.5 + shift[1]], 1)
        gb = rasterize(xy, z, rig.faces, width=size[0], height=size[1])
        whole = sample_texture(renderer.texture(weights), interpolate(gb, rig.faces, renderer.uv_px))
        whole[~gb.mask] = 0.45
        assert gb.mask.sum() > 100 and (face_width > 1 or not gb.mask.all())  # the last: face over the frame
        np.testing.assert_array_equal(got, to_uint8(whole))


def _landmarks_as_rendered(rig: Rig, weights, *, yaw, pitch, roll, face_width=0.35, size=(640, 480)):
    """Pixel positions of the rig's landmark vertices in :func:`render_rig`'s orthographic image."""
    from scanrig.puppet import face_axes, head_rotation

    centre, right, up, fwd = face_axes(rig)
    rot = head_rotation(yaw, pitch, roll)
    lmv = rig.landmark_vertices
    iod = float(np.linalg.norm(rig.neutral[lmv[42:48]].mean(0) - rig.neutral[lmv[36:42]].mean(0)))
    cam = (rig.evaluate(weights)[lmv] - centre) @ (rot @ np.stack([right, -up, -fwd])).T
    f = face_width * size[0] / (2.5 * iod)
    return f * cam[:, :2] + [0.5 * size[0] - 0.5, 0.5 * size[1] - 0.5]


def test_dense_refinement_recovers_a_known_pose_and_expression(photo_dir):
    """Render the rig with known weights and head pose, start the solve away from them, and let
    the flow refinement alone bring it back (the landmarks' weight is ~0)."""
    from scanrig.puppet import DenseRefiner, PoseExpressionSolver

    rig = Rig.load(photo_dir)
    truth = np.zeros(len(rig.names))
    for name, w in (("jawOpen", 0.6), ("eyeBlink_L", 0.8), ("mouthSmile_R", 0.5), ("browInnerUp", 0.4)):
        truth[rig.names.index(name)] = w
    pose_deg = dict(yaw=6.0, pitch=-3.0, roll=2.0)
    gray = cv2.cvtColor(render_rig(rig, truth, face_width=0.35, distance_iod=1e4, **pose_deg), cv2.COLOR_RGB2GRAY)
    exact = _landmarks_as_rendered(rig, truth, **pose_deg)
    reference = PoseExpressionSolver(rig, smoothing=0.0, damping=0.0, perspective=False)
    for _ in range(3):
        reference.solve(exact)  # exact landmarks of an uncalibrated rig: the true pose
    solver = PoseExpressionSolver(rig, smoothing=0.0, damping=0.0, perspective=False,
                                  landmark_weights=np.full(68, 1e-9))
    obs = np.flatnonzero(solver.observable)
    solver.pose = dataclasses.replace(reference.pose, translation=reference.pose.translation + [4.0, -3.0])
    # 5 px off, no expression
    start_pose = solver.pose
    start = np.abs(solver.w_obs - truth[obs]).max()

    def refined(**options):
        solver.pose, solver.w_obs = start_pose, np.zeros(len(obs))
        refiner = DenseRefiner(rig, solver, **options)
        for _ in range(6):
            refiner.refine(gray, exact)
            solver.w_prev = solver.w_obs.copy()
        assert refiner.last_points > 500
        return solver.w_obs.copy()

    shrunk = refined(relax=0.0)  # the sparsity's L1 pull kept on what acts
    w = refined()  # relaxed (the default): the L1 pull chooses what acts, not how much
    assert start >= 0.8 and np.abs(w - truth[obs]).max() < 0.1
    acting = truth[obs] > 0
    assert (truth[obs] - shrunk)[acting].mean() > 0.1 + (truth[obs] - w)[acting].mean()
    offset = solver.pose.project(reference.L0) - reference.pose.project(reference.L0)
    assert np.sqrt((offset ** 2).sum(1).mean()) < 1.0  # px


def test_dense_refinement_ignores_what_moves_beyond_the_rigs_outline(photo_dir):
    """The frame shows the rig, its expression known, in front of a textured background that
    slides (a neck or a wall moving behind the jaw line).  Flow patches across the rig's outline
    would read that motion as the face's; the flow is measured only deep enough inside it, so
    the solve started at the truth stays there."""
    from scanrig.puppet import DenseRefiner, PoseExpressionSolver

    rig = Rig.load(photo_dir)
    # the photo rig is a square sheet: cut it to the landmarks' outline, as a scanned face ends
    hull = cv2.convexHull(rig.neutral[rig.landmark_vertices][:, :2].astype(np.float32))
    centroids = rig.neutral[rig.faces].mean(axis=1)[:, :2]
    keep = [cv2.pointPolygonTest(hull, (float(x), float(y)), False) >= 0 for x, y in centroids]
    rig = dataclasses.replace(rig, faces=rig.faces[np.asarray(keep)])
    truth = np.zeros(len(rig.names))
    truth[rig.names.index("jawOpen")] = 0.6
    truth[rig.names.index("mouthSmile_R")] = 0.5
    on_dark = render_rig(rig, truth, face_width=0.35, distance_iod=1e4, background=0.0)
    on_light = render_rig(rig, truth, face_width=0.35, distance_iod=1e4, background=1.0)
    face = (on_dark == on_light).all(axis=2)
    rng = np.random.default_rng(5)
    wall = cv2.GaussianBlur(rng.uniform(0, 255, (on_dark.shape[0], on_dark.shape[1] + 40)).astype(np.float32), (0, 0), 1.5)
    exact = _landmarks_as_rendered(rig, truth, yaw=0.0, pitch=0.0, roll=0.0)
    solver = PoseExpressionSolver(rig, smoothing=0.0, damping=0.0, perspective=False)
    for _ in range(3):
        solver.solve(exact)
    obs = np.flatnonzero(solver.observable)
    solver.w_obs = truth[obs].copy()
    start_pose = solver.pose
    refiner = DenseRefiner(rig, solver)
    errors = []
    for step in range(6):
        behind = wall[:, 6 * step:6 * step + on_dark.shape[1]]  # slides 6 px a frame
        gray = np.where(face, cv2.cvtColor(on_dark, cv2.COLOR_RGB2GRAY), behind.clip(0, 255)).astype(np.uint8)
        refiner.refine(gray, exact)
        solver.w_prev = solver.w_obs.copy()
        errors.append(np.abs(solver.w_obs - truth[obs]).max())
    offset = solver.pose.project(solver.L0) - start_pose.project(solver.L0)
    assert refiner.last_points > 300
    # measured 0.004 (0.022 with the points 2 px inside the outline, 0.012 with 4 px)
    assert np.mean(errors) < 0.01, errors
    assert np.sqrt((offset ** 2).sum(1).mean()) < 1.0  # px


def test_dense_refinement_ignores_the_rigs_stretched_triangles(photo_dir, monkeypatch):
    """An open mouth stretches the rig's triangles across the lips' gap (the photo rig's jawOpen:
    up to 5.6 times their neutral area), their texture the lips' drawn out, where a person's
    mouth shows its dark inside: the flow is not measured on triangles stretched beyond
    ``DENSE_MAX_STRETCH`` by the weights so far, and is where the limit is lifted."""
    from scanrig.puppet import DenseRefiner, PoseExpressionSolver
    from scanrig.puppet import dense

    rig = Rig.load(photo_dir)
    truth = np.zeros(len(rig.names))
    truth[rig.names.index("jawOpen")] = 0.9
    truth[rig.names.index("mouthSmile_L")] = 0.4
    faces = rig.faces.astype(np.int64)
    stretch = (dense._doubled_areas(rig.evaluate(truth).astype(np.float64), faces)
               / dense._doubled_areas(rig.neutral.astype(np.float64), faces))
    stretched = stretch > dense.DENSE_MAX_STRETCH
    assert stretched.sum() > 50
    gray = cv2.cvtColor(render_rig(rig, truth, face_width=0.35, distance_iod=1e4), cv2.COLOR_RGB2GRAY)
    exact = _landmarks_as_rendered(rig, truth, yaw=0.0, pitch=0.0, roll=0.0)

    def measured_faces():
        solver = PoseExpressionSolver(rig, smoothing=0.0, damping=0.0, perspective=False)
        for _ in range(3):
            solver.solve(exact)
        solver.w_obs = truth[solver.observable].copy()
        refiner = DenseRefiner(rig, solver, samples=4000)
        assert refiner.refine(gray, exact)
        return refiner.last_faces

    kept_off = measured_faces()
    assert len(kept_off) > 1000 and not stretched[kept_off].any()
    monkeypatch.setattr(dense, "DENSE_MAX_STRETCH", np.inf)
    everywhere = measured_faces()
    assert stretched[everywhere].sum() > 20  # the gap is in view and textured: the limit decides


def test_pose_only_solve_keeps_the_weights_that_the_flow_moves(photo_dir):
    """With the flow refinement, the landmark solve moves the pose only (``weights=False``): the
    weights go on from the previous frame's, and a full solve would have moved them."""
    from scanrig.puppet import PoseExpressionSolver

    rig = Rig.load(photo_dir, textures=False)
    truth = np.zeros(len(rig.names))
    truth[rig.names.index("jawOpen")] = 0.7
    exact = _landmarks_as_rendered(rig, truth, yaw=5.0, pitch=-2.0, roll=1.0)
    solver = PoseExpressionSolver(rig, smoothing=0.0, damping=0.0, perspective=False)
    held = np.full(len(solver.w_obs), 0.1)
    solver.w_obs = held.copy()
    weights, pose = solver.solve(exact, weights=False)
    assert pose is not None and np.array_equal(solver.w_obs, held)
    assert np.allclose(weights[solver.observable], held)
    jaw = list(np.flatnonzero(solver.observable)).index(rig.names.index("jawOpen"))
    solver.solve(exact)
    assert abs(solver.w_obs[jaw] - 0.7) < abs(held[jaw] - 0.7) - 0.3


def test_the_flow_finds_the_cameras_focal_length(photo_dir):
    """A take of the rig turning its head through a camera of 39 degrees' field of view (focal
    length 896 px at 640 px wide), the solve started from a webcam's 60 degrees (554 px): over
    the frames the flow's evidence brings the focal length to the camera's, which a single
    frame's perspective cannot tell from the face's depth."""
    from scanrig.puppet import DenseRefiner, FocalEstimate, PoseExpressionSolver, RigRenderer
    from scanrig.puppet import face_axes, head_rotation, inter_ocular_distance

    rig = Rig.load(photo_dir)
    renderer = RigRenderer(rig)
    size, face_width, distance_iod = (640, 480), 0.35, 10.0
    centre, right, up, fwd = face_axes(rig)
    iod = inter_ocular_distance(rig)
    focal = face_width * size[0] / (2.5 * iod) * distance_iod * iod
    lmv = rig.landmark_vertices
    solver = PoseExpressionSolver(rig, smoothing=0.0, damping=0.0)
    solver.focal = FocalEstimate.from_field_of_view(size[0])
    refiner = DenseRefiner(rig, solver)
    start = solver.focal.px
    weights = np.zeros(len(rig.names))
    for i in range(60):
        yaw, pitch = 14.0 * np.sin(2 * np.pi * i / 30), 6.0 * np.sin(2 * np.pi * i / 45)
        frame = cv2.cvtColor(renderer.render(weights, size=size, yaw=yaw, pitch=pitch, face_width=face_width,
                                             distance_iod=distance_iod), cv2.COLOR_RGB2GRAY)
        cam = (rig.neutral[lmv] - centre) @ (head_rotation(yaw, pitch, 0.0) @ np.stack([right, -up, -fwd])).T
        z = cam[:, 2] + distance_iod * iod
        landmarks = focal * cam[:, :2] / z[:, None] + [0.5 * size[0] - 0.5, 0.5 * size[1] - 0.5]
        solver.solve(landmarks, weights=False)
        assert refiner.refine(frame, landmarks)
    assert abs(np.log(start / focal)) > 0.45
    # measured: 870 px for the 896 (3 %)
    assert abs(np.log(solver.focal.px / focal)) < 0.08, (solver.focal.px, focal)


def test_the_focal_estimate_moves_by_bounded_steps_within_its_field_of_view():
    """One frame's evidence moves the focal length by at most FOCAL_STEP, evidence that is not a
    number or carries no information is ignored, and the estimate stays between a 100-degree and
    a 20-degree field of view however long the evidence pushes."""
    from scanrig.puppet import FocalEstimate
    from scanrig.puppet.pose import FOCAL_STEP

    focal = FocalEstimate.from_field_of_view(640)
    start = focal.px
    assert abs(start - 320.0 / np.tan(np.radians(30.0))) < 1e-6  # 554 px: a webcam's 60 degrees
    focal.update(gradient=1e6, hessian=1.0)
    assert abs(np.log(focal.px / start) - FOCAL_STEP) < 1e-9
    before = focal.px
    for gradient, hessian in ((np.nan, 1.0), (1.0, np.inf), (1.0, 0.0), (1.0, -2.0)):
        focal.update(gradient, hessian)
    assert focal.px == before
    for _ in range(200):
        focal.update(gradient=1e6, hessian=1.0)
    assert abs(focal.px - 320.0 / np.tan(np.radians(10.0))) < 1e-6  # 20 degrees
    for _ in range(200):
        focal.update(gradient=-1e6, hessian=1.0)
    assert abs(focal.px - 320.0 / np.tan(np.radians(50.0))) < 1e-6  # 100 degrees
    assert abs(focal.kappa(2.0 * focal.px) - 2.0) < 1e-12







def test_aperture_rows_are_the_lids_openings():
    """Each facing lid pair gives the lower point's rows less the upper point's: a motion both
    points share (the face moving, the tracker drifting) cancels; a pair with a point off the rig
    gives none."""
    from scanrig.puppet import DLIB68, aperture_rows

    rng = np.random.default_rng(0)
    valid = np.ones(68, bool)
    valid[44] = False  # one of the left eye's upper lid points is not on the rig
    n = int(valid.sum())
    pos = np.cumsum(valid) - 1  # landmark -> row among the valid ones
    conf = rng.uniform(0.5, 2.0, n)
    r_lmk = rng.normal(size=(n, 2))
    jp, jw = rng.normal(size=(2 * n, 6)), rng.normal(size=(2 * n, 4))
    r, jp_a, jw_a, weight = aperture_rows(DLIB68.lid_pairs, valid, conf, r_lmk, jp, jw)
    assert r.shape == (6,) and jp_a.shape == (6, 6) and jw_a.shape == (6, 4) and weight.shape == (6,)
    for q, (up, down) in enumerate([(37, 41), (38, 40), (43, 47)]):  # (44, 46) left out
        u, d = pos[up], pos[down]
        np.testing.assert_allclose(r[2 * q:2 * q + 2], r_lmk[d] - r_lmk[u])
        np.testing.assert_allclose(jw_a[2 * q:2 * q + 2], jw[2 * d:2 * d + 2] - jw[2 * u:2 * u + 2])
        np.testing.assert_allclose(jp_a[2 * q:2 * q + 2], jp[2 * d:2 * d + 2] - jp[2 * u:2 * u + 2])
        assert weight[2 * q] == pytest.approx(0.5 * (conf[u] + conf[d]))
    shifted, *_ = aperture_rows(DLIB68.lid_pairs, valid, conf, r_lmk + [3.0, -2.0], jp, jw)
    np.testing.assert_allclose(shifted, r)
