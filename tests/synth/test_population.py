"""The population of virtual subjects (scanrig.synth.population) and the scanner options it needs."""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import replace

import numpy as np
import pytest

from scanrig.bench.score import load_groundtruth
from scanrig.scans import find_scans, uv_to_pixels
from scanrig.synth import (
    MAX_POSE_DEG,
    MM_PER_UNIT,
    BakedLight,
    Variation,
    draw_variation,
    get_subject,
    make_subject,
    scan_expression,
    synthesize,
    synthesize_variation,
)
from scanrig.synth.population import BASE_SKIN_TONE, POPULATION_SENSORS, POPULATION_UNITS, POSE_RANGE_MAX_DEG

#: Seeds of the coverage test: enough that every 1-in-6 choice shows up many times.
N_SEEDS = 600


def builtin_variation(**kw) -> Variation:
    return Variation(seed=kw.pop("seed", 7), base="builtin", identity_seed=None, identity_scale=None, **kw)


def vertex_colours(subject) -> np.ndarray:
    """(M, 3) albedo at each vertex's UV (nearest texel)."""
    h, w = subject.albedo.shape[:2]
    px = np.rint(uv_to_pixels(subject.uv, w, h)).astype(int)
    return subject.albedo[np.clip(px[:, 1], 0, h - 1), np.clip(px[:, 0], 0, w - 1)]


def lum(c):
    return c @ np.array([0.299, 0.587, 0.114])


def _redness(c):
    return c[:, 0] - c[:, 1]


@pytest.fixture(scope="module")
def builtin():
    return get_subject("builtin")


@pytest.fixture(scope="module")
def draws():
    return [draw_variation(s) for s in range(N_SEEDS)]


# ---------------------------------------------------------------------------- the draw

def test_draw_is_deterministic_and_round_trips(draws):
    for v in draws[:50]:
        assert draw_variation(v.seed) == v
        d = v.to_dict()
        assert json.loads(json.dumps(d)) == d
        assert Variation.from_dict(json.loads(json.dumps(d))) == v
    assert draw_variation(1) != draw_variation(2)


def test_draw_covers_the_ranges(draws):
    n = len(draws)
    assert set(Counter(v.sensor for v in draws)) == set(POPULATION_SENSORS)
    assert set(Counter(v.unit for v in draws)) == set(POPULATION_UNITS)
    frac = {k: np.mean([f(v) for v in draws]) for k, f in dict(
        builtin=lambda v: v.base == "builtin", glasses=lambda v: v.glasses, stubble=lambda v: v.stubble > 0,
        makeup=lambda v: v.makeup, light=lambda v: v.light is not None, fringe=lambda v: v.fringe > 0).items()}
    expected = dict(builtin=1 / 6, glasses=0.30, stubble=0.30, makeup=0.25, light=0.40, fringe=0.30)
    for k, p in expected.items():
        assert abs(frac[k] - p) < 4 * np.sqrt(p * (1 - p) / n), (k, frac[k])
    for sensor in POPULATION_SENSORS:
        assert abs(sum(v.sensor == sensor for v in draws) / n - 0.25) < 0.07
    ict = [v for v in draws if v.base == "ict"]
    assert all(v.identity_seed is None and v.identity_scale is None for v in draws if v.base == "builtin")
    assert len({v.identity_seed for v in ict}) == len(ict)
    scales = np.array([v.identity_scale for v in ict])
    assert 0.6 <= scales.min() < 0.65 and 1.35 < scales.max() <= 1.4
    head = np.array([v.head_scale for v in draws])
    assert 0.92 <= head.min() < 0.93 and 1.07 < head.max() <= 1.08
    tone = np.array([v.skin_tone for v in draws])
    assert tone.min() < 0.02 and tone.max() > 0.98
    stubble = np.array([v.stubble for v in draws if v.stubble > 0])
    fringe = np.array([v.fringe for v in draws if v.fringe > 0])
    assert 0.3 <= stubble.min() and stubble.max() <= 1.0
    assert 0.15 <= fringe.min() and fringe.max() <= 0.5
    pose = np.array([v.max_pose_deg for v in draws])
    assert np.all(pose >= np.array(MAX_POSE_DEG) - 1e-9) and np.all(pose <= np.array(POSE_RANGE_MAX_DEG) + 1e-9)
    assert pose[:, 0].max() > 24 and pose[:, 0].min() < 9
    for v in draws:
        if v.light is not None:
            d = np.array(v.light.direction)
            assert abs(np.linalg.norm(d) - 1) < 1e-3 and d[2] > 0 and 0.3 <= v.light.strength <= 0.8


