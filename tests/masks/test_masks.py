"""Region masks from landmarks, their assignment to expressions, left/right splits."""

from __future__ import annotations

import numpy as np
import pytest

from _synthrig import make_grid_rig, template_landmarks
from scanrig import masks
from scanrig.extract import clean_shapes, flipped_faces
from scanrig.rig import Rig


def _uv(lm_mm):
    return np.stack([(lm_mm[:, 0] + 60) / 120, (lm_mm[:, 1] + 60) / 120], 1)


def _at(img, uv):
    return masks.sample_image(img, np.atleast_2d(uv))[0]


def test_regions_partition_unity_and_sit_on_the_face():
    lm = template_landmarks()
    uv = _uv(lm)
    r = masks.make_region_masks(uv, size=128)
    assert set(r) == set(masks.REGIONS)
    total = sum(r.values())
    np.testing.assert_allclose(total, 1.0, atol=1e-5)
    assert all(m.min() >= 0 and m.max() <= 1 for m in r.values())
    assert _at(r["eye_L"], uv[42:48].mean(0)) > 0.95  # 42-47: the subject's left eye
    assert _at(r["eye_R"], uv[36:42].mean(0)) > 0.95
    assert _at(r["upper"], [0.5, 0.95]) > 0.95  # forehead
    assert _at(r["upper"], uv[19]) > 0.6  # brow
    assert _at(r["lower"], uv[8]) > 0.95  # chin
    assert _at(r["lower"], uv[48]) > 0.95  # mouth corner
    # smooth fall-off: every transition spans several millimetres (here ~1 texel per mm)
    assert max(np.abs(np.diff(m, axis=a)).max() for m in r.values() for a in (0, 1)) < 0.25


def test_sides_come_from_the_landmarks_not_an_axis():
    lm = template_landmarks()
    mirrored = lm.copy()
    mirrored[:, 0] *= -1  # a mirrored layout: the subject's left eye is now at -x
    uv = _uv(mirrored)
    r = masks.make_region_masks(uv, size=128)
    assert _at(r["eye_L"], uv[42:48].mean(0)) > 0.95
    assert _at(r["eye_L"], uv[36:42].mean(0)) < 0.05
    # upside-down layouts: the brows say where "up" is
    flipped = lm.copy()
    flipped[:, 1] *= -1
    r = masks.make_region_masks(_uv(flipped), size=128)
    assert _at(r["upper"], _uv(flipped)[19]) > 0.6 and _at(r["lower"], _uv(flipped)[8]) > 0.95


def test_assignment_follows_the_motion_and_overrides(tmp_path):
    rig = make_grid_rig(tmp_path / "rig", n=41, size=64, mask_size=64)
    lists = rig.masks.region_lists(rig.names)
    assert lists["eyeBlink_L"] == ["eye_L"]
    assert lists["mouthSmile"] == ["lower"]
    assert lists["jawOpen"] == ["lower"]
    assert "upper" in lists["browInnerUp"]
    assert lists["leaky"] == ["eye_L"]  # overridden in make_grid_rig
    shares = rig.masks.shares[rig.names.index("leaky")]
    assert shares[masks.REGIONS.index("lower")] > 0.5  # ...although most of its motion is lower
    # per-vertex mask = assigned regions sampled at the UVs
    k = rig.names.index("eyeBlink_L")
    m = rig.masks.vertex[k]
    eye = rig.landmark_vertices[42:48]
    assert m[eye].min() > 0.9 and m[rig.landmark_vertices[48:68]].max() < 0.01
    region = masks.make_region_masks(_uv(template_landmarks()), size=64)
    with pytest.raises(ValueError, match="unknown region"):
        masks.assign_masks(rig.neutral, rig.shapes, rig.uv, region, names=rig.names, overrides={"jawOpen": ["nose"]})
    with pytest.raises(ValueError, match="no such expression"):
        masks.assign_masks(rig.neutral, rig.shapes, rig.uv, region, names=rig.names, overrides={"x": ["upper"]})
    full = masks.assign_masks(rig.neutral, rig.shapes, rig.uv, region, names=rig.names, overrides={"jawOpen": "all"})
    np.testing.assert_allclose(full.vertex[rig.names.index("jawOpen")], 1.0, atol=1e-5)


