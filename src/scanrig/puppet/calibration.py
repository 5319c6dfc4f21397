"""Landmark calibration for ``scanrig puppet``: the rig as the 2D landmark tracker sees it.

A 2D landmark tracker does not put a face's landmarks where the rig's surface is under them: the
jaw contour is a silhouette, lips and lids are found where the image edges are, and the tracker's
shape prior shrinks unusual motion and couples regions (a blink of one eye moves the other eye's
landmarks a little, an open jaw moves the lip corners).  Solving the head pose and the weights
against the rig's own points inherits all of those biases.

:func:`calibrate_landmarks` renders the rig frontally with known weights (the neutral, every
expression alone at two strengths, and sparse random combinations), tracks its landmarks as a
video frame would be tracked, and moves every landmark back into 3D in the face's plane.  A linear
landmark model, neutral positions plus one offset per expression, is then fitted to all renders by
least squares: the model the solver uses is the tracker's average linear response, coupling
included.

Where a landmark is on the rig: dlib's 68 points are the rig's landmark vertices
(:attr:`scanrig.rig.Rig.landmark_vertices`, found when the rig was built); MediaPipe's 478 points
are embedded on the rig's surface where the tracker puts them on the render of the neutral (the
triangle and barycentric coordinates under each point): the rig needs no landmark vertices.

What a linear model cannot hold (the tracker follows a blink or a pucker only part of the way,
and not linearly) is left to the dense refinement of :mod:`scanrig.puppet.dense`, which has no
tracker in the loop.

Convention: landmark positions are in rig coordinates (rig units); images are ``(H, W, 3)``
uint8 RGB, pixel centres at integer coordinates.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import zipfile
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from .._version import __version__, code_digest
from ..core import InputError, StageError, atomic_path, rasterize
from ..rig import Rig
from .render import RigRenderer, face_axes, inter_ocular_distance
from .tracking import DLIB68, LandmarkScheme, make_tracker

__all__ = ["CALIBRATION_TEXTURE_SIZE", "LandmarkCalibration", "calibrate_landmarks", "calibration_weights"]

#: Texels across the textures of the calibration renders (:class:`RigRenderer`): the face is
#: 224 px wide in them.
CALIBRATION_TEXTURE_SIZE = 512


@dataclass
class LandmarkCalibration:
    """The rig's landmarks as the landmark detector sees them (see :func:`calibrate_landmarks`).

    Attributes
    ----------
    neutral : (N, 3) float64
        Landmark positions of the neutral, rig coordinates (NaN where the landmark is not on
        the rig: no landmark vertex, or off the rig's surface in the neutral's render).
    deltas : (K, N, 3) float64
        Offset of each landmark per unit weight of each expression.
    detected : (K,) bool
        Expressions whose offsets were measured (the others keep their ``prior``
        offsets: every render of them lost the face).
    prior : (K, N, 3) float64
        Offset of the rig's surface point under each landmark per unit weight (what a tracker
        without bias would see; 0 where the landmark is not on the rig).
    scheme : LandmarkScheme
        The tracker's landmarks (:data:`scanrig.puppet.DLIB68` or :data:`scanrig.puppet.MEDIAPIPE478`).
    spread : (N,) float64, optional
        RMS distance of each landmark from the model over the renders, in inter-ocular distances:
        how far the tracker's response is from linear there (inf where it was never seen).
    """

    neutral: np.ndarray
    deltas: np.ndarray
    detected: np.ndarray
    prior: np.ndarray
    scheme: LandmarkScheme = DLIB68
    spread: np.ndarray | None = None


def calibration_weights(k: int, *, random_samples: int | None = None, seed: int = 0) -> np.ndarray:
    """The weights rendered by :func:`calibrate_landmarks` after the neutral, (N, K) float64.

    Every expression alone at 1 and at 0.5, then ``random_samples`` (default
    ``2 K + 32``) random combinations, half of them sparse (each expression on
    with probability 0.25) and half dense (probability 0.6), each expression
    at a uniform weight: a performance moves several regions at once, and the
    detector's response to a combination is not the sum of its responses.
    """
    rng = np.random.default_rng(seed)
    n_random = 2 * k + 32 if random_samples is None else int(random_samples)
    single = np.concatenate([np.eye(k), 0.5 * np.eye(k)])
    density = np.where(np.arange(n_random) % 2 == 0, 0.25, 0.6)[:, None]
    mix = rng.uniform(0.1, 1.0, (n_random, k)) * (rng.random((n_random, k)) < density)
    return np.concatenate([single, mix])


def calibrate_landmarks(rig: Rig, *, tracker: str = "auto", masks: bool = True, face_width: float = 0.35,
                        size: tuple[int, int] = (640, 480), random_samples: int | None = None, seed: int = 0,
                        progress: Callable[[int, int], None] | None = None,
                        cache_dir: str | Path | None = None) -> LandmarkCalibration:
    """Fit the rig's landmark model, as ``tracker`` sees it, to frontal renders with known weights.

    The neutral is rendered first, then every row of :func:`calibration_weights`.  Each
    render's landmarks are found as in a video (dlib: the predictor's box placed from the
    neutral's landmarks, so box jitter does not enter the fit; MediaPipe: tracked from its own
    landmarks, each render given twice); each landmark's image offset from its rig point's projection is moved back into 3D at
    the point's depth (the near-orthographic camera makes that exact).  Renders at other head
    poses were tried (with dlib) and made the fit worse: the contour slides over a turned face,
    which one 3D model cannot follow.  Needs the rig's textures; costs one render and one
    landmark search per row (the next row is rendered on a worker thread while the tracker looks at
    this one: 77 rows of an 11-expression rig take 2.4-2.6 s with MediaPipe); ``progress(done, total)``
    is called after each.

    Parameters
    ----------
    tracker : {"auto", "mediapipe", "dlib"}
        The landmark tracker the video will be tracked with (:func:`scanrig.puppet.make_tracker`).
    cache_dir : path-like, optional
        A folder (``RIG_DIR/.cache`` for ``scanrig puppet``) where the calibration is kept under
        a key of everything it depends on (the rig's arrays, the tracker and its version, these
        options, the scanrig version): a rig is calibrated once, not at every start (the
        calibration is most of a first start-up).  A folder that cannot be written is only not used.

    Raises
    ------
    StageError
        No face is found in the render of the neutral.
    InputError
        dlib's landmarks on a rig without landmark vertices.
    """
    if rig.neutral_texture.size == 0:
        raise ValueError("landmark calibration renders the rig: load it with textures")
    track = make_tracker(tracker)
    scheme = track.scheme
    stored = None
    if cache_dir is not None:
        stored = Path(cache_dir) / f"{_CACHE_PREFIX}{scheme.name}-" \
            f"{_calibration_key(rig, track, masks, face_width, size, random_samples, seed)}.npz"
        cached = _read_calibration(stored, scheme)
        if cached is not None:
            track.close()
            if progress is not None:
                progress(1, 1)
            return cached
    centre, right, up, fwd = face_axes(rig)
    base = np.stack([right, -up, -fwd])
    w_img, h_img = size
    iod_rig = inter_ocular_distance(rig)
    f_eff = face_width * w_img / (2.5 * iod_rig)
    k = len(rig.names)
    table = np.concatenate([np.zeros((1, k)), calibration_weights(k, random_samples=random_samples, seed=seed)])

    def project(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cam = (points - centre) @ base.T
        return f_eff * cam[:, :2] + [0.5 * w_img - 0.5, 0.5 * h_img - 0.5], cam[:, 2]

    renderer = RigRenderer(rig, masks=masks, texture_size=CALIBRATION_TEXTURE_SIZE)

    def render(w):
        return renderer.render(w, size=size, face_width=face_width, distance_iod=1e4)

    # the next render is drawn on a worker thread while the tracker looks at this one
    pool = ThreadPoolExecutor(max_workers=1)
    try:
        anchor: np.ndarray | None = None
        embedding = None
        lifted, kept = [], []
        upcoming = pool.submit(render, table[0])
        for i, w in enumerate(table):
            img = upcoming.result()
            if i + 1 < len(table):
                upcoming = pool.submit(render, table[i + 1])
            if track.uses_anchor:
                pts, _ = track(img, anchor)
            else:
                # a video tracker's result depends on the region it tracks from, which a video places
                # from the previous frame, nearly the same face: so it is here, from the same render
                track(img)
                pts, _ = track(img)
            if i == 0:
                if pts is None:
                    raise StageError(None, "landmark calibration: no face found in a frontal render of the rig's neutral")
                anchor = pts
                embedding = _vertex_embedding(rig, scheme) if scheme is DLIB68 else \
                    _surface_embedding(rig, pts, project, size, masks=masks)
                on_rig = np.asarray(embedding.getnnz(axis=1) > 0)
                neutral_proj, _ = project(embedding @ rig.neutral.astype(np.float64))
            if pts is not None:
                verts = embedding @ rig.evaluate(w, masks=masks).astype(np.float64)
                verts[~on_rig] = np.nan
                proj, _ = project(verts)
                if not track.uses_anchor:
                    pts = _undrift(pts, anchor, proj - neutral_proj, on_rig & (scheme.confidence >= 1), f_eff * iod_rig)
                off = (pts - proj) / f_eff
                lifted.append(verts + off[:, :1] * right - off[:, 1:2] * up)
                kept.append(i)
            if progress is not None:
                progress(i + 1, len(table))
    finally:
        pool.shutdown(cancel_futures=True)
        track.close()

    weights = table[kept]
    vert_deltas = rig.deltas.astype(np.float64)
    if masks and rig.masks is not None:
        vert_deltas = vert_deltas * rig.vertex_masks()[..., None]
    prior = np.stack([embedding @ d for d in vert_deltas]) if k else np.zeros((0, scheme.count, 3))
    detected = (weights > 0).sum(axis=0) >= 2
    lifted = np.stack(lifted)
    neutral, deltas = _fit_linear_model(weights, lifted, prior=prior, detected=detected)
    model = neutral + np.tensordot(weights, deltas, axes=(1, 0))
    misfit = np.sum((lifted - model) ** 2, axis=2)  # (renders, N)
    seen = np.isfinite(misfit)
    spread = np.full(misfit.shape[1], np.inf)
    has = seen.any(axis=0)
    spread[has] = np.sqrt(np.where(seen, misfit, 0.0).sum(0)[has] / seen.sum(0)[has]) / iod_rig  # (N,)
    result = LandmarkCalibration(neutral=neutral, deltas=deltas, detected=detected, prior=prior, scheme=scheme,
                                 spread=spread)
    if stored is not None:
        _store_calibration(stored, result)
    return result


_CACHE_PREFIX = "puppet-calibration-"
_CACHED_ARRAYS = ("neutral", "deltas", "detected", "prior", "spread")


def _calibration_key(rig: Rig, track, masks: bool, face_width: float, size, random_samples, seed) -> str:
    """A digest of everything :func:`calibrate_landmarks` depends on (the rig's arrays hashed as
    they are in memory: 0.25 s for an 8-expression rig at 1024 pixels, most of it making the mask
    images, which the dense refinement makes anyway and keeps)."""
    h = hashlib.blake2b(digest_size=16)
    h.update(json.dumps([__version__, code_digest(), track.scheme.name, type(track).__name__, _tracker_version(track),
                         bool(masks), float(face_width), list(size), random_samples, int(seed), list(rig.names)])
             .encode())
    arrays = [rig.neutral, rig.shapes, rig.faces, rig.uv, rig.neutral_texture, rig.textures]
    if rig.landmark_vertices is not None:
        arrays.append(rig.landmark_vertices)
    if masks and rig.masks is not None:
        arrays += [rig.masks.vertex, *[rig.texture_mask(k) for k in range(len(rig.names))]]
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(memoryview(a).cast("B"))
    return h.hexdigest()


def _tracker_version(track) -> str:
    """The version of the library behind ``track`` (its model ships in that wheel)."""
    package = "dlib-bin" if track.scheme is DLIB68 else "mediapipe"
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _read_calibration(path: Path, scheme: LandmarkScheme) -> LandmarkCalibration | None:
    """The calibration stored at ``path``, or None (missing, unreadable, or not of ``scheme``)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in _CACHED_ARRAYS}
            if str(data["scheme"]) != scheme.name:
                return None
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        return None
    if arrays["neutral"].shape != (scheme.count, 3):
        return None
    return LandmarkCalibration(scheme=scheme, **arrays)


