"""The open jaw's chin found on the geometry (:mod:`scanrig.correspond.jaw`): known motions.

A face is a height field in millimetres on a 512x512 map (0.5 mm per pixel): cheeks curving
away, a lower lip, a chin dome, the turn under the chin.  The "expression" moves everything
below the mouth by a known translation (the jaw drops and moves back; the mouth between is
open, no data), the rest stays.  The tracked chin must recover that translation within a bound,
its pre-warp pairs must land on the same skin, a chin that stays put must not be reported as
dropping with the lip, and :func:`scanrig.correspond.correspond` must pre-warp on it.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from scanrig import correspond as cs
from scanrig.correspond.jaw import track_chin
from scanrig.unwrap import FaceMaps

N = 512
MM_PER_PX = 0.5
#: The jaw's true motion (mm, head frame: x to the subject's left, y up, z out of the face).
JAW = np.array([1.5, -25.0, -15.0])
MOUTH_Y = -37.0  # mm: the mouth; below it the jaw moves


def _mm(x_px, y_px):
    return (np.asarray(x_px) - N / 2) * MM_PER_PX, -(np.asarray(y_px) - N / 2) * MM_PER_PX


def _px(x_mm, y_mm):
    return np.asarray(x_mm) / MM_PER_PX + N / 2, -np.asarray(y_mm) / MM_PER_PX + N / 2


def face_depth(x, y):
    """Z (mm) of the face at (x, y) mm: curved cheeks, a lower lip, a chin dome, the turn under it."""
    z = 100.0 - x**2 / 240.0
    z = z + 6.0 * np.exp(-((x / 18.0) ** 2 + ((y + 40.0) / 5.0) ** 2))  # lower lip
    z = z + 12.0 * np.exp(-((x / 16.0) ** 2 + ((y + 62.0) / 11.0) ** 2))  # chin
    return z - 0.06 * np.clip(-78.0 - y, 0.0, None) ** 2  # under the chin


def _texture(x, y, seed=0):
    """Skin-like colour as a function of the skin's own (x, y) mm: it moves with the skin."""
    rng = np.random.default_rng(seed)
    field = cv2.GaussianBlur(rng.random((600, 600)).astype(np.float32), (0, 0), 2.0)
    field = (field - field.mean()) / field.std()
    u = (x / 0.5 + 300.0).astype(np.float32)
    v = (-y / 0.5 + 300.0).astype(np.float32)
    grey = cv2.remap(field, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return np.clip(0.55 + 0.08 * grey, 0, 1)[..., None] * np.array([1.0, 0.8, 0.7], np.float32)


#: With ``underside``: the chin's front ends here (mm), the map's rays graze the chin's underside
#: down to ``THROAT_Y`` (no data), and the throat below lies ``THROAT_Z`` mm from the map's axis.
UNDERSIDE_Y, THROAT_Y, THROAT_Z = -66.0, -80.0, 55.0


def _maps(jaw: np.ndarray, *, moved_texture_seed: int = 0, underside: bool = False) -> FaceMaps:
    """The face with everything below the mouth moved by ``jaw`` (mm); the open mouth has no data.

    ``moved_texture_seed`` other than 0 gives the moved skin another texture (one no flow can match).
    ``underside``: the chin's front ends early and the throat lies far behind it (see ``UNDERSIDE_Y``).
    """
    yy, xx = np.mgrid[0:N, 0:N].astype(np.float64)
    x, y = _mm(xx, yy)
    moved = y < MOUTH_Y + jaw[1]
    # a moved pixel shows the skin that was at (x - jx, y - jy)
    sx, sy = np.where(moved, x - jaw[0], x), np.where(moved, y - jaw[1], y)
    z = face_depth(sx, sy) + np.where(moved, jaw[2], 0.0)
    valid = moved | (y > MOUTH_Y)
    if underside:  # the throat stays (the chin, dropping, hides its top)
        throat = y < THROAT_Y + min(jaw[1], 0.0)
        sx, sy = np.where(throat, x, sx), np.where(throat, y, sy)
        z = np.where(throat, THROAT_Z - x**2 / 240.0, z)
        valid = np.where(throat, True, valid & (sy >= UNDERSIDE_Y))
    pos = np.stack([x, y, z], axis=-1)
    gy, gx = np.gradient(z, axis=(0, 1))
    normal = np.stack([-gx / MM_PER_PX, gy / MM_PER_PX, np.ones_like(z)], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    color = _texture(sx, sy)
    if moved_texture_seed:
        color = np.where(moved[..., None], _texture(sx, sy, seed=moved_texture_seed), color)
    keep = valid[..., None]
    return FaceMaps(position=np.where(keep, pos, 0).astype(np.float32),
                    color=np.where(keep, color, 0).astype(np.float32),
                    normal=np.where(keep, normal, 0).astype(np.float32), valid=valid)


#: The lower lip's landmarks move this much more than the jaw (a lip parts further than the chin
#: drops; detectors overshoot too): the ICP, not its start, must find the chin.
LIP_OVERSHOOT = 1.3


def _landmarks(jaw: np.ndarray) -> np.ndarray:
    """(68, 2) map landmarks: eye corners and the lower lip (moved with the jaw, and some); NaN elsewhere."""
    lm = np.full((68, 2), np.nan)
    for i, (x, y) in {36: (-45.0, 30.0), 39: (-16.0, 30.0), 42: (16.0, 30.0), 45: (45.0, 30.0)}.items():
        lm[i] = _px(x, y)
    for i, (x, y) in {56: (-9.0, -41.0), 57: (0.0, -42.0), 58: (9.0, -41.0)}.items():
        lm[i] = _px(x + LIP_OVERSHOOT * jaw[0], y + LIP_OVERSHOOT * jaw[1])
    return lm


@pytest.fixture(scope="module")
def neutral():
    return _maps(np.zeros(3)), _landmarks(np.zeros(3))


def _valid(src_lm, tgt_lm):
    return np.isfinite(src_lm).all(1) & np.isfinite(tgt_lm).all(1)


def test_the_chin_is_tracked_to_its_true_motion(neutral):
    target, tgt_lm = neutral
    source, src_lm = _maps(JAW), _landmarks(JAW)
    chin = track_chin(source, target, src_lm, tgt_lm, _valid(src_lm, tgt_lm))
    assert chin is not None
    assert np.linalg.norm(chin.translation_mm - JAW) < 0.5, chin.translation_mm
    assert chin.residual_mm < 0.3 and chin.inlier_fraction > 0.9
    # each pair is the same skin: the target pixel moved by the jaw's (x, y) motion in pixels
    expected = chin.target_xy + np.array([JAW[0], -JAW[1]]) / MM_PER_PX
    assert len(chin.target_xy) >= 5
    assert np.abs(chin.source_xy - expected).max() <= 1.5, np.abs(chin.source_xy - expected).max()
    # and on the chin: below the lower lip
    assert (chin.target_xy[:, 1] > tgt_lm[57, 1]).all()


def test_the_chin_patch_stays_on_the_chin_front_when_it_ends_early():
    """A short chin front (it ends 25 mm below the lower lip, under ``CHIN_BELOW_LIP``'s 30) with the
    throat, which stays, beyond the chin's hidden underside: the patch is centred on the front's
    lowest point, not on the throat (tuning seed 106's patch had fitted its throat, the chin lagged)."""
    target, tgt_lm = _maps(np.zeros(3), underside=True), _landmarks(np.zeros(3))
    source, src_lm = _maps(JAW, underside=True), _landmarks(JAW)
    chin = track_chin(source, target, src_lm, tgt_lm, _valid(src_lm, tgt_lm))
    assert chin is not None
    assert np.linalg.norm(chin.translation_mm - JAW) < 0.5, chin.translation_mm
    _, front_end = _px(0.0, UNDERSIDE_Y)
    assert (chin.target_xy[:, 1] <= front_end + 1).all()


#: A jaw that turns about its hinge (in front of the ears, behind the face): 17 degrees, as the
#: built-in subject's, about the face's right (x), which drops the chin by about 30 mm.
HINGE = np.array([0.0, -10.0, 20.0])
TURN_DEG = 17.0


def _turn(points: np.ndarray, degrees: float = TURN_DEG) -> np.ndarray:
    """Points (..., 3) below the mouth turned by the jaw (about ``HINGE``), the others as they are."""
    a = np.radians(degrees)
    rot = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])
    turned = (points - HINGE) @ rot.T + HINGE
    return np.where((points[..., 1] < MOUTH_Y)[..., None], turned, points)


