"""Landmarks as evidence: which of an expression's landmarks disagree with the rest.

A 2D detector misses a landmark now and then (a lid in shadow, a lip corner
under a hand, a jaw point on the silhouette), and lifting a missed point onto
the surface can put it centimetres away.  Such a landmark must neither decide
the rigid alignment nor pull the pre-warp of the correspondence.  Once an
expression is rigidly aligned to the neutral (both in the head frame, mm), each
landmark's **displacement** from the neutral's is compared with its
neighbours' along the 68-point layout's contours (:data:`scanrig.core.CONTOURS`,
plus each outer mouth corner with the inner one): skin moves smoothly, so a true
landmark moves like one of its neighbours (an upper lid point like the next lid
point) or halfway between two of them (a jaw point between the still jaw angle
and the dropping chin, a mouth corner between the lips).  A landmark whose
displacement is farther than :data:`MAX_NEIGHBOUR_DEVIATION_MM` from every such
prediction is an outlier.  The
outliers are removed one at a time, each time the landmark whose removal leaves the
others most consistent (a miss between two good neighbours, rather than a good
landmark between two misses), and the test is repeated without it.  The rigid
landmarks (eye corners, nose bridge: :data:`scanrig.align.RIGID_LANDMARKS`)
barely move in any expression, so for them the displacement itself is tested
(:data:`MAX_RIGID_DISPLACEMENT_MM`); when most of them fail it, the whole set is
off (shifted, in another unit or frame) and every landmark is an outlier.

Convention: arrays are (68, 3) in the head frame, millimetres, NaN or
``valid=False`` where a landmark is unknown; indices are the iBUG 68-point
layout (:mod:`scanrig.core.face68`).
"""

from __future__ import annotations

import numpy as np

from ..core import CONTOURS, N_LANDMARKS

__all__ = ["MAX_NEIGHBOUR_DEVIATION_MM", "MAX_RIGID_DISPLACEMENT_MM", "landmark_outliers"]

#: A landmark whose displacement is farther than this from every prediction of its neighbours is an
#: outlier.  Measured on the ground-truth landmark motion of the tuning subjects (the built-in
#: head's 9 expressions and the ICT-FaceKit head's 53, up to 41 mm of motion in jawOpen): at most
#: 3.9 and 4.8 mm for a true landmark; the misses that matter are 10 mm and more, and a detector's
#: own noise (1-3 mm) must not count.
MAX_NEIGHBOUR_DEVIATION_MM = 7.0
#: An eye corner or nose-bridge landmark farther than this from the neutral's after alignment is an
#: outlier (they move by 1-2 mm in a squint or a sneer).
MAX_RIGID_DISPLACEMENT_MM = 6.0


#: Landmarks of different contours that move together: the outer and the inner mouth corners.
_LINKS = ((48, 60), (54, 64))


def _neighbours() -> list[list[int]]:
    """For each landmark, its neighbours along the layout's contours (closed loops wrap) and links."""
    out: list[list[int]] = [[] for _ in range(N_LANDMARKS)]
    for contour, closed in CONTOURS:
        n = len(contour)
        for k, i in enumerate(contour):
            for j in (k - 1, k + 1):
                if closed or 0 <= j < n:
                    out[i].append(contour[j % n])
    for a, b in _LINKS:
        out[a].append(b)
        out[b].append(a)
    return out


NEIGHBOURS = _neighbours()


