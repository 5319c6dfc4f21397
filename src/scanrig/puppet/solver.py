"""Retargeting for ``scanrig puppet``: head pose and expression weights from 2D landmarks.

:class:`PoseExpressionSolver` fits the rig's landmark model, moved by the expressions, to a
frame's landmarks (MediaPipe's 478 or dlib's 68, :mod:`scanrig.puppet.tracking`) through a
camera of unknown focal length (:class:`Pose`), alternating Gauss-Newton pose steps with an
exact box-constrained quadratic program for the weights, with a sparsity prior
(:func:`scanrig.puppet.pose.sparse_box_qp`) that is stronger for expressions that others
explain together (:func:`combination_shares`).  :func:`scanrig.puppet.calibrate_landmarks`
renders the rig and tracks its landmarks first, so the solve runs against the rig as the
tracker sees it; :class:`scanrig.puppet.DenseRefiner` then refines each frame by the optical
flow between the rig's render and the frame.  Two corrections follow the person rather than
the rig: :class:`NeutralAdapter` (the landmark model's neutral moves onto the face at rest)
and :class:`RestBaseline` (each expression's level at rest is removed from the output).
:class:`VideoPuppeteer` chains tracking, smoothing, the solve and the corrections: video
frames in, weights out.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from ..core import InputError, rotation_from_vector
from ..rig import Rig
from .calibration import LandmarkCalibration, calibrate_landmarks
from .dense import DenseRefiner
from .pose import FocalEstimate, Pose, pose_jacobian, sparse_box_qp
from .render import face_axes
from .tracking import DLIB68, OneEuroFilter, eye_frame, make_tracker

__all__ = ["LANDMARK_WEIGHTS", "REST_QUANTILE", "REST_SECONDS", "REST_WARMUP", "FrameResult", "PoseExpressionSolver",
           "RestBaseline", "VideoPuppeteer"]


#: dlib's per-landmark confidence (:data:`scanrig.puppet.DLIB68`'s): the jaw contour counts 1/50.
LANDMARK_WEIGHTS = DLIB68.confidence
#: The landmark solve's sparsity prior (``sparsity`` of :class:`PoseExpressionSolver`; the flow
#: refinement has its own, :data:`scanrig.puppet.dense.DENSE_SPARSITY`).  Chosen on the
#: subject-video benchmark's tuning seeds 100, 101, 103 with the landmark solve giving the
#: weights (mean weight error): 0 gave 0.084, 0.05 0.064, 0.1 0.064, 0.2 0.073.
SPARSITY = 0.1
#: How much of the sparsity's shrinkage the landmark solve takes back on the expressions it lets act
#: (:func:`scanrig.puppet.pose.sparse_box_qp`'s ``relax``).  Mean weight error on the
#: subject-video tuning seeds / on the rig's own video (``benchmarks/bench_puppet.py``, photo
#: rig): 0 gave 0.064 / 0.099, 0.5 0.067 / 0.083, 1 0.075 / 0.074 (no sparsity: 0.084 / 0.074).
RELAX = 0.5


#: An expression whose landmark motion is explained this much (1 - relative residual) by a
#: non-negative mix of the others counts as their combination (:func:`combination_shares`),
#: fully so at 1; its L1 pull grows by up to :data:`COMBINATION_PENALTY` between the two.
#: Look-alikes are not combinations: on the benchmark's rigs pucker and puff explain each
#: other up to 0.63 (each the other's best match), every other expression less than 0.45.
COMBINATION_SHARE = 0.75
COMBINATION_PENALTY = 0.5


def combination_shares(deltas: np.ndarray, confidence: np.ndarray | None = None) -> np.ndarray:
    """How much of each expression's landmark motion the others explain together, (K,) in [0, 1].

    ``deltas`` (K, n, 3): each expression's landmark offsets; ``confidence`` (n,): per-landmark
    weights.  For each expression, the non-negative least-squares mix of the others (NNLS)
    that comes closest to its offsets; the share is ``1 - |residual| / |offsets|`` (``surprise``
    made of browsUp + jawOpen: near 1; an expression of its own: near 0).
    """
    from scipy.optimize import nnls

    k = len(deltas)
    out = np.zeros(k)
    if k < 2:
        return out
    w = np.sqrt(np.ones(deltas.shape[1]) if confidence is None else np.asarray(confidence, np.float64))
    flat = (np.asarray(deltas, np.float64) * w[None, :, None]).reshape(k, -1)
    for i in range(k):
        norm = float(np.linalg.norm(flat[i]))
        if norm <= 0:
            continue
        others = np.delete(flat, i, axis=0)
        _, residual = nnls(others.T, flat[i])
        out[i] = max(0.0, 1.0 - residual / norm)
    return out


class PoseExpressionSolver:
    """Head pose and expression weights from 2D landmarks, against the rig's landmark model.

    The landmark model is the ``calibration``'s (any tracker's landmarks, as the tracker sees
    the rig: :func:`scanrig.puppet.calibrate_landmarks`) or, without one, the rig's own 68
    landmark vertices moved by the expressions (dlib's landmarks, taken at face value).

    Parameters
    ----------
    rig : Rig
        Needs :attr:`Rig.landmark_vertices` when no ``calibration`` is given.
    masks : bool
        Use the masked expressions (what the viewer shows).
    smoothing : float
        Pull towards the previous frame's weights, relative to each
        expression's own landmark motion (0 = none).
    damping : float
        Pull towards 0, same scale (keeps look-alike expressions from fighting).
    min_motion : float
        An expression whose largest landmark motion in the face's plane is
        below this fraction of the inter-ocular distance cannot be seen in 2D
        landmarks: it is held at 0 (:attr:`observable`).
    perspective : bool
        Estimate the perspective strength (``Pose.kappa``) along with each frame's pose; with
        :attr:`focal` set, each frame's perspective is ``scale / focal`` instead.
    iterations : int
        Pose / weights alternations per frame.
    landmark_weights : (N,) array, optional
        Per-landmark confidence (default: the scheme's, :attr:`LandmarkScheme.confidence`).
    calibration : LandmarkCalibration, optional
        The landmark model as the tracker sees the rig.
    sparsity : float, optional
        An L1 pull of every weight towards 0, as a weight: an expression must explain more than
        this share of its own full motion before it takes any weight (default
        :data:`SPARSITY`).  A face does a few things at a time; without it every expression
        that can explain a little of the residual (a lighting change, the tracker's
        coupling of the eyes and the mouth) takes a little, and a combination expression
        takes what its parts explain (``surprise`` for browsUp + jawOpen).  The flow
        refinement's solve has its own (:class:`DenseRefiner`'s ``sparsity``).

    Attributes
    ----------
    scheme : LandmarkScheme
        The landmarks :meth:`solve` takes (N per frame).
    valid : (N,) bool
        The landmarks on the rig (the others are ignored).
    combination_pull : (Ko,) float64
        The extra L1 pull of each observable expression that the others explain together
        (:func:`combination_shares`), on top of the sparsity (both solves add it).
    focal : FocalEstimate or None
        The camera's focal length gathered over the frames (:class:`VideoPuppeteer` sets it
        when the flow refinement measures it); None: the perspective is fitted per frame.
    """

    def __init__(self, rig: Rig, *, masks: bool = True, smoothing: float = 0.05, damping: float = 0.01,
                 min_motion: float = 0.02, perspective: bool = True, iterations: int = 3,
                 landmark_weights: np.ndarray | None = None, calibration: LandmarkCalibration | None = None,
                 sparsity: float | None = None):
        self.names = list(rig.names)
        self.calibrated = calibration is not None
        if calibration is None:
            if rig.landmark_vertices is None:
                raise InputError(None, "the rig has no landmark vertices (rig.json 'landmark_vertices'): "
                                 "rebuild it with a scanrig version that records them to puppeteer it from video")
            self.scheme = DLIB68
            idx = np.asarray(rig.landmark_vertices)
            neutral = np.full((68, 3), np.nan)
            neutral[idx >= 0] = rig.neutral[idx[idx >= 0]]
            prior = rig.deltas[:, idx.clip(0)].astype(np.float64)
            if masks and rig.masks is not None:
                prior = prior * rig.vertex_masks()[:, idx.clip(0)][..., None]
            deltas = prior
        else:
            self.scheme = calibration.scheme
            neutral, prior = calibration.neutral, calibration.prior
            # the tracker's view of every landmark, including those that it moves along with the
            # moving ones (its shape prior couples the eyes, the lips and the jaw)
            deltas = np.where(calibration.detected[:, None, None], calibration.deltas, prior)
        confidence = self.scheme.confidence if landmark_weights is None else np.asarray(landmark_weights, np.float64)
        if calibration is not None and calibration.spread is not None and landmark_weights is None:
            # each landmark weighted by how well the linear model holds it (inverse variance, the
            # median landmark's spread as the floor)
            spread = calibration.spread
            ref = float(np.median(spread[np.isfinite(spread) & (confidence > 0)]))
            confidence = confidence / (1.0 + (spread / max(ref, 1e-9)) ** 2) * 2.0
        self.valid = np.isfinite(neutral).all(axis=1) & (confidence > 0)
        if self.valid.sum() < 20:
            raise InputError(None, f"the rig has only {int(self.valid.sum())} of its {self.scheme.count} "
                             "landmarks (too few to solve a head pose and expressions)")
        self.L0 = neutral[self.valid]
        self.L0_model = self.L0.copy()  # the calibrated neutral; L0 = L0_model + the adapted offset
        self.origin = self.L0.mean(axis=0)
        _, right, up, _ = face_axes(rig)
        prior = prior[:, self.valid]
        vertex_in_plane = np.linalg.norm(np.stack([prior @ right, prior @ up], -1), axis=2)  # (K, n)
        er = np.nanmean(neutral[self.scheme.right_eye], 0)
        el = np.nanmean(neutral[self.scheme.left_eye], 0)
        self.iod = float(np.linalg.norm(el - er)) if np.isfinite(er).all() and np.isfinite(el).all() else \
            float(np.linalg.norm(self.L0.max(0) - self.L0.min(0)) / 2.5)
        self.motion = vertex_in_plane.max(axis=1) / self.iod if len(prior) else np.zeros(0)  # (K,)
        self.observable = self.motion >= min_motion
        self.dL = deltas[self.observable][:, self.valid]  # (Ko, n, 3)
        self.c = confidence[self.valid]
        self.smoothing, self.damping, self.iterations = float(smoothing), float(damping), int(iterations)
        self.sparsity = float(SPARSITY if sparsity is None else sparsity)
        self.combination = combination_shares(self.dL, self.c)
        # the L1 pull per observable expression: the sparsity, and more for an expression that
        # others explain together (it takes only what they cannot)
        ramp = np.clip((self.combination - COMBINATION_SHARE) / (1.0 - COMBINATION_SHARE), 0.0, 1.0)
        self.combination_pull = COMBINATION_PENALTY * ramp
        self.l1 = self.sparsity + self.combination_pull
        self.relax = RELAX
        self.perspective = bool(perspective)
        self.focal: FocalEstimate | None = None
        self.pose: Pose | None = None
        self.w_obs = np.zeros(int(self.observable.sum()))
        self.w_prev = self.w_obs.copy()
        self.residual_px = float("nan")

    def reset(self) -> None:
        self.pose = None
        self.w_obs[:] = 0

    def deviation(self, points: np.ndarray) -> np.ndarray | None:
        """The frame's landmarks' offset from the calibrated neutral, (n, 3) rig units, after :meth:`solve`.

        The model's own offset (adapted neutral and expressions) plus the landmark residual
        moved back into the face's plane through the pose (depth is not seen: 0).
        """
        if self.pose is None:
            return None
        x = np.asarray(points, np.float64)[self.valid]
        model = self._shape(self.w_obs)
        r = (x - self.pose.project(model)) / self.pose.scale
        return model - self.L0_model + np.concatenate([r, np.zeros((len(r), 1))], axis=1) @ self.pose.rotation

    def set_neutral_offset(self, offset: np.ndarray) -> None:
        """Solve from now on against the calibrated neutral moved by ``offset`` (n, 3) rig units."""
        self.L0 = self.L0_model + offset

    def _shape(self, w: np.ndarray) -> np.ndarray:
        return self.L0 + np.tensordot(w, self.dL, axes=(0, 0)) if len(w) else self.L0

    def _init_pose(self, X: np.ndarray, x: np.ndarray) -> Pose:
        Xc = X - self.origin
        a = np.concatenate([Xc, np.ones((len(X), 1))], 1)
        sol, *_ = np.linalg.lstsq(a * self.c[:, None], x * self.c[:, None], rcond=None)
        p, t = sol[:3].T, sol[3]
        r1 = p[0] / np.linalg.norm(p[0])
        r2 = p[1] - r1 * (r1 @ p[1])
        r2 /= np.linalg.norm(r2)
        r = np.stack([r1, r2, np.cross(r1, r2)])
        s = 0.5 * (np.linalg.norm(p[0]) + np.linalg.norm(p[1]))
        return Pose(rotation=r, scale=float(s), translation=t.copy(), kappa=0.0, origin=self.origin)

    def _refine_pose(self, pose: Pose, X: np.ndarray, x: np.ndarray, iters: int = 3,
                     kappa_prev: float | None = None) -> Pose:
        cw = np.repeat(self.c, 2)
        free_kappa = self.perspective and self.focal is None
        n = 7 if free_kappa else 6
        for _ in range(iters):
            if self.focal is not None:
                pose = replace(pose, kappa=self.focal.kappa(pose.scale))
            proj, j, _ = pose_jacobian(pose, X, perspective=free_kappa)
            y = (X - pose.origin) @ pose.rotation.T
            res = (x - proj).reshape(-1)
            jj = j.reshape(-1, n)
            h = jj.T @ (jj * cw[:, None])
            reg = np.full(n, 1e-6) * np.diag(h).mean()
            g = jj.T @ (res * cw)
            if free_kappa:
                # kappa: weakly held at its previous value (the camera does not change)
                kp = pose.kappa if kappa_prev is None else kappa_prev
                reg[6] = 1e-3 * h[6, 6] + 1e-12
                g[6] -= reg[6] * (pose.kappa - kp)
            dlt = np.linalg.solve(h + np.diag(reg), g)
            rot = rotation_from_vector(dlt[:3]) @ pose.rotation
            u, _, vt = np.linalg.svd(rot)
            kappa = pose.kappa
            if free_kappa:
                zmax = float(np.abs(y[:, 2]).max()) + 1e-9
                kappa = float(np.clip(kappa + dlt[6], 0.0, 0.4 / zmax))
            pose = Pose(rotation=u @ vt, scale=float(pose.scale * math.exp(float(np.clip(dlt[3], -0.5, 0.5)))),
                        translation=pose.translation + dlt[4:6], kappa=kappa, origin=self.origin)
        if self.focal is not None:
            pose = replace(pose, kappa=self.focal.kappa(pose.scale))
        return pose

    def _solve_weights(self, pose: Pose, X: np.ndarray, x: np.ndarray, w_cur: np.ndarray,
                       w_prev: np.ndarray) -> np.ndarray:
        ko = len(w_prev)
        if ko == 0:
            return w_prev
        proj, _, jx = pose_jacobian(pose, X, perspective=False)
        a = np.einsum("nij,knj->nik", jx, self.dL).reshape(-1, ko) / (pose.scale * self.iod)
        b = (x - proj).reshape(-1) / (pose.scale * self.iod) + a @ w_cur
        cw = np.repeat(self.c, 2)
        h = a.T @ (a * cw[:, None])
        g = a.T @ (b * cw)
        diag = np.maximum(np.diag(h), 1e-4 * max(float(np.diag(h).mean()), 1e-12))
        lam_t, lam_0 = self.smoothing * diag, self.damping * diag
        h = h + np.diag(lam_t + lam_0)
        g = g + lam_t * w_prev
        return sparse_box_qp(h, g, self.l1 * diag, w_cur, relax=self.relax)

    def solve(self, points: np.ndarray, *, weights: bool = True) -> tuple[np.ndarray, Pose]:
        """Weights (K,) in rig order (unobservable ones 0) and the pose, for (N, 2) landmarks (pixels).

        ``weights=False``: the pose alone, the weights kept from the previous frame (the flow
        refinement then moves them: :class:`VideoPuppeteer`).
        """
        x = np.asarray(points, np.float64)[self.valid]
        w_prev = self.w_obs.copy()
        self.w_prev = w_prev
        w = w_prev.copy()
        kappa_prev = None if self.pose is None else self.pose.kappa
        if self.pose is None:
            self.pose = self._init_pose(self._shape(w), x)
        pose = self.pose
        if weights:
            for _ in range(self.iterations):
                X = self._shape(w)
                pose = self._refine_pose(pose, X, x, kappa_prev=kappa_prev)
                w = self._solve_weights(pose, X, x, w, w_prev)
            pose = self._refine_pose(pose, self._shape(w), x, iters=1, kappa_prev=kappa_prev)
        else:  # the shape is fixed: Gauss-Newton steps of the pose alone, from the previous frame's
            pose = self._refine_pose(pose, self._shape(w), x, iters=POSE_ONLY_ITERATIONS, kappa_prev=kappa_prev)
        self.pose, self.w_obs = pose, w
        res = x - pose.project(self._shape(w))
        self.residual_px = float(np.sqrt(np.mean(np.sum(res ** 2, 1))))
        out = np.zeros(len(self.names), np.float32)
        out[self.observable] = w
        return out, pose


#: :class:`RestBaseline`'s defaults: each expression's rest level is the 10th percentile of its
#: weight over the last 20 s, applied from 2 s into the stream and in full from 4 s.  Chosen on
#: the subject-video benchmark's tuning seeds 100, 101, 103 (``benchmarks/bench_puppet_subject.py``,
#: 10 s videos; mean weight error 0.143 without; with no warm-up 0.101 / 0.091 / 0.079 at the
#: 5th / 10th / 20th percentile; the 10th with a 1 / 2 / 3 s warm-up 0.101 / 0.108 / 0.117).  The
#: 10th, not the best (20th), so that an expression held for up to 90 % of the window is not taken
#: for the rest state; the warm-up because a percentile of the first second or two is no estimate
#: of anything (a take may start mid-expression).
REST_QUANTILE = 10.0
REST_SECONDS = 20.0
REST_WARMUP = 2.0


class RestBaseline:
    """Each expression's rest level in a stream of solved weights, subtracted from it.

    The rig and the person in the video never match exactly: glasses, a beard, the rig's lids
    that close less than the person's, the landmark detector's bias on a face it has not seen.
    The solve then explains the difference with some expression, which fires on every frame
    (on the subject-video benchmark, blink at 0.95 through a whole video with the eyes open).
    A person's face is at rest much of the time, so a low percentile of an expression's weight
    over a sliding window is that expression's false level at rest; it is subtracted (not
    rescaled: the rest of the range keeps its size) and the result clipped to [0, 1].  Causal:
    frame ``t`` only sees frames up to ``t``.  Nothing is subtracted in the first ``warmup``
    seconds of the stream, then a share growing to all of it by ``2 * warmup``.

    Parameters
    ----------
    count : int
        Expressions (K).
    quantile : float
        Percentile (0-100) of the window taken as the rest level.
    seconds : float
        Length of the window, in the stream's time.
    warmup : float
        Seconds of stream before any of the rest level is subtracted.

    Attributes
    ----------
    level : (K,) float64
        The rest level last subtracted (after the warm-up's share).
    """

    def __init__(self, count: int, *, quantile: float = REST_QUANTILE, seconds: float = REST_SECONDS,
                 warmup: float = REST_WARMUP):
        self.count, self.quantile = int(count), float(quantile)
        self.seconds, self.warmup = float(seconds), float(warmup)
        self._times: deque[float] = deque()
        self._weights: deque[np.ndarray] = deque()
        self._start: float | None = None
        self.level = np.zeros(self.count)

    def reset(self) -> None:
        self._times.clear()
        self._weights.clear()
        self._start = None
        self.level = np.zeros(self.count)

    def __call__(self, weights: np.ndarray, t: float) -> np.ndarray:
        """The (K,) ``weights`` of time ``t`` (s) less each expression's rest level, in [0, 1]."""
        w = np.asarray(weights, np.float64)
        if self._start is None:
            self._start = float(t)
        self._times.append(float(t))
        self._weights.append(w.copy())
        while self._times and self._times[0] < t - self.seconds:
            self._times.popleft()
            self._weights.popleft()
        span = float(t) - self._start
        share = 1.0 if self.warmup <= 0 else float(np.clip((span - self.warmup) / self.warmup, 0.0, 1.0))
        self.level = share * np.percentile(np.stack(self._weights), self.quantile, axis=0)
        return np.clip(w - self.level, 0.0, 1.0).astype(np.float32)


#: :class:`NeutralAdapter`'s defaults (tuned on the subject-video benchmark's tuning seeds).
ADAPT_QUANTILE = 15.0
ADAPT_SECONDS = 20.0
ADAPT_WARMUP = 1.0


class NeutralAdapter:
    """The person's face at rest, as the tracker sees it, learned from the video: the landmark
    model's neutral follows it.

    A rig calibrated on its own renders meets a face under other light, behind a real camera,
    with a tracker that places the lips and lids a little differently on it: the person's rest
    face reads as some expression (on the subject-video benchmark, jawOpen near 0.3 with the
    mouth closed) or below some (brows lower than the rig's: browsUp can then never fire).
    The weights' :class:`RestBaseline` can remove the first (weights are clipped at 0) but not
    the second.  Here the correction is in landmark space: the frames whose solved expression
    activity (each weight times its expression's landmark motion) is in the lowest
    ``quantile`` percent of the last ``seconds`` are taken as the face at rest, and the model's
    neutral is moved onto their mean deviation (:meth:`PoseExpressionSolver.deviation`).  Causal;
    nothing moves in the first ``warmup`` seconds, then a share growing to all by ``2 * warmup``.
    """

    def __init__(self, solver: "PoseExpressionSolver", *, quantile: float = ADAPT_QUANTILE,
                 seconds: float = ADAPT_SECONDS, warmup: float = ADAPT_WARMUP):
        self.solver = solver
        self.quantile, self.seconds, self.warmup = float(quantile), float(seconds), float(warmup)
        self._times: deque[float] = deque()
        self._activity: deque[float] = deque()
        self._deviation: deque[np.ndarray] = deque()
        self._start: float | None = None
        self.offset = np.zeros_like(solver.L0)

    def __call__(self, points: np.ndarray, t: float) -> None:
        """Record the frame just solved (its landmarks ``points``, time ``t`` s) and move the neutral."""
        s = self.solver
        dev = s.deviation(points)
        if dev is None:
            return
        if self._start is None:
            self._start = float(t)
        self._times.append(float(t))
        self._activity.append(float(s.w_obs @ s.motion[s.observable]))
        self._deviation.append(dev)
        while self._times and self._times[0] < t - self.seconds:
            self._times.popleft()
            self._activity.popleft()
            self._deviation.popleft()
        share = 1.0 if self.warmup <= 0 else float(np.clip((t - self._start - self.warmup) / self.warmup, 0.0, 1.0))
        if share <= 0:
            return
        act = np.asarray(self._activity)
        calm = act <= np.percentile(act, self.quantile)
        devs = np.stack([d for d, c in zip(self._deviation, calm) if c])
        self.offset = share * devs.mean(axis=0)
        s.set_neutral_offset(self.offset)

    def reset(self) -> None:
        self._times.clear()
        self._activity.clear()
        self._deviation.clear()
        self._start = None


@dataclass
class FrameResult:
    """One video frame's puppeteering result."""

    index: int
    time: float
    weights: np.ndarray | None  # (K,), None when no face was found
    landmarks: np.ndarray | None
    pose: Pose | None
    detected: bool
    seconds: float  # processing time of the frame (landmarks + solve)


#: Pose / weight alternations of the landmark solve per video frame (the solver's default is 3
#: for landmarks alone): the flow refinement's Gauss-Newton step follows it.  On the
#: subject-video benchmark's tuning seeds 100, 101, 103, weight MAE 0.060 / 0.039 / 0.073 with 2,
#: 0.061 / 0.041 / 0.074 with 3; a 300-frame run of the photo rig's take 4 % shorter (median of
#: three, whole process).
VIDEO_ITERATIONS = 2
#: Gauss-Newton steps of :meth:`PoseExpressionSolver.solve` with ``weights=False`` (the pose
#: alone, from the previous frame's; the flow refinement then moves the pose again).  On the
#: subject-video benchmark's tuning seeds 100-105, weight MAE over the moving columns 0.036 with 2
#: and with 7 (before: two pose / weight alternations of 3 steps, then 1), 0.037 with 3; 9-10 %
#: more frames per second with 2.
POSE_ONLY_ITERATIONS = 2


class VideoPuppeteer:
    """Frames in, weights out: a landmark tracker, One-Euro smoothing, :class:`PoseExpressionSolver`,
    :class:`DenseRefiner`.

    ``tracker``: ``"auto"`` (MediaPipe's Face Mesh when it imports, else dlib), ``"mediapipe"``
    or ``"dlib"`` (:func:`scanrig.puppet.make_tracker`).  Without ``calibrate`` the solver takes
    the landmarks at face value against the rig's landmark vertices, which are dlib's: the
    tracker is then dlib.  A frame without a face repeats the previous weights (or zeros before
    any).  With ``rest_baseline`` (the default) the weights given out have each expression's rest
    level removed (:class:`RestBaseline`); :attr:`solver` keeps the weights as solved.  With the
    flow refinement, the camera's focal length is gathered over the frames (``solver.focal``, a
    :class:`scanrig.puppet.FocalEstimate` started at a webcam's 60 degrees on the first frame;
    a face lost and found again keeps it: the camera has not changed).
    ``calibration_cache``: a folder where the landmark calibration is kept for the next start
    (:func:`scanrig.puppet.calibrate_landmarks`).
    """

    def __init__(self, rig: Rig, *, masks: bool = True, smoothing: float = 0.05, min_cutoff: float = 2.0,
                 beta: float = 1.0, refine_scale: int = 2, calibrate: bool = True, dense: bool = True,
                 rest_baseline: bool = True, tracker: str = "auto", adapt_neutral: bool = True,
                 progress: Callable[[int, int], None] | None = None, calibration_cache: str | Path | None = None):
        if not calibrate:
            tracker = "dlib"
        self.tracker = make_tracker(tracker)
        if hasattr(self.tracker, "refine_scale"):
            self.tracker.refine_scale = max(1, int(refine_scale))
        self.calibration = calibrate_landmarks(rig, tracker=tracker, masks=masks, progress=progress,
                                               cache_dir=calibration_cache) if calibrate else None
        self.solver = PoseExpressionSolver(rig, masks=masks, smoothing=smoothing, calibration=self.calibration,
                                           iterations=VIDEO_ITERATIONS)
        self.scheme = self.solver.scheme
        self.dense = DenseRefiner(rig, self.solver, masks=masks) if dense else None
        self.filter = OneEuroFilter(min_cutoff=min_cutoff, beta=beta)
        self.rest = RestBaseline(len(rig.names)) if rest_baseline else None
        self.adapter = NeutralAdapter(self.solver, quantile=ADAPT_QUANTILE, seconds=ADAPT_SECONDS,
                                       warmup=ADAPT_WARMUP) if adapt_neutral else None
        self.last = np.zeros(len(rig.names), np.float32)
        self.lost = 0

    @property
    def tracks_ahead(self) -> bool:
        """Whether :meth:`track` needs nothing from the previous frame's solve (MediaPipe's tracker
        follows the face itself; dlib's is anchored on the solved pose), so that a source may
        run it for the next frame while this one is solved."""
        return not self.tracker.uses_anchor

    def track(self, image: np.ndarray) -> tuple[np.ndarray | None, bool]:
        """The tracker alone on one frame: (landmarks or None, detected afresh).  Only for a
        tracker that :attr:`tracks_ahead`; called in frame order, from one thread at a time."""
        if not self.tracks_ahead:
            raise RuntimeError("this tracker is anchored on the previous frame's solve: use process()")
        return self.tracker(image, None)

    def process(self, image: np.ndarray, index: int, t: float, *,
                tracked: tuple[np.ndarray | None, bool] | None = None) -> FrameResult:
        """Weights of one frame ((H, W, 3) RGB or (H, W) grey uint8) at time ``t`` (s).

        ``tracked``: the frame's :meth:`track` result when a source ran it ahead (see
        :attr:`tracks_ahead`); None: the tracker runs here.
        """
        t0 = time.perf_counter()
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        if tracked is not None:
            pts, detected = tracked
        else:
            anchor = None
            if self.tracker.uses_anchor and self.solver.pose is not None:
                anchor = np.full((self.scheme.count, 2), np.nan)
                anchor[self.solver.valid] = self.solver.pose.project(self.solver.L0)
                eyes = np.concatenate([self.scheme.right_eye, self.scheme.left_eye])
                if not np.isfinite(anchor[eyes]).all():
                    anchor = None
            pts, detected = self.tracker(image, anchor)
        if pts is None:
            self.lost += 1
            self.filter.reset()
            self.solver.reset()
            return FrameResult(index, t, None, None, None, detected, time.perf_counter() - t0)
        if self.dense is not None and self.solver.focal is None:
            # the flow measures the camera's focal length over the frames (FocalEstimate)
            self.solver.focal = FocalEstimate.from_field_of_view(gray.shape[1])
        c, iod = eye_frame(pts, self.scheme)
        # smooth the face's shape (landmarks relative to the eyes), not the head's motion: no lag on head moves
        smooth = self.filter((pts - c) / iod, t) * iod + c
        # with the flow refinement, the landmarks give the pose and the flow the weights: the
        # landmark solve's weights carry the tracker's bias on a face that is not the rig's
        w, pose = self.solver.solve(smooth, weights=self.dense is None)
        if self.dense is not None:
            if self.dense.refine(gray, smooth):
                pose = self.solver.pose
            else:  # nothing to measure the flow on (the face at the frame's edge): landmarks only
                w, pose = self.solver.solve(smooth)
            w = np.zeros(len(w), np.float32)
            w[self.solver.observable] = self.solver.w_obs
        if self.adapter is not None:
            self.adapter(smooth, t)
        if self.rest is not None:
            w = self.rest(w, t)
        self.last = w
        return FrameResult(index, t, w, smooth, pose, detected, time.perf_counter() - t0)

    def close(self) -> None:
        """Free the tracker's model (MediaPipe's graph)."""
        self.tracker.close()
