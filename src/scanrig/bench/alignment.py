"""Stage 3 against the ground truth: each expression's rigid alignment vs the exact one."""

from __future__ import annotations

import numpy as np

from ..core import rotation_angle_deg, transform_points


def _uniform_scale(k: float) -> np.ndarray:
    """The 4x4 homogeneous matrix scaling by ``k``."""
    return np.diag([k, k, k, 1.0])


def alignment_errors(alignments: dict, gt, neutral_name: str, neutral_scale: float, face_points_mm) -> dict:
    """How far each expression's rigid alignment is from the exact one.

    The exact alignment of expression ``e`` (its head mm -> the neutral head frame, mm) is
    ``S(s_n) pose_neutral pose_e^-1 S(1/s_e)``, with the synth poses (canonical mm -> scan
    units) and ``S(k)`` a uniform scale; the error is what is left of the measured alignment
    after undoing the exact one.

    Parameters
    ----------
    alignments : dict
        name -> (4x4 expression head mm -> neutral head frame, the expression's mm per unit),
        from :func:`scanrig.align.align_to_neutral` (see :func:`scanrig.bench.peer.run_peer`).
    gt : scanrig.bench.score.GroundTruth
        The subject's ground truth (its ``poses``); expressions without a pose are left out.
    neutral_name : str
        The neutral's name among ``gt.poses``.
    neutral_scale : float
        The neutral scan's mm per unit ``s_n``.
    face_points_mm : (P, 3) array
        Points of the face in the neutral head frame (mm) at which the error's displacement is measured.

    Returns
    -------
    dict
        name -> ``rotation_deg`` (the error's rotation angle, degrees) and ``displacement_mm``
        (the mean distance the error moves ``face_points_mm``).
    """
    out = {}
    points = np.asarray(face_points_mm, dtype=np.float64)
    for n, (measured, expression_scale) in alignments.items():
        if n not in gt.poses or neutral_name not in gt.poses:
            continue
        exact = (_uniform_scale(neutral_scale) @ gt.poses[neutral_name] @ np.linalg.inv(gt.poses[n])
                 @ _uniform_scale(1.0 / expression_scale))
        error = np.asarray(measured) @ np.linalg.inv(exact)
        rotation = error[:3, :3] / np.cbrt(np.linalg.det(error[:3, :3]))
        moved = transform_points(error, points)
        out[n] = {"rotation_deg": rotation_angle_deg(rotation),
                  "displacement_mm": float(np.linalg.norm(moved - points, axis=1).mean())}
    return out
