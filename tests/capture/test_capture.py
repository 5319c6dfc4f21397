"""``scanrig capture``: virtual RGB-D recordings of the built-in subject fused into textured scans.

Recordings are short (30 frames instead of a real capture's 300-450, with the
same +-28 degree head sweep) so the module runs in about a minute; the
300-frame figures are in ``benchmarks/bench_capture.py``.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from scanrig import capture as C
from scanrig.capture import TUM_DEPTH_SCALE, open_frames
from scanrig.core import InputError, ScanrigError, transform_points
from scanrig.synth import builtin, sensor, sensor_score

N_FRAMES = 30
WRONG = (10, 20)
SENSORS = ("kinect1", "realsense", "structure")


@pytest.fixture(scope="module")
def subject():
    return builtin.builtin_subject(spacing_mm=2.0)


@pytest.fixture(scope="module")
def detector():
    from scanrig.landmarks import DlibDetector

    return DlibDetector()


@pytest.fixture(scope="module")
def recordings(tmp_path_factory, subject):
    """sensor -> (frames folder, FramesTruth): the smile, two frames with a wrong pose injected."""
    root = tmp_path_factory.mktemp("recordings")
    return {s: (root / s, sensor.render_frames(subject, "smile", root / s, sensor=s, n_frames=N_FRAMES, seed=3,
                                               wrong_pose_frames=WRONG)) for s in SENSORS}


@pytest.fixture(scope="module")
def captures(recordings, detector, tmp_path_factory):
    """sensor -> (fused CaptureResult, single-frame CaptureResult)."""
    out = tmp_path_factory.mktemp("scans")
    res = {}
    for s, (frames, _) in recordings.items():
        fused = C.capture_frames(frames, out / s / "smile.obj", detector=detector)
        single = C.capture(open_frames(frames), name="single", detector=detector,
                           options=C.CaptureOptions(max_frames=1))
        res[s] = (fused, single)
    return res


def _error(res, truth):
    return sensor_score.surface_error(res.vertices, truth, truth.frame_names.index(res.reference_frame))


@pytest.mark.parametrize("sensor_name", SENSORS)
def test_fused_scan_within_1mm_and_better_than_one_frame(sensor_name, recordings, captures):
    truth = recordings[sensor_name][1]
    fused, single = captures[sensor_name]
    e, e1 = _error(fused, truth), _error(single, truth)
    print(f"\n{sensor_name}: fused {e['rms_mm']:.3f} mm RMS, {e['coverage']:.0%} of the face skin; "
          f"single frame {e1['rms_mm']:.3f} mm, {e1['coverage']:.0%}")
    assert e["rms_mm"] < 1.0
    assert e["outliers"] == 0
    assert e["coverage"] > 0.8
    assert e["rms_mm"] < 0.9 * e1["rms_mm"]
    assert e["coverage"] > e1["coverage"] + 0.3


def test_wrong_pose_frames_rejected_and_recorded(recordings, captures):
    for s in SENSORS:
        frames, truth = recordings[s]
        res = captures[s][0]
        wrong = {truth.frame_names[i] for i in np.flatnonzero(truth.wrong)}
        assert wrong == {f"{i:06d}.png" for i in WRONG}
        doc = json.loads(res.json_path.read_text())
        rejected = {r["frame"]: r["reason"] for r in doc["frames_rejected"]}
        assert wrong <= set(rejected), (s, rejected)
        assert all(rejected[w] for w in wrong)
        assert not wrong & set(doc["frames_used"])
        assert len(doc["frames_used"]) >= N_FRAMES - len(WRONG) - 1  # the good frames are kept
        # the fused frames' poses are right (true reference <- frame)
        ri = truth.frame_names.index(doc["reference_frame"])
        for f in doc["per_frame"]:
            if f["status"] != "used":
                continue
            i = truth.frame_names.index(f["frame"])
            true = truth.poses[ri] @ np.linalg.inv(truth.poses[i])
            d = np.linalg.inv(true) @ np.array(f["pose_reference_from_frame"])
            assert np.rad2deg(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))) < 1.0


def _texture_scores(res, truth, frame):
    cyl = res.cylinder
    s = res.texture.shape[0] // cyl.height

    def layout(p):
        col, row, r = cyl.cell_coords(transform_points(cyl.from_ref, p))
        return np.stack([(col + 0.5) * s - 0.5, (row + 0.5) * s - 0.5], 1), -r

    gt, skin = sensor_score.albedo_in_layout(truth, frame, layout, (res.texture.shape[1], res.texture.shape[0]),
                                       max_span_px=60)
    covered = np.zeros(res.texture.shape[:2], bool)
    # texels of the face skin that the scan covers
    from scanrig.core import rasterize
    from scanrig.scans import uv_to_pixels

    gb = rasterize(uv_to_pixels(res.uv, res.texture.shape[1], res.texture.shape[0]), np.zeros(len(res.uv)),
                   res.faces, width=res.texture.shape[1], height=res.texture.shape[0])
    covered = gb.mask & skin
    grey = [cv2.GaussianBlur(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), (0, 0), 1.0) for im in (res.texture, gt)]
    detail = [g - cv2.GaussianBlur(g, (0, 0), 4.0) for g in grey]
    a, b = detail[0][covered], detail[1][covered]
    return {"error_levels": float(np.abs(res.texture - gt)[covered].mean() * 255),
            "detail_ncc": float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum())),
            "detail_ratio": float(a.std() / b.std())}


def test_texture_sharp_without_ghosting(recordings, captures, detector):
    for s in ("kinect1", "structure"):
        frames, truth = recordings[s]
        fused = captures[s][0]
        ri = truth.frame_names.index(fused.reference_frame)
        blended = _texture_scores(fused, truth, ri)
        ref_only = C.capture(open_frames(frames), name="r", detector=detector, options=C.CaptureOptions(keyframes=1))
        one = _texture_scores(ref_only, truth, ri)
        print(f"\n{s}: blended texture {blended}, reference view only {one}, shares {fused.texture_stats['share']}")
        assert len(fused.texture_stats["keyframes"]) >= 3
        assert blended["detail_ncc"] > 0.85  # matches the true albedo's detail
        assert blended["error_levels"] < 12.0
        assert blended["detail_ncc"] >= one["detail_ncc"] - 0.02  # blending does not ghost
        assert blended["detail_ratio"] > 0.75  # nor blur


def test_outputs(recordings, captures):
    from scanrig.scans import load_scan

    res = captures["structure"][0]
    scan = load_scan(res.obj_path)
    assert scan.has_texture and len(scan.vertices) == len(res.vertices)
    np.testing.assert_allclose(scan.vertices, res.vertices, atol=1e-5)
    doc = json.loads(res.json_path.read_text())
    assert res.json_path.name == "smile.capture.json"
    assert doc["reference_frame"] == "000000.png"
    assert set(doc["timing_s"]) >= {"reference_s", "tracking_s", "mesh_s", "texture_s", "total_s"}
    assert doc["residual_mm"]["median"] < 2.0
    assert len(doc["per_frame"]) == N_FRAMES
    # reference camera frame (OpenCV), millimetres: the face ~0.5 m in front, upright (chin below: y down)
    assert 400 < np.median(res.vertices[:, 2]) < 650
    lm = res.landmarks_3d
    assert lm[8, 1] > lm[27, 1] and lm[45, 0] > lm[36, 0]


def _copy_frames(src: Path, dst: Path, n: int = 6) -> Path:
    (dst / "color").mkdir(parents=True)
    (dst / "depth").mkdir()
    shutil.copy(src / "intrinsics.json", dst)
    for i in range(n):
        for k in ("color", "depth"):
            shutil.copy(src / k / f"{i:06d}.png", dst / k)
    return dst


def _break_missing_depth(d):
    (d / "depth" / "000003.png").unlink()
    return d / "depth" / "000003.png"


def _break_depth_scale(d):
    k = json.loads((d / "intrinsics.json").read_text())
    k["depth_scale"] = k["depth_scale"] / 10
    (d / "intrinsics.json").write_text(json.dumps(k))
    return d / "intrinsics.json"


def _break_no_face(d):
    for p in (d / "color").iterdir():
        img = cv2.imread(str(p))
        cv2.imwrite(str(p), cv2.GaussianBlur(img, (0, 0), 25))
    return d / "color"


def _break_truncated_colour(d):
    p = d / "color" / "000002.png"
    p.write_bytes(p.read_bytes()[:5000])
    return p


def _break_garbage_depth(d):
    p = d / "depth" / "000004.png"
    data = bytearray(p.read_bytes())
    data[100:4000] = bytes(3900)  # header and end intact, image data destroyed
    p.write_bytes(bytes(data))
    return p


def _break_intrinsics_missing(d):
    (d / "intrinsics.json").unlink()
    return d / "intrinsics.json"


def _break_8bit_depth(d):
    p = d / "depth" / "000001.png"
    cv2.imwrite(str(p), (cv2.imread(str(p), cv2.IMREAD_UNCHANGED) // 256).astype(np.uint8))
    return p


@pytest.mark.parametrize("breaker", [_break_missing_depth, _break_depth_scale, _break_no_face,
                                     _break_truncated_colour, _break_garbage_depth, _break_intrinsics_missing,
                                     _break_8bit_depth], ids=lambda f: f.__name__[7:])
def test_bad_input_names_the_file_and_writes_nothing(breaker, recordings, detector, tmp_path):
    frames = _copy_frames(recordings["structure"][0], tmp_path / "frames")
    culprit = breaker(frames)
    out = tmp_path / "scans"
    with pytest.raises(InputError) as exc:
        C.capture_frames(frames, out / "smile.obj", detector=detector,
                         options=C.CaptureOptions(reference_search=0))
    print(f"\n{exc.value}")
    assert exc.value.path == culprit
    assert str(exc.value).startswith(str(culprit))
    assert not out.exists() or not any(out.iterdir())


def test_bad_session_writes_nothing(recordings, detector, tmp_path):
    session = tmp_path / "session"
    _copy_frames(recordings["structure"][0], session / "neutral")
    bad = _copy_frames(recordings["structure"][0], session / "smile")
    _break_no_face(bad)
    with pytest.raises(InputError, match="no face"):
        C.capture_session(session, tmp_path / "scans", detector=detector)
    assert not (tmp_path / "scans").exists()


def test_tum_layout(recordings, detector, tmp_path):
    frames, truth = recordings["structure"]
    tum = tmp_path / "rgbd_tum_like"
    (tum / "rgb").mkdir(parents=True)
    (tum / "depth").mkdir()
    rgb, dep = ["# color images", "# timestamp filename"], ["# depth maps", "# timestamp filename"]
    k = json.loads((frames / "intrinsics.json").read_text())
    for i in range(N_FRAMES):
        t = 1305031102.175304 + i / 30.0
        shutil.copy(frames / "color" / f"{i:06d}.png", tum / "rgb" / f"{t:.6f}.png")
        d = cv2.imread(str(frames / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED).astype(np.float64)
        d16 = np.rint(d * k["depth_scale"] / TUM_DEPTH_SCALE).astype(np.uint16)
        cv2.imwrite(str(tum / "depth" / f"{t + 0.004:.6f}.png"), d16)
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        dep.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
    rgb.append(f"{t + 0.5:.6f} rgb/unpaired.png")  # a colour frame with no depth near it: skipped
    (tum / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (tum / "depth.txt").write_text("\n".join(dep) + "\n")
    # a TUM-style folder that is not a TUM sequence needs its intrinsics
    with pytest.raises(InputError) as exc:
        open_frames(tum)
    assert exc.value.path == tum / "intrinsics.json"
    (tum / "intrinsics.json").write_text(json.dumps({**k, "depth_scale": TUM_DEPTH_SCALE}))
    src = open_frames(tum)
    assert src.layout == "tum" and len(src) == N_FRAMES
    res = C.capture_frames(tum, tmp_path / "scans" / "smile.obj", detector=detector)
    e = sensor_score.surface_error(res.vertices, truth, 0)
    assert e["rms_mm"] < 1.0 and e["coverage"] > 0.8
    wrong_stamps = {src.names[i] for i in WRONG}
    assert wrong_stamps <= {r.name for r in res.rejected}
    assert any("skipped" in n for n in res.notes)


class _FakeCamera:
    """Replays a recording as a live camera would deliver it."""

    def __init__(self, frames: Path):
        self.src = open_frames(frames)
        self.intrinsics = self.src.intrinsics

    def frames(self):
        for i in range(len(self.src)):
            yield self.src.color(i), self.src.depth(i)


def test_live_capture_with_a_replayed_camera(recordings, detector, tmp_path):
    frames, truth = recordings["realsense"]
    statuses = []
    prompts = []
    res = C.capture_live(tmp_path / "scans", ["smile"], camera=_FakeCamera(frames), detector=detector,
                         prompt=prompts.append, status=lambda name, info: statuses.append(info))
    assert prompts and "smile" in prompts[0]
    assert (tmp_path / "scans" / "smile.obj").is_file() and (tmp_path / "scans" / "smile.capture.json").is_file()
    assert statuses[-1]["good_frames"] == len(res["smile"].used) >= N_FRAMES - len(WRONG) - 1
    assert statuses[-1]["coverage"] > statuses[0]["coverage"]
    e = sensor_score.surface_error(res["smile"].vertices, truth, 0)
    assert e["rms_mm"] < 1.0


def test_live_and_bag_without_pyrealsense2(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # as if not installed
    with pytest.raises(ScanrigError, match="pyrealsense2"):
        C.capture_live(tmp_path / "scans", ["neutral"])
    bag = tmp_path / "neutral.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n")
    with pytest.raises(InputError, match="pyrealsense2") as exc:
        C.capture_frames(bag, tmp_path / "scans" / "neutral.obj")
    assert exc.value.path == bag
    assert not (tmp_path / "scans").exists()


def test_virtual_sensor_noise_follows_its_model():
    """Depth noise of the virtual sensors: sigma(z) grows with z^2, quantised disparity for structured light."""
    rng = np.random.default_rng(0)
    for name in SENSORS:
        s = sensor.SENSORS[name]
        z = np.full((s.height, s.width), s.sigma_at_m * 1000.0, np.float32)
        head = np.ones_like(z, bool)
        cos = np.ones_like(z)
        s_nosys = dataclasses.replace(s, lateral_blur_px=0.0, grazing_cos=(-1.0, -0.5), holes_per_frame=0,
                                      pixel_dropout=0.0, flying_pixels=0.0)
        _, d16 = sensor.degrade(np.zeros((s.height, s.width, 3), np.float32), z, cos, head, s_nosys, rng)
        d = d16.astype(np.float64) * s.depth_scale * 1000.0
        assert abs(d.std() - s.sigma_mm) < 0.15 * s.sigma_mm + 0.1, name
        assert abs(d.mean() - z.mean()) < 0.35  # unbiased up to the quantisation
        if s.disparity_step:
            assert len(np.unique(d)) < 60  # quantised


@pytest.mark.slow
def test_session_of_12_expressions_then_build(subject, detector, tmp_path):
    """12 expressions recorded, captured as a session, then built into a rig."""
    from scanrig.pipeline import build

    ex = dict(subject.expressions)
    others = [n for n in ex if n != "neutral"]
    for k in range(max(0, 12 - len(ex))):  # top up to 12 with half-strength expressions
        ex[f"half_{others[k]}"] = 0.5 * (ex["neutral"] + ex[others[k]])
    sub = dataclasses.replace(subject, expressions=ex)
    names = sub.select("all")[:12]
    assert len(names) == 12
    session = tmp_path / "session"
    for k, name in enumerate(names):
        sensor.render_frames(sub, name, session / name, sensor="structure", n_frames=12, seed=k, yaw_deg=10.0,
                             pitch_deg=2.0)
    results = C.capture_session(session, tmp_path / "scans", detector=detector)
    assert sorted(results) == sorted(names)
    assert all(len(r.rejected) <= 1 for r in results.values()), {n: r.rejected for n, r in results.items()}
    rig = build(tmp_path / "scans", tmp_path / "rig", resolution=256, vertices=3000, detector=detector)
    assert sorted(rig.names) == sorted(n for n in names if n != "neutral")
    assert (tmp_path / "rig" / "rig.glb").is_file()


def test_cli_command(recordings, tmp_path):
    import typer
    from typer.testing import CliRunner

    from scanrig.cli import capture_command

    app = typer.Typer()
    app.command("capture")(capture_command)
    app.command("other")(lambda: None)  # a multi-command app, as scanrig's
    frames = recordings["structure"][0]
    r = CliRunner().invoke(app, ["capture", str(frames), "-o", str(tmp_path / "scans" / "smile.obj")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "scans" / "smile.obj").is_file() and "scan:" in r.output
    r = CliRunner().invoke(app, ["capture", str(frames), "--realsense", "-o", str(tmp_path / "x")])
    assert r.exit_code == 2 and "exactly one" in r.output
    r = CliRunner().invoke(app, ["capture", str(tmp_path / "nowhere"), "-o", str(tmp_path / "y.obj")])
    assert r.exit_code == 2 and "nowhere" in r.output


def _write_realsense_recording(frames: Path, out: Path, n: int, *, skip=()) -> None:
    """Record frames through a pyrealsense2 software device (what a RealSense recording holds)."""
    import time

    import pyrealsense2 as rs

    k = json.loads((frames / "intrinsics.json").read_text())
    dev = rs.software_device()
    sensors, profiles = [], []
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = k["width"], k["height"], k["fx"], k["fy"], \
        k["cx"], k["cy"]
    intr.model, intr.coeffs = rs.distortion.none, [0, 0, 0, 0, 0]
    for uid, (name, stream, fmt, bpp) in enumerate((("Depth", rs.stream.depth, rs.format.z16, 2),
                                                    ("Color", rs.stream.color, rs.format.rgb8, 3))):
        s = dev.add_sensor(name)
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt, vs.intrinsics = \
            stream, 0, uid, k["width"], k["height"], 30, bpp, fmt, intr
        profiles.append(s.add_video_stream(vs))
        sensors.append(s)
    sensors[0].add_read_only_option(rs.option.depth_units, k["depth_scale"])
    ext = rs.extrinsics()
    ext.rotation, ext.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
    profiles[0].register_extrinsics_to(profiles[1], ext)
    rec = rs.recorder(str(out), dev)
    q = rs.frame_queue(100)
    for s, p in zip(sensors, profiles):
        s.open(p)
        s.start(q)
    keep = []
    for i in range(n):
        if i in skip:  # a frame the camera never delivered
            continue
        d = cv2.imread(str(frames / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        c = cv2.cvtColor(cv2.imread(str(frames / "color" / f"{i:06d}.png")), cv2.COLOR_BGR2RGB)
        for s, p, img, bpp in ((sensors[0], profiles[0], d, 2), (sensors[1], profiles[1], c, 3)):
            f = rs.software_video_frame()
            img = np.ascontiguousarray(img)
            keep.append(img)
            f.pixels, f.bpp, f.stride, f.timestamp = img, bpp, k["width"] * bpp, i * 1000.0 / 30
            f.domain, f.frame_number, f.profile = rs.timestamp_domain.hardware_clock, i, p.as_video_stream_profile()
            s.on_video_frame(f)
        time.sleep(0.03)  # the recorder drops a frame when fed faster on a loaded machine
    time.sleep(0.5)
    for s in sensors:
        s.stop()
        s.close()
    del rec


def test_realsense_recording(recordings, detector, tmp_path):
    """A RealSense recording written by pyrealsense2 itself (skipped where pyrealsense2 is not installed,
    a failure under CI)."""
    from _ci import require_module

    require_module("pyrealsense2")
    frames, truth = recordings["structure"]
    rec = tmp_path / "smile.db3"  # SDK 2.56+ records ROS2 sqlite bags; older ones .bag
    _write_realsense_recording(frames, rec, N_FRAMES, skip=(4,))
    res = C.capture_frames(rec, tmp_path / "scans" / "smile.obj", detector=detector)
    # frames are named by the camera's frame counter: the missing frame 4 renames none of the later ones
    assert {r.name for r in res.rejected} >= {f"{i:06d}" for i in WRONG}
    assert sensor_score.surface_error(res.vertices, truth, 0)["rms_mm"] < 1.0