def _store_calibration(path: Path, cal: LandmarkCalibration) -> None:
    """Keep ``cal`` at ``path`` (atomically), dropping older calibrations of the same tracker there."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        for old in path.parent.glob(f"{_CACHE_PREFIX}{cal.scheme.name}-*.npz"):
            if old != path:
                old.unlink(missing_ok=True)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, scheme=np.array(cal.scheme.name), **{k: getattr(cal, k) for k in _CACHED_ARRAYS})
    except OSError:
        pass  # a read-only rig folder: calibrated again next time


def _undrift(points: np.ndarray, neutral_points: np.ndarray, motion: np.ndarray, usable: np.ndarray,
             iod_px: float, *, still: float = 0.01) -> np.ndarray:
    """``points`` less the tracker's own drift: the 2D similarity that takes their still landmarks
    back onto the neutral render's, applied to all of them.

    A video tracker moves the whole face a little with the expression (its region follows the
    face's outline: an open jaw makes the face longer and shifts every point, the forehead's
    included).  That motion is a pose change, which the solver's pose takes in the video; left in
    the landmark model, it would be explained by either, and the solve would trade the two.  Still
    landmarks are those whose rig point moves less than ``still`` inter-ocular distances in the
    image (``motion``, (N, 2) px, the rig's own motion under the render's weights); with fewer than
    12 of them the points are returned as they are.
    """
    keep = usable & (np.linalg.norm(motion, axis=1) < still * iod_px) & np.isfinite(points).all(1)
    if keep.sum() < 12:
        return points
    src, dst = points[keep], neutral_points[keep]
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    # the least-squares similarity (Umeyama), 2D: complex ratio of the centred point sets
    zs, zd = a[:, 0] + 1j * a[:, 1], b[:, 0] + 1j * b[:, 1]
    m = np.vdot(zs, zd) / max(float(np.vdot(zs, zs).real), 1e-12)
    z = (points[:, 0] - mu_s[0]) + 1j * (points[:, 1] - mu_s[1])
    out = m * z
    return np.stack([out.real + mu_d[0], out.imag + mu_d[1]], axis=1)


def _vertex_embedding(rig: Rig, scheme: LandmarkScheme) -> sp.csr_matrix:
    """(N, V) selection of the rig's landmark vertices (empty rows where it has none)."""
    if rig.landmark_vertices is None:
        raise InputError(None, "the rig has no landmark vertices (rig.json 'landmark_vertices'), which dlib's "
                         "landmarks need: rebuild it with this scanrig version, or use the MediaPipe tracker")
    idx = np.asarray(rig.landmark_vertices)
    rows = np.flatnonzero(idx >= 0)
    return sp.csr_matrix((np.ones(len(rows)), (rows, idx[rows])), shape=(scheme.count, len(rig.neutral)))


