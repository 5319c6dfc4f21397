"""Stage 3, align: rigid registration of expressions to the neutral on the upper face."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from _facesurf import expression, head, rigid, rotation, rotation_angle_deg, transform
from scanrig import align
from scanrig.core import StageError

OK = np.ones(68, dtype=bool)


@pytest.fixture(scope="module")
def face():
    """Neutral test head (~77k vertices, 152k triangles), landmarks, grid angles."""
    return head(nt=320, nh=240)


def _random_motion(rng, deg_range=(5.0, 10.0), trans_mm=20.0):
    axis = rng.normal(size=3)
    deg = rng.uniform(*deg_range)
    t = rng.normal(size=3)
    t *= trans_mm / np.linalg.norm(t)
    return rigid(rotation(axis, deg), t)


def _errors(estimated, true_motion):
    """Rotation (deg) and translation (mm) error of ``estimated`` as the inverse of ``true_motion``."""
    inv = np.linalg.inv(true_motion)
    e = estimated @ true_motion
    return rotation_angle_deg(e[:3, :3]), float(np.linalg.norm(estimated[:3, 3] - inv[:3, 3]))


# --------------------------------------------------------------------------- the upper-face region

def test_upper_face_mask_region(face):
    v, f, lm, grid = face
    mask = align.upper_face_mask(v, lm, OK)
    th, h = grid[:, 0], grid[:, 1]

    def frac(sel):
        return mask[sel].mean()

    assert frac((np.abs(th) < 0.3) & (h > 40) & (h < 60)) == 1.0      # forehead
    assert frac((np.abs(th) < 0.05) & (h > -25) & (h < 0)) == 1.0     # nose bridge
    assert frac((np.abs(np.abs(th) - 0.37) < 0.08) & (np.abs(h) < 6)) == 0.0   # eyes
    assert frac((np.abs(th) < 0.5) & (h < -45)) == 0.0               # nostrils, mouth, jaw, chin
    assert frac(np.abs(th) > 1.2) == 0.0                             # sides of the head, ears
    assert frac((h > 10) & (h < 20) & (np.abs(np.abs(th) - 0.37) < 0.1)) == 0.0  # the brows themselves
    # defined from the landmarks only: the same skin under any rigid motion
    m = _random_motion(np.random.default_rng(3))
    np.testing.assert_array_equal(align.upper_face_mask(transform(m, v), transform(m, lm), OK), mask)
    grown = align.upper_face_mask(v, lm, OK, margin_mm=10.0)
    assert grown[mask].all() and grown.sum() > mask.sum()


def test_upper_face_mask_needs_eyes(face):
    v, f, lm, _ = face
    ok = OK.copy()
    ok[36:42] = False
    with pytest.raises(ValueError, match="eyes"):
        align.upper_face_mask(v, lm, ok)


# --------------------------------------------------------------------------- alignment

@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_recovers_rigid_motion_despite_expression_and_landmark_noise(face, seed):
    """5-10 deg, 20 mm; jaw open 12 deg and a smile; ~2 mm landmark noise on both scans."""
    v, f, lm, _ = face
    rng = np.random.default_rng(seed)
    m_true = _random_motion(rng)
    expr = expression(v, jaw_deg=12.0, smile_mm=5.0)
    expr_lm = expression(lm, jaw_deg=12.0, smile_mm=5.0)
    noisy = transform(m_true, expr_lm) + rng.normal(scale=2.0 / np.sqrt(3), size=(68, 3))
    neutral_lm = lm + rng.normal(scale=1.0 / np.sqrt(3), size=(68, 3))
    a = align.align_to_neutral(transform(m_true, expr), f, noisy, OK, v, f, neutral_lm, OK, path="smile.obj")
    rot_err, trans_err = _errors(a.matrix, m_true)
    assert rot_err < 0.3 and trans_err < 0.3, (rot_err, trans_err)
    assert np.isclose(np.linalg.det(a.matrix[:3, :3]), 1.0) and np.allclose(a.matrix[3], [0, 0, 0, 1])
    assert a.residual_mm < 0.1
    assert a.inlier_fraction > 0.95
    assert 0.5 < a.landmark_rms_mm < 8.0  # the landmark noise, not an alignment error
    assert 1 <= a.iterations <= 80
    # the lower face really was deformed: a whole-face rigid fit could not have been exact
    moved = np.linalg.norm(expr - v, axis=1)
    assert moved.max() > 10.0


@pytest.mark.parametrize("noise_mm,seed", [(0.1, 0), (0.3, 1)])
def test_differently_meshed_noisy_scans(face, noise_mm, seed):
    """Neutral and expression sampled on different grids, white vertex noise on both (per axis)."""
    v, f, lm, _ = face
    v2, f2, lm2, _ = head(nt=277, nh=263)
    rng = np.random.default_rng(seed)
    m_true = _random_motion(rng)
    expr = expression(v2, jaw_deg=12.0, smile_mm=5.0) + rng.normal(scale=noise_mm, size=v2.shape)
    expr_lm = transform(m_true, expression(lm2, jaw_deg=12.0, smile_mm=5.0)) + rng.normal(scale=1.15, size=(68, 3))
    neutral = v + rng.normal(scale=noise_mm, size=v.shape)
    a = align.align_to_neutral(transform(m_true, expr), f2, expr_lm, OK, neutral, f, lm, OK)
    rot_err, trans_err = _errors(a.matrix, m_true)
    assert rot_err < 0.3 and trans_err < 0.3, (rot_err, trans_err)
    assert a.residual_mm < 3 * noise_mm and a.inlier_fraction > 0.95


def test_neutral_as_point_cloud_and_prepared_reference(face):
    """The pipeline passes the neutral's position map as a cloud (faces None), or a prepared reference."""
    from _facesurf import surface_points

    v, f, lm, _ = face
    rng = np.random.default_rng(8)
    th = rng.uniform(-1.9, 1.9, 400_000)
    h = rng.uniform(-130, 110, 400_000)
    cloud = surface_points(th, h)  # dense samples of the neutral's surface, no faces
    m_true = _random_motion(rng)
    ve = transform(m_true, expression(v, jaw_deg=12.0, smile_mm=5.0))
    le = transform(m_true, expression(lm, jaw_deg=12.0, smile_mm=5.0)) + rng.normal(scale=1.15, size=(68, 3))
    a = align.align_to_neutral(ve, f, le, OK, cloud, None, lm, OK)
    rot_err, trans_err = _errors(a.matrix, m_true)
    assert rot_err < 0.3 and trans_err < 0.3, (rot_err, trans_err)
    # the expression as a cloud too
    b = align.align_to_neutral(ve, None, le, OK, cloud, None, lm, OK)
    assert max(_errors(b.matrix, m_true)) < 0.3
    # a prepared reference gives the very same result as preparing on every call
    ref = align.prepare_neutral(v, f, lm, OK, path="neutral.obj")
    c = align.align_to_neutral(ve, f, le, OK, None, None, None, None, reference=ref)
    d = align.align_to_neutral(ve, f, le, OK, v, f, lm, OK)
    np.testing.assert_array_equal(c.matrix, d.matrix)
    assert c.to_dict() == d.to_dict()


