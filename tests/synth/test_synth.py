"""Virtual subjects and their fused scans (scanrig.synth)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scanrig.core import InputError, rasterize
from scanrig.scans import load_scan, shade
from scanrig.synth import (
    CORE_EXPRESSIONS,
    SENSORS,
    get_subject,
    resolve_expression_name,
    scan_expression,
    scan_subject,
    synthesize,
)
from scanrig.synth.albedo import detect_photo_landmarks
from scanrig.synth.builtin import build_builtin
from scanrig.synth.subject import face_normals

# ---------------------------------------------------------------------------- helpers

def frontal_render(scan, size=512):
    """Orthographic frontal render (scan frame: x right, y up, z to the viewer) of a Scan,
    framed on its bounding box; returns the image and the vertex -> pixel mapping."""
    v = np.asarray(scan.vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    centre = 0.5 * (lo + hi)
    scale = 0.9 * size / max(hi[0] - lo[0], hi[1] - lo[1])

    def to_px(p):
        p = np.asarray(p, np.float64)
        return np.stack([(p[..., 0] - centre[0]) * scale + size / 2, (centre[1] - p[..., 1]) * scale + size / 2], -1)

    gb = rasterize(to_px(v), -v[:, 2], scan.faces, width=size, height=size)
    return shade(scan, gb), gb.mask, to_px


def posed_landmarks(subject, name, pose):
    v = subject.expressions[name][subject.landmarks]
    return v @ pose[:3, :3].T + pose[:3, 3]


def check_dlib(subject, scans):
    """dlib finds a face on every scan render; detected landmarks match the true ones."""
    errors = {}
    for sc in scans:
        img, _, to_px = frontal_render(sc.to_scan())
        lm = detect_photo_landmarks(img, upsample=0)
        assert lm is not None, f"dlib found no face on the {subject.name} {sc.name} scan"
        true = to_px(posed_landmarks(subject, sc.name, sc.pose))
        width = np.linalg.norm(true[16] - true[0])
        errors[sc.name] = float(np.median(np.linalg.norm(lm - true, axis=1)) / width)
    bad = {k: round(v, 3) for k, v in errors.items() if v >= 0.04}
    assert not bad, f"median landmark error >= 4% of face width: {bad}"
    return errors


def lum(img):
    return img @ np.array([0.299, 0.587, 0.114])


# ---------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def builtin():
    return get_subject("builtin")


@pytest.fixture(scope="module")
def written(builtin, tmp_path_factory):
    """All ten builtin expressions written by synthesize() with the default sensor."""
    out = tmp_path_factory.mktemp("synth")
    return synthesize(out, subject="builtin", seed=0)


@pytest.fixture(scope="module")
def structure_scans(builtin):
    # the scans synthesize() writes, in memory (each expression has its own seeded stream)
    return {s.name: s for s in scan_subject(builtin, sensor="structure", seed=0)}


@pytest.fixture(scope="module")
def ideal_scans(builtin):
    return {s.name: s for s in scan_subject(builtin, ["neutral", "jawOpen", "blink"], sensor="ideal", seed=3)}


# ---------------------------------------------------------------------------- subject

def test_builtin_subject_is_well_formed(builtin):
    builtin.validate()
    assert list(builtin.expressions)[:len(CORE_EXPRESSIONS)] == list(CORE_EXPRESSIONS)
    assert 50_000 <= len(builtin.vertices) <= 150_000
    assert builtin.vertices.dtype == np.float64 and builtin.faces.dtype == np.int64
    assert builtin.uv.dtype == np.float32 and builtin.albedo.dtype == np.float32
    assert 0.0 <= builtin.albedo.min() and builtin.albedo.max() <= 1.0
    # head-sized, millimetres, face towards +z, subject's left at +x
    size = np.ptp(builtin.vertices, axis=0)
    assert 130 < size[0] < 200 and 250 < size[1] < 400 and 150 < size[2] < 230
    lm = builtin.vertices[builtin.landmarks]
    assert lm[30, 2] > lm[36:48, 2].max() + 10  # nose tip in front of the eyes
    assert lm[16, 0] > 40 and lm[0, 0] < -40  # landmark 0 is on the subject's right (x < 0)
    # interior parts are not skin; landmarks are face skin; face excludes the back of the head and neck
    assert 0 < (~builtin.skin).sum() < 0.1 * len(builtin.vertices)
    assert builtin.skin[builtin.landmarks].all() and builtin.face[builtin.landmarks[17:]].all()
    fv = builtin.vertices[builtin.face]
    assert fv[:, 2].min() > 0 and fv[:, 1].min() > lm[8, 1] - 10 and fv[:, 1].max() < lm[17:27, 1].max() + 50


def test_builtin_builds_deterministically():
    s = build_builtin()
    assert np.array_equal(s.vertices, get_subject("builtin").vertices)
    assert len(s.vertices) == len(get_subject("builtin").vertices)


def test_expressions_do_not_fold_the_skin(builtin):
    fn0 = face_normals(builtin.vertices, builtin.faces)
    v = builtin.vertices
    area = np.linalg.norm(np.cross(v[builtin.faces[:, 1]] - v[builtin.faces[:, 0]],
                                   v[builtin.faces[:, 2]] - v[builtin.faces[:, 0]]), axis=1)
    skin = builtin.face_is_skin & (area > 1e-4)
    for name, ve in builtin.expressions.items():
        flipped = skin & (np.einsum("ij,ij->i", face_normals(ve, builtin.faces), fn0) < 0)
        assert flipped.sum() == 0, f"{name}: {flipped.sum()} skin triangles folded over"


def test_expressions_move_the_face_like_faces_do(builtin):
    lm = builtin.landmarks
    n = builtin.expressions["neutral"][lm]

    def d(name):
        return builtin.expressions[name][lm] - n

    jaw = d("jawOpen")
    assert jaw[8, 1] < -15 and jaw[57, 1] < -12, "jaw must open (chin and lower lip down)"
    assert abs(jaw[51, 1]) < 1.5, "the upper lip stays"
    e = builtin.expressions["jawOpen"][lm]
    assert np.linalg.norm(e[62] - e[66]) > 12, "the lips separate along the cut"
    assert np.linalg.norm(n[62] - n[66]) < 1e-9, "the neutral mouth is closed"
    blink = d("blink")
    for i in (37, 38, 43, 44):
        assert blink[i, 1] < -4.0, f"upper eyelid landmark {i} must move down by several mm ({blink[i, 1]:.1f})"
    b = builtin.expressions["blink"][lm]
    for up, lo in ((37, 41), (38, 40), (43, 47), (44, 46)):
        assert abs(b[up, 1] - b[lo, 1]) < 1.0, "the eyes close (upper lid down onto the lower lid)"
    smile = d("smile")
    for i, side in ((48, -1), (54, 1)):
        assert smile[i, 1] > 4 and smile[i, 2] < -2 and side * smile[i, 0] > 2, "mouth corners up, back and out"
    assert d("browsUp")[[19, 24], 1].min() > 5
    assert d("pucker")[[51, 57], 2].min() > 5 and d("pucker")[48, 0] > 1 and d("pucker")[54, 0] < -1
    assert d("mouthLeft")[[48, 51, 54, 57], 0].min() > 4
    assert d("sneer")[[31, 35], 1].min() > 2
    # cheeks puff outwards (away from the vertical axis) at the cheek between mouth corner and jaw
    v0, v1 = builtin.expressions["neutral"], builtin.expressions["puff"]
    cheek = np.argmin(np.linalg.norm(v0[:, :2] - (0.5 * (v0[lm[54], :2] + v0[lm[12], :2])), axis=1)
                      + 1e3 * (v0[:, 2] < 0) + 1e3 * ~builtin.skin)
    assert np.hypot(v1[cheek, 0], v1[cheek, 2]) - np.hypot(v0[cheek, 0], v0[cheek, 2]) > 4
    # the combined expression is the sum of its parts on the skin
    s = builtin.skin
    comb = builtin.expressions["smileBlink"][s] - builtin.vertices[s]
    parts = builtin.expressions["smile"][s] + builtin.expressions["blink"][s] - 2 * builtin.vertices[s]
    assert np.abs(comb - parts).max() < 1e-9


def test_expression_name_spellings(builtin):
    assert resolve_expression_name("eyeBlinkLeft", ["eyeBlink_L", "eyeBlink_R"]) == "eyeBlink_L"
    assert resolve_expression_name("mouthSmile_R", ["mouthSmileRight"]) == "mouthSmileRight"
    assert builtin.select(["smile", "neutral"]) == ["neutral", "smile"]
    assert builtin.select(None) == list(CORE_EXPRESSIONS) and builtin.select("all") == list(builtin.expressions)
    with pytest.raises(KeyError, match="available"):
        builtin.select(["frown"])


# ---------------------------------------------------------------------------- acceptance 1: dlib

def test_dlib_finds_the_face_on_every_builtin_scan(builtin, structure_scans):
    # in-memory scans; test_synthesize_writes_scans_and_groundtruth checks they equal the written OBJs
    errors = check_dlib(builtin, list(structure_scans.values()))
    assert set(errors) == set(CORE_EXPRESSIONS)


@pytest.mark.shared
def test_dlib_finds_the_face_on_every_ict_scan(ict_dir):
    subject = get_subject("ict", ict_dir=ict_dir)
    scans = scan_subject(subject, list(CORE_EXPRESSIONS), sensor="structure", seed=1)
    check_dlib(subject, scans)


# ---------------------------------------------------------------------------- acceptance 2: ground truth

@pytest.mark.parametrize("unit", ["mm", "cm"])
def test_groundtruth_is_exact_without_noise(builtin, ideal_scans, unit):
    scans = ideal_scans if unit == "mm" else {n: scan_expression(builtin, n, sensor="structure", noise=False,
                                                                 unit=unit, seed=3) for n in ideal_scans}
    for name, sc in scans.items():
        ve = builtin.expressions[name][builtin.faces[sc.triangle]]
        on_expr = np.einsum("nk,nkc->nc", sc.bary, ve)
        predicted = on_expr @ sc.pose[:3, :3].T + sc.pose[:3, 3]
        err = np.abs(predicted - sc.vertices).max() * sc.mm_per_unit
        assert err < 1e-6, f"{name}: ground truth off by {err} mm"
        v0 = builtin.vertices[builtin.faces[sc.triangle]]
        assert np.allclose(np.einsum("nk,nkc->nc", sc.bary, v0), sc.skin_points)
        assert np.allclose(sc.bary.sum(1), 1.0) and sc.bary.min() >= 0
        assert sc.is_skin.mean() > 0.9
        if name == "jawOpen":
            assert (~sc.is_skin).sum() > 50, "the open mouth shows interior (non-skin) points"


def test_sensor_noise_is_ordered_and_plausible(builtin):
    resid = {}
    for sensor in ("photogrammetry", "structure", "realsense", "kinect1"):
        sc = scan_expression(builtin, "neutral", sensor=sensor, seed=5)
        ve = builtin.vertices[builtin.faces[sc.triangle]]
        exact = np.einsum("nk,nkc->nc", sc.bary, ve) @ sc.pose[:3, :3].T + sc.pose[:3, 3]
        resid[sensor] = float(np.median(np.linalg.norm(exact - sc.vertices, axis=1)))
    assert resid["photogrammetry"] < resid["structure"] < resid["realsense"] < resid["kinect1"], resid
    assert 0.005 < resid["photogrammetry"] < 0.2 and 0.1 < resid["structure"] < 0.8 and resid["kinect1"] < 3.0
    # coarser sensors give coarser scans
    n = {s: len(scan_expression(builtin, "neutral", sensor=s, seed=5).vertices) for s in ("photogrammetry", "kinect1")}
    assert n["photogrammetry"] > 4 * n["kinect1"]


# ---------------------------------------------------------------------------- acceptance 3: scans

def test_scans_have_their_own_topology_and_pose(structure_scans):
    counts = [len(s.vertices) for s in structure_scans.values()]
    assert len(set(counts)) == len(counts), "every scan has its own vertex count"
    rots = [s.pose[:3, :3] for s in structure_scans.values()]
    for i in range(len(rots)):
        r = rots[i] * structure_scans["neutral"].mm_per_unit
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-9)  # rigid (mm)
        for j in range(i):
            ang = np.degrees(np.arccos(np.clip((np.trace(rots[i] @ rots[j].T) - 1) / 2, -1, 1)))
            assert ang > 0.3, "poses differ between scans"
    for s in structure_scans.values():
        assert 30_000 < len(s.vertices) < 150_000
        assert s.faces.max() < len(s.vertices) and len(s.uv) == len(s.vertices)
        assert 0 <= s.uv.min() and s.uv.max() <= 1
        # ear-to-ear: the scan spans well beyond the face width and the head turns away at the sides
        assert np.ptp(s.vertices[:, 0]) > 140
        assert np.abs(s.pose[:3, 3]).max() <= 20.0 + 1e-9


def test_units_are_honoured(builtin):
    a = scan_expression(builtin, "smile", sensor="structure", seed=2, unit="mm")
    b = scan_expression(builtin, "smile", sensor="structure", seed=2, unit="m")
    assert b.mm_per_unit == 1000.0
    assert np.allclose(a.vertices / 1000.0, b.vertices, atol=1e-12)
    assert np.allclose(a.pose[:3] / 1000.0, b.pose[:3])
    assert np.array_equal(a.faces, b.faces) and np.array_equal(a.texture, b.texture)


def test_jaw_open_scan_shows_a_dark_mouth(builtin, structure_scans):
    import cv2

    def mouth_stats(name, ring):
        sc = structure_scans[name]
        img, mask, to_px = frontal_render(sc.to_scan())
        poly = to_px(posed_landmarks(builtin, name, sc.pose))[ring]
        m = np.zeros(mask.shape, np.uint8)
        cv2.fillPoly(m, [np.rint(poly).astype(np.int32)], 1)
        inside = m.astype(bool)
        return lum(img)[inside], inside.sum()

    # the inner-lip polygon of the open mouth
    inner = [60, 61, 62, 63, 64, 65, 66, 67]
    l_open, n_open = mouth_stats("jawOpen", inner)
    assert n_open > 300, "the mouth opening is a sizeable region"
    assert np.mean(l_open < 0.15) > 0.6, f"open mouth must be dark ({np.mean(l_open < 0.15):.2f} dark)"
    # the same place in the neutral is lips (the outer lip contour), not dark
    l_neutral, _ = mouth_stats("neutral", list(range(48, 60)))
    assert np.mean(l_neutral < 0.15) < 0.05 and np.median(l_neutral) > 0.35


def test_lighting_is_baked_per_pose(builtin):
    flat = scan_expression(builtin, "neutral", sensor="ideal", seed=4)
    lit = scan_expression(builtin, "neutral", sensor="ideal", seed=4, lighting=True)
    assert np.array_equal(flat.vertices, lit.vertices)
    assert np.abs(flat.texture - lit.texture).mean() > 0.02
    # the shading depends on the pose: same expression, other pose -> other shading ratio
    lit2 = scan_expression(builtin, "neutral", sensor="ideal", seed=9, lighting=True)
    flat2 = scan_expression(builtin, "neutral", sensor="ideal", seed=9)
    r1 = lit.texture.mean() / flat.texture.mean()
    r2 = lit2.texture.mean() / flat2.texture.mean()
    assert abs(r1 - r2) > 1e-3


# ---------------------------------------------------------------------------- acceptance 4 + files

def test_scans_are_deterministic_for_a_seed(builtin, structure_scans):
    again = scan_expression(builtin, "jawOpen", sensor="structure", seed=0)
    ref = structure_scans["jawOpen"]
    for attr in ("vertices", "faces", "uv", "texture", "pose", "triangle", "bary", "skin_points", "is_skin"):
        assert np.array_equal(getattr(ref, attr), getattr(again, attr)), attr
    other = scan_expression(builtin, "jawOpen", sensor="structure", seed=1)
    assert not np.allclose(other.pose, ref.pose)


def test_missing_ict_data_names_the_path(tmp_path, monkeypatch):
    missing = tmp_path / "no-ict-here"
    with pytest.raises(InputError) as err:
        get_subject("ict", ict_dir=missing)
    assert str(missing) in str(err.value)
    monkeypatch.setenv("SCANRIG_ICT_DIR", str(missing / "env"))
    with pytest.raises(InputError, match="env"):
        synthesize(tmp_path / "out", subject="ict")


def test_synthesize_writes_scans_and_groundtruth(builtin, written, structure_scans):
    result = written
    out = result.out_dir
    assert result.expressions == list(CORE_EXPRESSIONS)
    info = json.loads((out / "synth.json").read_text())
    assert info["subject"] == "builtin" and info["sensor"] == "structure" and info["seed"] == 0
    assert info["unit"] == "mm" and info["expressions"] == list(CORE_EXPRESSIONS) and "total" in info["timings"]
    for name in CORE_EXPRESSIONS:
        for suffix in (".obj", ".mtl", ".png"):
            assert (out / f"{name}{suffix}").is_file()
        gt = np.load(out / "groundtruth" / f"{name}.npz")
        assert {"pose", "mm_per_unit", "skin_points", "triangle", "bary", "is_skin"} <= set(gt.files)
        mem = structure_scans[name]
        assert np.array_equal(gt["triangle"], mem.triangle) and np.allclose(gt["pose"], mem.pose)
    for name in ("neutral", "jawOpen"):
        scan = load_scan(out / f"{name}.obj")
        mem = structure_scans[name]
        assert len(scan.vertices) == len(mem.vertices) and np.array_equal(scan.faces, mem.faces)
        assert np.abs(scan.vertices - mem.vertices).max() < 1e-5
        assert scan.has_texture and np.abs(scan.texture - mem.texture).max() <= 0.5 / 255 + 1e-6
    subj = np.load(out / "groundtruth" / "subject.npz")
    assert subj["expression_vertices"].shape == (len(builtin.expressions), len(builtin.vertices), 3)
    assert list(subj["expression_names"]) == list(builtin.expressions)
    assert np.array_equal(subj["landmarks"], builtin.landmarks)
    assert (out / "groundtruth" / "albedo.png").is_file()
    assert not list(out.rglob(".*.tmp*")), "no temporary files left behind"


def test_sensor_names_are_validated(builtin):
    with pytest.raises(ValueError, match="kinect1"):
        scan_expression(builtin, "neutral", sensor="kinect9")
    with pytest.raises(ValueError, match="unit"):
        scan_expression(builtin, "neutral", unit="furlong")
    assert set(SENSORS) >= {"ideal", "photogrammetry", "structure", "realsense", "kinect1"}


# ---------------------------------------------------------------------------- ICT

@pytest.mark.shared
def test_ict_subject(ict_dir):
    s = get_subject("ict", ict_dir=ict_dir)
    s.validate()
    assert {"browDown_L", "eyeBlink_R", "jawOpen", "mouthSmile_L", "noseSneer_R"} <= set(s.expressions)
    assert set(CORE_EXPRESSIONS) <= set(s.expressions) and len(s.expressions) >= 53 + 8
    assert s.select(None) == list(CORE_EXPRESSIONS) and len(s.select("all")) == len(s.expressions)
    assert np.array_equal(s.expression("eyeBlinkLeft"), s.expressions["eyeBlink_L"])
    assert 120 < np.ptp(s.vertices[:, 0]) < 280  # millimetres
    lm = s.landmarks
    d = s.expressions["blink"][lm] - s.vertices[lm]
    assert d[[37, 38, 43, 44], 1].max() < -4
    jaw = s.expressions["jawOpen"][lm] - s.vertices[lm]
    assert jaw[8, 1] < -10
    assert s.skin[lm].all() and s.face[lm].all() and (~s.skin).sum() > 1000