def _surface_embedding(rig: Rig, points: np.ndarray, project, size: tuple[int, int], *,
                       masks: bool) -> sp.csr_matrix:
    """(N, V) barycentric rows: the rig's visible surface point under each landmark of the neutral's render.

    A landmark that falls off the rig (its render's background) gets an empty row.
    """
    w_img, h_img = size
    neutral = rig.evaluate(np.zeros(len(rig.names)), masks=masks).astype(np.float64)
    xy, depth = project(neutral)
    faces = np.asarray(rig.faces, np.int64)
    gb = rasterize(xy, depth, faces, width=w_img, height=h_img)
    rows, cols, vals = [], [], []
    for i, p in enumerate(np.asarray(points, np.float64)):
        c, r = int(round(p[0])), int(round(p[1]))
        if not (np.isfinite(p).all() and 0 <= c < w_img and 0 <= r < h_img) or gb.face[r, c] < 0:
            continue
        tri = faces[gb.face[r, c]]
        a, b, d = xy[tri]
        m = np.stack([b - a, d - a], axis=1)
        try:
            l1, l2 = np.linalg.solve(m, p - a)
            bary = np.array([1.0 - l1 - l2, l1, l2])
        except np.linalg.LinAlgError:
            bary = np.asarray(gb.bary[r, c], np.float64)
        if bary.min() < -0.5:  # the point's pixel centre is in the triangle, the point is not: take the centre's
            bary = np.asarray(gb.bary[r, c], np.float64)
        bary = np.clip(bary, 0.0, None)
        rows += [i] * 3
        cols += list(tri)
        vals += list(bary / bary.sum())
    return sp.csr_matrix((vals, (rows, cols)), shape=(len(points), len(neutral)))