def test_a_small_region_that_moves_as_much_as_the_rest_is_kept(tmp_path):
    """A smile with one eye closing: the eye holds a few % of the displacement energy (it is
    small) but moves as far as the mouth corners, so it is part of the expression's mask."""
    rig = make_grid_rig(tmp_path / "rig", n=41, size=64, mask_size=64)
    region = masks.make_region_masks(_uv(template_landmarks()), size=64)
    k_eye, k_jaw = rig.names.index("eyeBlink_L"), rig.names.index("jawOpen")
    eye = rig.shapes[k_eye] - rig.neutral
    combo = rig.neutral + (rig.shapes[k_jaw] - rig.neutral) + 2.0 * eye  # the eye moves ~ as far as the jaw
    out = masks.assign_masks(rig.neutral, combo[None], rig.uv, region)
    i_eye = masks.REGIONS.index("eye_L")
    assert out.shares[0, i_eye] < masks.MIN_SHARE  # by energy alone it would be left out
    assert out.assignment[0, i_eye] == 1.0 and out.assignment[0, masks.REGIONS.index("lower")] == 1.0
    assert out.assignment[0, masks.REGIONS.index("eye_R")] == 0.0
    tiny = rig.neutral + (rig.shapes[k_jaw] - rig.neutral) + 0.1 * eye  # an eye that hardly moves: no
    assert masks.assign_masks(rig.neutral, tiny[None], rig.uv, region).assignment[0, i_eye] == 0.0


def test_masks_round_trip_through_the_rig_folder(tmp_path):
    rig = make_grid_rig(tmp_path / "rig", n=41, size=64, mask_size=64)
    loaded = Rig.load(tmp_path / "rig")
    assert loaded.masks.regions == list(masks.REGIONS)
    np.testing.assert_array_equal(loaded.masks.assignment, rig.masks.assignment)
    np.testing.assert_allclose(loaded.masks.vertex, rig.masks.vertex, atol=2e-4)  # 16-bit PNG
    assert loaded.metadata["masks"]["files"]["eye_L"] == "masks/eye_L.png"
    assert loaded.masks.overridden[rig.names.index("leaky")]


def _face_points():
    lm = template_landmarks()
    lm3 = np.concatenate([lm, np.full((68, 1), 30.0)], 1)
    x, y = np.meshgrid(np.linspace(-50, 50, 41), np.linspace(-50, 50, 41))
    pts = np.stack([x.ravel(), y.ravel(), 30 - 0.002 * (x.ravel() ** 2 + y.ravel() ** 2)], 1)
    return lm3, pts


def test_split_left_right_halves_sum_to_the_scan():
    lm3, neutral = _face_points()
    mid = masks.Midline.from_landmarks(lm3)
    np.testing.assert_allclose(mid.normal, [1, 0, 0], atol=1e-9)  # right eye -> left eye
    smile = neutral.copy()
    for corner in (lm3[48], lm3[54]):
        g = np.exp(-np.sum((neutral[:, :2] - corner[:2]) ** 2, 1) / (2 * 8 ** 2))
        smile[:, 1] += 4 * g
    sl, sr = masks.split_left_right(neutral, smile, mid)
    np.testing.assert_allclose(sl + sr - neutral, smile, atol=1e-4)
    left = np.argmin(np.sum((neutral[:, :2] - lm3[54, :2]) ** 2, 1))  # 54: the subject's left corner
    right = np.argmin(np.sum((neutral[:, :2] - lm3[48, :2]) ** 2, 1))
    assert sl[left, 1] - neutral[left, 1] > 3.5 and abs(sl[right, 1] - neutral[right, 1]) < 1e-3
    assert sr[right, 1] - neutral[right, 1] > 3.5
    # sides follow the landmarks: mirror the whole face (x -> -x), the left half is still the subject's left
    m = np.array([-1.0, 1.0, 1.0])
    mid_m = masks.Midline.from_landmarks(lm3 * m)
    sl_m, _ = masks.split_left_right(neutral * m, smile * m, mid_m)
    np.testing.assert_allclose(sl_m * m, sl, atol=1e-4)
    sym = masks.symmetry(neutral, smile, mid)
    assert sym["symmetry"] > 0.9 and sym["central"] < 0.2
    assert masks.should_split("smile", neutral, smile, mid)
    one_sided = neutral.copy()
    one_sided[:, 1] += 4 * np.exp(-np.sum((neutral[:, :2] - lm3[54, :2]) ** 2, 1) / 128)
    assert not masks.should_split("smirk", neutral, one_sided, mid)
    jaw = neutral.copy()
    jaw[:, 1] -= 8 * np.exp(-np.sum((neutral[:, :2] - lm3[8, :2]) ** 2, 1) / 400)
    assert not masks.should_split("open", neutral, jaw, mid)  # on the midline
    assert masks.should_split("eyeBlink", neutral, one_sided, mid)  # ARKit pair: always
    assert not masks.should_split("jawOpen", neutral, smile, mid)  # ARKit central: never
    assert not masks.should_split("smile_L", neutral, smile, mid)  # a side already


