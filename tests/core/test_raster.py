"""The rasteriser: coverage, pixel-centre convention, barycentrics, z-buffer."""

import numpy as np

from scanrig.core import interpolate, rasterize


def _grid(n, size):
    u, v = np.meshgrid(np.linspace(-0.5, size - 0.5, n), np.linspace(-0.5, size - 0.5, n))
    xy = np.stack([u.ravel(), v.ravel()], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return xy, np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])


def test_grid_covers_every_pixel_and_interpolates_positions_exactly():
    xy, faces = _grid(37, 64)
    g = rasterize(xy, np.zeros(len(xy)), faces, width=64, height=64)
    assert g.mask.all()
    pos = interpolate(g, faces, xy)
    cols, rows = np.meshgrid(np.arange(64), np.arange(64))
    # Convention: pixel (row, col) has its centre at (x, y) = (col, row).
    assert np.abs(pos[..., 0] - cols).max() < 1e-3
    assert np.abs(pos[..., 1] - rows).max() < 1e-3


def test_pixel_centre_rule_on_a_single_triangle():
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    g = rasterize(xy, np.zeros(3), np.array([[0, 1, 2]]), width=16, height=16)
    rows, cols = np.nonzero(g.mask)
    assert (cols + rows <= 10).all() and len(rows) == 66  # centres on or inside x + y <= 10
    assert np.allclose(g.bary[g.mask].sum(axis=1), 1.0, atol=1e-6)


def test_nearest_surface_wins_whatever_the_drawing_order():
    xy = np.array([[0, 0], [20, 0], [0, 20], [0, 0], [20, 0], [0, 20]], float)
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    for near_first in (True, False):
        depth = np.array([1, 1, 1, 2, 2, 2.0]) if near_first else np.array([2, 2, 2, 1, 1, 1.0])
        g = rasterize(xy, depth, faces, width=8, height=8)
        expected = 0 if near_first else 1
        assert (g.face[g.mask] == expected).all()
        assert np.allclose(g.depth[g.mask], 1.0)


def test_empty_degenerate_and_non_finite_triangles_draw_nothing():
    xy = np.array([[1, 1], [5, 5], [9, 9], [np.nan, 0], [3, 0], [0, 3]], float)
    g = rasterize(xy, np.zeros(6), np.array([[0, 1, 2], [3, 4, 5]]), width=12, height=12)
    assert not g.mask.any()
    assert np.isinf(g.depth).all()


def test_face_mask_limits_the_triangles_drawn():
    xy, faces = _grid(5, 16)
    keep = np.zeros(len(faces), bool)
    keep[:3] = True
    g = rasterize(xy, np.zeros(len(xy)), faces, width=16, height=16, face_mask=keep)
    assert set(np.unique(g.face[g.mask])) <= {0, 1, 2}


def test_interpolate_fills_empty_pixels_and_blends_each_channel_by_the_barycentrics():
    """Per covered pixel, the three corners' attributes weighted by the G-buffer's barycentrics;
    ``fill`` elsewhere; a 1-D attribute gives an (H, W) image."""
    rng = np.random.default_rng(3)
    xy = rng.uniform(-5, 45, (60, 2))
    faces = rng.integers(0, 60, (40, 3))
    g = rasterize(xy, rng.uniform(0, 1, 60), faces, width=40, height=30)
    assert 0 < g.mask.sum() < g.mask.size
    attributes = rng.normal(size=(60, 3))
    got = interpolate(g, faces, attributes, fill=np.nan)
    rows, cols = np.nonzero(g.mask)
    corners = attributes[faces[g.face[rows, cols]]]  # (P, 3 corners, C)
    want = np.einsum("pj,pjc->pc", g.bary[rows, cols].astype(np.float64), corners)
    np.testing.assert_allclose(got[rows, cols], want, atol=1e-5)
    assert np.isnan(got[~g.mask]).all()
    one = interpolate(g, faces, attributes[:, 1])
    assert one.shape == (30, 40) and (one[~g.mask] == 0).all()
    np.testing.assert_array_equal(one, np.where(g.mask, got[..., 1], 0))