def _turned_maps(degrees: float = TURN_DEG) -> FaceMaps:
    """The face with its jaw turned (:func:`_turn`), rasterised from the neutral's skin sampled every
    quarter pixel: each map pixel keeps the outermost point (largest z) landing on it."""
    ys, xs = np.mgrid[0:N:0.25, 0:N:0.25]
    x, y = _mm(xs.ravel(), ys.ravel())
    skin = np.stack([x, y, face_depth(x, y)], axis=1)
    skin = skin[skin[:, 1] > -100.0]
    moved = _turn(skin, degrees)
    col, row = (np.rint(v).astype(int) for v in _px(moved[:, 0], moved[:, 1]))
    keep = (col >= 0) & (col < N) & (row >= 0) & (row < N)
    order = np.argsort(moved[keep, 2])  # the outermost last, so it is the one written
    col, row, moved = col[keep][order], row[keep][order], moved[keep][order]
    pos = np.zeros((N, N, 3), np.float32)
    valid = np.zeros((N, N), bool)
    pos[row, col] = moved
    valid[row, col] = True
    gy, gx = np.gradient(np.where(valid, pos[..., 2], np.nan), axis=(0, 1))
    normal = np.stack([-gx / MM_PER_PX, gy / MM_PER_PX, np.ones((N, N))], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    valid &= np.isfinite(normal).all(axis=-1)
    color = np.full((N, N, 3), 0.5, np.float32)
    keep3 = valid[..., None]
    return FaceMaps(position=np.where(keep3, pos, 0).astype(np.float32), color=np.where(keep3, color, 0),
                    normal=np.where(keep3, normal, 0).astype(np.float32), valid=valid)


def _turned_landmarks(neutral_landmarks: np.ndarray, degrees: float = TURN_DEG) -> np.ndarray:
    """The neutral's landmarks with the lower lip's where the jaw (:func:`_turn`) took them."""
    out = neutral_landmarks.copy()
    for i in (56, 57, 58):
        x, y = _mm(*neutral_landmarks[i])
        lip = _turn(np.array([x, y, face_depth(x, y)]), degrees)
        out[i] = _px(lip[0], lip[1])
    return out


def test_a_turning_jaw_is_tracked_when_asked_to_turn_the_patch(neutral):
    """The jaw turns 17 degrees about its hinge: the unturned dome fits it 7x worse (1.25 mm median
    residual), while ``turning`` finds the turn and puts every pre-warp pair on its own skin."""
    target, tgt_lm = neutral
    source, src_lm = _turned_maps(), _turned_landmarks(tgt_lm)
    ok = _valid(src_lm, tgt_lm)
    plain = track_chin(source, target, src_lm, tgt_lm, ok)
    turned = track_chin(source, target, src_lm, tgt_lm, ok, turning=True)
    assert turned is not None and abs(turned.turn_deg - TURN_DEG) <= 5.0, turned and turned.turn_deg
    assert turned.residual_mm < 0.3
    # every pair: the expression pixel shows the neutral pixel's skin, turned with the jaw
    rows, cols = np.rint(turned.target_xy[:, 1]).astype(int), np.rint(turned.target_xy[:, 0]).astype(int)
    want = _turn(target.position[rows, cols].astype(np.float64))
    got = source.position[np.rint(turned.source_xy[:, 1]).astype(int), np.rint(turned.source_xy[:, 0]).astype(int)]
    assert np.linalg.norm(got - want, axis=1).max() < 2.0, np.linalg.norm(got - want, axis=1).max()
    assert plain is None or plain.residual_mm > 3.0 * turned.residual_mm  # the unturned dome fits worse


def test_the_correspondence_turns_the_patch_when_nothing_else_carries_the_chin(neutral):
    """A jaw turned 24 degrees: the unturned patch fits nowhere and there is no jaw outline to fall
    back on (the detector gave none), so the correspondence asks for the turned patch, and the
    chin's skin lands where the jaw took it: within 4 px (2 mm; the turn is searched in 5-degree
    steps), where an unmoved chin would be 60 px off."""
    target, tgt_lm = neutral
    source, src_lm = _turned_maps(24.0), _turned_landmarks(tgt_lm, 24.0)
    ok = _valid(src_lm, tgt_lm)
    assert track_chin(source, target, src_lm, tgt_lm, ok) is None
    result = cs.correspond(source, target, src_lm, tgt_lm, ok)
    assert result.stats["chin"] is not None and result.stats["chin"]["turn_deg"] >= 15.0, result.stats["chin"]
    cx, cy = _px(0.0, -62.0)
    ys, xs = np.mgrid[int(cy) - 10:int(cy) + 11:5, int(cx) - 10:int(cx) + 11:5]
    skin = _turn(target.position[ys, xs].astype(np.float64), 24.0)
    want = np.stack(_px(skin[..., 0], skin[..., 1]), axis=-1)
    err = np.linalg.norm(result.source_xy[ys, xs] - want, axis=-1)
    assert np.isfinite(err).all() and err.max() < 4.0, err.max()


def test_a_patch_that_fits_better_without_dropping_does_not_hide_the_chin(neutral):
    """The expression's surface holds, besides the dropped chin (its depth noisy, 0.3 mm), an exact
    copy of the neutral's chin that has hardly dropped, within reach of the first ICP start: the best
    fit by residual is that copy, which the chin-must-drop test rejects.  The track must then be the
    dropped chin, not none at all (tuning seed 1451: a fit 16 mm behind the chin that did not drop;
    the open jaw lost its chin and scored 4.1 mm mean instead of 2.0)."""
    target, tgt_lm = neutral
    jaw = np.array([0.0, -12.0, -8.0])
    source = _maps(jaw)
    src_lm = tgt_lm.copy()
    src_lm[[56, 57, 58]] += np.array([jaw[0], -jaw[1]]) / MM_PER_PX  # the lip drops with the jaw
    position, normal = source.position.copy(), source.normal.copy()
    color, valid = source.color.copy(), source.valid.copy()
    rng = np.random.default_rng(0)
    noisy = valid & (np.arange(N)[:, None] > _px(0.0, -62.0)[1] - 40)
    position[..., 2] += np.where(noisy, rng.normal(0.0, 0.3, (N, N)), 0.0).astype(np.float32)
    # the copy: the neutral's chin, 0.7 of the lip's motion plus 2.6 mm back up (it drops 5.8 mm,
    # under half the lip's 12), written into pixels at the map's lower left corner
    cx, cy = (int(v) for v in _px(0.0, -62.0))
    r = int(28.0 / MM_PER_PX)
    chin_block, corner = (slice(cy - r, cy + r), slice(cx - r, cx + r)), (slice(N - 2 * r, N), slice(0, 2 * r))
    position[corner] = target.position[chin_block] + (0.7 * jaw + np.array([0.0, 2.6, 0.0])).astype(np.float32)
    normal[corner], color[corner], valid[corner] = (target.normal[chin_block], target.color[chin_block],
                                                    target.valid[chin_block])
    source = FaceMaps(position=position, color=color, normal=normal, valid=valid)
    chin = track_chin(source, target, src_lm, tgt_lm, _valid(src_lm, tgt_lm))
    assert chin is not None
    assert np.linalg.norm(chin.translation_mm - jaw) < 0.5, chin.translation_mm


def test_a_chin_that_stays_put_is_not_called_dropped(neutral):
    """The lower lip drops (its landmarks move) but the chin does not: no chin track, whatever the lip says."""
    target, tgt_lm = neutral
    src_lm = _landmarks(JAW)
    chin = track_chin(target, target, src_lm, tgt_lm, _valid(src_lm, tgt_lm))
    assert chin is None


def test_without_the_landmarks_it_needs_there_is_no_track(neutral):
    target, tgt_lm = neutral
    source, src_lm = _maps(JAW), _landmarks(JAW)
    src_lm[[56, 57, 58]] = np.nan
    assert track_chin(source, target, src_lm, tgt_lm, _valid(src_lm, tgt_lm)) is None


def test_the_correspondence_pre_warps_on_the_chin(neutral):
    target, tgt_lm = neutral
    source, src_lm = _maps(JAW), _landmarks(JAW)
    result = cs.correspond(source, target, src_lm, tgt_lm, _valid(src_lm, tgt_lm))
    assert result.stats["chin"] is not None and not result.stats["landmarks"]["jaw_contour"]
    # the chin's skin (neutral pixels around the dome) corresponds to where it moved, within 2 px
    cx, cy = _px(0.0, -62.0)
    ys, xs = np.mgrid[int(cy) - 15:int(cy) + 16:5, int(cx) - 15:int(cx) + 16:5]
    got = result.source_xy[ys, xs]
    want = np.stack([xs, ys], axis=-1) + np.array([JAW[0], -JAW[1]]) / MM_PER_PX
    err = np.linalg.norm(got - want, axis=-1)
    assert np.isfinite(err).all() and err.max() < 2.0, err.max()


def test_where_the_flow_fails_the_chin_keeps_its_track(neutral):
    """The chin's skin looks different in the expression (no flow can match it: stubble, a shadow,
    a sensor's blur): the tracked chin, not the flow filled in from its neighbours, decides there,
    and the warped maps keep the chin for the mesh instead of leaving a hole to fill."""
    target, tgt_lm = neutral
    source, src_lm = _maps(JAW, moved_texture_seed=7), _landmarks(JAW)
    result = cs.correspond(source, target, src_lm, tgt_lm, _valid(src_lm, tgt_lm))
    assert result.stats["chin"] is not None
    cx, cy = _px(0.0, -62.0)
    ys, xs = np.mgrid[int(cy) - 10:int(cy) + 11:5, int(cx) - 10:int(cx) + 11:5]
    want = np.stack([xs, ys], axis=-1) + np.array([JAW[0], -JAW[1]]) / MM_PER_PX
    err = np.linalg.norm(result.source_xy[ys, xs] - want, axis=-1)
    assert np.isfinite(err).all() and err.max() < 2.0, err.max()
    assert result.warped.valid[ys, xs].all() and result.follows_prewarp[ys, xs].all()


def test_the_patch_weight_covers_the_tracked_patch_and_falls_off_outside():
    """1 inside the convex hull of the chin's pre-warp points, a Gaussian of the falloff outside."""
    square = np.array([[100.0, 100.0], [140.0, 100.0], [140.0, 140.0], [100.0, 140.0], [120.0, 120.0]])
    chin = cs.ChinTrack(translation_mm=np.zeros(3), lip_motion_mm=np.zeros(3), residual_mm=0.0,
                        inlier_fraction=1.0, target_xy=square, source_xy=square + 5.0)
    weight = chin.patch_weight((256, 256), 8.0)
    assert weight.shape == (256, 256) and weight.dtype == np.float32
    assert weight[101:140, 101:140].min() == 1.0  # the whole patch, not only around its points
    assert abs(weight[120, 148] - np.exp(-0.5)) < 0.05  # one falloff (8 px) past the edge
    assert weight[120, 180] < 1e-5 and weight[10, 10] < 1e-6  # five falloffs out, and far away
