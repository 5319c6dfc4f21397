"""The whole `scanrig build` on the built-in virtual subject, scored against exact ground truth.

Real-sized data: 1024x1024 maps, ~70k-vertex scans with their own topology,
noise, holes and head pose (the `structure` sensor model), all built-in
expressions.  The quality figures asserted here are the product's targets.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from scanrig import export
from scanrig.bench.score import score_rig_object
from scanrig.pipeline import build
from scanrig.synth import synthesize

pytestmark = pytest.mark.slow

KEY_EXPRESSIONS = ("jawOpen", "smile", "blink", "puff", "pucker")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    synthesize(root / "scans", subject="builtin", sensor="structure", seed=0)
    rig = build(root / "scans", root / "rig", jobs=2)
    return root, rig, score_rig_object(rig, root / "scans")


def test_outputs_are_complete_and_consistent(built):
    root, rig, _ = built
    out = root / "rig"
    names = rig.names
    assert len(names) >= 9 and set(KEY_EXPRESSIONS) <= set(names)
    for sub, suffix in (("shapes", ".obj"), ("textures", ".png"), ("maps", ".exr")):
        present = {p.stem for p in (out / sub).glob(f"*{suffix}")}
        assert set(names) | {"neutral"} <= present, (sub, present)
    manifest = json.loads((out / "rig.json").read_text())
    assert manifest["expressions"] == names and manifest["vertex_count"] == len(rig.neutral)
    assert manifest["unit"] == "mm" and manifest["mm_per_unit"] == 1.0
    for name in names:
        q = manifest["quality"][name]
        for key in ("alignment_residual_mm", "landmark_residual_mm", "flow_confidence", "filled_vertices"):
            assert np.isfinite(q[key]), (name, key)
    assert not (out / ".staging").exists()
    assert not [p for p in out.rglob("*") if ".tmp" in p.name]
    # every expression shape has the neutral's topology
    shapes = [p for p in (out / "shapes").glob("*.obj")]
    counts = {p.read_text().count("\nv ") for p in shapes}
    assert len(counts) == 1


def test_rig_glb_passes_the_khronos_validator(built):
    root, rig, _ = built
    report = export.validate_glb(root / "rig" / "rig.glb")
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]


def test_targets_are_clean_and_rig_glb_plays_what_the_viewer_plays(built):
    """Every target: no folded triangle but in a closed eye's opening, still outside its region;
    rig.glb's morph targets are ``Rig.evaluate({name: 1})`` (the masks applied), as the viewer and
    recordings play them."""
    import pygltflib

    from scanrig.core import LEFT_EYE, RIGHT_EYE
    from scanrig.extract import flipped_faces

    root, rig, _ = built
    lmv = rig.landmark_vertices  # -1 where the neutral lost a landmark (the built-in head: 38 and 40)
    near_eye = np.zeros(len(rig.neutral), bool)
    for eye in (RIGHT_EYE, LEFT_EYE):
        assert lmv[eye[0]] >= 0 and lmv[eye[3]] >= 0
        width = np.linalg.norm(rig.neutral[lmv[eye[0]]] - rig.neutral[lmv[eye[3]]])
        centre = rig.neutral[[lmv[i] for i in eye if lmv[i] >= 0]].mean(axis=0)
        near_eye |= np.linalg.norm(rig.neutral - centre, axis=1) < 0.75 * width
    masked = {n: rig.evaluate({n: 1.0}) for n in rig.names}
    for k, name in enumerate(rig.names):
        quality = rig.metadata["quality"][name]
        folded = flipped_faces(rig.neutral, rig.faces, rig.shapes[k])
        assert near_eye[rig.faces[folded]].all(), name
        assert folded.sum() == quality["folds_in_closed_eyes"], name
        assert near_eye[rig.faces[flipped_faces(rig.neutral, rig.faces, masked[name])]].all(), name
        outside = rig.masks.vertex[k] == 0.0
        moved = np.linalg.norm(masked[name] - rig.neutral, axis=1) > 0.1
        assert not moved[outside].any(), name
        assert quality["folds"] == 0
        if "blink" not in name.lower():
            assert quality["folds_in_closed_eyes"] == 0, name
    gltf = pygltflib.GLTF2().load(str(root / "rig" / "rig.glb"))
    assert gltf.asset.extras["deltas"] == "masked"
    blob = gltf.binary_blob()
    prim = gltf.meshes[0].primitives[0]
    scale = rig.mm_per_unit / 1000.0
    for k, name in enumerate(rig.names):
        acc = gltf.accessors[prim.targets[k]["POSITION"]]
        view = gltf.bufferViews[acc.bufferView]
        start = view.byteOffset + (acc.byteOffset or 0)
        delta = np.frombuffer(blob[start:start + acc.count * 12], "<f4").reshape(-1, 3)
        expected = (masked[name].astype(np.float64) - rig.neutral) * scale
        np.testing.assert_allclose(delta, expected, atol=1e-7, err_msg=name)


def test_expression_vertices_land_on_the_true_skin_points(built):
    _, _, score = built
    per = score["expressions"]
    good = [n for n, s in per.items() if s["error_mm"]["mean"] <= 1.0 and s["error_mm"]["p95"] <= 3.0]
    assert set(KEY_EXPRESSIONS) <= set(good), {n: (round(s["error_mm"]["mean"], 2), round(s["error_mm"]["p95"], 2))
                                               for n, s in per.items()}
    assert len(good) >= 8


def test_blink_closes_the_lids(built):
    """The lids stretch over the eyeballs (eye_closure_weight): the rig's upper-lid landmark
    vertices come down towards the lower lid's in blink, and stay put where the eyes stay open."""
    _, rig, _ = built
    lmv = rig.landmark_vertices

    def opening(vertices):
        pairs = [(u, d) for u, d in ((37, 41), (38, 40), (43, 47), (44, 46)) if lmv[u] >= 0 and lmv[d] >= 0]
        assert len(pairs) >= 2, "too few lid landmark vertices"
        return np.mean([np.linalg.norm(vertices[lmv[u]] - vertices[lmv[d]]) for u, d in pairs])

    neutral = opening(rig.neutral)
    # dlib's landmarks on closed lids stay apart (0.4 of the neutral's opening in the map), and the
    # closed lid bulges: 0.58 here, against 0.85 when the flow alone decided and the lids stayed open
    for name in ("blink", "smileBlink"):
        assert opening(rig.shapes[rig.names.index(name)]) < 0.7 * neutral, name
    assert opening(rig.shapes[rig.names.index("jawOpen")]) > 0.9 * neutral