def test_variation_refuses_bad_values():
    for bad in (dict(base="mannequin"), dict(sensor="kinect9"), dict(unit="furlong"), dict(skin_tone=1.5),
                dict(stubble=-0.1), dict(fringe=1.0), dict(head_scale=0.0), dict(max_pose_deg=(5.0, -1.0, 0.0))):
        with pytest.raises(ValueError):
            Variation(seed=0, **bad)
    with pytest.raises(ValueError):
        BakedLight((0.0, 0.0, 0.0), 0.5)
    assert BakedLight((0.0, 0.0, 2.0), 0.5).direction == (0.0, 0.0, 1.0)


# ---------------------------------------------------------------------------- the subject

def test_default_variation_is_the_base_subject(builtin):
    s = make_subject(builtin_variation())
    assert s.name == "builtin-v7" and s is not builtin
    assert np.array_equal(s.vertices, builtin.vertices) and np.array_equal(s.albedo, builtin.albedo)
    assert not s.albedo.flags.writeable and not s.vertices.flags.writeable


def test_head_scale_is_exact_and_the_base_is_untouched(builtin):
    before = builtin.vertices.copy(), builtin.albedo.copy()
    s = make_subject(builtin_variation(head_scale=1.07, skin_tone=0.9))
    lm0, lm1 = builtin.vertices[builtin.landmarks], s.vertices[s.landmarks]
    for i, j in ((36, 45), (8, 27), (48, 54)):
        assert np.linalg.norm(lm1[i] - lm1[j]) == pytest.approx(1.07 * np.linalg.norm(lm0[i] - lm0[j]), rel=1e-12)
    for name in ("neutral", "smile", "jawOpen"):
        assert np.allclose(s.expression(name), 1.07 * builtin.expression(name), rtol=0, atol=1e-9)
    assert np.array_equal(builtin.vertices, before[0]) and np.array_equal(builtin.albedo, before[1])
    s.validate()
    assert s.meta["variation"]["head_scale"] == 1.07


def test_skin_tone_darkens_monotonically_and_keeps_detail(builtin):
    skin = builtin.face & builtin.skin
    base = lum(vertex_colours(builtin))[skin]
    means = []
    for tone in (0.0, BASE_SKIN_TONE, 0.4, 0.6, 0.8, 1.0):
        s = make_subject(builtin_variation(skin_tone=tone))
        c = lum(vertex_colours(s))[skin]
        means.append(c.mean())
        assert np.corrcoef(np.log(base + 1e-3), np.log(c + 1e-3))[0, 1] > 0.97  # the texture's detail is kept
    assert all(a > b for a, b in zip(means, means[1:])), means
    assert means[-1] < 0.4 * means[1]  # very dark is much darker than the photo's light skin
    # the eyes are not skin and keep their colour
    eyes = ~builtin.skin
    dark = make_subject(builtin_variation(skin_tone=1.0))
    assert np.abs(vertex_colours(dark)[eyes] - vertex_colours(builtin)[eyes]).max() < 1e-6


def _eye_frame(subject):
    lm = subject.vertices[subject.landmarks]
    eyes = [lm[36:42].mean(0), lm[42:48].mean(0)]
    width = np.linalg.norm(lm[39] - lm[36])
    return lm, eyes, width


