"""The open jaw's chin, found on the geometry: pre-warp points on the same skin as the jaw drops.

A detector's jaw contour (iBUG 0-16) is the face's *outline* in a frontal view, not a set of skin
points: as the jaw opens, the outline slides over the chin.  Where the detected chin does not
follow the lower lip, ``_contour_follows_jaw`` in :mod:`scanrig.correspond.correspondence` leaves
the contour out, and the pre-warp spreads the lip's motion between the lip and the map's fixed
border: the chin lags its skin by 20-40 px at 512, which the flow cannot make up; where it is
used, it pulls the skin along the outline.  Either way jawOpen scored 3.2-4.4 mm mean, p95 13-25
mm on tuning subjects 100, 102, 103 and 109.  With the subject's true jaw-contour points in the
pre-warp instead (an experiment: ``benchmarks/README.md``, the population) the same subjects
scored 1.1-2.3 mm: the chin's skin points are what the pre-warp lacks.

The chin is bone under thin skin, and it is a dome: a patch of it moves almost rigidly (the
tuning subjects' truth: a patch of 20 mm radius moves 37-42 mm with 1.8-2.6 mm of non-rigid
residual, turning 3-6 degrees), and a dome locks a translation in every direction.  So
:func:`track_chin` takes the neutral's chin patch (below the lower lip, from the position map)
and slides it onto the expression's surface by point-to-plane ICP, translation only, started
from the lower lip's 3D motion (a few starts, the best fit kept).  A fit whose chin does not drop
with the lip is refused: a dome fits other domes (the lip's).  The patch's centre and two rings
of eight points around it, each paired with the expression pixel whose surface point is nearest
to where the patch put it, become pre-warp points (skin points, unlike the contour).

The translation is a model of the chin's motion, not of the jaw's: a jaw that turns by 20
degrees turns the patch by as much.  The ICT subjects' jawOpen turns the chin by 2-6 degrees,
which the translation fits; the built-in subject's jaw turns 17 degrees about its hinge, and
there the unturned dome fits a smaller drop elsewhere (tuning seed 112: 8 mm along the face's
up against the lip's 17, refused).  Where no unturned patch is accepted and the detector's jaw
outline cannot carry the chin either, :func:`scanrig.correspond.correspond` asks again with
``turning``: the patch turned by each of :data:`TURNS_DEG` before its translation is fitted
(112: 15 degrees, residual 0.76 -> 0.13 mm, jawOpen 2.77 -> 0.72 mm mean, p95 20.7 -> 5.3).
It is not the first choice: where the outline follows the jaw (built-in seeds 113, 126, 127;
ICT 110, 111) a turned patch in its place scored 0.14-0.24 mm worse.

Convention
----------
Map pixels ``(x, y) = (column, row)``, pixel centres at integers; positions in the head frame (mm),
as in :class:`scanrig.unwrap.FaceMaps`.  Lengths are given in outer eye-corner distances (3D), so
they hold at any map resolution and head size.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from ..core import EYE_CORNERS, INNER_EYE_CORNERS, OUTER_EYE_CORNERS, sample_texture
from ..unwrap import FaceMaps

__all__ = ["CHIN_BELOW_LIP", "CHIN_RADIUS", "CHIN_UNDERSIDE", "TURNS_DEG", "ChinTrack", "track_chin"]

#: The chin patch's centre lies this far (3D) below the lower lip's centre (iBUG 57), in outer
#: eye-corner distances (the truth's chin front: 0.35-0.38 on the tuning subjects).
CHIN_BELOW_LIP = 0.33
#: A step of the surface between two neighbouring rows with data, down the chin, larger than this
#: (eye-corner distances: about 9 mm) is the chin's underside (see :func:`_chin_centres`).
CHIN_UNDERSIDE = 0.1
#: The patch's radius (3D), eye-corner distances (about 21 mm).
CHIN_RADIUS = 0.24
#: With ``turning``, the patch is turned by each of these (degrees, about the face's right) before
#: its translation is fitted: a jaw that opens about its hinge turns the chin by 10-25 degrees,
#: which a translation of the unturned dome fits elsewhere.
TURNS_DEG = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0)
#: Starts of the ICP: these multiples of the lower lip's 3D motion.
STARTS = (0.7, 0.85, 1.0)
#: A fit is kept when its patch's median point-to-plane residual is under this (eye-corner distances:
#: about 1.5 mm) and at least ``MIN_INLIERS`` of the patch lies on the expression's surface.
MAX_RESIDUAL = 0.017
MIN_INLIERS = 0.7
#: A patch point farther than this from the expression's surface (eye-corner distances, ~5 mm) is an
#: outlier of an ICP step.
OUTLIER = 0.055
#: The pre-warp points: the patch's centre and eight around it at each of these shares of its
#: radius (one ring at 0.7 gave a jawOpen mean over tuning seeds 100-109 of 1.95 mm, these two
#: 1.82; single subjects moved by up to 0.6 mm with the pattern: fewer points, more luck).
RINGS = (0.4, 0.8)
#: The chin must drop (along the face's up, from the lips to the eyes) at least this share of the
#: lower lip's drop (the truth: 0.78-0.84 on the tuning subjects; fits that slid to the wrong
#: place: 0.11 and 0.44, a right one 0.57).
MIN_FOLLOW = 0.5
#: Outer over inner eye-corner distance (3D), for a face whose outer corners are not on the map
#: (2.3-2.8 on the tuning subjects' truth).
OUTER_PER_INNER = 2.4
_LOWER_LIP = (56, 57, 58)
_ITERATIONS = 20


@dataclass
class ChinTrack:
    """The chin patch moved onto the expression.

    Attributes
    ----------
    translation_mm : (3,) float
        The patch's motion, head frame (mm): its centre's, after the turn (``turn_deg``).
    lip_motion_mm : (3,) float
        The lower lip landmarks' median motion (mm), where the ICP started from.
    residual_mm : float
        Median point-to-plane distance of the moved patch to the expression's surface.
    inlier_fraction : float
        Share of the patch within the outlier distance of the expression's surface.
    target_xy, source_xy : (K, 2) float
        Pre-warp point pairs: neutral map pixels and the expression map pixels of the same skin.
    turn_deg : float
        How far the patch was turned about the face's right before its translation was fitted
        (degrees; positive drops the chin's front); 0 unless ``track_chin(turning=True)``.
    """

    translation_mm: np.ndarray
    lip_motion_mm: np.ndarray
    residual_mm: float
    inlier_fraction: float
    target_xy: np.ndarray
    source_xy: np.ndarray
    turn_deg: float = 0.0

    def patch_weight(self, shape: tuple[int, int], falloff_px: float) -> np.ndarray:
        """(H, W) float32: 1 over the tracked patch (the convex hull of ``target_xy``), falling off
        outside it as a Gaussian of ``falloff_px`` (neutral map pixels): where the track holds."""
        h, w = shape
        inside = np.zeros((h, w), np.uint8)
        if len(self.target_xy) >= 3:
            hull = cv2.convexHull(np.round(self.target_xy).astype(np.int32).reshape(-1, 1, 2))
            cv2.fillConvexPoly(inside, hull, 1)
        else:
            for x, y in np.round(self.target_xy).astype(int):
                if 0 <= x < w and 0 <= y < h:
                    inside[y, x] = 1
        if not inside.any():
            return np.zeros((h, w), np.float32)
        dist = cv2.distanceTransform(1 - inside, cv2.DIST_L2, 5)
        return np.exp(-0.5 * (dist / max(falloff_px, 1e-6)) ** 2).astype(np.float32)

    def to_dict(self) -> dict:
        return {"translation_mm": [round(float(v), 3) for v in self.translation_mm],
                "lip_motion_mm": [round(float(v), 3) for v in self.lip_motion_mm],
                "residual_mm": round(self.residual_mm, 3), "inlier_fraction": round(self.inlier_fraction, 3),
                "turn_deg": round(float(self.turn_deg), 1),
                "points": int(len(self.target_xy))}


def _read(maps: FaceMaps, xy: np.ndarray) -> np.ndarray:
    """(N, 3) head-frame points at map pixels ``xy`` (N, 2); NaN where the map has no data."""
    pos = sample_texture(maps.position, xy, outside="nan").reshape(-1, 3)
    ok = sample_texture(maps.valid.astype(np.float32), xy, outside="nan").reshape(-1) > 0.999
    return np.where(ok[:, None], pos, np.nan)


def _eye_scale(maps: FaceMaps, landmarks_xy: np.ndarray) -> float | None:
    """The outer eye corners' 3D distance (mm) on ``maps``, or the inner ones' times
    :data:`OUTER_PER_INNER` where an outer corner lies on a hole (glasses rims, a scan's gap)."""
    for corners, factor in ((OUTER_EYE_CORNERS, 1.0), (INNER_EYE_CORNERS, OUTER_PER_INNER)):
        xy = landmarks_xy[list(corners)]
        if np.isfinite(xy).all():
            p = _read(maps, xy)
            if np.isfinite(p).all():
                return factor * float(np.linalg.norm(p[0] - p[1]))
    return None


def _icp_translation(patch: np.ndarray, tree: cKDTree, cloud: np.ndarray, normals: np.ndarray,
                     start: np.ndarray, outlier_mm: float) -> tuple[np.ndarray, float, float]:
    """Point-to-plane ICP, translation only: ``(t, median residual, inlier share)``."""
    t = start.astype(np.float64).copy()
    for _ in range(_ITERATIONS):
        dist, idx = tree.query(patch + t)
        keep = dist < outlier_mm
        if keep.sum() < 6:
            return t, np.inf, 0.0
        n = normals[idx[keep]]
        r = np.einsum("ij,ij->i", n, cloud[idx[keep]] - (patch[keep] + t))  # signed distance along n
        step = np.linalg.lstsq(n, r, rcond=None)[0]  # (n . step = r) in the least-squares sense
        t += step
        if np.linalg.norm(step) < 0.01:
            break
    dist, idx = tree.query(patch + t)
    keep = dist < outlier_mm
    if not keep.any():
        return t, np.inf, 0.0
    r = np.abs(np.einsum("ij,ij->i", normals[idx[keep]], cloud[idx[keep]] - (patch[keep] + t)))
    return t, float(np.median(r)), float(keep.mean())


def track_chin(source: FaceMaps, target: FaceMaps, source_landmarks: np.ndarray, target_landmarks: np.ndarray,
               valid: np.ndarray, *, turning: bool = False) -> ChinTrack | None:
    """The neutral's (target's) chin patch moved onto the expression (source) by translation-only ICP.

    Parameters
    ----------
    source, target : FaceMaps
        Expression and neutral maps, rigidly aligned (head frame), same (H, W).
    source_landmarks, target_landmarks : (68, 2) float
        Map pixels ``(x, y)``; the lower lip (56-58) and the eye corners (36, 39, 42, 45: the scale
        and the face's up) are used.
    valid : (68,) bool
        Landmarks found in both maps.
    turning : bool
        Also try the patch turned about the face's right by each of :data:`TURNS_DEG` before its
        translation is fitted (the best fit of all is kept).

    Returns
    -------
    ChinTrack or None
        The patch is centred :data:`CHIN_BELOW_LIP` below the lower lip on the chin's front; where
        the front ends sooner, the better of a patch at its lowest point and one beyond the chin's
        underside (:func:`_chin_centres`).  With ``turning``, each patch is also tried turned by
        :data:`TURNS_DEG` (:func:`scanrig.correspond.correspond` asks for that only when neither the
        unturned patch nor the detector's jaw outline can carry the chin).  None when the
        landmarks it needs are missing, the neutral has no chin below the lip, or no
        start fits the expression's surface within :data:`MAX_RESIDUAL` and :data:`MIN_INLIERS`.
    """
    src_lm = np.asarray(source_landmarks, np.float64)
    tgt_lm = np.asarray(target_landmarks, np.float64)
    ok = np.asarray(valid, bool) & np.isfinite(src_lm).all(1) & np.isfinite(tgt_lm).all(1)
    lip = [i for i in _LOWER_LIP if ok[i]]
    scale = _eye_scale(target, tgt_lm) or _eye_scale(source, src_lm)
    if not lip or scale is None:
        return None
    lip_t, lip_s = _read(target, tgt_lm[lip]), _read(source, src_lm[lip])
    both = np.isfinite(lip_t).all(1) & np.isfinite(lip_s).all(1)
    if not both.any():
        return None
    lip_motion = np.median(lip_s[both] - lip_t[both], axis=0)

    # the chin centre: down the lower lip's column, the first neutral pixel that far from the lip
    h, w = target.valid.shape
    lip_xy = np.median(tgt_lm[lip], axis=0)
    col = int(round(lip_xy[0]))
    if not 0 <= col < w:
        return None
    lip_point = np.median(lip_t[both], axis=0)
    centres = _chin_centres(target, col, int(np.ceil(lip_xy[1])), lip_point, scale)
    eyes = _read(target, tgt_lm[list(EYE_CORNERS)])
    eyes = eyes[np.isfinite(eyes).all(1)]
    if not centres or not len(eyes):
        return None
    up = eyes.mean(axis=0) - lip_point  # the face's up, head frame
    up /= np.linalg.norm(up)

    # the expression's surface below the lips' top (every other pixel at 512)
    step = max(1, w // 256)
    top = int(max(0, np.floor(min(src_lm[lip, 1].min(), tgt_lm[lip, 1].min()))))
    sy, sx = np.mgrid[top:h:step, 0:w:step]
    have = source.valid[sy, sx]
    if have.sum() < 12:
        return None
    cloud = source.position[sy, sx][have].astype(np.float64)
    surface = _Surface(cloud=cloud, normals=source.normal[sy, sx][have].astype(np.float64),
                       xy=np.stack([sx[have], sy[have]], axis=1).astype(np.float64), tree=cKDTree(cloud),
                       outlier_mm=OUTLIER * scale)
    ys, xs = np.mgrid[0:h:step, 0:w:step]
    grid_pos, grid_xy = target.position[ys, xs], np.stack([xs, ys], axis=-1).astype(np.float64)
    grid_ok = target.valid[ys, xs]

    tracks = []
    for row in centres:
        centre = target.position[row, col].astype(np.float64)
        right = np.cross(up, target.normal[row, col].astype(np.float64))  # across the face, in its plane
        if np.linalg.norm(right) < 1e-6:
            continue
        right /= np.linalg.norm(right)
        chin = _fit_patch(centre, (right, up), grid_pos, grid_ok, grid_xy, surface,
                          [k * lip_motion for k in STARTS], scale, turns=TURNS_DEG if turning else (0.0,),
                          follows=lambda t: float(t @ up) <= MIN_FOLLOW * float(lip_motion @ up))
        if chin is None:
            continue
        t, residual, inliers, turn, pairs = chin
        tracks.append(ChinTrack(translation_mm=t, lip_motion_mm=lip_motion, residual_mm=residual,
                                inlier_fraction=inliers, target_xy=pairs[0], source_xy=pairs[1], turn_deg=turn))
    return min(tracks, key=lambda track: track.residual_mm) if tracks else None


def _chin_centres(target: FaceMaps, col: int, top: int, lip_point: np.ndarray, scale: float) -> list[int]:
    """Rows of column ``col`` (below row ``top``, the lower lip's) where the chin patch may be centred.

    The first neutral pixel :data:`CHIN_BELOW_LIP` (3D) from ``lip_point`` on the chin's front,
    which ends where the surface jumps by more than :data:`CHIN_UNDERSIDE` between two rows with
    data: the chin's underside, which the map's rays graze (no data), and the throat behind it.
    Where the front ends sooner, its lowest pixel, and after it the first pixel that far beyond the
    underside; :func:`track_chin` keeps the better fit.  On tuning seed 106 the front ends 29 mm
    below the lip (``CHIN_BELOW_LIP``: 31): the patch beyond it fitted the throat and the chin lagged
    (jawOpen 1.73 mm, 1.26 on the front); on 131 the front's patch, half of it over the underside,
    fits no drop and the throat's does (1.82 mm; without it 2.63).
    """
    h = target.valid.shape[0]
    rows = np.arange(max(0, top), h)
    rows = rows[target.valid[rows, col]]
    if rows.size == 0:
        return []
    points = target.position[rows, col].astype(np.float64)
    reaches = np.linalg.norm(points - lip_point, axis=1) >= CHIN_BELOW_LIP * scale
    cut = np.flatnonzero(np.linalg.norm(np.diff(points, axis=0), axis=1) > CHIN_UNDERSIDE * scale)
    end = int(cut[0]) + 1 if cut.size else rows.size
    front = rows[:end][reaches[:end]]
    if front.size:
        return [int(front[0])]
    beyond = rows[end:][reaches[end:]]
    return [int(rows[end - 1])] + ([int(beyond[0])] if beyond.size else [])


@dataclass
class _Surface:
    """The expression's surface points (head frame), their normals and map pixels, for nearest queries."""

    cloud: np.ndarray
    normals: np.ndarray
    xy: np.ndarray
    tree: cKDTree
    outlier_mm: float


def _fit_patch(centre: np.ndarray, axes: tuple, grid_pos: np.ndarray, grid_ok: np.ndarray, grid_xy: np.ndarray,
               surface: _Surface, starts: list, scale: float, *, turns=(0.0,), follows=None):
    """The neutral's patch around ``centre`` moved onto ``surface`` from the best of ``starts``, turned
    first by each of ``turns`` (degrees, about the face's right: positive drops the chin's front):
    ``(translation, residual, inliers, turn, (target_xy, source_xy))``, or None when no start fits.
    ``axes`` are two unit vectors across the patch (the face's right and up), for its pairs.
    ``follows(translation) -> bool``, when given, says which fits may be kept at all (the chin
    dropping with the lip, :data:`MIN_FOLLOW`): it is asked of every start before the best is
    chosen, since a dome fits in more places than one, and the one that stays put can have the
    lowest residual of all (tuning seed 1451: 0.77 mm, 76 % inliers, not dropping; the right fit
    0.79 mm, 100 %)."""
    near = grid_ok & (np.linalg.norm(grid_pos - centre, axis=-1) < CHIN_RADIUS * scale)
    if near.sum() < 12:
        return None
    patch, patch_xy = grid_pos[near].astype(np.float64), grid_xy[near]
    fits = []
    for turn in turns:
        rotation = _rotation(axes[0], np.radians(turn))
        turned = (patch - centre) @ rotation.T + centre
        for start in starts:
            t, residual, inliers = _icp_translation(turned, surface.tree, surface.cloud, surface.normals, start,
                                                    surface.outlier_mm)
            usable = inliers >= MIN_INLIERS and (follows is None or follows(t))
            fits.append((residual if usable else np.inf, t, residual, inliers, turn, rotation))
    score, t, residual, inliers, turn, rotation = min(fits, key=lambda f: f[0])
    if not (np.isfinite(score) and residual <= MAX_RESIDUAL * scale):
        return None
    # the pairs: the patch point nearest the centre and eight around it on each ring
    angles = np.arange(8) * np.pi / 4
    ring = np.cos(angles)[:, None] * axes[0] + np.sin(angles)[:, None] * axes[1]
    offsets = CHIN_RADIUS * scale * np.concatenate([np.zeros((1, 3))] + [r * ring for r in RINGS])
    chosen = np.unique(cKDTree(patch).query(centre + offsets)[1])
    dist, idx = surface.tree.query((patch[chosen] - centre) @ rotation.T + centre + t)
    good = dist < 0.5 * surface.outlier_mm
    if not good.any():
        return None
    return t, residual, inliers, turn, (patch_xy[chosen][good], surface.xy[idx[good]])


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` (radians) about the unit ``axis`` (Rodrigues' formula)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)
