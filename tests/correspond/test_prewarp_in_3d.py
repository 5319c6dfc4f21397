"""The pre-warp that interpolates its points' motion on the head (:func:`scanrig.correspond.prewarp_in_3d`).

A head is a vertical cylinder of radius ``R`` mm around the map's own axis, unwrapped at 512x512.
The "expression" moves the jaw (everything below ``MOUTH_H``) rigidly, down and back by ``JAW``;
the mouth between has no data.  Backwards motion on a cylinder carries the jaw's sides round it,
towards the ears, further the further round they are, which a pre-warp that interpolates the
points' *map* motion misses between its points.  The point pairs sit on the moving jaw only (the
chin and the jaw's sides), so the true motion between them is the one the 3D interpolation
assumes there: a known warp, with an error bound.
"""

from __future__ import annotations

import numpy as np
import pytest

from scanrig import correspond as cs
from scanrig.unwrap import Cylinder, FaceMaps

N = 512
R = 80.0  # mm: the head's radius about the map's axis
JAW = np.array([0.0, -20.0, -24.0])  # mm, head frame (x to the subject's left, y up, z out of the face)
MOUTH_H = -40.0  # mm: the jaw moves below this height
CYLINDER = Cylinder(origin=np.zeros(3), rotation=np.eye(3), theta_range=(-1.4, 1.4), height_range=(-130.0, 70.0),
                    resolution=N)


def _grid_xy() -> np.ndarray:
    ys, xs = np.mgrid[0:N, 0:N].astype(np.float64)
    return np.stack([xs, ys], axis=-1)


def _maps(jaw: np.ndarray) -> FaceMaps:
    """The head with the jaw moved by ``jaw`` (mm): each pixel's ray meets the moved jaw's circle
    (centre ``jaw``'s x/z, radius R) or the still head's; the mouth between the two has no data."""
    xy = _grid_xy()
    theta, height = CYLINDER.column_theta(xy[..., 0]), CYLINDER.row_height(xy[..., 1])
    s, c = np.sin(theta), np.cos(theta)
    # the ray rho * (sin, cos) meets the circle |p - (jx, jz)| = R at rho (the far root: the outside)
    b = jaw[0] * s + jaw[2] * c
    rho = b + np.sqrt(b**2 - (jaw[0] ** 2 + jaw[2] ** 2 - R**2))
    on_jaw = height < MOUTH_H + jaw[1]
    radius = np.where(on_jaw, rho, R)
    valid = on_jaw | (height >= MOUTH_H)
    position = CYLINDER.from_map(xy, radius)
    normal = position - np.where(on_jaw[..., None], jaw * [1.0, 0.0, 1.0], 0.0)
    normal[..., 1] = 0.0
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    keep = valid[..., None]
    return FaceMaps(position=np.where(keep, position, 0).astype(np.float32),
                    color=np.where(keep, 0.5, 0).astype(np.float32),
                    normal=np.where(keep, normal, 0).astype(np.float32), valid=valid)


def _moved_xy(target_xy: np.ndarray) -> np.ndarray:
    """Where the jaw's skin seen at neutral pixels ``target_xy`` (..., 2) is seen in the expression."""
    return CYLINDER.to_map(CYLINDER.from_map(target_xy, np.full(target_xy.shape[:-1], R)) + JAW)[0]


@pytest.fixture(scope="module")
def jaw_pairs():
    """Point pairs on the chin and the jaw's sides (0.9 rad round), on two rows, and the pre-warp's field."""
    theta = np.array([-0.9, 0.0, 0.9])
    cols = (theta - CYLINDER.theta_range[0]) / (CYLINDER.theta_range[1] - CYLINDER.theta_range[0]) * N - 0.5
    rows = (CYLINDER.height_range[1] - np.array([-60.0, -100.0])) / np.ptp(CYLINDER.height_range) * N - 0.5
    target_xy = np.stack(np.meshgrid(cols, rows), axis=-1).reshape(-1, 2)
    source_xy = _moved_xy(target_xy)
    field, info = cs.prewarp(source_xy, target_xy, shape=(N, N))
    return source_xy, target_xy, field, info


def _between(target_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Neutral pixels well inside the pairs' rectangle: (K, 2) xy and their true source xy."""
    (x0, y0), (x1, y1) = target_xy.min(0) + 8, target_xy.max(0) - 8
    ys, xs = np.mgrid[int(y0):int(y1):4, int(x0):int(x1):4]
    xy = np.stack([xs, ys], axis=-1).reshape(-1, 2).astype(np.float64)
    return xy, _moved_xy(xy)


def test_the_jaws_sides_move_round_the_head_between_the_pairs(jaw_pairs):
    source_xy, target_xy, field, info = jaw_pairs
    lifted = cs.prewarp_in_3d(field, info, _maps(JAW), _maps(np.zeros(3)), CYLINDER)
    xy, truth = _between(target_xy)
    rows, cols = xy[:, 1].astype(int), xy[:, 0].astype(int)
    err_3d = np.linalg.norm(lifted[rows, cols] - truth, axis=1)
    err_map = np.linalg.norm(field[rows, cols] - truth, axis=1)
    assert err_3d.max() < 1.0, err_3d.max()
    # the map's interpolation lags the swing round the head halfway between the chin and a side
    assert err_map.max() > 5.0, err_map.max()
    # the pairs themselves still map onto their sources
    at_pairs = lifted[np.round(target_xy[:, 1]).astype(int), np.round(target_xy[:, 0]).astype(int)]
    assert np.abs(at_pairs - _moved_xy(np.round(target_xy))).max() < 0.5


def test_a_pair_over_a_hole_fades_to_the_maps_interpolation(jaw_pairs):
    """The expression has no data around the chin's pair (a hole in the scan), so its backwards
    motion is unknown: that pair moves by its map motion at the neutral's radius, and towards it
    the field fades to the map's interpolation.  It still maps every pair onto its source, and
    errs no more than twice as far as the map's interpolation does."""
    source_xy, target_xy, field, info = jaw_pairs
    expression = _maps(JAW)
    ys, xs = np.mgrid[0:N, 0:N]
    chin = np.argmin(np.abs(target_xy[:, 0] - N / 2) + target_xy[:, 1])
    hole = np.hypot(xs - source_xy[chin, 0], ys - source_xy[chin, 1]) < 6
    expression = FaceMaps(position=np.where(hole[..., None], 0, expression.position).astype(np.float32),
                          color=expression.color, normal=expression.normal, valid=expression.valid & ~hole)
    lifted = cs.prewarp_in_3d(field, info, expression, _maps(np.zeros(3)), CYLINDER)
    xy, truth = _between(target_xy)
    rows, cols = xy[:, 1].astype(int), xy[:, 0].astype(int)
    err = np.linalg.norm(lifted[rows, cols] - truth, axis=1)
    err_map = np.linalg.norm(field[rows, cols] - truth, axis=1)
    assert np.isfinite(err).all() and err.max() < 2.0 * err_map.max(), (err.max(), err_map.max())
    at_pairs = lifted[np.round(target_xy[:, 1]).astype(int), np.round(target_xy[:, 0]).astype(int)]
    assert np.abs(at_pairs - _moved_xy(np.round(target_xy))).max() < 0.5
    near = np.hypot(*(xy - target_xy[chin]).T) < 10
    assert near.any() and np.abs(lifted[rows, cols] - field[rows, cols])[near].max() < 1.0