def test_prepare_neutral_names_the_neutral(face):
    v, f, lm, grid = face
    keep = grid[:, 1] < -38.0  # no forehead, no nose bridge
    with pytest.raises(StageError) as info:
        align.prepare_neutral(v[keep], None, lm, OK, path="neutral.obj")
    assert str(info.value).startswith("neutral.obj") and "upper face" in str(info.value)
    ok = OK.copy()
    ok[36:42] = False
    with pytest.raises(StageError) as info:
        align.prepare_neutral(v, f, lm, ok, path="neutral.obj")
    assert str(info.value).startswith("neutral.obj") and "eyes" in str(info.value)


def test_raised_brows_bias_little(face):
    """Brows raised by 6 mm: the forehead above them and the nose keep the fit within ~0.5 mm."""
    v, f, lm, _ = face
    rng = np.random.default_rng(7)
    m_true = _random_motion(rng)
    expr = expression(v, jaw_deg=5.0, brow_mm=6.0)
    expr_lm = expression(lm, jaw_deg=5.0, brow_mm=6.0)
    a = align.align_to_neutral(transform(m_true, expr), f, transform(m_true, expr_lm), OK, v, f, lm, OK)
    rot_err, trans_err = _errors(a.matrix, m_true)
    assert rot_err < 0.3 and trans_err < 0.5, (rot_err, trans_err)


