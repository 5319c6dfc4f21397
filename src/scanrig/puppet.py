"""``scanrig puppet``: drive a rig in real time from video, a webcam, or streamed weights.

From video (method paper, section 6: real-time facial performance capture)
-------------------------------------------------------------------------
Per frame: 68 landmarks (:class:`LandmarkTracker`: dlib's HOG face detector
only when tracking is lost, otherwise the 68-point predictor on a box placed
from the previous frame's landmarks), a One-Euro filter on the landmarks
(temporal smoothing without lag on fast motion), then head pose and expression
weights by bounded least squares against the rig's own landmark vertices
(:class:`PoseExpressionSolver`):

    x_i = s * (R (L0_i + sum_k w_k dL_k,i))[:2] + t,   0 <= w_k <= 1

with a weak-perspective camera (scale ``s``, rotation ``R``, image translation
``t``), ``L0`` the neutral's landmark vertices and ``dL_k`` each expression's
(masked) offsets there.  Pose (Gauss-Newton from the previous frame) and
weights (a box-constrained quadratic program, solved exactly by an active set,
with a pull towards the previous frame's weights) alternate a few times per
frame.  Expressions that barely move any landmark cannot be seen in 2D
landmarks and are held at 0 (:attr:`PoseExpressionSolver.observable`).

From weights
------------
A CSV/JSON file of per-frame weights or a live UDP/WebSocket stream
(:mod:`scanrig.weights_io`), mapped to the rig's expressions by name.

Output
------
Weights stream to the viewer over its WebSocket (:mod:`scanrig.viewer`), and
``--record OUT`` writes ``OUT.csv`` and ``OUT.glb`` (the rig, masks baked in,
with a ``weights`` animation).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError, StageError
from .rig import Rig

# -------------------------------------------------------------------------------------------------
# Landmark tracking
# -------------------------------------------------------------------------------------------------


class LandmarkTracker:
    """68 landmarks per video frame, running full face detection only when tracking is lost.

    Parameters
    ----------
    refine_scale : int
        The predictor runs on the face crop upscaled this much (dlib returns
        integer pixels; 2 gives half-pixel landmarks).
    min_plausibility : float
        Below this :func:`scanrig.landmarks.shape_plausibility` the track is
        considered lost and the face detected afresh.
    """

    def __init__(self, *, refine_scale: int = 2, min_plausibility: float = 0.6):
        self.refine_scale = max(1, int(refine_scale))
        self.min_plausibility = float(min_plausibility)
        self.previous: np.ndarray | None = None
        self._box_rel: tuple[float, float, float] | None = None  # (dx, dy, size) in inter-ocular units
        self.detections = 0
        self.frames = 0
        self._models = None

    def _load(self):
        if self._models is None:
            import dlib

            from .landmarks import predictor_model_path

            self._models = (dlib.get_frontal_face_detector(), dlib.shape_predictor(str(predictor_model_path())))
        return self._models

    @staticmethod
    def _eye_frame(pts: np.ndarray):
        c = 0.5 * (pts[36:42].mean(0) + pts[42:48].mean(0))
        iod = float(np.linalg.norm(pts[42:48].mean(0) - pts[36:42].mean(0)))
        return c, max(iod, 1.0)

    def _predict(self, gray: np.ndarray, box: tuple[float, float, float, float]) -> np.ndarray:
        import cv2
        import dlib

        _, predictor = self._load()
        h, w = gray.shape
        l, t, r, b = box
        m = 0.25 * (r - l)
        x0, y0 = max(int(l - m), 0), max(int(t - m), 0)
        x1, y1 = min(int(math.ceil(r + m)) + 1, w), min(int(math.ceil(b + m)) + 1, h)
        if x1 - x0 < 16 or y1 - y0 < 16:
            raise ValueError("face box outside the image")
        crop = gray[y0:y1, x0:x1]
        s = self.refine_scale
        if s > 1:
            crop = cv2.resize(crop, ((x1 - x0) * s, (y1 - y0) * s), interpolation=cv2.INTER_LINEAR)
        rect = dlib.rectangle(int(round((l - x0) * s)), int(round((t - y0) * s)),
                              int(round((r - x0) * s + s - 1)), int(round((b - y0) * s + s - 1)))
        shape = predictor(np.ascontiguousarray(crop), rect)
        pts = np.array([[p.x, p.y] for p in shape.parts()], np.float64)
        return (pts + 0.5) / s - 0.5 + [x0, y0]

    def _detect(self, gray: np.ndarray) -> np.ndarray | None:
        from .landmarks import shape_plausibility

        detector, _ = self._load()
        self.detections += 1
        for upsample in (0, 1):
            rects, scores, _ = detector.run(gray, upsample, 0.0)
            best = None
            for rect, score in zip(rects, scores):
                box = (rect.left(), rect.top(), rect.right(), rect.bottom())
                try:
                    pts = self._predict(gray, box)
                except ValueError:
                    continue
                area = (box[2] - box[0]) * (box[3] - box[1])
                rank = (shape_plausibility(pts) >= 0.8, area * (1 + min(max(score, 0), 3)))
                if best is None or rank > best[0]:
                    best = (rank, pts, box)
            if best is not None:
                _, pts, box = best
                c, iod = self._eye_frame(pts)
                size = 0.5 * ((box[2] - box[0]) + (box[3] - box[1]))
                self._box_rel = ((0.5 * (box[0] + box[2]) - c[0]) / iod, (0.5 * (box[1] + box[3]) - c[1]) / iod,
                                 size / iod)
                return pts
        return None

    def __call__(self, image: np.ndarray, anchor: np.ndarray | None = None) -> tuple[np.ndarray | None, bool]:
        """Landmarks of the face in ``image`` (RGB or grey uint8).

        ``anchor`` (68, 2), optional: where the *neutral* face's landmarks are
        expected (the previous frame's head pose applied to the rig's neutral).
        The predictor's box is placed from it rather than from the previous
        frame's landmarks, so the box does not follow the expression (dlib's
        result depends on the box: a box that follows a blink biases the eyes).

        Returns
        -------
        (68, 2) float64 or None, bool
            Pixel coordinates (or None: no face), and whether the face
            detector ran on this frame.
        """
        import cv2

        from .landmarks import shape_plausibility

        self.frames += 1
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        gray = np.ascontiguousarray(gray)
        if self.previous is not None and self._box_rel is not None:
            c, iod = self._eye_frame(self.previous if anchor is None else anchor)
            dx, dy, size = self._box_rel
            cx, cy = c[0] + dx * iod, c[1] + dy * iod
            box = (cx - 0.5 * size * iod, cy - 0.5 * size * iod, cx + 0.5 * size * iod, cy + 0.5 * size * iod)
            try:
                pts = self._predict(gray, box)
                c2, iod2 = self._eye_frame(pts)
                if shape_plausibility(pts) >= self.min_plausibility and 0.7 < iod2 / iod < 1.4 \
                        and np.linalg.norm(c2 - c) < 0.5 * iod:
                    self.previous = pts
                    return pts, False
            except ValueError:
                pass
        pts = self._detect(gray)
        self.previous = pts
        return pts, True

    def reset(self) -> None:
        self.previous = None


class OneEuroFilter:
    """The One-Euro filter (Casiez et al. 2012) on arrays: little jitter at rest, little lag in motion.

    ``min_cutoff`` (Hz) sets the smoothing at rest, ``beta`` how fast the cut-off
    rises with speed (speed in the array's units per second, here inter-ocular
    distances per second).
    """

    def __init__(self, *, min_cutoff: float = 1.5, beta: float = 0.3, d_cutoff: float = 1.0):
        self.min_cutoff, self.beta, self.d_cutoff = float(min_cutoff), float(beta), float(d_cutoff)
        self.x = self.dx = None
        self.t: float | None = None

    @staticmethod
    def _alpha(cutoff, dt):
        tau = 1.0 / (2 * math.pi * cutoff)
        return 1.0 / (1.0 + tau / dt)

    def __call__(self, x: np.ndarray, t: float) -> np.ndarray:
        x = np.asarray(x, np.float64)
        if self.x is None or self.t is None or t <= self.t:
            self.x, self.dx, self.t = x.copy(), np.zeros_like(x), t
            return x
        dt = t - self.t
        dx = (x - self.x) / dt
        a_d = self._alpha(self.d_cutoff, dt)
        self.dx = a_d * dx + (1 - a_d) * self.dx
        cutoff = self.min_cutoff + self.beta * np.abs(self.dx)
        a = 1.0 / (1.0 + 1.0 / (2 * math.pi * cutoff * dt))
        self.x = a * x + (1 - a) * self.x
        self.t = t
        return self.x.copy()

    def reset(self) -> None:
        self.x = self.dx = self.t = None


# -------------------------------------------------------------------------------------------------
# Pose and expression solve
# -------------------------------------------------------------------------------------------------

def _rodrigues(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * kx @ kx


def box_qp(h: np.ndarray, g: np.ndarray, x0: np.ndarray | None = None, *, max_iter: int = 50) -> np.ndarray:
    """``argmin 1/2 x'Hx - g'x`` subject to ``0 <= x <= 1`` (H symmetric positive definite).

    A primal active-set method: solve on the free variables, clamp the ones
    that leave the box, release the clamped ones whose gradient points inside;
    exact in a few iterations for the few dozen variables of a rig.
    """
    n = len(g)
    lo = np.zeros(n, bool)
    hi = np.zeros(n, bool)
    if x0 is not None:
        lo, hi = x0 <= 0.0, x0 >= 1.0
    x = np.zeros(n)
    for _ in range(max_iter):
        free = ~(lo | hi)
        x = np.where(hi, 1.0, 0.0)
        if free.any():
            rhs = g[free] - h[np.ix_(free, hi)].sum(axis=1)
            try:
                x[free] = np.linalg.solve(h[np.ix_(free, free)], rhs)
            except np.linalg.LinAlgError:
                x[free] = np.linalg.lstsq(h[np.ix_(free, free)], rhs, rcond=None)[0]
        below, above = free & (x < 0), free & (x > 1)
        if below.any() or above.any():
            # clamp the worst violator only and re-solve (keeps the method monotone)
            viol = np.where(below, -x, 0) + np.where(above, x - 1, 0)
            j = int(np.argmax(viol))
            (lo if below[j] else hi)[j] = True
            continue
        grad = h @ x - g
        rel_lo = lo & (grad < -1e-12)
        rel_hi = hi & (grad > 1e-12)
        if not (rel_lo.any() or rel_hi.any()):
            return x
        j = int(np.argmax(np.where(rel_lo, -grad, 0) + np.where(rel_hi, grad, 0)))
        lo[j] = hi[j] = False
    return np.clip(x, 0.0, 1.0)


@dataclass
class Pose:
    """Head pose seen through a camera of unknown focal length.

    Image point of a rig point ``X``: ``y = rotation @ (X - origin)``, then
    ``scale * y[:2] / (1 + kappa * y[2]) + translation``.  ``rotation`` maps rig
    coordinates to camera axes (x right, y down, z away from the camera);
    ``kappa`` is one over the camera distance (0: weak perspective).
    """

    rotation: np.ndarray
    scale: float
    translation: np.ndarray
    kappa: float = 0.0
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def project(self, points: np.ndarray) -> np.ndarray:
        y = (np.asarray(points, np.float64) - self.origin) @ self.rotation.T
        return self.scale * y[:, :2] / (1.0 + self.kappa * y[:, 2:3]) + self.translation

    def angles_deg(self) -> tuple[float, float, float]:
        """(yaw, pitch, roll) of the head relative to facing the camera, degrees (approximate)."""
        r = self.rotation @ np.diag([1.0, -1.0, -1.0])
        yaw = math.degrees(math.asin(max(-1.0, min(1.0, -r[2, 0]))))
        pitch = math.degrees(math.atan2(r[2, 1], r[2, 2]))
        roll = math.degrees(math.atan2(r[1, 0], r[0, 0]))
        return yaw, pitch, roll


#: Per-landmark confidence: the jaw contour (a silhouette, slides over the face) counts half.
LANDMARK_WEIGHTS = np.ones(68)
LANDMARK_WEIGHTS[0:17] = 0.5
LANDMARK_WEIGHTS[6:11] = 1.0


@dataclass
class LandmarkCalibration:
    """The rig's landmarks as the landmark detector sees them (see :func:`calibrate_landmarks`).

    ``neutral`` (68, 3) and ``deltas`` (K, 68, 3) replace the landmark vertices'
    positions and offsets in the solve; ``detected`` (K,) says which
    expressions' renders were detected (the others keep their vertex offsets).
    """

    neutral: np.ndarray
    deltas: np.ndarray
    detected: np.ndarray


def calibrate_landmarks(rig: Rig, *, masks: bool = True, face_width: float = 0.35,
                        size: tuple[int, int] = (640, 480)) -> LandmarkCalibration:
    """Render the rig frontally (neutral, then each expression at weight 1) and detect its landmarks.

    A 2D landmark detector does not see a face's landmarks exactly where the
    rig's landmark vertices are: the jaw contour is a silhouette, lips and lids
    are found where the image edges are, and its shape prior shrinks unusual
    motion.  Solving against the rig *as the detector sees it* removes those
    biases: each detected landmark is moved back into 3D in the face's plane
    (keeping its vertex's depth), giving calibrated neutral positions and
    per-expression offsets.  Needs the rig's textures; costs one render and
    one landmark detection per expression.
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
    tracker = LandmarkTracker()

    anchor: list = [None]

    def seen(weights) -> np.ndarray | None:
        img = render_rig(rig, weights, size=size, face_width=face_width, distance_iod=1e4, masks=masks)
        pts, _ = tracker(img, anchor[0])
        if anchor[0] is None:
            anchor[0] = pts
        if pts is None:
            return None
        verts = np.full((68, 3), np.nan)
        verts[ok] = rig.evaluate(weights, masks=masks)[lmv[ok]]
        cam = (verts - centre) @ base.T
        proj = f_eff * cam[:, :2] + [0.5 * w_img - 0.5, 0.5 * h_img - 0.5]
        off = (pts - proj) / f_eff
        return verts + off[:, :1] * right - off[:, 1:2] * up

    k = len(rig.names)
    neutral = seen(np.zeros(k))
    if neutral is None:
        raise StageError(None, "landmark calibration: no face found in a frontal render of the rig's neutral")
    deltas = np.zeros((k, 68, 3))
    detected = np.zeros(k, bool)
    vert_deltas = rig.deltas[:, lmv.clip(0)].astype(np.float64)
    if masks and rig.masks is not None:
        vert_deltas = vert_deltas * rig.vertex_masks()[:, lmv.clip(0)][..., None]
    for i in range(k):
        w = np.zeros(k)
        w[i] = 1.0
        pts = seen(w)  # tracked from the neutral's box, as in a video: no detector-box jitter
        if pts is None:
            deltas[i] = vert_deltas[i]
        else:
            deltas[i] = pts - neutral
            detected[i] = True
    return LandmarkCalibration(neutral=neutral, deltas=deltas, detected=detected)


class PoseExpressionSolver:
    """Head pose and expression weights from 2D landmarks, against the rig's landmark vertices.

    Parameters
    ----------
    rig : Rig
        Needs :attr:`Rig.landmark_vertices`.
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
        Estimate the perspective strength (``Pose.kappa``) along with the pose.
    iterations : int
        Pose / weights alternations per frame.
    """

    def __init__(self, rig: Rig, *, masks: bool = True, smoothing: float = 0.05, damping: float = 0.01,
                 min_motion: float = 0.02, perspective: bool = True, iterations: int = 3,
                 landmark_weights: np.ndarray | None = None, calibration: LandmarkCalibration | None = None):
        if rig.landmark_vertices is None:
            raise InputError(None, "the rig has no landmark vertices (rig.json 'landmark_vertices'): "
                             "rebuild it with a scanrig version that records them to puppeteer it from video")
        idx = np.asarray(rig.landmark_vertices)
        self.valid = idx >= 0
        if self.valid.sum() < 20:
            raise InputError(None, f"the rig knows only {int(self.valid.sum())} of its 68 landmark vertices")
        self.names = list(rig.names)
        sel = idx[self.valid]
        L0 = rig.neutral[sel].astype(np.float64)
        self.origin = L0.mean(axis=0)
        self.L0 = L0
        deltas = rig.deltas[:, sel].astype(np.float64)
        if masks and rig.masks is not None:
            deltas = deltas * rig.vertex_masks()[:, sel][..., None]
        _, right, up, _ = face_axes(rig)
        vertex_in_plane = np.linalg.norm(np.stack([deltas @ right, deltas @ up], -1), axis=2)  # (K, n)
        self.calibrated = calibration is not None
        if calibration is not None:
            L0 = calibration.neutral[self.valid]
            self.origin = L0.mean(axis=0)
            self.L0 = L0
            # the detector's view of every landmark, including those that it moves along with the
            # moving ones (its shape prior couples the eyes, the lips and the jaw)
            deltas = np.where(calibration.detected[:, None, None], calibration.deltas[:, self.valid], deltas)
        lm_all = np.full((68, 3), np.nan)
        lm_all[self.valid] = L0
        er, el = np.nanmean(lm_all[36:42], 0), np.nanmean(lm_all[42:48], 0)
        self.iod = float(np.linalg.norm(el - er)) if np.isfinite(er).all() and np.isfinite(el).all() else \
            float(np.linalg.norm(L0.max(0) - L0.min(0)) / 2.5)
        self.motion = vertex_in_plane.max(axis=1) / self.iod  # (K,) largest in-plane landmark motion
        self.observable = self.motion >= min_motion
        self.dL = deltas[self.observable]  # (Ko, n, 3)
        self.c = (landmark_weights if landmark_weights is not None else LANDMARK_WEIGHTS)[self.valid]
        self.smoothing, self.damping, self.iterations = float(smoothing), float(damping), int(iterations)
        self.perspective = bool(perspective)
        self.pose: Pose | None = None
        self.w_obs = np.zeros(int(self.observable.sum()))
        self.residual_px = float("nan")

    def reset(self) -> None:
        self.pose = None
        self.w_obs[:] = 0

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

    def _jacobians(self, pose: Pose, X: np.ndarray):
        """Projections (n, 2), d proj / d y (n, 2, 3) and y (n, 3)."""
        y = (X - self.origin) @ pose.rotation.T
        d = 1.0 + pose.kappa * y[:, 2]
        s = pose.scale
        proj = s * y[:, :2] / d[:, None] + pose.translation
        dpdy = np.zeros((len(X), 2, 3))
        dpdy[:, 0, 0] = dpdy[:, 1, 1] = s / d
        dpdy[:, 0, 2] = -s * pose.kappa * y[:, 0] / d ** 2
        dpdy[:, 1, 2] = -s * pose.kappa * y[:, 1] / d ** 2
        return proj, dpdy, y, d

    def _refine_pose(self, pose: Pose, X: np.ndarray, x: np.ndarray, iters: int = 3,
                     kappa_prev: float | None = None) -> Pose:
        cw = np.repeat(self.c, 2)
        n = 7 if self.perspective else 6
        for _ in range(iters):
            proj, dpdy, y, d = self._jacobians(pose, X)
            res = (x - proj).reshape(-1)
            dydw = np.zeros((len(X), 3, 3))
            dydw[:, 0, 1], dydw[:, 0, 2] = y[:, 2], -y[:, 1]
            dydw[:, 1, 0], dydw[:, 1, 2] = -y[:, 2], y[:, 0]
            dydw[:, 2, 0], dydw[:, 2, 1] = y[:, 1], -y[:, 0]
            j = np.zeros((len(X), 2, n))
            j[:, :, :3] = dpdy @ dydw
            j[:, :, 3] = pose.scale * y[:, :2] / d[:, None]
            j[:, 0, 4] = 1.0
            j[:, 1, 5] = 1.0
            if self.perspective:
                j[:, :, 6] = -pose.scale * y[:, :2] * (y[:, 2] / d ** 2)[:, None]
            jj = j.reshape(-1, n)
            h = jj.T @ (jj * cw[:, None])
            reg = np.full(n, 1e-6) * np.diag(h).mean()
            g = jj.T @ (res * cw)
            if self.perspective:
                # kappa: weakly held at its previous value (the camera does not change)
                kp = pose.kappa if kappa_prev is None else kappa_prev
                reg[6] = 1e-3 * h[6, 6] + 1e-12
                g[6] -= reg[6] * (pose.kappa - kp)
            dlt = np.linalg.solve(h + np.diag(reg), g)
            rot = _rodrigues(dlt[:3]) @ pose.rotation
            u, _, vt = np.linalg.svd(rot)
            kappa = pose.kappa
            if self.perspective:
                zmax = float(np.abs(y[:, 2]).max()) + 1e-9
                kappa = float(np.clip(kappa + dlt[6], 0.0, 0.4 / zmax))
            pose = Pose(rotation=u @ vt, scale=float(pose.scale * math.exp(float(np.clip(dlt[3], -0.5, 0.5)))),
                        translation=pose.translation + dlt[4:6], kappa=kappa, origin=self.origin)
        return pose

    def _solve_weights(self, pose: Pose, X: np.ndarray, x: np.ndarray, w_cur: np.ndarray,
                       w_prev: np.ndarray) -> np.ndarray:
        ko = len(w_prev)
        if ko == 0:
            return w_prev
        proj, dpdy, _, _ = self._jacobians(pose, X)
        jx = dpdy @ pose.rotation  # (n, 2, 3): d proj / d X
        a = np.einsum("nij,knj->nik", jx, self.dL).reshape(-1, ko) / (pose.scale * self.iod)
        b = (x - proj).reshape(-1) / (pose.scale * self.iod) + a @ w_cur
        cw = np.repeat(self.c, 2)
        h = a.T @ (a * cw[:, None])
        g = a.T @ (b * cw)
        diag = np.maximum(np.diag(h), 1e-4 * max(float(np.diag(h).mean()), 1e-12))
        lam_t, lam_0 = self.smoothing * diag, self.damping * diag
        h = h + np.diag(lam_t + lam_0)
        g = g + lam_t * w_prev
        return box_qp(h, g, w_cur)

    def solve(self, points: np.ndarray) -> tuple[np.ndarray, Pose]:
        """Weights (K,) in rig order (unobservable ones 0) and the pose, for 68 landmarks (pixels)."""
        x = np.asarray(points, np.float64)[self.valid]
        w_prev = self.w_obs.copy()
        w = w_prev.copy()
        kappa_prev = None if self.pose is None else self.pose.kappa
        if self.pose is None:
            self.pose = self._init_pose(self._shape(w), x)
        pose = self.pose
        for _ in range(self.iterations):
            X = self._shape(w)
            pose = self._refine_pose(pose, X, x, kappa_prev=kappa_prev)
            w = self._solve_weights(pose, X, x, w, w_prev)
        pose = self._refine_pose(pose, self._shape(w), x, iters=1, kappa_prev=kappa_prev)
        self.pose, self.w_obs = pose, w
        res = x - pose.project(self._shape(w))
        self.residual_px = float(np.sqrt(np.mean(np.sum(res ** 2, 1))))
        out = np.zeros(len(self.names), np.float32)
        out[self.observable] = w
        return out, pose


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


class VideoPuppeteer:
    """Frames in, weights out: :class:`LandmarkTracker`, One-Euro smoothing, :class:`PoseExpressionSolver`.

    A frame without a face repeats the previous weights (or zeros before any).
    """

    def __init__(self, rig: Rig, *, masks: bool = True, smoothing: float = 0.05, min_cutoff: float = 2.0,
                 beta: float = 1.0, refine_scale: int = 2, calibrate: bool = True):
        self.tracker = LandmarkTracker(refine_scale=refine_scale)
        self.calibration = calibrate_landmarks(rig, masks=masks) if calibrate else None
        self.solver = PoseExpressionSolver(rig, masks=masks, smoothing=smoothing, calibration=self.calibration)
        self.filter = OneEuroFilter(min_cutoff=min_cutoff, beta=beta)
        self.last = np.zeros(len(rig.names), np.float32)
        self.lost = 0

    def process(self, image: np.ndarray, index: int, t: float) -> FrameResult:
        t0 = time.perf_counter()
        anchor = None
        if self.solver.pose is not None:
            anchor = np.full((68, 2), np.nan)
            anchor[self.solver.valid] = self.solver.pose.project(self.solver.L0)
            if not np.isfinite(anchor[36:48]).all():
                anchor = None
        pts, detected = self.tracker(image, anchor)
        if pts is None:
            self.lost += 1
            self.filter.reset()
            self.solver.reset()
            return FrameResult(index, t, None, None, None, detected, time.perf_counter() - t0)
        c, iod = LandmarkTracker._eye_frame(pts)
        # smooth the face's shape (landmarks relative to the eyes), not the head's motion: no lag on head moves
        smooth = self.filter((pts - c) / iod, t) * iod + c
        w, pose = self.solver.solve(smooth)
        self.last = w
        return FrameResult(index, t, w, smooth, pose, detected, time.perf_counter() - t0)


# -------------------------------------------------------------------------------------------------
# Rendering a rig to images (virtual subject videos for the retargeting benchmark)
# -------------------------------------------------------------------------------------------------

def face_axes(rig: Rig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(centre, right, up, forward) of the rig's face in its own frame (see
    :func:`scanrig.viewer.server.face_view`), in rig units."""
    from .viewer.server import face_view

    v = face_view(rig)
    k = 1000.0 / rig.mm_per_unit
    return (np.asarray(v["target"]) * k, np.asarray(v["right"]), np.asarray(v["up"]), np.asarray(v["forward"]))


def render_rig(rig: Rig, weights, *, size: tuple[int, int] = (640, 480), yaw: float = 0.0, pitch: float = 0.0,
               roll: float = 0.0, shift: tuple[float, float] = (0.0, 0.0), face_width: float = 0.45,
               distance_iod: float = 10.0, background: float = 0.45, masks: bool = True) -> np.ndarray:
    """A perspective render of the rig with ``weights`` and its blended texture, (H, W, 3) uint8 RGB.

    The head turns by ``yaw``/``pitch``/``roll`` degrees from facing the camera
    and moves by ``shift`` pixels; ``face_width`` is the width of the face (2.5
    inter-ocular distances) as a fraction of the image width, ``distance_iod``
    the camera distance in inter-ocular distances (10: about 63 cm).
    """
    from .fileio import to_uint8
    from .raster import interpolate, rasterize
    from .scans import sample_texture, uv_to_pixels

    w_img, h_img = size
    verts = rig.evaluate(weights, masks=masks).astype(np.float64)
    centre, right, up, fwd = face_axes(rig)
    base = np.stack([right, -up, -fwd])  # rig -> camera axes (x right, y down, z into the scene)
    rot = _rodrigues(np.radians([0.0, 0.0, roll])) @ _rodrigues(np.radians([pitch, 0.0, 0.0])) \
        @ _rodrigues(np.radians([0.0, yaw, 0.0]))
    lmv = rig.landmark_vertices
    iod = float(np.linalg.norm(rig.neutral[lmv[42:48]].mean(0) - rig.neutral[lmv[36:42]].mean(0))) \
        if lmv is not None else float(np.linalg.norm(verts.max(0) - verts.min(0)) / 3)
    cam = (verts - centre) @ (rot @ base).T
    dist = distance_iod * iod
    z = cam[:, 2] + dist
    f = face_width * w_img / (2.5 * iod) * dist
    xy = np.stack([f * cam[:, 0] / z + 0.5 * w_img - 0.5 + shift[0], f * cam[:, 1] / z + 0.5 * h_img - 0.5 + shift[1]], 1)
    gb = rasterize(xy, z, rig.faces, width=w_img, height=h_img)
    tex = rig.texture(weights, masks=masks)
    s = tex.shape[0]
    uvp = interpolate(gb, rig.faces, uv_to_pixels(rig.uv, s, s))
    img = sample_texture(tex, uvp)
    img[~gb.mask] = background
    return to_uint8(img)


# -------------------------------------------------------------------------------------------------
# Running it
# -------------------------------------------------------------------------------------------------

@dataclass
class PuppetResult:
    """What a puppeteering run produced."""

    names: list[str]
    times: np.ndarray
    weights: np.ndarray  # (N, K)
    frames: int
    seconds: float  # wall time of the processing loop
    fps: float  # frames processed per second (processing only, excluding any real-time pacing)
    detections: int = 0
    frames_without_face: int = 0
    observable: list[str] = field(default_factory=list)
    outputs: list[Path] = field(default_factory=list)


def _video_frames(cap, fps: float) -> Iterator[tuple[int, float, np.ndarray]]:
    import cv2

    i = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            return
        yield i, i / fps, cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
        i += 1


def run_puppet(rig_dir: str | Path, *, video: str | Path | None = None, camera: int | None = None,
               weights: str | Path | None = None, listen: int | None = None, listen_host: str = "127.0.0.1",
               mapping: str | Path | None = None, record: str | Path | None = None, masks: bool = True,
               viewer=None, realtime: bool | None = None, max_frames: int | None = None,
               duration: float | None = None, fps: float | None = None, calibrate: bool = True,
               on_frame: Callable[[int, float, np.ndarray], None] | None = None,
               stop: Callable[[], bool] | None = None) -> PuppetResult:
    """Drive a rig from one source and stream/record the weights.

    Parameters
    ----------
    rig_dir : path-like
        The rig folder.
    video, camera, weights, listen :
        Exactly one source: a video file, a camera index, a weights file, or a
        local port to listen on (UDP and WebSocket).
    listen_host : str
        Address for ``listen`` (loopback by default).
    mapping : path-like, optional
        Name mapping file for weights sources.
    record : path-like, optional
        ``OUT``: write ``OUT.csv`` and ``OUT.glb``.
    masks : bool
        Solve with (and bake into the recording) the masked expressions.
    viewer : ViewerServer, optional
        Open viewer to stream the weights to.
    realtime : bool, optional
        Pace file sources at their own frame rate (default: when a viewer is given).
    max_frames, duration :
        Stop after this many frames / seconds (live sources: required to end
        without Ctrl-C unless ``stop`` says so).
    fps : float, optional
        Frame rate of weights files without times.
    on_frame : callable, optional
        Called as ``on_frame(index, time, weights)`` per output frame.
    stop : callable, optional
        Polled; return True to end the run.
    """
    from . import weights_io

    sources = [s for s in (video, camera, weights, listen) if s is not None]
    if len(sources) != 1:
        raise InputError(None, "give exactly one of --video, --camera, --weights, --listen")
    rig_dir = Path(rig_dir)
    rig = Rig.load(rig_dir, textures=record is not None or (calibrate and (video is not None or camera is not None)))
    names = list(rig.names)
    recorder = weights_io.Recorder(names) if record is not None else None
    map_table = weights_io.load_mapping(mapping) if mapping is not None else None
    realtime = (viewer is not None) if realtime is None else realtime
    result = PuppetResult(names=names, times=np.zeros(0), weights=np.zeros((0, len(names))), frames=0,
                          seconds=0.0, fps=0.0)
    times, rows = [], []
    busy = 0.0

    def emit(i: int, t: float, w: np.ndarray) -> None:
        times.append(t)
        rows.append(w)
        if recorder is not None:
            recorder.add(t, w)
        if viewer is not None:
            viewer.publish_weights(w, time=t, frame=i)
        if on_frame is not None:
            on_frame(i, t, w)

    def done(i: int, t: float) -> bool:
        return ((max_frames is not None and i >= max_frames) or (duration is not None and t >= duration)
                or (stop is not None and stop()))

    start = time.perf_counter()
    if video is not None or camera is not None:
        import cv2

        if video is not None:
            if not Path(video).is_file():
                raise InputError(video, "video file not found")
            cap = cv2.VideoCapture(str(video))
        else:
            cap = cv2.VideoCapture(int(camera))
        if not cap.isOpened():
            raise InputError(video if video is not None else None,
                             "cannot be opened as a video" if video is not None else f"camera {camera} cannot be opened")
        vfps = cap.get(cv2.CAP_PROP_FPS) or 30.0
        vfps = vfps if 1.0 <= vfps <= 240.0 else 30.0
        puppeteer = VideoPuppeteer(rig, masks=masks, calibrate=calibrate)
        result.observable = [n for n, o in zip(names, puppeteer.solver.observable) if o]
        wall0 = time.perf_counter()
        try:
            for i, t, frame in _video_frames(cap, vfps):
                if done(i, t):
                    break
                t0 = time.perf_counter()
                fr = puppeteer.process(frame, i, t)
                w = fr.weights if fr.weights is not None else puppeteer.last
                busy += time.perf_counter() - t0
                emit(i, t, w)
                if realtime and video is not None:
                    lag = wall0 + t - time.perf_counter()
                    if lag > 0:
                        time.sleep(lag)
        finally:
            cap.release()
        result.detections = puppeteer.tracker.detections
        result.frames_without_face = puppeteer.lost
    elif weights is not None:
        track = weights_io.read_weights(weights, fps=fps)
        nm = weights_io.NameMap(track.names, names, map_table)
        if not (nm.matrix != 0).any():
            raise InputError(weights, f"none of its columns ({', '.join(track.names[:8])}...) names an expression "
                             f"of the rig ({', '.join(names)}); give a --mapping file")
        mapped = nm.apply(track.values)
        wall0 = time.perf_counter()
        for i, (t, w) in enumerate(zip(track.times, mapped)):
            if done(i, float(t)):
                break
            emit(i, float(t), w)
            if realtime:
                lag = wall0 + float(t) - time.perf_counter()
                if lag > 0:
                    time.sleep(lag)
        busy = time.perf_counter() - wall0
    else:
        listener = weights_io.LiveListener(int(listen), host=listen_host)
        print(f"scanrig puppet: listening on {listen_host} UDP {listener.udp_port}, "
              f"WebSocket ws://{listen_host}:{listener.ws_port}/", flush=True)
        cache: dict = {}
        i = 0
        t_first = None
        try:
            while True:
                fr = listener.get(timeout=0.1)
                if fr is None:
                    if done(i, (time.perf_counter() - t_first) if t_first else 0.0):
                        break
                    continue
                t_first = fr.arrival if t_first is None else t_first
                t = fr.arrival - t_first
                if done(i, t):
                    break
                t0 = time.perf_counter()
                if fr.weights is not None:
                    w = weights_io.map_dict(fr.weights, names, map_table, cache)
                else:
                    v = np.zeros(len(names), np.float32)
                    vals = np.asarray(fr.values[:len(names)], np.float32)
                    v[:len(vals)] = vals
                    w = np.clip(v, 0, 1)
                busy += time.perf_counter() - t0
                emit(i, t, w)
                i += 1
        finally:
            listener.close()
    result.seconds = time.perf_counter() - start
    result.frames = len(times)
    result.times = np.asarray(times, np.float64)
    result.weights = np.stack(rows) if rows else np.zeros((0, len(names)), np.float32)
    result.fps = result.frames / busy if busy > 0 else float("inf")
    if recorder is not None:
        if not recorder.rows:
            raise InputError(None, "nothing to record: no frames came in")
        glb = recording_glb(rig_dir, rig, masks=masks)
        result.outputs = list(recorder.write(record, glb))
    return result


def recording_glb(rig_dir: Path, rig: Rig, *, masks: bool = True) -> bytes:
    """The GLB a recording animates: the rig with its masks baked into the targets and textures
    (so any glTF player shows what the viewer showed), or ``rig.glb`` itself for an unmasked rig."""
    from .export import glb_bytes

    if rig.masks is None or not masks:
        return (Path(rig_dir) / "rig.glb").read_bytes()
    return glb_bytes(rig.baked(masks=True))


# -------------------------------------------------------------------------------------------------
# CLI
# -------------------------------------------------------------------------------------------------

def puppet(rig_dir: Path, *, video: Path | None = None, camera: int | None = None, weights: Path | None = None,
           listen: int | None = None, listen_host: str = "127.0.0.1", mapping: Path | None = None,
           record: Path | None = None, no_masks: bool = False, view: bool = True, open_browser: bool = True,
           port: int = 0, viewer_url: str | None = None, fps: float | None = None) -> PuppetResult:
    """What ``scanrig puppet`` runs (see :func:`register`): a viewer (own, or ``viewer_url``), then
    :func:`run_puppet`, then a one-line summary."""
    import webbrowser

    from .viewer import ViewerServer

    server = None
    remote = None
    if viewer_url:
        remote = _RemoteViewer(viewer_url)
    elif view:
        server = ViewerServer(rig_dir, port=port).start()
        print(f"scanrig viewer: {server.url}", flush=True)
        if open_browser:
            webbrowser.open(server.url)
    try:
        res = run_puppet(rig_dir, video=video, camera=camera, weights=weights, listen=listen,
                         listen_host=listen_host, mapping=mapping, record=record, masks=not no_masks,
                         viewer=server or remote, fps=fps)
    except KeyboardInterrupt:
        res = None
    finally:
        if remote is not None:
            remote.close()
    if res is not None:
        print(f"puppet: {res.frames} frames, {res.fps:.1f} frames/s processing"
              + (f", face detection on {res.detections} frames" if video is not None or camera is not None else ""),
              flush=True)
        for p in res.outputs:
            print(f"recorded: {p}", flush=True)
    if server is not None:
        if res is not None and sys_stdin_interactive():
            print("viewer still open; Ctrl-C to quit", flush=True)
            try:
                while True:
                    time.sleep(3600)
            except KeyboardInterrupt:
                pass
        server.stop()
    return res


def sys_stdin_interactive() -> bool:
    import sys

    return sys.stdin is not None and sys.stdin.isatty()


class _RemoteViewer:
    """Publishes weights to an already open ``scanrig view`` over its WebSocket."""

    def __init__(self, url: str):
        from .viewer import websocket

        url = url.rstrip("/")
        if url.startswith("http://"):
            url = "ws://" + url[len("http://"):]
        if not url.endswith("/ws"):
            url += "/ws"
        self.ws = websocket.connect(url)

    def publish_weights(self, w, *, time=None, frame=None) -> None:
        import json

        msg = {"type": "weights", "values": [round(float(v), 5) for v in np.asarray(w).reshape(-1)]}
        if time is not None:
            msg["time"] = float(time)
        if frame is not None:
            msg["frame"] = int(frame)
        self.ws.send_text(json.dumps(msg, separators=(",", ":")))

    def close(self) -> None:
        self.ws.close()
