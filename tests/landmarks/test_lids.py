"""Lid points refined on the colour map (:func:`scanrig.landmarks.refine_lids`), on eyes of known shape.

A map of skin with one eye drawn in: an elliptical opening of sclera with an iris in it.  The
detector's lid points are put where dlib puts them on the scans (the upper ones on the crease,
above the lid), and the refinement must bring them onto the ellipse, to 1.5 px (the hull of
the sclera pixels, whose edge is half a pixel out, and a noisy skin pixel beside it): the lower
lid onto its edge, the upper one :data:`scanrig.landmarks.UPPER_LID_INSET` of the eye's width
above it (a real margin lies above the sclera that shows, under the lashes' shade).  Expressions are the same
eye half closed, closed but for a sliver, and closed.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from scanrig.core import LEFT_EYE, RIGHT_EYE
from scanrig.landmarks import CLOSED_GAP_PX, UPPER_LID_INSET, paired_lids, refine_lids

SKIN = (0.72, 0.52, 0.42)
SCLERA = (0.90, 0.88, 0.86)
IRIS = (0.35, 0.22, 0.12)
CENTRE = (150.0, 100.0)  # (x, y) map pixels
HALF_WIDTH = 30.0
UPPER, LOWER = (37, 38), (41, 40)  # right eye: lower[i] is below upper[i]
#: Where the refined upper lid sits above the sclera's top (map pixels).
INSET = UPPER_LID_INSET * 2.0 * HALF_WIDTH


def eye_map(half_height: float, *, seed: int = 0, centre_y: float = CENTRE[1]):
    """(color, valid, lid truth) for an opening of ``half_height`` px (0: closed)."""
    rng = np.random.default_rng(seed)
    h, w = 200, 300
    color = np.empty((h, w, 3), np.float32)
    color[:] = SKIN
    color += rng.normal(0.0, 0.015, color.shape).astype(np.float32)  # skin texture
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    if half_height > 0:
        inside = ((xx - CENTRE[0]) / HALF_WIDTH) ** 2 + ((yy - centre_y) / half_height) ** 2 <= 1.0
        color[inside] = SCLERA
        color[inside & ((xx - CENTRE[0]) ** 2 + (yy - centre_y) ** 2 <= 9.0 ** 2)] = IRIS
    valid = np.ones((h, w), bool)

    def lid(x, sign):  # the ellipse's edge at column x
        return centre_y + sign * half_height * np.sqrt(max(0.0, 1.0 - ((x - CENTRE[0]) / HALF_WIDTH) ** 2))

    return np.clip(color, 0, 1), valid, lid


def detected(*, upper_y: float = CENTRE[1] - 14.0, lower_y: float = CENTRE[1] + 12.0):
    """dlib-like right-eye points (corners on the ellipse, lids off it); the rest unusable."""
    pts = np.zeros((68, 2))
    cx, cy = CENTRE
    pts[36], pts[39] = (cx - HALF_WIDTH, cy), (cx + HALF_WIDTH, cy)
    pts[37], pts[38] = (cx - 10.0, upper_y), (cx + 10.0, upper_y)
    pts[41], pts[40] = (cx - 10.0, lower_y), (cx + 10.0, lower_y)
    usable = np.zeros(68, bool)
    usable[list(RIGHT_EYE)] = True
    return pts, usable


def opening(points):
    return float(np.mean([points[d, 1] - points[u, 1] for u, d in zip(UPPER, LOWER)]))


def assert_on_the_opening(points, lid):
    """Each refined upper lid point :data:`INSET` above the opening's edge in its column, each lower
    one on it, to 1.5 px."""
    for u, d in zip(UPPER, LOWER):
        x = points[u, 0]
        assert abs(points[u, 1] - (lid(x, -1) - INSET)) < 1.5, (u, points[u], lid(x, -1))
        assert abs(points[d, 1] - lid(x, +1)) < 1.5, (d, points[d], lid(x, +1))


@pytest.fixture(scope="module")
def neutral():
    color, valid, lid = eye_map(10.0)
    pts, usable = detected()
    return refine_lids(color, valid, pts, usable), lid


def test_neutral_lids_land_on_the_opening(neutral):
    lids, lid = neutral
    assert lids.refined.tolist() == [True, False]
    assert np.isfinite(lids.thresholds[0]) and np.isnan(lids.thresholds[1])
    assert_on_the_opening(lids.points, lid)
    untouched = np.setdiff1d(np.arange(68), list(UPPER + LOWER))
    pts, _ = detected()
    np.testing.assert_array_equal(lids.points[untouched], pts[untouched])


@pytest.mark.parametrize("half_height", [10.0, 5.0, 1.5])
def test_an_expression_opening_is_measured_against_the_neutral(neutral, half_height):
    """The dlib-like points stay where an open eye's would be; the refined opening follows the eye."""
    lids, _ = neutral
    color, valid, _ = eye_map(half_height, seed=1)
    pts, usable = detected()
    expr = refine_lids(color, valid, pts, usable, neutral=lids)
    assert expr.refined[0]
    # the opening at the lid points' columns (x = +-10 of the centre), the inset on both
    edge = np.sqrt(1.0 - (10.0 / HALF_WIDTH) ** 2)
    expected = (2.0 * half_height * edge + INSET) / (20.0 * edge + INSET)
    assert abs(opening(expr.points) / opening(lids.points) - expected) < 0.12


