"""Landmark calibration for ``scanrig puppet``: the rig as the 2D landmark detector sees it.

A 2D landmark detector does not put a face's landmarks where the rig's
landmark vertices are: the jaw contour is a silhouette, lips and lids are
found where the image edges are, and the detector's shape prior shrinks
unusual motion and couples regions (a blink of one eye moves the other eye's
landmarks a little, an open jaw moves the lip corners).  Solving the head pose
and the weights against the landmark *vertices* inherits all of those biases.

:func:`calibrate_landmarks` renders the rig frontally with known weights (the
neutral, every expression alone at two strengths, and sparse random
combinations), detects its landmarks as a video frame would be tracked, and
moves every detected landmark back into 3D in the face's plane.  A linear
landmark model, neutral positions plus one offset per expression, is then
fitted to all renders by least squares: the model the solver uses is the
detector's average linear response, coupling included.

What a linear model cannot hold (the detector follows a blink or a pucker
only part of the way, and not linearly) is left to the dense refinement of
:mod:`scanrig.retarget_dense`, which has no detector in the loop.

Convention: landmark positions are in rig coordinates (rig units); images are
``(H, W, 3)`` uint8 RGB, pixel centres at integer coordinates.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core import StageError
from ..rig import Rig
from .render import face_axes, render_rig
from .tracking import LandmarkTracker

__all__ = ["LandmarkCalibration", "calibrate_landmarks", "calibration_weights"]


@dataclass
class LandmarkCalibration:
    """The rig's landmarks as the landmark detector sees them (see :func:`calibrate_landmarks`).

    Attributes
    ----------
    neutral : (68, 3) float64
        Landmark positions of the neutral, rig coordinates (NaN where the rig
        has no landmark vertex).
    deltas : (K, 68, 3) float64
        Offset of each landmark per unit weight of each expression.
    detected : (K,) bool
        Expressions whose offsets were measured (the others keep their vertex
        offsets: every render of them lost the face).
    """

    neutral: np.ndarray
    deltas: np.ndarray
    detected: np.ndarray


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


def calibrate_landmarks(rig: Rig, *, masks: bool = True, face_width: float = 0.35,
                        size: tuple[int, int] = (640, 480), random_samples: int | None = None, seed: int = 0,
                        progress: Callable[[int, int], None] | None = None) -> LandmarkCalibration:
    """Fit the rig's landmark model, as the detector sees it, to frontal renders with known weights.

    The neutral is rendered first, then every row of :func:`calibration_weights`.
    Each render is tracked from the neutral's landmarks (the predictor's box
    placed as in a video, so box jitter does not enter the fit); each detected
    landmark's image offset from its vertex's projection is moved back into
    3D at the vertex's depth (the near-orthographic camera makes that exact).
    Renders at other head poses were tried and made the fit worse: the
    detector's contour slides over a turned face, which one 3D model cannot
    follow.  Needs the rig's textures; costs one render and one landmark
    prediction per row (about 40 ms each at 640x480); ``progress(done,
    total)`` is called after each.

    Raises
    ------
    StageError
        No face is found in the render of the neutral.
    """
    if rig.neutral_texture.size == 0:
        raise ValueError("landmark calibration renders the rig: load it with textures")
    centre, right, up, fwd = face_axes(rig)
    base = np.stack([right, -up, -fwd])
    lmv = np.asarray(rig.landmark_vertices)
    ok = lmv >= 0
    iod = float(np.linalg.norm(rig.neutral[lmv[42:48]].mean(0) - rig.neutral[lmv[36:42]].mean(0)))
    w_img, h_img = size
    f_eff = face_width * w_img / (2.5 * iod)
    k = len(rig.names)
    table = np.concatenate([np.zeros((1, k)), calibration_weights(k, random_samples=random_samples, seed=seed)])
    tracker = LandmarkTracker()

    anchor: np.ndarray | None = None
    lifted, kept = [], []
    for i, w in enumerate(table):
        img = render_rig(rig, w, size=size, face_width=face_width, distance_iod=1e4, masks=masks)
        pts, _ = tracker(img, anchor)
        if i == 0:
            if pts is None:
                raise StageError(None, "landmark calibration: no face found in a frontal render of the rig's neutral")
            anchor = pts
        if pts is not None:
            verts = np.full((68, 3), np.nan)
            verts[ok] = rig.evaluate(w, masks=masks)[lmv[ok]]
            cam = (verts - centre) @ base.T
            proj = f_eff * cam[:, :2] + [0.5 * w_img - 0.5, 0.5 * h_img - 0.5]
            off = (pts - proj) / f_eff
            lifted.append(verts + off[:, :1] * right - off[:, 1:2] * up)
            kept.append(i)
        if progress is not None:
            progress(i + 1, len(table))

    weights = table[kept]
    vert_deltas = rig.deltas[:, lmv.clip(0)].astype(np.float64)
    if masks and rig.masks is not None:
        vert_deltas = vert_deltas * rig.vertex_masks()[:, lmv.clip(0)][..., None]
    detected = (weights > 0).sum(axis=0) >= 2
    neutral, deltas = _fit_linear_model(weights, np.stack(lifted), prior=vert_deltas, detected=detected)
    return LandmarkCalibration(neutral=neutral, deltas=deltas, detected=detected)


def _fit_linear_model(weights: np.ndarray, lifted: np.ndarray, *, prior: np.ndarray, detected: np.ndarray,
                      ridge: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares ``lifted[i] = neutral + sum_k weights[i, k] deltas[k]``, per landmark coordinate.

    Expressions not ``detected`` keep their ``prior`` offsets; a small ridge
    towards the prior keeps rarely seen expressions well posed.
    """
    n, k = weights.shape
    det = np.flatnonzero(detected)
    target = lifted.reshape(n, -1) - np.tensordot(weights[:, ~detected], prior[~detected], axes=(1, 0)).reshape(n, -1)
    a = np.concatenate([np.ones((n, 1)), weights[:, det]], axis=1)
    scale = ridge * max(n, 1)
    reg = np.sqrt(scale) * np.eye(len(det) + 1)[1:]
    a_aug = np.concatenate([a, reg])
    t_aug = np.concatenate([target, np.sqrt(scale) * prior[det].reshape(len(det), -1)])
    out = np.full((len(det) + 1, target.shape[1]), np.nan)
    finite = np.isfinite(target).all(axis=0)
    out[:, finite] = np.linalg.lstsq(a_aug, t_aug[:, finite], rcond=None)[0]
    deltas = prior.copy()
    deltas[det] = out[1:].reshape(len(det), 68, 3)
    return out[0].reshape(68, 3), np.nan_to_num(deltas)
