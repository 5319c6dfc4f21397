"""The head pose through a camera, its Jacobian, and the box-constrained QP of the weights.

The pieces both video solvers stand on: :class:`scanrig.puppet.PoseExpressionSolver`
(landmarks) and :class:`scanrig.puppet.DenseRefiner` (optical flow) take
Gauss-Newton steps on a :class:`Pose` with :func:`pose_jacobian` and solve
the expression weights exactly in the unit box with :func:`box_qp`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Pose", "box_qp", "pose_jacobian", "sparse_box_qp"]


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