def test_auto_split_names_shapes_and_textures():
    lm3, neutral = _face_points()
    mid = masks.Midline.from_landmarks(lm3)
    smile = neutral.copy()
    for corner in (lm3[48], lm3[54]):
        smile[:, 1] += 4 * np.exp(-np.sum((neutral[:, :2] - corner[:2]) ** 2, 1) / 128)
    n = 41
    ids = np.arange(n * n).reshape(n, n)
    faces = np.concatenate([np.stack([ids[:-1, :-1], ids[1:, :-1], ids[:-1, 1:]], -1).reshape(-1, 3),
                            np.stack([ids[:-1, 1:], ids[1:, :-1], ids[1:, 1:]], -1).reshape(-1, 3)])
    uv = (neutral[:, :2] + 50) / 100
    t0 = np.full((32, 32, 3), 0.5, np.float32)
    tex = np.stack([np.full((32, 32, 3), 0.9, np.float32), np.full((32, 32, 3), 0.2, np.float32)])
    names, shapes, texs, origin = masks.auto_split(["mouthSmile", "jawOpen"], neutral, np.stack([smile, neutral]),
                                                   mid, textures=tex, neutral_texture=t0, faces=faces, uv=uv)
    assert names == ["mouthSmile_L", "mouthSmile_R", "jawOpen"]
    assert origin["mouthSmile_R"] == "mouthSmile"
    np.testing.assert_allclose(texs[0] + texs[1] - t0, tex[0], atol=1e-5)
    assert texs[0][16, 30].mean() > 0.85 and texs[0][16, 1].mean() < 0.55  # u right = +x = subject's left


def test_noise_gives_every_region_until_the_deltas_are_cleaned(tmp_path):
    """Scan noise over the whole face holds more displacement energy than a blink: the raw
    noisy shapes get every region; the cleaned ones (extract.clean_shapes) only their own."""
    rig = make_grid_rig(tmp_path / "rig", n=41, size=64, mask_size=64)
    region = masks.make_region_masks(_uv(template_landmarks()), size=64)
    rng = np.random.default_rng(5)
    noisy = rig.shapes.astype(np.float64) + rng.normal(0.0, 0.25, rig.shapes.shape)
    names = rig.names
    raw = masks.assign_masks(rig.neutral, noisy, rig.uv, region, names=names).region_lists(names)
    assert {"eye_L", "upper", "lower"} <= set(raw["eyeBlink_L"])  # the noise of the forehead and the cheeks
    cleaned = clean_shapes(rig.neutral, rig.faces, noisy).vertices
    lists = masks.assign_masks(rig.neutral, cleaned, rig.uv, region, names=names).region_lists(names)
    assert lists["eyeBlink_L"] == ["eye_L"]
    assert lists["mouthSmile"] == ["lower"] and lists["jawOpen"] == ["lower"]


def test_localize_shapes_zero_outside_the_mask_exact_inside_and_unfolded(tmp_path):
    rig = make_grid_rig(tmp_path / "rig", n=41, size=64, mask_size=64)
    k = rig.names.index("leaky")  # moves the eye and the mouth, masked to the eye
    m = rig.masks.vertex[k]
    out = masks.localize_shapes(rig.neutral, rig.faces, rig.shapes, rig.masks)
    delta = out[k] - rig.neutral
    assert np.abs(rig.shapes[k] - rig.neutral)[m == 0].max() > 1.0  # the mouth moved before
    assert np.all(delta[m == 0] == 0.0)
    np.testing.assert_array_equal(out[k][m == 1], rig.shapes[k][m == 1])
    np.testing.assert_allclose(delta, m[:, None] * (rig.shapes[k] - rig.neutral), atol=1e-5)
    assert not any(flipped_faces(rig.neutral, rig.faces, s).any() for s in out)