def _fit_linear_model(weights: np.ndarray, lifted: np.ndarray, *, prior: np.ndarray, detected: np.ndarray,
                      ridge: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares ``lifted[i] = neutral + sum_k weights[i, k] deltas[k]``, per landmark coordinate,
    with ``neutral = lifted[0]`` (the render of the neutral, ``weights[0] = 0``).

    The model is exact at rest, where a face spends most of a performance: a free intercept is
    pulled away from the neutral by the tracker's non-linear response to strong expressions,
    and every still face then reads as a little of several expressions.  Expressions not
    ``detected`` keep their ``prior`` offsets; a small ridge towards the prior keeps rarely seen
    expressions well posed.
    """
    n, k = weights.shape
    det = np.flatnonzero(detected)
    neutral = lifted[0]
    target = (lifted - neutral).reshape(n, -1) \
        - np.tensordot(weights[:, ~detected], prior[~detected], axes=(1, 0)).reshape(n, -1)
    a = weights[:, det]
    scale = ridge * max(n, 1)
    a_aug = np.concatenate([a, np.sqrt(scale) * np.eye(len(det))])
    t_aug = np.concatenate([target, np.sqrt(scale) * prior[det].reshape(len(det), -1)])
    out = np.full((len(det), target.shape[1]), np.nan)
    finite = np.isfinite(target).all(axis=0)
    if len(det):
        out[:, finite] = np.linalg.lstsq(a_aug, t_aug[:, finite], rcond=None)[0]
    n_points = lifted.shape[1]
    deltas = prior.copy()
    deltas[det] = out.reshape(len(det), n_points, 3)
    return neutral.copy(), np.nan_to_num(deltas)