def test_neutral_to_itself_is_identity(face):
    v, f, lm, _ = face
    a = align.align_to_neutral(v, f, lm, OK, v, f, lm, OK)
    np.testing.assert_allclose(a.matrix, np.eye(4), atol=1e-6)
    assert a.residual_mm < 1e-6 and a.landmark_rms_mm < 1e-6 and a.inlier_fraction == 1.0


def test_inverted_winding_and_missing_landmarks(face):
    """Face winding is irrelevant; a few invalid (NaN) rigid landmarks are tolerated."""
    v, f, lm, _ = face
    rng = np.random.default_rng(11)
    m_true = _random_motion(rng)
    lm_e = transform(m_true, expression(lm, jaw_deg=8.0))
    ok = OK.copy()
    ok[[28, 45]] = False
    lm_e[[28, 45]] = np.nan
    a = align.align_to_neutral(transform(m_true, expression(v, jaw_deg=8.0)), f[:, ::-1], lm_e, ok, v, f, lm, OK)
    rot_err, trans_err = _errors(a.matrix, m_true)
    assert rot_err < 0.3 and trans_err < 0.3


def test_one_grossly_wrong_landmark_is_dropped(face):
    v, f, lm, _ = face
    m_true = _random_motion(np.random.default_rng(5))
    lm_e = transform(m_true, lm)
    lm_e[30] += [0.0, -12.0, 15.0]  # a mis-detected nose tip
    a = align.align_to_neutral(transform(m_true, v), f, lm_e, OK, v, f, lm, OK)
    rot_err, trans_err = _errors(a.matrix, m_true)
    assert rot_err < 0.05 and trans_err < 0.05


def test_alignment_dict_round_trip(face):
    v, f, lm, _ = face
    a = align.align_to_neutral(v, f, lm, OK, v, f, lm, OK)
    b = align.Alignment.from_dict(a.to_dict())
    np.testing.assert_array_equal(a.matrix, b.matrix)
    assert a.to_dict() == b.to_dict()


# --------------------------------------------------------------------------- refusals

def _sphere_like(grid, r=90.0):
    th, h = grid[:, 0], grid[:, 1]
    a = h / r * 0.8
    return np.stack([r * np.sin(th) * np.cos(a), r * np.sin(a), r * np.cos(th) * np.cos(a)], axis=1)


def _refuse(v, f, lm_e, ok_e, face, name):
    v_n, f_n, lm_n, _ = face
    path = Path("scans") / name
    with pytest.raises(StageError) as info:
        align.align_to_neutral(v, f, lm_e, ok_e, v_n, f_n, lm_n, OK, path=path)
    message = str(info.value)
    assert message.startswith(str(path)), message
    assert info.value.path == path
    return message


def test_refuses_a_different_shape(face):
    v, f, lm, grid = face
    m = _random_motion(np.random.default_rng(1))
    sphere = transform(m, _sphere_like(grid))
    msg = _refuse(sphere, f, transform(m, lm), OK, face, "sphere.obj")
    assert "cannot align" in msg
    flat = np.column_stack([v[:, 0], v[:, 1], np.full(len(v), 80.0)])
    _refuse(transform(m, flat), f, transform(m, lm), OK, face, "flat.obj")


