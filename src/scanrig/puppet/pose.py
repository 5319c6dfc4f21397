"""The head pose through a camera, its Jacobian, and the box-constrained QP of the weights.

The pieces both video solvers stand on: :class:`scanrig.puppet.PoseExpressionSolver`
(landmarks) and :class:`scanrig.puppet.DenseRefiner` (optical flow) take
Gauss-Newton steps on a :class:`Pose` with :func:`pose_jacobian` and solve
the expression weights exactly in the unit box with :func:`box_qp`.  The camera's
focal length, which every frame's perspective depends on, is one number for the
whole take: :class:`FocalEstimate` gathers it over the frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["FOCAL_MEMORY", "FOCAL_STEP", "FocalEstimate", "Pose", "box_qp", "pose_jacobian", "sparse_box_qp"]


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


def sparse_box_qp(h: np.ndarray, g: np.ndarray, penalty: np.ndarray, x0: np.ndarray | None = None, *,
                  relax: float = 1.0) -> np.ndarray:
    """``argmin 1/2 x'Hx - g'x + penalty'x`` on ``0 <= x <= 1``, then relaxed (the relaxed lasso).

    The L1 ``penalty`` (>= 0) chooses which variables act (the support); with ``relax`` > 0 the
    support is solved again without it (the others held at 0) and the result is
    ``(1 - relax) * penalised + relax * refitted``: the penalty then decides which expressions
    act, and shrinks how much they act only by ``1 - relax`` of its own size.
    """
    x = box_qp(h, g - penalty, x0)
    act = x > 0
    if relax <= 0 or not act.any():
        return x
    refit = np.zeros_like(x)
    refit[act] = box_qp(h[np.ix_(act, act)], g[act], x[act])
    return (1.0 - relax) * x + relax * refit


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


#: :class:`FocalEstimate`'s memory: the information of each frame decays by this factor per frame
#: (about 330 frames, 11 s at 30 frames/s).  Chosen on the subject-video benchmark's tuning seeds
#: 100-105 (moving / static columns' MAE): 0.99 gave 0.034 / 0.046, 0.997 0.033 / 0.043 (the
#: per-frame fit: 0.037 / 0.058).
FOCAL_MEMORY = 0.997
#: The largest change of the focal length one frame may make (log units: 5 %).
FOCAL_STEP = 0.05


@dataclass
class FocalEstimate:
    """The camera's focal length (pixels), estimated over a take's frames.

    A frame's perspective (:attr:`Pose.kappa`, one over the head's distance) is
    ``scale / focal``: the head's distance and size are per frame, the focal
    length belongs to the camera.  A single frame tells the two apart only by
    how points at different depths shift (the nose against the cheeks), which a
    model that is not the person's face exactly confuses with its expressions:
    on the subject-video benchmark's tuning seeds the per-frame fit of ``kappa``
    put the focal length anywhere between 0.6 and 2 times the truth, so that a
    turned head looked like ``jawForward``.  Each frame instead adds its Gauss-
    Newton gradient and information on ``log focal`` (with the pose and weights
    solved out, :meth:`update`) to a running recursive estimate.

    Attributes
    ----------
    log_px : float
        Natural log of the focal length, pixels.
    information : float
        The frames' accumulated Gauss-Newton information on ``log_px`` (decayed by
        :data:`FOCAL_MEMORY` per frame).
    bounds_px : (2,) tuple of float
        The focal lengths allowed (a horizontal field of view from 100 to 20 degrees).
    """

    log_px: float
    information: float = 0.0
    bounds_px: tuple[float, float] = (1.0, 1e9)

    @classmethod
    def from_field_of_view(cls, width_px: int, hfov_deg: float = 60.0) -> FocalEstimate:
        """The starting estimate for images ``width_px`` wide: a webcam's ``hfov_deg`` field of view."""
        def focal(deg: float) -> float:
            return 0.5 * width_px / math.tan(math.radians(deg) / 2.0)
        return cls(log_px=math.log(focal(hfov_deg)), bounds_px=(focal(100.0), focal(20.0)))

    @property
    def px(self) -> float:
        """The focal length, pixels."""
        return math.exp(self.log_px)

    def kappa(self, scale: float) -> float:
        """:attr:`Pose.kappa` for a pose of this ``scale`` (pixels per rig unit), one over rig units."""
        return float(scale) / self.px

    def update(self, gradient: float, hessian: float) -> None:
        """One frame's Gauss-Newton gradient and information on ``log_px`` (the frame's other unknowns
        solved out): a recursive Gauss-Newton step, at most :data:`FOCAL_STEP`."""
        if not (np.isfinite(gradient) and np.isfinite(hessian)) or hessian <= 0.0:
            return
        self.information = FOCAL_MEMORY * self.information + float(hessian)
        step = float(np.clip(gradient / self.information, -FOCAL_STEP, FOCAL_STEP))
        lo, hi = (math.log(b) for b in self.bounds_px)
        self.log_px = float(np.clip(self.log_px + step, lo, hi))


def pose_jacobian(pose: Pose, points: np.ndarray, *, perspective: bool = True):
    """Projections of rig points and their derivatives, for Gauss-Newton steps on a :class:`Pose`.

    Returns
    -------
    proj : (n, 2) float64
        ``pose.project(points)``, pixels.
    j_pose : (n, 2, 6) or (n, 2, 7) float64
        d proj / d (rotation increment (3, left-multiplied, radians), log
        scale, translation x, y[, kappa]).
    j_points : (n, 2, 3) float64
        d proj / d point (rig units).
    """
    y = (np.asarray(points, np.float64) - pose.origin) @ pose.rotation.T
    d = 1.0 + pose.kappa * y[:, 2]
    s = pose.scale
    proj = s * y[:, :2] / d[:, None] + pose.translation
    dpdy = np.zeros((len(y), 2, 3))
    dpdy[:, 0, 0] = dpdy[:, 1, 1] = s / d
    dpdy[:, 0, 2] = -s * pose.kappa * y[:, 0] / d ** 2
    dpdy[:, 1, 2] = -s * pose.kappa * y[:, 1] / d ** 2
    dydw = np.zeros((len(y), 3, 3))
    dydw[:, 0, 1], dydw[:, 0, 2] = y[:, 2], -y[:, 1]
    dydw[:, 1, 0], dydw[:, 1, 2] = -y[:, 2], y[:, 0]
    dydw[:, 2, 0], dydw[:, 2, 1] = y[:, 1], -y[:, 0]
    j = np.zeros((len(y), 2, 7 if perspective else 6))
    j[:, :, :3] = dpdy @ dydw
    j[:, :, 3] = s * y[:, :2] / d[:, None]
    j[:, 0, 4] = 1.0
    j[:, 1, 5] = 1.0
    if perspective:
        j[:, :, 6] = -s * y[:, :2] * (y[:, 2] / d ** 2)[:, None]
    return proj, j, dpdy @ pose.rotation
