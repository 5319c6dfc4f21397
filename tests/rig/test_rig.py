"""Rig.load / evaluate / texture: equations 1 and 3 of the paper, names, clamping, speed."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from _synthrig import make_grid_rig
from scanrig.core import InputError
from scanrig.core import canonical_name
from scanrig.rig import Rig


@pytest.fixture(scope="module")
def rig_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("rig")
    make_grid_rig(out, n=41, size=64, mask_size=64)
    return out


@pytest.fixture(scope="module")
def rig(rig_dir):
    return Rig.load(rig_dir)


def test_load_reads_the_rig_folder(rig, rig_dir):
    meta = json.loads((rig_dir / "rig.json").read_text())
    assert rig.names == meta["expressions"]
    assert rig.shapes.shape == (len(rig.names), len(rig.neutral), 3)
    assert rig.textures.shape == (len(rig.names), 64, 64, 3)
    assert rig.masks is not None and rig.masks.vertex.shape == (len(rig.names), len(rig.neutral))
    assert rig.landmark_vertices.shape == (68,)
    assert rig.unit == "mm" and rig.mm_per_unit == 1.0


def test_evaluate_is_equation_3_and_equation_1(rig):
    rng = np.random.default_rng(0)
    w = rng.uniform(0, 1, len(rig.names)).astype(np.float32)
    m = rig.vertex_masks()
    d = rig.shapes - rig.neutral[None]
    eq3 = rig.neutral + np.einsum("k,kv,kvc->vc", w, m, d)
    eq1 = rig.neutral + np.einsum("k,kvc->vc", w, d)
    np.testing.assert_allclose(rig.evaluate(w), eq3, atol=1e-4)
    np.testing.assert_allclose(rig.evaluate(w, masks=False), eq1, atol=1e-4)
    assert not np.allclose(eq1, eq3, atol=1e-3)  # the masks matter for this rig ("leaky")
    np.testing.assert_array_equal(rig.evaluate(np.zeros(len(rig.names))), rig.neutral)
    k = rig.names.index("mouthSmile")
    np.testing.assert_allclose(rig.evaluate({"mouthSmile": 1.0}, masks=False), rig.shapes[k], atol=1e-5)


def test_weights_by_name_any_spelling_and_clamped(rig):
    a = rig.evaluate({"eyeBlink_L": 0.5})
    assert np.array_equal(rig.evaluate({"eyeBlinkLeft": 0.5}), a)
    assert np.array_equal(rig.evaluate({"EyeBlinkLeft": 0.5}), a)
    assert np.array_equal(rig.evaluate({"eyeBlink_L": 3.0}), rig.evaluate({"eyeBlink_L": 1.0}))
    assert np.array_equal(rig.evaluate({"eyeBlink_L": -1.0}), rig.neutral)
    for bad in (float("nan"), float("inf"), "half"):
        with pytest.raises(ValueError, match="eyeBlink_L"):
            rig.evaluate({"eyeBlink_L": bad})
    with pytest.raises(ValueError, match="finite"):
        rig.evaluate([np.nan, 0, 0, 0, 0])
    assert np.array_equal(rig.evaluate({"eyeblink_l": 0.5}), a)  # case and spelling are not misspellings
    with pytest.raises(ValueError, match=r"'eyeBlnk_L' \(did you mean 'eyeBlink_L'"):
        rig.evaluate({"eyeBlnk_L": 0.5})
    w = rig.weight_vector([2, -1, 0.5, 0, 0])
    np.testing.assert_array_equal(w, [1, 0, 0.5, 0, 0])
    with pytest.raises(ValueError, match="unknown expression"):
        rig.evaluate({"noSuchShape": 1.0})
    assert rig.weight_vector({"noSuchShape": 1.0}, strict=False).sum() == 0
    with pytest.raises(ValueError, match="expected 5 weights"):
        rig.evaluate([0.1, 0.2])
    assert canonical_name("mouthSmile_R") == canonical_name("MouthSmileRight") == "mouthsmileright"


def test_texture_blends_with_masks_in_uv(rig):
    w = {"leaky": 0.8, "mouthSmile": 0.3}
    assert rig.textures.dtype == np.uint8 and rig.neutral_texture.dtype == np.uint8  # as their PNGs hold them
    t0 = rig.neutral_texture / np.float32(255)
    expected = t0.copy()
    expected_off = t0.copy()
    for name, x in w.items():
        k = rig.names.index(name)
        tk = rig.textures[k] / np.float32(255)
        expected += x * rig.texture_mask(k)[..., None] * (tk - t0)
        expected_off += x * (tk - t0)
    np.testing.assert_allclose(rig.texture(w), np.clip(expected, 0, 1), atol=1e-5)
    np.testing.assert_allclose(rig.texture(w, masks=False), np.clip(expected_off, 0, 1), atol=1e-5)
    assert np.abs(rig.texture(w) - rig.texture(w, masks=False)).max() > 0.02
    np.testing.assert_array_equal(rig.texture({}), t0)


def test_eight_bit_textures_blend_like_their_float_values(rig):
    """The build keeps textures as their PNGs hold them (uint8): every method reads them as the
    float rig with the same 8-bit values."""
    from dataclasses import replace

    from scanrig.core import to_uint8
    t8, n8 = to_uint8(rig.textures), to_uint8(rig.neutral_texture)
    eight = replace(rig, neutral_texture=n8, textures=t8)
    floats = replace(rig, neutral_texture=n8 / np.float32(255), textures=t8 / np.float32(255))
    w = {"leaky": 0.8, "mouthSmile": 0.3}
    for masks in (True, False):
        np.testing.assert_allclose(eight.texture(w, masks=masks), floats.texture(w, masks=masks), atol=1e-6)
    for k in range(len(rig.names)):
        np.testing.assert_allclose(eight.baked_texture(k), floats.baked().textures[k], atol=1e-6)
    assert np.abs(eight.texture(w) - eight.texture({})).max() > 0.02  # not read as 255 times too dark or bright
    assert eight.texture({}).max() <= 1.0


def test_baked_rig_is_equation_1_of_the_masked_rig(rig):
    b = rig.baked()
    assert b.masks is None
    w = np.linspace(0, 1, len(rig.names))
    np.testing.assert_allclose(b.evaluate(w), rig.evaluate(w), atol=1e-4)
    np.testing.assert_allclose(b.texture(w), rig.texture(w), atol=1e-4)


def test_load_errors_name_the_file(rig_dir, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(rig_dir, bad)
    (bad / "shapes" / "jawOpen.obj").unlink()
    with pytest.raises(InputError, match="jawOpen.obj"):
        Rig.load(bad)
    shutil.copy(rig_dir / "shapes" / "neutral.obj", bad / "shapes" / "jawOpen.obj")
    Rig.load(bad)  # same vertex count: fine
    text = (bad / "shapes" / "jawOpen.obj").read_text().splitlines()
    (bad / "shapes" / "jawOpen.obj").write_text("\n".join(line for i, line in enumerate(text) if i != 3))
    with pytest.raises(InputError, match="vertices"):
        Rig.load(bad)
    with pytest.raises(InputError, match="rig.json"):
        Rig.load(tmp_path)
    lite = Rig.load(rig_dir, textures=False)
    with pytest.raises(ValueError, match="without textures"):
        lite.texture({})


def test_evaluate_50_shapes_15k_vertices_matches_the_formula():
    """Equation 1 on a real-sized rig (its speed is measured by benchmarks/bench_runtime.py)."""
    k, v = 50, 15000
    rng = np.random.default_rng(1)
    neutral = rng.normal(size=(v, 3)).astype(np.float32)
    big = Rig(names=[f"e{i}" for i in range(k)], neutral=neutral,
              shapes=(neutral + 0.01 * rng.normal(size=(k, v, 3))).astype(np.float32),
              faces=np.zeros((0, 3), np.int32), uv=np.zeros((v, 2), np.float32),
              neutral_texture=np.zeros((1, 1, 3), np.float32), textures=np.zeros((k, 1, 1, 3), np.float32))
    w = rng.uniform(size=k).astype(np.float32)
    out = np.empty((v, 3), np.float32)
    got = big.evaluate(w, out=out)
    expected = neutral + np.einsum("k,kvc->vc", w.astype(np.float64), (big.shapes - neutral).astype(np.float64))
    assert np.abs(got - expected).max() < 1e-4
