"""Eyelid landmarks refined on the unwrapped colour map, from the eyeball that shows.

dlib's lid points follow the eye's outline loosely: on a closed eye they stay
about where an open eye's lids would be (the population's blinks: 20-55 % of
the true closure), and on an open one they sit on the lid crease above the
margin.  The pre-warp then neither closes a closing eye nor opens it again.
What a colour map does show is the eyeball: the sclera is brighter and less
saturated than the skin around it, and an eye is as open as the sclera (and
the iris between) is tall.

:func:`refine_lids` scores each pixel around an eye by how sclera-like it is
against the skin ring around that eye (lightness up, chroma down, each in
units of the ring's own spread), separates sclera from lid on the neutral by
Otsu's threshold (over the eye, or, where that split comes out dark against
light, over its pixels lighter or less saturated than the skin), and moves the
four lid points onto the top and bottom of the convex hull of the sclera found,
in their own columns, the upper ones :data:`UPPER_LID_INSET` higher (the
lashes shade the sclera's upper band); where no sclera shows in a column the
upper lid meets the lower.  An expression is read with the
neutral's threshold (same subject, same skin), so a blink whose eyeball is
hidden scores as closed instead of re-thresholding its skin; where its lids
meet, they meet on the neutral's lower lid (a closing eye's lower lid hardly
moves, and the detector's, on an eye it takes for open, is too high).
:func:`paired_lids` hands the pre-warp refined lids only for the eyes refined
in both scans, so a point never pairs dlib's definition of a lid with this
one's.

An eye is left as detected when a corner or both lid pairs are not usable (a
lid point lost in a hole stands in from its partner, a lost pair from the other
pair), when more than :data:`MAX_HOLE_FRACTION` of it is a hole of the scan
(a sensor's miss on the wet eyeball: the holes inside the outline count as
eyeball, but then there is little left to see), or, on the neutral, when the sclera
does not stand out from the lid (:data:`MIN_SEPARATION`, :data:`MIN_THRESHOLD`;
:data:`LIGHT_MIN_SEPARATION`, :data:`LIGHT_MIN_THRESHOLD` for the second split).

Convention: map pixels ``(x, y) = (column, row)``, pixel centres at integers
(:mod:`scanrig.unwrap`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..core import LEFT_EYE, N_LANDMARKS, RIGHT_EYE

__all__ = ["CLOSED_GAP_PX", "EYE_LIDS", "EYE_ZONE", "LIGHT_MIN_SEPARATION", "LIGHT_MIN_THRESHOLD", "Lids",
           "MAX_HOLE_FRACTION", "MIN_SEPARATION", "MIN_THRESHOLD", "UPPER_LID_INSET", "in_the_eye_openings",
           "lid_points_of", "near_the_eyes", "paired_lids", "refine_lids"]

#: The eyes (subject's right, then left), each as dlib's six points: outer corner, upper lid
#: (two), inner corner, lower lid (two; ``eye[5]`` below ``eye[1]``, ``eye[4]`` below ``eye[2]``).
EYES = (tuple(RIGHT_EYE), tuple(LEFT_EYE))
#: Per eye (subject's right, left), its four lid points (upper two, lower two): what
#: :func:`refine_lids` moves and :func:`paired_lids` pairs.
EYE_LIDS = tuple((eye[1], eye[2], eye[4], eye[5]) for eye in EYES)


def lid_points_of(eyes) -> np.ndarray:
    """(68,) bool: the four lid points (:data:`EYE_LIDS`) of each eye true in ``eyes`` (subject's
    right, left): the points read on the map of a refined (or paired) eye."""
    out = np.zeros(N_LANDMARKS, bool)
    for lid_points, chosen in zip(EYE_LIDS, eyes):
        if chosen:
            out[list(lid_points)] = True
    return out

#: An eye more than this share of a hole (inside its grown outline) is left as detected.  The
#: holes inside the detected outline count as the eyeball for the lids' extent (:func:`refine_lids`):
#: a wet eyeball is what a depth sensor misses.  0.15 until the fifth stop of 2026-12-25; with a
#: lost lid point standing in from its partner or the other pair (:func:`_stand_in_for_lost_lids`:
#: the hole under the point is often what lost it) and the holes taken for the eyeball, 0.5.  Eyes
#: of the tuning seeds with holes of 0.16-0.37 of the outline, each closing eye's share of the
#: truth's closure in blink: 1451's left 0.01 -> 0.54, 131's 0.29 -> 0.88 (its right 0.59 -> 0.50),
#: 102's 0.77 / 0.53 -> 0.80 / 0.82, 122's left 0.04 -> 0.30, 100's right 0.59 -> 1.11, 292's right
#: (0.30) 0.04 -> 0.05; blink's error over those seven subjects 0.690 -> 0.701 mm (100's 0.84 ->
#: 0.88, 102's 0.70 -> 0.74).  The built-in head (both inner lid points of its right eye lost at 512
#: and 1024, a hole of 0.29): that eye 0.36 -> 0.84 (smileBlink's 0.53 -> 0.90), blink's texture
#: 36.2 -> 37.3 dB, jawOpen 0.632 / 2.04 -> 0.511 / 1.03 mm (at 1024).  At 0.25 without the
#: holes taken for the eyeball: 1451's left 0.53, 131's 0.83, 100's right 1.11, 102's 0.71 / 0.58.
MAX_HOLE_FRACTION = 0.5
#: On the neutral, the sclera class must stand this far (in ring spreads) above the lid class,
#: and its threshold at least :data:`MIN_THRESHOLD` above the skin ring's median: a lower one
#: takes lit skin for sclera (the population's tuning subjects: 1.0-4.2 where the refined lids
#: land within 1-3 px of the truth; 0.46 on the built-in head's greyish sclera, 0.76 on one
#: light-skinned eye whose lids it put 15-30 % of the eye's width off).
MIN_SEPARATION = 2.0
MIN_THRESHOLD = 1.0
#: Where that test fails, the eye is split again over its pixels lighter or less saturated than
#: the skin only (score > 0), with these bounds: the iris, the lashes, a glasses rim or a shadow,
#: darker than the skin, otherwise draw Otsu's threshold between dark and light instead of between
#: sclera and skin (on the tuning subjects 100-111, 9 of 24 eyes failed the first test with the
#: sclera plainly showing, thresholds -0.37 to 0.83; a light skin's faint sclera beside a dark
#: iris does it too).  Neutral + blink builds of those subjects, each closing eye's share of the
#: truth's closure, median / mean / worst: 0.54 / 0.47 / 0.05 without this second split, **0.56 /
#: 0.55 / 0.06** with it (105's right eye 0.12 -> 0.55, 107's 0.23 / 0.26 -> 0.55 / 0.56, 110's
#: 0.21 / 0.42 -> 0.60 / 0.56; blink's error unchanged, 0.19-1.6 mm mean), 0.56 / 0.54 / 0.06 with
#: every eye split this way (102's and 111's eyes, which passed the first test, closing less);
#: without the bounds, 108's eyes 0.06 / 0.26 -> 0.19 / 0.19.  The refined points there are within
#: 6 px (at 512) of the truth's, the detector's up to 11.5 px off.  The separation's bound was
#: 1.5 until the fifth stop of 2026-12-25: on six tuning subjects drawn like the population's
#: worst (Kinect v1 colour, glasses, make-up: seeds 292, 307, 673, 684, 1174, 1451) 9 of 12 eyes
#: were left as detected, their sclera 1.0-1.44 ring spreads above the lid (the rims and the
#: eye shadow in the ring widen its spread), and closed 2-29 % of the truth's closure in blink.
#: At 1.0, six of them refined: closure median / mean over the 36 eyes of those six and of
#: 100-111 0.63 / 0.53 -> 0.71 / 0.61 (292's left eye 0.03 -> 0.86, 684's 0.02 -> 1.04, 673's right
#: 0.49 -> 0.80, its left 0.84 -> 0.70), blink's error 0.579 -> 0.574 mm (three of the six worse
#: by 0.01-0.03); seeds 112-135 (after the choice): two eyes more refined (0.08 -> 0.18, 0.43 ->
#: 0.59), blink 0.370 -> 0.370 mm.
LIGHT_MIN_SEPARATION = 1.0
LIGHT_MIN_THRESHOLD = 1.0
#: The upper lid's margin lies this share of the eye's width (corner to corner) above the top of
#: the sclera seen: the lashes shade the sclera's upper band, and the margin has a thickness.
#: Measured against the truth's lid points on the tuning subjects 100-111 (neutrals, every eye
#: refined): the sclera's top 0 to 9 px (at 512) below the upper lid points, median 2.9 px, 0.06
#: of the eye's width; the lower lid's edge median 1.3 px outside.  The same inset is taken on
#: every scan, so an expression's opening is measured like the neutral's.  Neutral + blink builds
#: of those subjects, each closing eye's share of the truth's closure (median / mean): 0.56 /
#: 0.55 without it, 0.66 / 0.60 with 0.06, 0.65 / 0.59 with 0.09 (blink's error worse there:
#: 109's p95 1.27 -> 2.18 mm).
UPPER_LID_INSET = 0.06
#: The eye's outline grown by this share of its width: the lids' search area.
GROW = 0.2
#: A closed eye's upper lid point stays this far (map pixels) above the lower one.
CLOSED_GAP_PX = 1.5


@dataclass
class Lids:
    """One scan's lid points refined on its map (:func:`refine_lids`).

    Attributes
    ----------
    points : (68, 2) float64
        The landmarks given, with the lid points (37, 38, 40, 41 and 43, 44, 46, 47) of each
        refined eye moved onto the sclera's edge; map pixels.
    refined : (2,) bool
        Per eye (subject's right, left): refined.
    thresholds : (2,) float64
        Per eye, the sclera threshold used (NaN where not refined), for the expressions.
    known : (68,) bool or None
        The landmarks usable after the refinement: those given usable, and the four lid points
        of each refined eye, read on the map (on the neutral, one of them may have been
        unusable: a hole of the scan under it, see :func:`refine_lids`).  None: as given.
    """

    points: np.ndarray
    refined: np.ndarray
    thresholds: np.ndarray
    known: np.ndarray | None = None


def refine_lids(color: np.ndarray, valid: np.ndarray, points_xy: np.ndarray, usable: np.ndarray, *,
                neutral: Lids | None = None) -> Lids:
    """Move each eye's lid points onto the edge of the sclera seen in ``color`` (see the module).

    Parameters
    ----------
    color : (H, W, 3) float
        Linear-ish RGB in [0, 1], the scan's colour map.
    valid : (H, W) bool
        The map's validity (False on holes of the scan).
    points_xy : (68, 2) float
        The scan's landmarks in map pixels.
    usable : (68,) bool
        Landmarks that may be used (found, not outliers).
    neutral : Lids, optional
        The neutral's: an expression is read with its thresholds, its eye points that are not
        usable are the neutral's, and its closed lids meet on the neutral's lower lid (both
        scans' maps share the neutral's UV).  None: this is the neutral, whose thresholds are
        found here.

    Returns
    -------
    Lids
    """
    pts = np.asarray(points_xy, np.float64).copy()
    usable = np.asarray(usable, bool)
    valid = np.asarray(valid, bool)
    color = np.asarray(color)
    h, w = valid.shape
    refined = np.zeros(2, bool)
    used = np.full(2, np.nan)
    for e, eye in enumerate(EYES):
        idx = list(eye)
        if neutral is not None:
            if not neutral.refined[e]:
                continue
            # both maps are in the neutral's UV and the eye's outline hardly moves: where this
            # scan's detection of it is unusable (a closed eye's points are often outliers), the
            # neutral's refined points place the search
            lost = [i for i in idx if not (usable[i] and np.isfinite(pts[i]).all())]
            pts[lost] = neutral.points[lost]
        else:
            lost = [i for i in idx if not (usable[i] and np.isfinite(pts[i]).all())]
            if lost and not _stand_in_for_lost_lids(pts, idx, lost):
                continue
        outline = pts[idx]
        width = float(np.linalg.norm(outline[3] - outline[0]))
        lo = np.maximum(np.floor(outline.min(0) - 2.0 * width).astype(int), 0)
        hi = np.minimum(np.ceil(outline.max(0) + 2.0 * width).astype(int), [w - 1, h - 1])
        if width < 6.0 or (hi - lo < 2.0 * width).any():
            continue
        win = (slice(lo[1], hi[1] + 1), slice(lo[0], hi[0] + 1))
        local = outline - lo
        shape = (hi[1] - lo[1] + 1, hi[0] - lo[0] + 1)
        poly = np.zeros(shape, np.uint8)
        cv2.fillPoly(poly, [np.rint(local).astype(np.int32)], 1)
        k = max(3, int(GROW * width)) | 1
        inner = cv2.dilate(poly, np.ones((k, k), np.uint8)).astype(bool)
        ok = valid[win]
        ring = cv2.dilate(poly, np.ones((3 * k, 3 * k), np.uint8)).astype(bool) & ~inner & ok
        if ring.sum() < 30 or (~ok & inner).sum() > MAX_HOLE_FRACTION * inner.sum():
            continue
        lab = cv2.cvtColor(np.clip(color[win].astype(np.float32), 0.0, 1.0), cv2.COLOR_RGB2LAB)  # L 0-100
        score = _sclera_score(lab[..., 0], np.hypot(lab[..., 1], lab[..., 2]), ring)
        inside = inner & ok
        if neutral is None:
            t = _sclera_threshold(score, inside, MIN_THRESHOLD, MIN_SEPARATION)
            if t is None:  # the whole eye's split may be dark against light: sclera against skin only
                t = _sclera_threshold(score, inside & (score > 0), LIGHT_MIN_THRESHOLD, LIGHT_MIN_SEPARATION)
            if t is None:
                continue
        else:
            t = float(neutral.thresholds[e])
        # a hole inside the outline is the eyeball: its wet surface is what a sensor misses
        hull = _sclera_hull(((score > t) & inside) | (~ok & poly.astype(bool)), poly.astype(bool))
        for up, down in ((1, 5), (2, 4)):
            top = _column_extent(hull, local[up, 0])
            bottom = _column_extent(hull, local[down, 0])
            if top is not None and bottom is not None:
                # the hull's pixel centres (the edge is half a pixel out), the upper margin above it
                pts[idx[up], 1] = top[0] - 0.5 - UPPER_LID_INSET * width + lo[1]
                pts[idx[down], 1] = bottom[1] + 0.5 + lo[1]
            else:  # no sclera in this column: the lids meet, on the neutral's lower lid if known
                if neutral is not None:
                    pts[idx[down]] = neutral.points[idx[down]]
                pts[idx[up], 1] = pts[idx[down], 1]
            # a closed lid keeps the upper point a margin's thickness above its partner (the
            # pre-warp's triangles between them must not collapse or flip)
            pts[idx[up], 1] = min(pts[idx[up], 1], pts[idx[down], 1] - CLOSED_GAP_PX)
        refined[e] = True
        used[e] = t
    return Lids(points=pts, refined=refined, thresholds=used, known=usable | lid_points_of(refined))


def _stand_in_for_lost_lids(pts: np.ndarray, idx: list[int], lost: list[int]) -> bool:
    """Stand-ins for one eye's lost lid points (``idx``: its six landmarks), in place in ``pts``;
    False (nothing changed) where a corner is lost or both pairs are.

    A point whose partner across the eye is known takes the partner's column, its row mirrored
    across the corners' line; a pair lost together takes the column a third of the way from its
    own corner (dlib's lid points sit about there) and the rows of the other pair.

    A neutral's lid point is lost where the scan has a hole under it (a sensor's miss at the lid's
    rim: on the tuning seeds 7 of 84 neutral eyes, which then closed 0-66 % of the truth's
    closure; the built-in head's right eye loses both inner lid points at 512 and at 1024).  Only
    its column matters to :func:`refine_lids`, which finds the lids' rows on the sclera; the
    stand-in row only shapes the outline the search area grows from.
    """
    pairs = ((idx[1], idx[5]), (idx[2], idx[4]))  # (upper, lower): the outer pair, the inner one
    a, b = pts[idx[0]], pts[idx[3]]
    if idx[0] in lost or idx[3] in lost or not (np.isfinite(a).all() and np.isfinite(b).all()):
        return False
    if abs(b[0] - a[0]) < 1.0 or all(p in lost and q in lost for p, q in pairs):
        return False
    for upper, lower in pairs:
        for i, partner in ((upper, lower), (lower, upper)):
            if i in lost and partner not in lost:
                x, y = pts[partner]
                y_line = a[1] + (x - a[0]) / (b[0] - a[0]) * (b[1] - a[1])
                pts[i] = (x, 2.0 * y_line - y)
    for k, (upper, lower) in enumerate(pairs):
        if upper in lost and lower in lost:
            other_upper, other_lower = pairs[1 - k]
            x = a[0] + (1.0 + k) / 3.0 * (b[0] - a[0])
            pts[upper] = (x, pts[other_upper, 1])
            pts[lower] = (x, pts[other_lower, 1])
    return True


def paired_lids(expression: Lids | None, neutral: Lids | None, expression_xy: np.ndarray,
                neutral_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[bool, bool]]:
    """(expression, neutral) landmarks for the pre-warp, each (68, 2) map pixels: refined lids
    for the eyes refined in both, the landmarks as given for the others; and which eyes
    (subject's right, left) are refined."""
    src = np.asarray(expression_xy, np.float64).copy()
    tgt = np.asarray(neutral_xy, np.float64).copy()
    paired = [False, False]
    if expression is None or neutral is None:
        return src, tgt, (False, False)
    for e, lid_points in enumerate(EYE_LIDS):
        if expression.refined[e] and neutral.refined[e]:
            lids = list(lid_points)
            src[lids] = expression.points[lids]
            tgt[lids] = neutral.points[lids]
            paired[e] = True
    return src, tgt, (paired[0], paired[1])


def _sclera_score(lightness: np.ndarray, chroma: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """How much lighter and less saturated than the skin ring each pixel is, in the ring's
    spreads (median absolute deviations, floored at half a Lab unit against a flat ring)."""
    l_skin, c_skin = np.median(lightness[ring]), np.median(chroma[ring])
    l_spread = 1.4826 * np.median(np.abs(lightness[ring] - l_skin)) + 0.5
    c_spread = 1.4826 * np.median(np.abs(chroma[ring] - c_skin)) + 0.5
    return (lightness - l_skin) / l_spread + (c_skin - chroma) / c_spread


def _sclera_threshold(score: np.ndarray, pixels: np.ndarray, min_threshold: float,
                      min_separation: float) -> float | None:
    """Otsu's threshold of ``score`` over ``pixels``, or None where the class above it does not
    stand out (threshold under ``min_threshold``, fewer than 5 pixels above it, or the classes'
    means less than ``min_separation`` apart)."""
    t = _otsu(score[pixels])
    if t is None or t < min_threshold:
        return None
    above, below = score[pixels & (score > t)], score[pixels & (score <= t)]
    if len(above) < 5 or above.mean() - below.mean() < min_separation:
        return None
    return t


def _otsu(values: np.ndarray) -> float | None:
    """Otsu's threshold of 1-D values (None with fewer than 20), exact over the sorted values.

    Not ``skimage.filters.threshold_otsu``: its histogram (1024 bins) moves the threshold by up
    to 0.07 ring spreads on the tuning subjects, across :data:`MIN_THRESHOLD` for one eye.
    """
    v = np.sort(np.asarray(values, np.float64).ravel())
    n = len(v)
    if n < 20:
        return None
    i = np.arange(1, n)
    cum = np.cumsum(v)[:-1]
    m0, m1 = cum / i, (v.sum() - cum) / (n - i)
    between = (i / n) * (1 - i / n) * (m0 - m1) ** 2
    best = int(np.argmax(between))
    return float(0.5 * (v[best] + v[best + 1]))


def _sclera_hull(mask: np.ndarray, outline: np.ndarray) -> np.ndarray | None:
    """Convex hull ((M, 2) x, y) of the sclera components touching the eye's outline: the
    opening, the iris between the two whites included.  None when none shows."""
    mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((2, 2), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    touching = np.unique(labels[outline & (labels > 0)])
    keep = [j for j in touching if stats[j, cv2.CC_STAT_AREA] >= 3]
    if not keep:
        return None
    ys, xs = np.nonzero(np.isin(labels, keep))
    if len(xs) < 3:
        return None
    return cv2.convexHull(np.column_stack([xs, ys]).astype(np.int32)).reshape(-1, 2).astype(np.float64)


def _column_extent(hull: np.ndarray | None, x: float) -> tuple[float, float] | None:
    """(top, bottom) of the hull polygon in column ``x``, or None where it does not reach."""
    if hull is None:
        return None
    ys = []
    for (xa, ya), (xb, yb) in zip(hull, np.roll(hull, -1, axis=0)):
        if xa != xb and (xa - x) * (xb - x) <= 0:
            ys.append(ya + (x - xa) / (xb - xa) * (yb - ya))
    return (min(ys), max(ys)) if ys else None


def in_the_eye_openings(points_xy: np.ndarray, landmarks_xy: np.ndarray, usable: np.ndarray) -> np.ndarray:
    """(2, N) bool: per eye (subject's right, left), the points (``points_xy``, (N, 2), in the
    landmarks' pixels) inside its opening, the polygon of its six points (corner, upper lid,
    corner, lower lid); all False for an eye whose six points are not all usable.

    The build lets the triangles there fold where an expression closes that eye
    (:func:`scanrig.extract.clean_shapes` ``collapsing``): in the neutral they span the eyeball
    between the lids, and a closing eye collapses them onto the lids' contact.
    """
    from skimage.measure import points_in_poly

    pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    lm = np.asarray(landmarks_xy, dtype=np.float64).reshape(-1, 2)
    ok = np.asarray(usable, dtype=bool).reshape(-1) & np.isfinite(lm).all(axis=1)
    inside = np.zeros((2, len(pts)), bool)
    for e, eye in enumerate(EYES):
        if ok[list(eye)].all():
            inside[e] = points_in_poly(pts, lm[list(eye)])
    return inside


#: :func:`near_the_eyes`: within this many eye widths (corner to corner) of an eye's centre.
EYE_ZONE = 1.0


def near_the_eyes(points_xy: np.ndarray, landmarks_xy: np.ndarray, valid: np.ndarray, *,
                  zone: float = EYE_ZONE) -> np.ndarray:
    """(N,) bool: the points (``points_xy``, (N, 2), in the landmarks' pixels) within ``zone`` eye
    widths of an eye's centre (the mean of its valid points; the width corner to corner, or the
    other eye's where a corner is missing, a hole in the scan).

    The build keeps its filled vertices there off :func:`scanrig.extract.onto_surface`: at a
    closing lid's margin the scan's surface is lashes, eyeball and a gap, and on the tuning seeds
    100-111 putting them onto it opened lids the pre-warp had closed (blink's lid closure, mean
    over the eyes 0.47 -> 0.45, worst 0.05 -> -0.09; with the eyes left out, 0.47 and 0.05).
    """
    pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    lm = np.asarray(landmarks_xy, dtype=np.float64).reshape(-1, 2)
    ok = np.asarray(valid, dtype=bool).reshape(-1) & np.isfinite(lm).all(axis=1)
    near = np.zeros(len(pts), bool)
    eyes = [np.array(eye) for eye in (RIGHT_EYE, LEFT_EYE)]
    widths = [float(np.linalg.norm(lm[e[0]] - lm[e[3]])) for e in eyes if ok[[e[0], e[3]]].all()]
    if not widths:
        return near
    for eye in eyes:
        known = eye[ok[eye]]
        if len(known) < 2:
            continue
        width = float(np.linalg.norm(lm[eye[0]] - lm[eye[3]])) if ok[[eye[0], eye[3]]].all() else max(widths)
        near |= np.linalg.norm(pts - lm[known].mean(axis=0), axis=1) <= zone * width
    return near
