"""Clean deltas (extract.py): the noise floor, fold detection and repair, on known inputs.

The mesh is a domed grid (2 mm spacing, head-frame mm), the expressions are
Gaussian bumps of known extent, the noise is seeded, so "where the skin does
not move" and "where it does" are known exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from scanrig.extract import NOISE_FLOOR, clean_shapes, flipped_faces, noise_weights, pooled_neutral, repair_folds

SPACING = 2.0  # mm between grid vertices
SIGMA = 0.1  # mm, per-axis scan noise of the known inputs


def grid(n: int = 61):
    """(V, 3) domed grid in mm (spacing ``SPACING``, centred on 0) and its (F, 3) triangles."""
    xs = (np.arange(n) - (n - 1) / 2) * SPACING
    gx, gy = np.meshgrid(xs, xs[::-1])
    z = 40.0 * np.sqrt(np.clip(1 - (gx / 150) ** 2 - (gy / 150) ** 2, 0, None))
    ids = np.arange(n * n).reshape(n, n)
    a, b, c, d = ids[:-1, :-1], ids[:-1, 1:], ids[1:, :-1], ids[1:, 1:]
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    return np.stack([gx.ravel(), gy.ravel(), z.ravel()], 1), faces


def bump(v, centre, *, radius=8.0, amount=(0.0, -4.0, -1.5)):
    """A smooth local motion: ``amount`` (mm) times a Gaussian of ``radius`` mm around ``centre`` (x, y)."""
    g = np.exp(-((v[:, 0] - centre[0]) ** 2 + (v[:, 1] - centre[1]) ** 2) / (2 * radius**2))
    return g[:, None] * np.asarray(amount)[None]


def noise(v, rng):
    """Scan noise as measured on real rigs: mostly a smooth drift, a little speckle (mm)."""
    drift = 0.15 * np.stack([np.sin(v[:, 0] / 17 + rng.uniform(0, 6)) * np.cos(v[:, 1] / 23),
                             np.cos(v[:, 0] / 19) * np.sin(v[:, 1] / 13 + rng.uniform(0, 6)),
                             np.sin((v[:, 0] + v[:, 1]) / 29 + rng.uniform(0, 6))], 1)
    return drift + rng.normal(0.0, SIGMA, v.shape)


@pytest.fixture(scope="module")
def noisy_set():
    v, f = grid()
    rng = np.random.default_rng(7)
    centres = [(-30, 25), (30, 25), (0, -30), (-25, -20), (25, -5)]
    true = np.stack([bump(v, c) for c in centres])
    shapes = v[None] + true + np.stack([noise(v, rng) for _ in centres])
    return v, f, true, shapes


@pytest.mark.parametrize("floor", ["default", "strict"])
def test_noise_floor_zero_where_still_exact_where_moving(noisy_set, floor):
    """The default floor (1 to 2 noise levels, tuned on the benchmark's accuracy) removes most
    of the still skin's noise; a stricter one (2 to 3.5) all of it.  Both keep the motion exactly:
    the default over 2 mm, the stricter one over 3 mm (at 2-3 mm its weight, smoothed over the
    motion's edge, is 0.9999 on 8 % of the vertices)."""
    v, f, true, shapes = noisy_set
    res = clean_shapes(v, f, shapes) if floor == "default" else clean_shapes(v, f, shapes, low=2.0, high=3.5)
    motion = np.linalg.norm(true, axis=2)
    delta = res.vertices - v[None]
    still = motion < 1e-3  # the skin does not move: farther than ~30 mm from the bump centre
    moving = motion > (2.0 if floor == "default" else 3.0)
    assert still.sum() > 0.5 * still.size and moving.sum() > 150
    # zero where the skin is still (before: most vertices move by more than 0.1 mm of noise)
    assert np.mean(np.linalg.norm(shapes - v[None], axis=2)[still] > 0.1) > 0.5
    if floor == "strict":
        assert np.all(delta[still] == 0.0)
    else:
        assert np.mean(np.linalg.norm(delta[still], axis=1) > 0.1) < 0.15
        assert np.mean(np.linalg.norm(delta[still], axis=1) > 0.3) < 0.01
    # exactly the input where it moves, so within the noise of the truth
    np.testing.assert_array_equal(res.vertices[moving], shapes[moving])
    assert np.abs(delta[moving] - true[moving]).max() < 0.15 + 5 * SIGMA
    # the noise level found is the inputs' (|noise| ~ 0.1-0.3 mm), far below the motion
    assert 0.05 < np.median(res.noise) < 0.5
    # smooth falloff: no step between neighbouring vertices
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert np.abs(res.weight[:, edges[:, 0]] - res.weight[:, edges[:, 1]]).max() < 0.4  # over >= 5 mm
    assert res.flips_after.tolist() == [0] * len(shapes)


def test_with_three_expressions_the_still_skins_noise_is_removed_too():
    """The population benchmark's quick builds have three expressions: a vertex's lowest reading
    of three is well under the noise at many vertices, so the noise level is at least
    NOISE_FLOOR times its median over the mesh (a scanner's noise is much the same over the
    face).  The still skin then keeps almost none of its noise, and the motion stays exact."""
    v, f = grid()
    rng = np.random.default_rng(11)
    centres = [(-30, 25), (30, 25), (0, -30)]
    true = np.stack([bump(v, c) for c in centres])
    shapes = v[None] + true + np.stack([noise(v, rng) for _ in centres])
    res = clean_shapes(v, f, shapes)
    motion = np.linalg.norm(true, axis=2)
    still, moving = motion < 1e-3, motion > 2.0
    delta = np.linalg.norm(res.vertices - v[None], axis=2)
    assert np.mean(np.linalg.norm(shapes - v[None], axis=2)[still] > 0.1) > 0.5
    # (the lowest of three readings as the noise level left 8 % of it over 0.2 mm, 0.061 mm on average;
    # a floor of the median level 4.5 %, 0.043 mm)
    assert np.mean(delta[still] > 0.1) < 0.02 and delta[still].mean() < 0.01
    np.testing.assert_array_equal(res.vertices[moving], shapes[moving])
    assert res.noise.max() <= 2.0 / NOISE_FLOOR * res.noise.min() + 1e-9


def test_noise_weights_do_not_read_common_motion_as_noise():
    """A vertex that moves in most expressions (a mouth corner) keeps its motion: the noise
    level is capped at twice its median over the mesh."""
    v, f = grid(41)
    rng = np.random.default_rng(3)
    shapes = np.stack([v + bump(v, (0, 0), amount=(0, 2.0 + k, 0)) + rng.normal(0, SIGMA, v.shape)
                       for k in range(4)])
    weight, sigma = noise_weights(v, f, shapes)
    centre = np.argmin(np.linalg.norm(v[:, :2], axis=1))
    assert np.all(weight[:, centre] == 1.0)
    assert sigma[centre] <= 2.0 * np.median(sigma) + 1e-12


def test_flipped_faces_against_the_neutral():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    f = np.array([[0, 1, 2], [1, 3, 2]])
    assert not flipped_faces(v, f, v).any()
    moved = v.copy()
    moved[2] = [0.0, -1.0, 0.0]  # the apex of the first triangle crosses its base
    np.testing.assert_array_equal(flipped_faces(v, f, moved), [True, False])
    flat = v.copy()
    flat[2] = [0.5, 0.0, 0.0]  # degenerate: not folded
    assert not flipped_faces(v, f, flat)[0]


def test_repair_folds_unfolds_planted_folds_locally():
    v, f = grid()
    smooth = v + bump(v, (0, 0), radius=15.0, amount=(1.0, -6.0, -2.0))
    assert not flipped_faces(v, f, smooth).any()
    folded = smooth.copy()
    planted = [int(np.argmin(np.linalg.norm(v[:, :2] - p, axis=1))) for p in [(-30, 20), (10, 0), (24, -30)]]
    for i in planted:
        folded[i, 0] += 1.6 * SPACING  # across its right-hand neighbour
        folded[i, 1] -= 0.8 * SPACING
    assert flipped_faces(v, f, folded).sum() >= 6
    out, repaired = repair_folds(v, f, folded)
    assert flipped_faces(v, f, out).sum() == 0
    # only the neighbourhood of the folds changed, by no more than the planted offsets
    dist = np.min(np.linalg.norm(v[:, None, :2] - v[planted][None, :, :2], axis=2), axis=1)
    changed = np.any(out != folded, axis=1)
    assert changed.any() and np.all(dist[changed] < 6 * SPACING)
    np.testing.assert_array_equal(changed & ~repaired, np.zeros(len(v), bool))
    assert np.linalg.norm(out - folded, axis=1).max() < 2.0 * SPACING
    # the repaired vertices are close to the smooth field the folds were planted into
    assert np.linalg.norm(out[planted] - smooth[planted], axis=1).max() < 1.2 * SPACING


def test_repair_folds_leaves_a_fold_free_shape_alone():
    v, f = grid(21)
    shape = v + bump(v, (3, -2), radius=6.0)
    out, repaired = repair_folds(v, f, shape)
    np.testing.assert_array_equal(out, shape)
    assert not repaired.any()


def test_repair_folds_moves_copies_of_a_vertex_together():
    """UV-seam copies (``source_index``) are one vertex: the repair gives them one delta."""
    v, f = grid(21)
    n = len(v)
    seam = int(np.argmin(np.linalg.norm(v[:, :2], axis=1)))
    # a copy of the centre vertex takes over the triangles on its right (x > 0)
    v2 = np.concatenate([v, v[seam][None]])
    f2 = f.copy()
    right = np.any(f == seam, axis=1) & (v[f].mean(axis=1)[:, 0] > v[seam, 0])
    f2[right] = np.where(f[right] == seam, n, f[right])
    source = np.concatenate([np.arange(n), [seam]])
    shape = v2 + bump(v2, (0, 0), radius=6.0)
    shape[[seam, n], 0] += 1.6 * SPACING
    assert flipped_faces(v2, f2, shape).any()
    out, _ = repair_folds(v2, f2, shape, source_index=source)
    assert not flipped_faces(v2, f2, out).any()
    np.testing.assert_array_equal(out[seam] - v2[seam], out[n] - v2[n])


def test_repair_folds_unfolds_a_cluster_of_slivers():
    """A band of slivers (a decimation's leftovers: 0.02 mm wide) under a jittering motion folds
    again wherever one sliver is averaged; the last resort, patches moved as one piece, ends it."""
    n = 41
    v, f = grid(n)
    rows = np.arange(n * n).reshape(n, n)
    mid = v[rows[20], 1][0]
    for r in (19, 21):  # the rows beside row 20 squeezed onto it
        v[rows[r], 1] = mid + (v[rows[r], 1] - mid) * 0.01
    rng = np.random.default_rng(4)
    band = (np.abs(v[:, 1] - mid) < 3.0)[:, None]
    shape = v + bump(v, (0, 0), radius=12.0) + rng.normal(0.0, 0.05, v.shape) * band
    assert flipped_faces(v, f, shape).sum() > 50
    stuck, _ = repair_folds(v, f, shape, patch_rounds=0)
    assert flipped_faces(v, f, stuck).sum() > 20  # smoothing and averaging alone do not converge here
    out, repaired = repair_folds(v, f, shape)
    assert flipped_faces(v, f, out).sum() == 0
    assert np.all(np.abs(v[repaired, 1] - mid) < 8 * SPACING)  # only around the band
    assert np.linalg.norm(out - shape, axis=1).max() < 4.0  # mm: within the motion's own size


def test_clean_shapes_on_threads_gives_the_same_shapes(noisy_set):
    v, f, _, shapes = noisy_set
    folded = shapes.copy()
    folded[1, 61 * 30 + 30] += (2.5 * SPACING, 0.0, 0.0)  # pulled past its neighbour: its triangles fold
    one, two = clean_shapes(v, f, folded), clean_shapes(v, f, folded, jobs=2)
    assert one.flips_before[1] > 0
    np.testing.assert_array_equal(one.vertices, two.vertices)
    np.testing.assert_array_equal(one.flips_before, two.flips_before)
    np.testing.assert_array_equal(one.flips_after, two.flips_after)
    np.testing.assert_array_equal(one.repaired, two.repaired)


def test_clean_shapes_of_no_expressions():
    v, f = grid(5)
    res = clean_shapes(v, f, np.zeros((0, len(v), 3)))
    assert res.vertices.shape == (0, len(v), 3) and res.weight.shape == (0, len(v))


def test_pooled_neutral_is_nearer_the_truth_where_the_skin_is_still():
    """Every scan is noisy, the neutral too (each with its own drift and speckle); where an
    expression leaves the skin still its reading is one more measurement of the neutral.  The
    pooled neutral is nearer the true surface there (at most five more readings where no
    expression moves, those the noise floor calls still: 0.60 of the error, 1 / sqrt(6) = 0.41 at
    best), the moving skin keeps its own scan's reading, and the cleaned shapes are nearer their
    truth than without pooling."""
    v, f = grid()
    rng = np.random.default_rng(11)
    centres = [(-30, 25), (30, 25), (0, -30), (-25, -20), (25, -5)]
    true = np.stack([bump(v, c) for c in centres])
    neutral = v + noise(v, rng)
    shapes = v[None] + true + np.stack([noise(v, rng) for _ in centres])
    plain = clean_shapes(neutral, f, shapes)
    pooled = clean_shapes(neutral, f, shapes, pool_neutral=True)
    np.testing.assert_array_equal(plain.neutral, neutral)

    def error(x, truth):
        return np.linalg.norm(x - truth, axis=-1)

    still = np.linalg.norm(true, axis=2).max(axis=0) < 0.01  # in every expression
    assert still.mean() > 0.3
    assert error(pooled.neutral, v)[still].mean() < 0.7 * error(neutral, v)[still].mean()
    assert error(pooled.neutral, v).mean() < 0.7 * error(neutral, v).mean()
    for k in range(len(shapes)):
        moving = (pooled.weight[k] == 1.0) & ~pooled.repaired[k]
        resting = (pooled.weight[k] == 0.0) & ~pooled.repaired[k]
        assert moving.sum() > 50 and resting.sum() > 300
        np.testing.assert_array_equal(pooled.vertices[k][moving], shapes[k][moving])
        np.testing.assert_array_equal(pooled.vertices[k][resting], pooled.neutral[resting])
    truth = v[None] + true
    assert error(pooled.vertices, truth).mean() < 0.8 * error(plain.vertices, truth).mean()


def test_pooled_neutral_takes_no_part_from_unobserved_vertices():
    """A vertex no expression's scan saw (filled from its neighbours) keeps the neutral scan's
    reading; one seen by some is pooled from those only."""
    v, f = grid(21)
    rng = np.random.default_rng(3)
    neutral = v + rng.normal(0.0, 0.2, v.shape)
    shapes = v[None] + rng.normal(0.0, 0.2, (3, *v.shape))
    still = np.zeros((3, len(v)))
    observed = np.ones((3, len(v)), bool)
    observed[:, :10] = False
    observed[1:, 10:20] = False
    out = pooled_neutral(neutral, shapes, still, observed=observed)
    np.testing.assert_array_equal(out[:10], neutral[:10])
    np.testing.assert_allclose(out[10:20], 0.5 * (neutral[10:20] + shapes[0, 10:20]))
    np.testing.assert_allclose(out[20:], (neutral[20:] + shapes[:, 20:].sum(axis=0)) / 4.0)
    moving = np.ones((3, len(v)))
    np.testing.assert_array_equal(pooled_neutral(neutral, shapes, moving), neutral)
    with pytest.raises(ValueError, match="expected"):  # one expression's weights short
        pooled_neutral(neutral, shapes, still[:2])


def closing_eye(v, rng):
    """A blink on the grid: an eye opening (an ellipse 24 x 8 mm around the origin) whose upper
    lid comes down onto the lower one, the eyeball's vertices squeezed onto their contact with a
    tenth of a millimetre of jitter, so the opening's triangles fold.  Returns the shape, the
    opening's vertices and the upper lid's margin (the row above the opening)."""
    half = 4.0 * np.sqrt(np.clip(1 - (v[:, 0] / 12.0) ** 2, 0, None))  # half the opening's height at x
    opening = np.abs(v[:, 1]) < half
    above = (v[:, 1] >= half) & (np.abs(v[:, 0]) < 12.0)
    shape = v.copy()
    lift = v[:, 1] - half  # how far above the opening
    shape[above, 1] -= 2 * half[above] * np.exp(-(lift[above] / 6.0) ** 2)  # the upper lid onto the lower
    shape[opening, 1] = -half[opening] + rng.normal(0.0, 0.1, opening.sum())
    margin = above & (lift < SPACING)
    return shape, opening, margin


def test_clean_shapes_leaves_a_closed_eye_closed():
    """The folds of a closed eye's opening are left (``collapsing``): unfolded, they pushed the
    lids apart again.  Folds elsewhere are still repaired."""
    v, f = grid(41)
    shape, opening, margin = closing_eye(v, np.random.default_rng(3))
    elsewhere = int(np.argmin(np.linalg.norm(v[:, :2] - (20.0, -24.0), axis=1)))
    shape[elsewhere, 0] += 1.6 * SPACING  # a fold of noise, away from the eye
    collapsing = opening[f].any(axis=1)
    folds = flipped_faces(v, f, shape)
    assert folds[collapsing].sum() > 5 and folds[~collapsing].any()

    def gap(s):  # the upper lid's margin above the lower lid, mean, mm
        return float(np.mean(s[margin, 1] + 4.0 * np.sqrt(1 - (v[margin, 0] / 12.0) ** 2)))

    closed = gap(shape)
    assert closed < 0.8

    opened = clean_shapes(v, f, shape[None])
    assert gap(opened.vertices[0]) > 1.6 * closed  # without: the repair opens the eye again

    kept = clean_shapes(v, f, shape[None], collapsing=collapsing)
    out = kept.vertices[0]
    assert not kept.repaired[0][margin].any() and gap(out) < closed + 0.02  # the lids as given (the noise floor aside)
    left = flipped_faces(v, f, out)
    assert not left[~collapsing].any() and kept.flips_after[0] == 0
    assert kept.collapsed[0] == left[collapsing].sum() > 0
    assert abs(out[elsewhere, 0] - v[elsewhere, 0]) < SPACING  # the other fold repaired
    # per shape: an open eye's fold in the same opening is repaired, the closed one's kept
    open_eye = v.copy()
    inner = int(np.argmin(np.linalg.norm(v[:, :2] - (0.0, 0.0), axis=1)))
    open_eye[inner, 0] += 1.6 * SPACING
    assert flipped_faces(v, f, open_eye)[collapsing].any()
    both = clean_shapes(v, f, np.stack([shape, open_eye]), collapsing=np.stack([collapsing, np.zeros_like(collapsing)]))
    assert both.collapsed[0] > 0 and both.collapsed[1] == 0 and both.flips_after.tolist() == [0, 0]
    assert not flipped_faces(v, f, both.vertices[1]).any()