@pytest.mark.parametrize("base", ["builtin", "ict"])
def test_glasses_darken_around_the_eyes_not_the_cheeks(base, request):
    ict = None
    if base == "ict":
        ict = request.getfixturevalue("ict_dir")
        v = Variation(seed=11, identity_seed=3, identity_scale=1.0)
    else:
        v = builtin_variation()
    plain = make_subject(v, ict_dir=ict)
    worn = make_subject(replace(v, glasses=True), ict_dir=ict)
    lm, eyes, width = _eye_frame(plain)
    p = plain.vertices
    front = plain.skin & (p[:, 2] > lm[[0, 16], 2].mean())
    changed = np.abs(vertex_colours(worn) - vertex_colours(plain)).max(axis=1) > 0.05
    dark = changed & (lum(vertex_colours(worn)) < 0.12)
    # rims: dark vertices on a ring around each eye, none on the eye itself
    for c in eyes:
        r = np.linalg.norm(p[:, :2] - c[:2], axis=1)
        ring = front & (r > 0.45 * width) & (r < 1.0 * width)
        assert dark[ring].mean() > 0.08, dark[ring].mean()
        assert not dark[front & (r < 0.3 * width)].any()
    # bridge over the nose, between the eyes
    bridge = front & (np.abs(p[:, 0]) < 3.0) & (np.abs(p[:, 1] - (eyes[0][1] + 0.2 * width)) < 8.0)
    assert dark[bridge].any()
    # cheeks (below the rims, beside the nose) and the mouth are untouched
    cheek = front & (np.abs(p[:, 1] - lm[33, 1]) < 6.0) & (np.abs(np.abs(p[:, 0]) - np.abs(lm[31, 0]) - 15) < 6.0)
    mouth = front & (np.linalg.norm(p[:, :2] - lm[list(range(48, 60)), :2].mean(0), axis=1) < 15)
    assert cheek.sum() > 20 and not changed[cheek].any() and not changed[mouth].any()


def test_stubble_makeup_and_light_change_their_regions(builtin):
    plain = vertex_colours(builtin)
    lm = builtin.vertices[builtin.landmarks]
    p = builtin.vertices
    front = builtin.skin & (p[:, 2] > lm[[0, 16], 2].mean())
    chin = front & (np.linalg.norm(p[:, :2] - lm[8, :2] - [0, 12], axis=1) < 8)
    forehead = front & (np.linalg.norm(p[:, :2] - [lm[27, 0], lm[19:25, 1].max() + 12], axis=1) < 8)
    stub = vertex_colours(make_subject(builtin_variation(stubble=1.0)))
    assert lum(stub[chin]).mean() < 0.8 * lum(plain[chin]).mean()
    assert np.abs(stub[forehead] - plain[forehead]).max() < 1e-6
    lips = front & (np.linalg.norm(p[:, :2] - lm[list(range(48, 60)), :2].mean(0), axis=1) < 4)
    made = vertex_colours(make_subject(builtin_variation(makeup=True)))
    assert _redness(made[lips]).mean() > _redness(plain[lips]).mean() + 0.05
    assert np.abs(made[chin] - plain[chin]).max() < 1e-6
    # a light from the subject's left: its left cheek brighter than its right
    lit = vertex_colours(make_subject(builtin_variation(light=BakedLight((1.0, 0.3, 0.4), 0.8))))
    left = front & (p[:, 0] > 35) & (np.abs(p[:, 1] - lm[30, 1]) < 10)
    right = front & (p[:, 0] < -35) & (np.abs(p[:, 1] - lm[30, 1]) < 10)
    ratio = lum(lit) / np.maximum(lum(plain), 1e-3)
    assert ratio[left].mean() > ratio[right].mean() + 0.2