def test_expression_textures_do_not_drift(built):
    _, _, score = built
    psnr = {n: s["texture"]["psnr_db"] for n, s in score["expressions"].items()}
    assert min(psnr[n] for n in KEY_EXPRESSIONS) >= 30.0, psnr


def test_rerun_reuses_the_cache_and_recomputes_only_what_changed(built, tmp_path):
    root, rig, _ = built
    scans = tmp_path / "scans"
    shutil.copytree(root / "scans", scans)
    out = tmp_path / "rig"
    shutil.copytree(root / "rig", out)
    # the copied cache keys hash file contents, so the copy is a warm cache
    again = build(scans, out, jobs=2)
    assert all(q["cached"] for q in again.metadata["quality"].values())
    assert np.allclose(again.shapes, rig.shapes)
    # edit one scan: only it is recomputed
    obj = scans / "smile.obj"
    obj.write_text(obj.read_text().replace("\nv ", "\nv  ", 1))
    third = build(scans, out, jobs=2)
    recomputed = [n for n, q in third.metadata["quality"].items() if not q["cached"]]
    assert recomputed == ["smile"]
    # on the neutral from the cache, the same shape as on the neutral computed (the cache keeps all
    # the expressions use: its view for the landmarks, the holes its mesh spans)
    smile = rig.names.index("smile")
    np.testing.assert_allclose(third.shapes[third.names.index("smile")], rig.shapes[smile], atol=1e-6)


def test_a_changed_scanrig_never_serves_the_old_ones_results(monkeypatch):
    """The cache keys hash scanrig's own code: a checkout between two releases (same version)
    recomputes what an older checkout stored."""
    from scanrig.pipeline import cache

    key = cache.make_key("expression", "scan digest", {"resolution": 512})
    assert key == cache.make_key("expression", "scan digest", {"resolution": 512})
    monkeypatch.setattr(cache, "code_digest", lambda: "another scanrig")
    assert cache.make_key("expression", "scan digest", {"resolution": 512}) != key
