"""sample_texture: bilinear values, shapes, the clamp and NaN borders, and any number of points."""

import numpy as np
import pytest

from scanrig.core import sample_map, sample_texture

H, W = 6, 9


def _ramp(channels=None):
    """f(x, y) = 1 + 2x + 3y (x = column, y = row): bilinear interpolation reproduces it exactly."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    f = 1.0 + 2.0 * xx + 3.0 * yy
    return f if channels is None else np.stack([f * (c + 1) for c in range(channels)], axis=-1)


def test_known_values_at_centres_and_between():
    img = _ramp()
    # eighths of a pixel: exact also where OpenCV quantises the weights to 1/32 pixel
    xy = np.array([[0, 0], [3, 2], [8, 5], [2.5, 1.5], [0.125, 4.875], [7.75, 0.375]])
    np.testing.assert_array_equal(sample_texture(img, xy), 1 + 2 * xy[:, 0] + 3 * xy[:, 1])
    # pixel (row, col) has its centre at (x, y) = (col, row)
    assert sample_texture(img, [[4.0, 1.0]])[0] == img[1, 4]


def test_shapes_and_dtype():
    xy = np.full((5, 7, 2), 2.0)
    assert sample_texture(_ramp(), xy).shape == (5, 7)
    assert sample_texture(_ramp(3), xy).shape == (5, 7, 3)
    assert sample_texture(_ramp(1), xy).shape == (5, 7, 1)
    assert sample_texture(_ramp(3), xy[0, 0]).shape == (3,)  # one point
    out = sample_texture(_ramp(3).astype(np.uint8), xy.reshape(-1, 2))
    assert out.shape == (35, 3) and out.dtype == np.float32
    assert sample_texture(_ramp(3), np.zeros((0, 2))).shape == (0, 3)
    assert sample_texture(_ramp(), np.zeros((0, 4, 2))).shape == (0, 4)


def test_clamp_replicates_the_border():
    img = _ramp(2)
    outside = np.array([[-3.0, 2.0], [20.0, 2.0], [4.0, -1.5], [4.0, 40.0], [-5.0, -5.0], [100.0, 100.0]])
    nearest = np.array([[0, 2], [W - 1, 2], [4, 0], [4, H - 1], [0, 0], [W - 1, H - 1]])
    np.testing.assert_array_equal(sample_texture(img, outside), img[nearest[:, 1], nearest[:, 0]])
    np.testing.assert_array_equal(sample_texture(img, outside, outside="clamp"), sample_texture(img, outside))


@pytest.mark.parametrize("channels", [None, 2, 6])
def test_nan_outside_in_every_channel(channels):
    img = _ramp(channels)
    # the 2x2 footprint must lie inside: 0 <= x < W - 1, 0 <= y < H - 1
    inside = np.array([[0.0, 0.0], [W - 1.5, H - 1.5], [4.0, 2.0]])
    out_of = np.array([[-0.5, 2.0], [W - 1.0, 2.0], [W + 3.0, 2.0], [4.0, -0.5], [4.0, H - 1.0], [np.nan, 1.0]])
    got = sample_texture(img, inside, outside="nan")
    np.testing.assert_array_equal(got, sample_texture(img, inside))
    assert np.isnan(sample_texture(img, out_of, outside="nan")).all()


def test_unknown_outside_and_bad_coordinates_are_refused():
    with pytest.raises(ValueError, match="outside"):
        sample_texture(_ramp(), [[1.0, 1.0]], outside="zero")
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        sample_texture(_ramp(), np.zeros((4, 3)))


def test_more_points_than_remap_takes_in_a_row():
    """100k points (cv2.remap takes at most 32766 columns): same values as the coordinate-image path."""
    rng = np.random.default_rng(0)
    img = rng.random((40, 50, 3), dtype=np.float32)
    grid = rng.uniform(-2.0, 52.0, (250, 400, 2)).astype(np.float32)  # 100k points, some outside
    flat = grid.reshape(-1, 2)
    for outside in ("clamp", "nan"):
        from_grid = sample_texture(img, grid, outside=outside)
        from_list = sample_texture(img, flat, outside=outside)
        assert from_list.shape == (100_000, 3)
        np.testing.assert_array_equal(from_list.reshape(from_grid.shape), from_grid)
        one_row = sample_texture(img, flat[None], outside=outside)  # (1, 100k, 2): too wide for one remap
        np.testing.assert_array_equal(one_row[0], from_list)
    # and the values are the bilinear ones (float64 reference), to OpenCV 4's 1/32-pixel weights
    np.testing.assert_allclose(sample_texture(img, flat), sample_map(img, flat), atol=0.04)
