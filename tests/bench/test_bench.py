"""The benchmark's scorer, texture drift and template-fitting peer.

The scorer is validated on a small subject built here (a curved height field
with known expressions, written in the ``scanrig synth`` ground-truth layout),
so these tests do not depend on the synth module: a rig made from the ground
truth scores ~0 mm, an all-neutral rig scores exactly the motion, a known
offset scores that offset.  One test checks the same on ``scanrig.synth``
output, and one runs ``--quick`` end to end, when synth is importable.
"""

from __future__ import annotations

import importlib.util
import os

import numpy as np
import pytest

from scanrig.bench import (
    accuracy_check,
    machine_info,
    markdown,
    score_rig,
    template_fit,
    texture_drift,
    timing_summary,
    verdict,
)
from scanrig.bench.nricp import nricp_amberg_fast, sample_closest_texture
from scanrig.bench.score import MeshQuery, face_texture_mask, load_groundtruth, stats

# --------------------------------------------------------------------------- a small virtual subject


def grid(n: int, half: float = 60.0):
    """Vertices (n*n, 2) over [-half, half]^2 and triangles of a regular grid."""
    xs = np.linspace(-half, half, n)
    gx, gy = np.meshgrid(xs, xs)
    ids = np.arange(n * n).reshape(n, n)
    a, b, c, d = ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel(), ids[1:, :-1].ravel(), ids[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return np.stack([gx.ravel(), gy.ravel()], 1), faces.astype(np.int64)


def surface(xy: np.ndarray) -> np.ndarray:
    """A face-sized curved height field (mm): a dome with a 'nose'."""
    x, y = xy[:, 0], xy[:, 1]
    z = 80.0 - (x ** 2 + y ** 2) / 160.0 + 15.0 * np.exp(-(x ** 2 + (y + 5) ** 2) / 150.0)
    return np.stack([x, y, z], 1)


def expressions(v: np.ndarray) -> dict:
    """Known expressions: a bulge (normal motion) and a slide (tangential motion)."""
    x, y = v[:, 0], v[:, 1]
    g = np.exp(-((x - 15) ** 2 + (y + 25) ** 2) / 300.0)
    bulge = v + np.stack([0 * x, 0 * x, 6.0 * g], 1)
    h = np.exp(-(x ** 2 + (y - 20) ** 2) / 400.0)
    slide = v + np.stack([3.0 * h, 4.0 * h, 0 * x], 1)
    return {"bulge": bulge, "slide": slide}


def similarity(rot_deg, axis, trans, mm_per_unit) -> np.ndarray:
    """Canonical mm -> scan frame in units of ``mm_per_unit``."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.radians(rot_deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    r = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k
    m = np.eye(4)
    m[:3, :3] = r / mm_per_unit
    m[:3, 3] = np.asarray(trans, float) / mm_per_unit
    return m


def apply(m, p):
    return np.asarray(p) @ m[:3, :3].T + m[:3, 3]


@pytest.fixture(scope="module")
def subject(tmp_path_factory):
    """A ground-truth folder in the synth layout; neutral scan in cm, posed."""
    folder = tmp_path_factory.mktemp("gt") / "groundtruth"
    folder.mkdir()
    xy, faces = grid(41)
    v = surface(xy)
    ex = expressions(v)
    face = (np.abs(xy[:, 0]) < 45) & (np.abs(xy[:, 1]) < 45)
    names = ["neutral", *ex]
    np.savez(folder / "subject.npz", vertices=v, faces=faces, uv=(xy + 60) / 120, skin=np.ones(len(v), bool),
             face=face, landmarks=np.arange(68), expression_names=np.array(names),
             expression_vertices=np.stack([v, *ex.values()]))
    poses = {"neutral": similarity(20, (0.3, 1, 0.1), (5, -40, 700), 10.0),
             "bulge": similarity(-10, (1, 0, 0), (0, 0, 500), 10.0),
             "slide": similarity(5, (0, 0, 1), (1, 2, 3), 10.0)}
    for n, p in poses.items():
        np.savez(folder / f"{n}.npz", pose=p, mm_per_unit=10.0)
    return {"dir": folder, "v": v, "faces": faces, "face": face, "ex": ex, "pose": poses["neutral"], "xy": xy}


def gt_rig(subject, n=400, seed=0):
    """Rig vertices sampled at random points of face triangles: neutral and true shapes, scan frame (cm)."""
    rng = np.random.default_rng(seed)
    ftri = np.flatnonzero(subject["face"][subject["faces"]].all(axis=1))
    tri = rng.choice(ftri, n)
    b = rng.dirichlet((2, 2, 2), n)
    corners = subject["faces"][tri]

    def at(verts):
        return apply(subject["pose"], np.einsum("nk,nkc->nc", b, verts[corners]))

    return at(subject["v"]), {k: at(e) for k, e in subject["ex"].items()}, (tri, b)


# --------------------------------------------------------------------------- the scorer

def test_ground_truth_rig_scores_zero(subject):
    neutral, shapes, _ = gt_rig(subject)
    s = score_rig(neutral, shapes, subject["dir"])
    assert s["scored"] == len(neutral)
    assert s["neutral_surface_mm"]["max"] < 1e-6
    for name in shapes:
        e = s["expressions"][name]
        assert e["error_mm"]["max"] < 1e-3, (name, e["error_mm"])
        assert e["surface_mm"]["max"] < 1e-3
        assert e["motion_mm"]["mean"] > 0.5  # there is motion to get right
    assert s["summary"]["error_mean_mm"] < 1e-3


def test_all_neutral_rig_scores_the_motion(subject):
    neutral, shapes, (tri, b) = gt_rig(subject, seed=1)
    s = score_rig(neutral, {k: neutral for k in shapes}, subject["dir"])
    corners = subject["faces"][tri]
    for name, verts in subject["ex"].items():
        e = s["expressions"][name]
        # the motion computed independently, in mm
        motion = np.linalg.norm(np.einsum("nk,nkc->nc", b, verts[corners] - subject["v"][corners]), axis=1)
        for k in ("mean", "median", "p95", "max"):
            assert e["error_mm"][k] == pytest.approx(e["motion_mm"][k], abs=1e-3)
            assert e["motion_mm"][k] == pytest.approx(stats(motion)[k], abs=1e-3)


def test_known_offset_scores_that_offset(subject):
    neutral, shapes, _ = gt_rig(subject, seed=2)
    d = np.array([0.6, -0.0, 0.8])  # 1 mm in the canonical frame
    r = subject["pose"][:3, :3]  # includes 1/10 (cm)
    moved = {k: v + d @ r.T for k, v in shapes.items()}
    s = score_rig(neutral, moved, subject["dir"])
    for name in moved:
        e = s["expressions"][name]["error_mm"]
        assert e["mean"] == pytest.approx(1.0, abs=1e-3)
        assert e["max"] == pytest.approx(1.0, abs=1e-3)


def test_vertices_off_the_face_or_surface_are_not_scored(subject):
    neutral, shapes, _ = gt_rig(subject, n=100, seed=3)
    off_face = apply(subject["pose"], subject["v"][~subject["face"]][:20])
    lifted = neutral[:10] + np.array([0, 0, 5.0]) @ (subject["pose"][:3, :3]).T  # 5 mm off along canonical z
    rig_n = np.concatenate([neutral, off_face, lifted])
    rig_s = {k: np.concatenate([v, off_face, lifted]) for k, v in shapes.items()}
    s = score_rig(rig_n, rig_s, subject["dir"])
    assert s["scored"] == 100
    assert s["vertices"] == 130
    assert s["summary"]["error_max_mm"] < 1e-3


def test_score_with_textures_and_rig_object(subject):
    from scanrig.bench.score import score_rig_object
    from scanrig.rig import Rig

    xy, faces = grid(21, 40.0)
    rig_v = apply(subject["pose"], surface(xy))
    uv = (xy + 40.0) / 80.0
    rng = np.random.default_rng(0)
    tex = rng.uniform(0.2, 0.8, (64, 64, 3)).astype(np.float32)
    shifted = np.clip(tex + 0.1, 0, 1)
    rig = Rig(names=["bulge", "slide"], neutral=rig_v, shapes=np.stack([rig_v, rig_v]), faces=faces, uv=uv,
              neutral_texture=tex, textures=np.stack([tex, shifted]), metadata={"neutral": "neutral"})
    s = score_rig_object(rig, subject["dir"])
    assert s["texture_texels"] > 0.5 * 64 * 64
    assert s["expressions"]["bulge"]["texture"]["psnr_db"] == pytest.approx(100.0)
    assert s["expressions"]["slide"]["texture"]["psnr_db"] == pytest.approx(20.0, abs=1e-3)
    assert s["expressions"]["slide"]["texture"]["mad"] == pytest.approx(0.1, abs=1e-5)


def test_load_groundtruth_accepts_the_synth_folder(subject):
    gt = load_groundtruth(subject["dir"].parent)
    assert gt.expression_names == ["neutral", "bulge", "slide"]
    assert set(gt.poses) == {"neutral", "bulge", "slide"}
    assert gt.mm_per_unit["neutral"] == 10.0
    np.testing.assert_array_equal(gt.positions("neutral"), gt.vertices)


# --------------------------------------------------------------------------- texture drift and masks

def test_texture_drift():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, (32, 32, 3)).astype(np.float32)
    mask = np.zeros((32, 32), bool)
    mask[8:24, 8:24] = True
    assert texture_drift(a, a, mask) == (pytest.approx(100.0), 0.0)
    b = a + 0.05
    b[~mask] = 0.0  # outside the mask: ignored
    psnr, mad = texture_drift(a, b, mask)
    assert psnr == pytest.approx(10 * np.log10(1 / 0.05 ** 2), abs=1e-3)
    assert mad == pytest.approx(0.05, abs=1e-6)
    # uint8 inputs are read as [0, 1]
    _, mad8 = texture_drift((a * 200).astype(np.uint8), (a * 200).astype(np.uint8) + 10, mask)
    assert mad8 == pytest.approx(10 / 255, abs=1e-6)
    with pytest.raises(ValueError):
        texture_drift(a, a[:16], mask)


def test_face_texture_mask_covers_the_uv_layout():
    xy, faces = grid(11, 1.0)
    uv = (xy * 0.25) + 0.5  # the middle half of the texture
    full = face_texture_mask(uv, faces, np.ones(len(uv), bool), 64, erode=0)
    assert full[20:44, 20:44].all() and not full[:14].any() and not full[:, 50:].any()
    left = face_texture_mask(uv, faces, xy[:, 0] <= 0, 64, erode=0)
    assert left.sum() < 0.6 * full.sum() and left[:, 20:30].any() and not left[:, 36:].any()


# --------------------------------------------------------------------------- closest points

def test_mesh_query_matches_exhaustive_search():
    import trimesh

    xy, faces = grid(31)
    rng = np.random.default_rng(0)
    v = surface(xy) + rng.normal(0, 0.4, (len(xy), 3))
    pts = v[rng.integers(0, len(v), 3000)] + rng.normal(0, 3.0, (3000, 3))
    c, d, tri, bary = MeshQuery(v, faces).query(pts)
    _, d_ref, _ = trimesh.proximity.closest_point(trimesh.Trimesh(v, faces, process=False), pts)
    assert np.all(d <= d_ref + 1e-9)  # never worse than trimesh's search (which is itself not always exact)
    assert np.percentile(d_ref - d, 99.9) < 1e-6
    np.testing.assert_allclose(np.linalg.norm(c - pts, axis=1), d, atol=1e-9)
    np.testing.assert_allclose(np.einsum("qk,qkc->qc", bary, v[faces[tri]]), c, atol=1e-9)
    assert np.all(bary >= -1e-12) and np.allclose(bary.sum(1), 1.0)


# --------------------------------------------------------------------------- the template-fitting peer

def strong(v: np.ndarray) -> np.ndarray:
    """A large deformation: the bulge, plus the lower half turning 12 degrees about a 'jaw' hinge."""
    p = expressions(v)["bulge"]
    w = np.clip((-v[:, 1] - 5.0) / 25.0, 0.0, 1.0)
    a = np.radians(12.0) * w * w * (3 - 2 * w)
    y, z = p[:, 1] - 10.0, p[:, 2] - 40.0
    return np.stack([p[:, 0], 10.0 + y * np.cos(a) - z * np.sin(a), 40.0 + y * np.sin(a) + z * np.cos(a)], 1)


def _pair(n_template=25, n_target=45):
    """Template = the neutral surface; target = a strong expression, finer and differently meshed."""
    xy_t, f_t = grid(n_template, 50.0)
    tv = surface(xy_t)
    xy_g, f_g = grid(n_target, 58.0)
    gv = strong(surface(xy_g))
    true = strong(tv)
    return tv, f_t, gv, f_g, true, xy_t, xy_g


def test_template_fit_reaches_a_deformed_target():
    tv, f_t, gv, f_g, true, _, _ = _pair()
    lm = np.array([0, 24, 600, 624, 312, 162, 462])
    fit = template_fit(tv, f_t, gv, f_g, template_landmarks_idx=lm, target_landmarks=true[lm])
    vertices, texture = fit  # unpacks as a pair
    assert texture is None and vertices.shape == tv.shape
    _, d, _, _ = MeshQuery(gv, f_g).query(vertices)
    _, d0, _, _ = MeshQuery(gv, f_g).query(tv)
    assert d0.mean() > 1.0 and d0.max() > 5.0  # the undeformed template is far from the target
    assert d.mean() < 0.5, d.mean()
    assert fit.iterations > 0 and fit.timings["nricp_s"] > 0


def test_fast_solver_is_trimesh_nricp_amberg():
    import trimesh
    from trimesh.registration import nricp_amberg

    tv, f_t, gv, f_g, true, _, _ = _pair(15, 25)
    lm = np.array([0, 14, 210, 224, 112])
    steps = [[0.05, 10, 0.5, 2], [0.01, 5, 0.5, 2], [0.005, 0, 0.0, 2]]
    ours, iterations = nricp_amberg_fast(tv, f_t, gv, f_g, source_landmarks=lm, target_positions=true[lm],
                                         steps=steps, distance_threshold=0.1)
    ref = nricp_amberg(trimesh.Trimesh(tv.copy(), f_t, process=False), trimesh.Trimesh(gv.copy(), f_g, process=False),
                       source_landmarks=lm, target_positions=true[lm], steps=steps, distance_threshold=0.1)
    assert iterations == 6
    moved = np.linalg.norm(ref - tv, axis=1).max()
    assert moved > 1.0
    # same algorithm: only the closest-point search differs (ours is exact, trimesh's nearly so)
    assert np.abs(ours - ref).max() < 0.02 * moved


def test_closest_point_texture_reproduces_the_target_texture():
    xy_t, f_t = grid(25, 50.0)
    xy_g, f_g = grid(60, 58.0)
    gv = surface(xy_g)
    size = 96
    u = np.linspace(0, 1, size)
    pattern = np.stack(np.meshgrid(u, u), -1)
    target_tex = np.concatenate([0.5 + 0.4 * np.sin(6 * pattern), 0.5 * np.ones((size, size, 1))], -1)
    target_uv = (xy_g + 58.0) / 116.0
    uv_t = (xy_t + 50.0) / 100.0
    tex, mask = sample_closest_texture(surface(xy_t), f_t, uv_t, gv, f_g, target_uv=target_uv,
                                       target_texture=target_tex.astype(np.float32), size=size)
    assert mask.mean() > 0.9
    # expected: the target texture at the same surface point, i.e. at uv = (x + 58) / 116
    from scanrig.core import interpolate, rasterize, sample_texture
    from scanrig.scans import uv_to_pixels

    gb = rasterize(uv_to_pixels(uv_t, size, size), np.zeros(len(uv_t)), f_t, width=size, height=size)
    p = interpolate(gb, f_t, surface(xy_t)[:, :2])[gb.mask]
    expect = sample_texture(target_tex.astype(np.float32), uv_to_pixels((p + 58.0) / 116.0, size, size))
    psnr, _ = texture_drift(tex, _scatter(expect, gb.mask, size), mask)
    assert psnr > 40.0, psnr


def _scatter(values, mask, size):
    out = np.zeros((size, size, 3), np.float32)
    out[mask] = values
    return out


# --------------------------------------------------------------------------- on scanrig.synth output

def _synth_ready() -> bool:
    if importlib.util.find_spec("scanrig.synth") is None:
        return False
    import scanrig.synth as synth

    return hasattr(synth, "synthesize")


def _need_synth():
    if not _synth_ready():
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail("CI=true but scanrig.synth.synthesize is missing", pytrace=False)
        pytest.skip("scanrig.synth.synthesize not available yet")


def test_scorer_on_synth_ground_truth(tmp_path):
    """A rig made of the synth subject's own face points scores ~0; an all-neutral one its motion."""
    _need_synth()
    from scanrig.synth import synthesize

    synthesize(tmp_path, subject="builtin", expressions=["neutral", "jawOpen", "smile"], seed=0, unit="cm")
    gt = load_groundtruth(tmp_path / "groundtruth")
    assert {"neutral", "jawOpen", "smile"} <= set(gt.poses)
    # triangle centroids, not vertices: the builtin head's lips are a cut whose two rows of vertices
    # coincide in the neutral, so a point exactly on the seam belongs to either lip
    tri = np.flatnonzero(gt.face_triangles)[::3]
    pose = gt.poses["neutral"]

    def at(v):
        return apply(pose, v[gt.faces[tri]].mean(axis=1))

    neutral = at(gt.vertices)
    shapes = {n: at(gt.positions(n)) for n in ("jawOpen", "smile")}
    s = score_rig(neutral, shapes, gt)
    assert s["scored_fraction"] > 0.95
    for n in shapes:
        assert s["expressions"][n]["error_mm"]["max"] < 1e-3
    assert s["expressions"]["jawOpen"]["motion_mm"]["max"] > 3.0
    flat = score_rig(neutral, {n: neutral for n in shapes}, gt)
    for n in shapes:
        assert flat["expressions"][n]["error_mm"]["mean"] == pytest.approx(
            flat["expressions"][n]["motion_mm"]["mean"], abs=1e-3)


@pytest.mark.slow
def test_quick_bench_meets_the_floor(tmp_path):
    """``scanrig bench --quick``: builtin subject, 5 expressions, 512x512; asserts the quality floor."""
    _need_synth()
    import json

    from scanrig.bench import run_bench

    summary = run_bench(tmp_path, quick=True)
    report = json.loads((tmp_path / "bench.json").read_text())
    assert (tmp_path / "bench.md").is_file()
    failed = {k: v for k, v in summary["verdict"].items() if not v["pass"]}
    assert summary["passed"], f"quick bench below the floor: {failed}"
    assert report["subjects"]["builtin"]["score"]["expressions"]


def test_rigid_misalignment_is_separated(subject):
    """A rig whose shapes are the truth turned 1 degree: rigid_part finds the turn, and nothing else."""
    from scanrig.bench.score import rigid_part

    neutral, shapes, _ = gt_rig(subject, n=600, seed=4)
    turn = similarity(1.0, (0, 1, 0), (0, 0, 0), 1.0)
    to_c = np.linalg.inv(subject["pose"])
    turned = {k: apply(subject["pose"], apply(turn, apply(to_c, v))) for k, v in shapes.items()}
    s = score_rig(neutral, turned, subject["dir"])
    e = s["expressions"]["bulge"]
    assert e["static_points"] > 100
    assert e["rigid"]["rotation_deg"] == pytest.approx(1.0, abs=1e-3)
    assert e["error_mm"]["mean"] > 0.5
    assert e["error_after_rigid_mm"]["max"] < 1e-3
    assert rigid_part(np.zeros((10, 3)), np.zeros((10, 3)), np.zeros(10)) == {}  # too few static points


# --------------------------------------------------------------------------- verdict and report

def _fake_subject_result(score, peer_score, *, per_expr_s=0.5, wall=20.0, rss=900.0, n_cold=12):
    run = {"build_s": 18.0, "process_s": wall, "peak_rss_mb": rss, "jobs": 1, "expressions": list(score["expressions"]),
           "timings": {"load_s": 1.0, "total_s": 18.5, "neutral": {"landmarks_s": 1.0},
                       "per_expression": {n: {"landmarks_s": per_expr_s / 5, "align_s": per_expr_s / 5,
                                              "unwrap_s": per_expr_s / 5, "correspond_s": per_expr_s / 5,
                                              "extract_s": per_expr_s / 5} for n in score["expressions"]}}}
    return {"resolution": 1024, "synth_s": 5.0, "score": score, "peer_score": peer_score,
            "cold": {**run, "expressions": [f"e{i}" for i in range(n_cold)], "jobs": 2},
            "timing": timing_summary([run, run]), "peer_timing": {"wall_s": 30.0, "workers": 2, "median_s": {}},
            "ablations": {"flow": {"error": "not run"}}, "phase_s": {"synth": 5.0}}


def test_verdict_and_markdown(subject):
    neutral, shapes, _ = gt_rig(subject, seed=5)
    good = score_rig(neutral, shapes, subject["dir"])
    flat = score_rig(neutral, {k: neutral for k in shapes}, subject["dir"])
    acc = accuracy_check(good, mean_mm=1.0, p95_mm=3.0, min_expressions=2, required=("bulge", "slide"))
    assert acc["pass"] and acc["within"] == ["bulge", "slide"]
    acc = accuracy_check(flat, mean_mm=1.0, p95_mm=3.0, min_expressions=2, required=("bulge", "slide"))
    assert not acc["pass"]
    assert not accuracy_check(good, mean_mm=1.0, p95_mm=3.0, min_expressions=2, required=("jawOpen",))["pass"]

    res = {"sub": _fake_subject_result(good, flat)}
    v = verdict(res, quick=False)
    by = {k.split(":")[1].split("(")[0].strip(): x for k, x in v.items()}
    assert not by["accuracy"]["pass"]  # 2 expressions < 8, and jawOpen... are not in the set
    assert by["better than template fitting"]["pass"]
    assert by["peak memory of a build"]["pass"]
    assert by["stages 2-7 per expression"]["pass"]
    assert by["12-expression rig end to end"]["pass"]
    slow = verdict({"sub": _fake_subject_result(good, flat, per_expr_s=1.5, wall=40.0, rss=3000.0)}, quick=False)
    assert [x["pass"] for k, x in slow.items() if "memory" in k or "per expression" in k or "end to end" in k] == [
        False, False, False]
    worse = verdict({"sub": _fake_subject_result(flat, good)}, quick=True)
    assert not [x for k, x in worse.items() if "template" in k][0]["pass"]
    assert "end to end" not in " ".join(verdict(res, quick=True))  # speed is not asserted in --quick

    report = {"quick": False, "machine": machine_info(), "subjects": res, "verdict": v, "passed": False,
              "total_s": 1.0}
    md = markdown(report)
    assert "| bulge |" in md and "## Verdict" in md and "**FAILED**" in md
    assert report["machine"]["cores"] >= 1
