"""core.geometry: rigid motions, Kabsch, axis-angle and vertex normals, against known answers."""

from __future__ import annotations

import numpy as np
import pytest

from _facesurf import rigid, rotation, transform
from scanrig.core import (
    rigid_from_points,
    rotate_points,
    rotation_angle_deg,
    rotation_from_vector,
    transform_points,
    vertex_normals,
)


def test_rigid_from_points_exact_and_proper():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(10, 3)) * 50
    m_true = rigid(rotation([0.3, -1, 2], 37.0), [5, -7, 11])
    m = rigid_from_points(src, transform(m_true, src))
    np.testing.assert_allclose(m, m_true, atol=1e-10)
    assert np.isclose(np.linalg.det(m[:3, :3]), 1.0)
    # mirrored target: the best *proper* rotation, never a reflection
    mirrored = transform(m_true, src) * np.array([-1.0, 1.0, 1.0])
    m2 = rigid_from_points(src, mirrored)
    assert np.isclose(np.linalg.det(m2[:3, :3]), 1.0)
    # weights: a gross outlier with zero weight is ignored; NaN rows are ignored
    dst = transform(m_true, src)
    dst[0] += 100.0
    w = np.ones(10)
    w[0] = 0.0
    np.testing.assert_allclose(rigid_from_points(src, dst, w), m_true, atol=1e-10)
    dst[0] = np.nan
    np.testing.assert_allclose(rigid_from_points(src, dst), m_true, atol=1e-10)


def test_rigid_from_points_degenerate():
    with pytest.raises(ValueError, match="at least 3"):
        rigid_from_points(np.zeros((2, 3)), np.zeros((2, 3)))
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="collinear"):
        rigid_from_points(line, line)


def test_apply_shapes_and_nan():
    m = rigid(rotation([0, 0, 1], 90), [1, 2, 3])
    np.testing.assert_allclose(transform_points(m, [1.0, 0, 0]), [1, 3, 3], atol=1e-12)
    pts = np.array([[[1.0, 0, 0], [np.nan, 0, 0]]])
    out = transform_points(m, pts)
    assert out.shape == (1, 2, 3)
    assert np.isnan(out[0, 1]).all()


def test_axis_angle_round_trip():
    for axis, deg in (([0, 0, 1], 90.0), ([1, -2, 0.5], 33.0), ([0.2, 0.1, -1], 179.0)):
        w = np.radians(deg) * np.asarray(axis, float) / np.linalg.norm(axis)
        r = rotation_from_vector(w)
        np.testing.assert_allclose(r, rotation(axis, deg), atol=1e-12)
        assert rotation_angle_deg(r) == pytest.approx(deg, abs=1e-6)
    np.testing.assert_array_equal(rotation_from_vector(np.zeros(3)), np.eye(3))
    assert rotation_angle_deg(np.eye(3)) == 0.0


def test_rotate_points_is_the_matrix_product():
    rng = np.random.default_rng(1)
    r = rotation_from_vector(rng.normal(size=3))
    p = rng.normal(size=(7, 3))
    np.testing.assert_allclose(rotate_points(r, p), p @ r.T, atol=1e-12)


def test_vertex_normals_area_weighted_and_masked():
    # a unit square in z=0 split in two, and a tall triangle standing on the x axis
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1.0], [9, 9, 9]], float)
    f = np.array([[0, 1, 2], [0, 2, 3], [0, 4, 1]])
    n = vertex_normals(v, f)
    np.testing.assert_allclose(np.linalg.norm(n[:5], axis=1), 1.0)
    np.testing.assert_allclose(n[2], [0, 0, 1], atol=1e-12)  # only on the square
    # vertex 0: the square (area 1, two triangles) along +z, the wall (0, 4, 1) (area 1/2) along +y
    np.testing.assert_allclose(n[0], np.array([0, 0.5, 1.0]) / np.linalg.norm([0, 0.5, 1.0]), atol=1e-12)
    np.testing.assert_array_equal(n[5], 0.0)  # unused vertex
    masked = vertex_normals(v, f, np.array([False, False, True, False, False, False]))
    np.testing.assert_allclose(masked[2], n[2], atol=1e-12)
    np.testing.assert_array_equal(masked[4], 0.0)  # no face touches a masked vertex