def test_fringe_hides_scan_geometry_above_the_line_not_the_ground_truth(builtin):
    v = builtin_variation(fringe=0.4)
    s = make_subject(v)
    line = s.meta["fringe_line_mm"]
    brows = s.vertices[s.landmarks[17:27], 1].max()
    assert brows < line < s.meta["hairline_mm"] and line == pytest.approx(brows + 0.6 * 32.0, abs=1e-3)
    full = scan_expression(s, "neutral", seed=2)
    cut = scan_expression(s, "neutral", seed=2, hide_above_mm=line)
    assert full.skin_points[:, 1].max() > line + 10
    assert cut.skin_points[:, 1].max() <= line + 1e-9
    assert 0.5 * len(full.vertices) < len(cut.vertices) < len(full.vertices)
    # the cells kept are exactly the full scan's (same positions, same ground truth): the random streams agree
    key = {(t, *np.round(b, 6)): i for i, (t, b) in enumerate(zip(full.triangle, full.bary))}
    idx = np.array([key[(t, *np.round(b, 6))] for t, b in zip(cut.triangle, cut.bary)])
    assert np.array_equal(cut.vertices, full.vertices[idx]) and np.array_equal(cut.skin_points, full.skin_points[idx])
    # the subject (the ground truth) keeps its forehead; its texture is the subject's hair just under the line
    assert (s.vertices[s.face, 1] > line).any()
    v = s.vertices
    band = s.skin & (v[:, 2] > 60) & (np.abs(v[:, 0]) < 20) & (np.abs(v[:, 1] - (line - 1.0)) < 1.0)
    crown = s.skin & (v[:, 2] > 0) & (v[:, 1] > s.meta["hairline_mm"] + 20)
    colours = vertex_colours(s)
    assert band.sum() > 20 and np.abs(colours[band].mean(0) - np.median(colours[crown], axis=0)).max() < 0.05
    skin_below = s.skin & (v[:, 2] > 60) & (np.abs(v[:, 0]) < 20) & (np.abs(v[:, 1] - (line - 8.0)) < 1.0)
    assert np.abs(colours[skin_below].mean(0) - colours[band].mean(0)).max() > 0.1


# ---------------------------------------------------------------------------- scanner options

def test_scanner_defaults_are_unchanged(builtin):
    a = scan_expression(builtin, "smile", seed=3)
    b = scan_expression(builtin, "smile", seed=3, max_pose_deg=MAX_POSE_DEG, hide_above_mm=None)
    for k in ("vertices", "faces", "uv", "texture", "pose", "triangle", "bary"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k


def test_max_pose_deg_bounds_the_pose(builtin):
    still = scan_expression(builtin, "neutral", sensor="ideal", seed=4, max_pose_deg=(0.0, 0.0, 0.0))
    assert np.allclose(still.pose[:3, :3], np.eye(3), atol=1e-12)
    wide = [scan_expression(builtin, "neutral", sensor="ideal", seed=s, max_pose_deg=(25.0, 0.0, 0.0)).pose
            for s in range(4)]
    yaw = [np.degrees(np.arctan2(p[0, 2], p[0, 0])) for p in wide]
    assert max(abs(y) for y in yaw) <= 25.0 + 1e-9 and max(abs(y) for y in yaw) > 8.0


def test_extra_info_may_not_overwrite_synth_json(tmp_path):
    with pytest.raises(ValueError, match="seed"):
        synthesize(tmp_path / "out", subject="builtin", expressions=["neutral"], extra_info={"seed": 3})
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------- the dataset

def test_synthesize_variation_writes_a_dataset(tmp_path, ict_dir):
    v = replace(draw_variation(109), sensor="structure")  # ICT, glasses, stubble, fringe, a wide yaw, metres
    assert v.base == "ict" and v.glasses and v.fringe > 0 and v.unit == "m"
    out = tmp_path / "ds"
    result = synthesize_variation(out, v, expressions=["neutral", "smile"], ict_dir=ict_dir)
    assert set(find_scans(out)) == {"neutral", "smile"} == set(result.scans)
    gt = load_groundtruth(out)
    assert set(gt.poses) == {"neutral", "smile"} and gt.mm_per_unit == {"neutral": 1000.0, "smile": 1000.0}
    info = json.loads((out / "synth.json").read_text())
    assert info["variation"] == v.to_dict() and Variation.from_dict(info["variation"]) == v
    assert info["subject"] == v.name and info["unit"] == "m" and info["mm_per_unit"] == MM_PER_UNIT["m"]
    assert info["max_pose_deg"] == list(v.max_pose_deg)
    line = info["hide_above_mm"]
    assert line == info["subject_meta"]["fringe_line_mm"]
    for name in ("neutral", "smile"):
        with np.load(out / "groundtruth" / f"{name}.npz") as d:
            assert d["skin_points"][:, 1].max() < line + 5.0  # the smile's cut is on the expression surface
    with np.load(out / "groundtruth" / "neutral.npz") as d:
        assert d["skin_points"][:, 1].max() <= line + 1e-9
    assert gt.vertices[:, 1].max() > line + 30  # the ground truth keeps the whole head
    assert np.allclose(gt.vertices, make_subject(v, ict_dir=ict_dir).vertices, atol=0)