def test_a_closed_eye_closes_on_the_neutral_lower_lid(neutral):
    lids, _ = neutral
    color, valid, _ = eye_map(0.0, seed=2)
    pts, usable = detected(upper_y=CENTRE[1] - 9.0, lower_y=CENTRE[1] + 7.0)  # the detector: "half open"
    expr = refine_lids(color, valid, pts, usable, neutral=lids)
    assert expr.refined[0]
    for u, d in zip(UPPER, LOWER):
        np.testing.assert_allclose(expr.points[d], lids.points[d])
        assert expr.points[u, 1] == pytest.approx(expr.points[d, 1] - CLOSED_GAP_PX)


def test_an_expression_eye_the_detector_lost_is_read_where_the_neutral_has_it(neutral):
    """A closed eye's detected points are often outliers (unusable): the neutral's outline places the
    search (both maps share the neutral's UV), and the closed lids are read all the same."""
    lids, _ = neutral
    color, valid, _ = eye_map(0.0, seed=4)
    pts, usable = detected()
    pts[[36, 38]] += [[25.0, -30.0], [40.0, 20.0]]  # two blunders of the detector, left out as outliers
    usable[[36, 38]] = False
    expr = refine_lids(color, valid, pts, usable, neutral=lids)
    assert expr.refined[0]
    for u, d in zip(UPPER, LOWER):
        np.testing.assert_allclose(expr.points[d], lids.points[d])
        assert expr.points[u, 1] == pytest.approx(expr.points[d, 1] - CLOSED_GAP_PX)
    np.testing.assert_allclose(expr.points[36], lids.points[36])  # the lost corner is the neutral's
    assert expr.points[38, 0] == lids.points[38, 0]  # and the lost lid point is read in the neutral's column
    # the same on the neutral itself is not refined: it has nobody to borrow the outline from
    assert not refine_lids(eye_map(10.0)[0], valid, pts, usable).refined[0]


@pytest.mark.parametrize("rim", [False, True], ids=["light skin", "light skin, glasses rim"])
def test_a_faint_sclera_beside_a_dark_iris_is_split_from_the_skin_alone(monkeypatch, rim):
    """Light skin with a sclera barely lighter than it (and, with glasses, a dark rim round the eye):
    Otsu's split over the whole eye falls between the dark iris (and rim) and everything else,
    under :data:`MIN_THRESHOLD`, and the eye was left as detected.  Split again over the pixels
    lighter or less saturated than the skin, the lids land on the opening all the same."""
    from scanrig.landmarks import lids as lid_module

    monkeypatch.setattr(sys.modules[__name__], "SKIN", (0.80, 0.68, 0.60))
    monkeypatch.setattr(sys.modules[__name__], "SCLERA", (0.86, 0.79, 0.74))
    color, valid, lid = eye_map(10.0)
    if rim:
        yy, xx = np.mgrid[0:valid.shape[0], 0:valid.shape[1]].astype(np.float64)
        r = np.hypot((xx - CENTRE[0]) / (HALF_WIDTH + 4.0), (yy - CENTRE[1]) / 14.0)
        color[(r >= 1.0) & (r <= 1.15)] = (0.06, 0.05, 0.05)
    pts, usable = detected()
    refined = refine_lids(color, valid, pts, usable)
    assert refined.refined[0]
    assert_on_the_opening(refined.points, lid)
    monkeypatch.setattr(lid_module, "LIGHT_MIN_THRESHOLD", np.inf)  # the whole eye's split alone
    assert not refine_lids(color, valid, pts, usable).refined[0]


def test_eyes_left_as_detected_when_nothing_can_be_seen(neutral):
    lids, _ = neutral
    pts, usable = detected()
    color, valid, _ = eye_map(10.0)
    holed = valid.copy()
    holed[85:115, 115:185] = False  # a sensor's hole over the eye
    for args in ((color, holed, pts, usable), (eye_map(0.0)[0], valid, pts, usable)):  # hole; a neutral with no sclera
        out = refine_lids(*args)
        assert not out.refined.any()
        np.testing.assert_array_equal(out.points, pts)
    for lost in ([39], [37, 38, 40, 41]):  # a corner; every lid point
        missing = usable.copy()
        missing[lost] = False
        assert not refine_lids(color, valid, pts, missing).refined.any()
    # an expression eye the neutral could not refine is not refined either
    blind = refine_lids(color, valid, pts, usable, neutral=type(lids)(lids.points, np.zeros(2, bool), lids.thresholds))
    assert not blind.refined.any()


@pytest.mark.parametrize("lost", [[41], [38], [37, 38], [38, 40]],
                         ids=["lower lid point", "upper lid point", "both upper points", "one pair"])