def landmark_outliers(moved_mm: np.ndarray, reference_mm: np.ndarray, valid: np.ndarray, *,
                      rigid: tuple[int, ...] = (), max_neighbour_deviation_mm: float = MAX_NEIGHBOUR_DEVIATION_MM,
                      max_rigid_displacement_mm: float = MAX_RIGID_DISPLACEMENT_MM) -> np.ndarray:
    """Landmarks that disagree with the others (see the module docstring).

    Parameters
    ----------
    moved_mm : (68, 3) float
        The expression's landmarks after rigid alignment to the neutral (head frame, mm).
    reference_mm : (68, 3) float
        The neutral's landmarks (head frame, mm).
    valid : (68,) bool
        Landmarks known in both.
    rigid : tuple of int
        Landmarks that do not move with expressions (tested by their own displacement).
    max_neighbour_deviation_mm, max_rigid_displacement_mm : float
        The two limits (module constants by default).

    Returns
    -------
    (68,) bool
        True for an outlier; never True where ``valid`` is False.
    """
    moved = np.asarray(moved_mm, dtype=np.float64).reshape(N_LANDMARKS, 3)
    ref = np.asarray(reference_mm, dtype=np.float64).reshape(N_LANDMARKS, 3)
    ok = np.asarray(valid, dtype=bool) & np.isfinite(moved).all(1) & np.isfinite(ref).all(1)
    disp = np.where(ok[:, None], moved - ref, 0.0)
    outlier = np.zeros(N_LANDMARKS, dtype=bool)
    for i in rigid:
        if ok[i] and np.linalg.norm(disp[i]) > max_rigid_displacement_mm:
            outlier[i] = True
    if rigid and outlier.sum() > 0.5 * ok[list(rigid)].sum():
        return ok.copy()  # the points that never move moved: the whole detection is off (shifted, scaled...)
    rigid_outliers = outlier.copy()
    limit = max_neighbour_deviation_mm
    _remove_inconsistent(disp, ok, outlier, limit)
    # a landmark flagged on the way that agrees with the final set comes back
    for c in np.flatnonzero(outlier & ~rigid_outliers):
        trial = ok & ~outlier
        trial[c] = True
        near = [j for j in NEIGHBOURS[c] if trial[j]]
        dev = _deviations(disp, trial)
        if near and dev[c] <= limit and all(dev[j] <= limit for j in near):
            outlier[c] = False
    # a landmark whose every neighbour is an outlier has nobody to vouch for it
    for i in np.flatnonzero(ok & ~outlier):
        if NEIGHBOURS[i] and all(outlier[j] for j in NEIGHBOURS[i]):
            outlier[i] = True
    return outlier


def _remove_inconsistent(disp: np.ndarray, ok: np.ndarray, outlier: np.ndarray, limit: float) -> None:
    """Flag (in place) landmarks one at a time until every other one agrees with its neighbours."""
    while True:
        usable = ok & ~outlier
        dev = _deviations(disp, usable)
        if not (dev > limit).any():
            return
        # remove the landmark whose removal leaves the others most consistent: a miss between two
        # good neighbours, not a good landmark between two misses
        suspects = {int(i) for i in np.flatnonzero(dev > limit)}
        suspects |= {j for i in list(suspects) for j in NEIGHBOURS[i] if usable[j]}
        excess = {c: _excess(disp, usable & (np.arange(N_LANDMARKS) != c), limit)
                  for c in sorted(suspects)}
        outlier[min(excess, key=lambda c: (excess[c], -dev[c]))] = True


def _predictions(neighbours: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
    """Each landmark's predictions from its neighbours as index pairs ``(j, k)``, predicting
    ``(disp[j] + disp[k]) / 2`` (``j == k``: one neighbour's displacement), padded with -1:
    two (68, P) int arrays."""
    rows = []
    for near in neighbours:
        rows.append([(j, j) for j in near] + [(j, k) for a, j in enumerate(near) for k in near[a + 1:]])
    width = max(len(r) for r in rows)
    pairs = np.full((len(rows), width, 2), -1, dtype=np.intp)
    for i, r in enumerate(rows):
        if r:
            pairs[i, :len(r)] = r
    return pairs[..., 0], pairs[..., 1]


_PRED_J, _PRED_K = _predictions(NEIGHBOURS)


def _deviations(disp: np.ndarray, usable: np.ndarray) -> np.ndarray:
    """(68,) distance (mm) of each usable landmark's displacement from the nearest prediction of its
    usable neighbours (one neighbour's displacement, or halfway between two); 0 when it has none."""
    known = np.append(usable, False)  # index -1 (padding) reads False
    ok = known[_PRED_J] & known[_PRED_K] & usable[:, None]
    predicted = 0.5 * (disp[_PRED_J] + disp[_PRED_K])  # (68, P, 3)
    dist = np.where(ok, np.linalg.norm(disp[:, None, :] - predicted, axis=2), np.inf)
    out = dist.min(axis=1)
    return np.where(np.isfinite(out), out, 0.0)


def _excess(disp: np.ndarray, usable: np.ndarray, limit: float) -> float:
    """How far (mm, summed) the usable landmarks are past ``limit``: the inconsistency left."""
    return float(np.maximum(_deviations(disp, usable) - limit, 0.0).sum())