def _garbage(lm_e, m, kind, rng):
    if kind == "shuffled":
        return lm_e[rng.permutation(68)]
    if kind == "random":
        return lm_e + rng.normal(scale=25.0, size=(68, 3))
    if kind == "shifted":  # every landmark 15 mm off
        return lm_e + transform(m, np.array([0.0, 15.0, 0.0])) - m[:3, 3]
    perm = np.arange(68)  # left/right eyes exchanged: a mirrored face
    perm[36:42], perm[42:48] = np.arange(42, 48)[[3, 2, 1, 0, 5, 4]], np.arange(36, 42)[[3, 2, 1, 0, 5, 4]]
    return lm_e[perm]


@pytest.mark.parametrize("kind", ["random", "shifted"])
def test_a_confident_alignment_stands_against_garbage_landmarks(face, kind):
    """Landmarks are evidence, not the judge: the geometry aligns, the landmarks are all set aside."""
    v, f, lm, _ = face
    rng = np.random.default_rng(2)
    m = _random_motion(rng)
    lm_e = _garbage(transform(m, lm), m, kind, rng)
    a = align.align_to_neutral(transform(m, v), f, lm_e, OK, v, f, lm, OK, path=f"{kind}.obj")
    rot_err, trans_err = _errors(a.matrix, m)
    assert rot_err < 0.05 and trans_err < 0.05
    assert a.landmark_outliers.all()  # none of them may pull the correspondence


@pytest.mark.parametrize("kind", ["shuffled", "swapped_eyes"])
def test_refuses_garbage_landmarks(face, kind):
    v, f, lm, _ = face
    rng = np.random.default_rng(2)
    m = _random_motion(rng)
    lm_e = _garbage(transform(m, lm), m, kind, rng)
    _refuse(transform(m, v), f, lm_e, OK, face, f"{kind}.obj")


def test_refuses_too_few_landmarks(face):
    v, f, lm, _ = face
    ok = OK.copy()
    ok[list(align.RIGID_LANDMARKS)] = False
    ok[[36, 45]] = True
    msg = _refuse(v, f, lm, ok, face, "few.obj")
    assert "rigid landmarks" in msg


def test_refuses_scan_without_forehead(face):
    v, f, lm, grid = face
    keep = grid[:, 1] < -20.0  # only the lower face was scanned
    idx = np.full(len(v), -1)
    idx[keep] = np.arange(keep.sum())
    ff = f[keep[f].all(axis=1)]
    msg = _refuse(v[keep], idx[ff], lm, OK, face, "lower.obj")
    assert "upper face" in msg


def test_a_sparsely_sampled_scan_covers_as_much_as_a_dense_one(face):
    """Coverage is area, not sampling density: a Kinect-like mesh (2x coarser) of the same head aligns."""
    v, f, lm, _ = face
    coarse_v, coarse_f, coarse_lm, _ = head(nt=160, nh=120)
    rng = np.random.default_rng(5)
    m = _random_motion(rng)
    a = align.align_to_neutral(transform(m, coarse_v), coarse_f, transform(m, coarse_lm), OK, v, f, lm, OK,
                               path="coarse.obj")
    rot_err, trans_err = _errors(a.matrix, m)
    assert rot_err < 0.1 and trans_err < 0.2, (rot_err, trans_err)



def test_point_tree_answers_as_scipy_and_survives_pickling():
    """The ICP's nearest neighbours (small_gicp's k-d tree) are scipy's, misses included."""
    import pickle

    from scipy.spatial import cKDTree

    from scanrig.align.rigid import PointTree

    rng = np.random.default_rng(4)
    target = rng.uniform(0.0, 100.0, (5000, 3))
    queries = rng.uniform(-10.0, 110.0, (800, 3))
    tree = pickle.loads(pickle.dumps(PointTree(target)))
    dist, idx = tree.nearest(queries, 3.0)
    want_dist, want_idx = cKDTree(target).query(queries, k=1, distance_upper_bound=3.0)
    assert np.isinf(want_dist).sum() > 50 and np.isfinite(want_dist).sum() > 50  # both cases occur
    assert np.array_equal(idx, want_idx)
    assert np.array_equal(np.isfinite(dist), np.isfinite(want_dist))
    assert np.allclose(dist[np.isfinite(dist)], want_dist[np.isfinite(want_dist)], atol=1e-9)