def test_a_neutral_lid_point_lost_in_a_hole_is_found_on_the_sclera(neutral, lost):
    """Some of the neutral's lid points are unusable (a hole of the scan under them: their
    coordinates are garbage): each stands in from its partner's column, or a whole pair from the
    other pair, and the eye is refined as if they had been found; they are known afterwards."""
    lids, lid = neutral
    pts, usable = detected()
    pts[lost] = (-60.0, 170.0)
    usable[lost] = False
    color, valid, _ = eye_map(10.0)
    out = refine_lids(color, valid, pts, usable)
    assert out.refined[0] and out.known[lost].all()
    np.testing.assert_allclose(out.points[list(RIGHT_EYE)], lids.points[list(RIGHT_EYE)], atol=1.5)
    assert_on_the_opening(out.points, lid)


def test_a_hole_over_the_eyeball_counts_as_eyeball():
    """A depth sensor misses the wet eyeball: the middle of the opening (the iris and the sclera
    beside it, a quarter of the eye's grown outline) is a hole of the scan.  The eye is refined all
    the same, and the lids land on the opening's edge, over the hole as beside it."""
    color, valid, lid = eye_map(10.0)
    yy, xx = np.mgrid[0:valid.shape[0], 0:valid.shape[1]].astype(np.float64)
    opening = ((xx - CENTRE[0]) / HALF_WIDTH) ** 2 + ((yy - CENTRE[1]) / 10.0) ** 2 <= 1.0
    valid &= ~(opening & (np.abs(xx - CENTRE[0]) < 16.0))
    color[~valid] = 0.0
    pts, usable = detected()
    out = refine_lids(color, valid, pts, usable)
    assert out.refined[0]
    assert_on_the_opening(out.points, lid)


def test_pairs_use_refined_lids_only_where_both_scans_have_them(neutral):
    lids, _ = neutral
    color, valid, _ = eye_map(5.0, seed=3)
    pts, usable = detected()
    expr = refine_lids(color, valid, pts, usable, neutral=lids)
    src, tgt, paired = paired_lids(expr, lids, pts, pts)
    assert paired == (True, False)
    lid_idx = list(UPPER + LOWER)
    np.testing.assert_array_equal(src[lid_idx], expr.points[lid_idx])
    np.testing.assert_array_equal(tgt[lid_idx], lids.points[lid_idx])
    left = [LEFT_EYE[i] for i in (1, 2, 4, 5)]
    np.testing.assert_array_equal(src[left], pts[left])
    unrefined = type(expr)(expr.points, np.array([False, False]), expr.thresholds)
    src, tgt, paired = paired_lids(unrefined, lids, pts, pts)
    assert paired == (False, False)
    np.testing.assert_array_equal(src, pts)
    np.testing.assert_array_equal(tgt, pts)
    src, tgt, _ = paired_lids(None, lids, pts, pts)
    np.testing.assert_array_equal(tgt, pts)


def two_eyes():
    """(68, 2) landmarks with only the eyes known: 30 px wide, 10 px open, centres (100, 100) and
    (200, 100); and their validity."""
    lm = np.full((68, 2), np.nan)
    for start, cx in ((36, 100.0), (42, 200.0)):
        lm[start:start + 6] = [[cx - 15, 100], [cx - 5, 95], [cx + 5, 95], [cx + 15, 100], [cx + 5, 105],
                               [cx - 5, 105]]
    return lm, np.isfinite(lm).all(axis=1)


def test_near_the_eyes_covers_each_eye_and_nothing_between_or_below():
    from scanrig.landmarks import near_the_eyes

    lm, valid = two_eyes()
    points = np.array([[100, 100], [100, 125], [128, 100], [150, 100], [100, 140], [200, 80]], float)
    assert near_the_eyes(points, lm, valid).tolist() == [True, True, True, False, False, True]
    # the left eye misses its outer corner (a hole in the scan): the right eye's width stands in
    valid[45] = False
    near = near_the_eyes(np.array([[198.0, 125.0], [198.0, 140.0]]), lm, valid)
    assert near.tolist() == [True, False]
    # without an eye whose corners are known there is no zone
    assert not near_the_eyes(points, lm, np.zeros(68, bool)).any()


def test_in_the_eye_openings_is_inside_each_eyes_six_points():
    from scanrig.landmarks import in_the_eye_openings

    lm, valid = two_eyes()
    # inside each eye; on the lid skin above and below; beyond a corner; between the eyes
    points = np.array([[100, 100], [95, 103], [200, 98], [100, 92], [100, 108], [84, 100], [150, 100]], float)
    right, left = in_the_eye_openings(points, lm, valid).tolist()
    assert right == [True, True, False, False, False, False, False]
    assert left == [False, False, True, False, False, False, False]
    # an eye with an unusable point has no opening (its outline is not known)
    valid[38] = False
    right, left = in_the_eye_openings(points, lm, valid)
    assert not right.any() and left.tolist() == [False, False, True, False, False, False, False]
