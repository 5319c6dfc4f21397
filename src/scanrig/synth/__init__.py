"""Virtual subjects and their fused scans, with exact ground truth.

* :mod:`.subject` - the :class:`Subject` type (canonical frame, millimetres).
* :mod:`.builtin` - the procedural head (no external data; ``make demo``).
* :mod:`.ict` - the ICT-FaceKit head (``../shared/data/ict-facekit``).
* :mod:`.albedo` - the astronaut photo, its dlib landmarks, warps and baking.
* :mod:`.scanner` - fused cylindrical-map scans of a posed expression.
* :mod:`.writer` - :func:`synthesize`: scans + ground truth to a folder.
* :mod:`.population` - :class:`Variation`, :func:`draw_variation`: a population of subjects and capture
  set-ups drawn from a seed; :func:`make_subject`, :func:`synthesize_variation`.
* :mod:`.webcam` - :func:`write_webcam_video`: a webcam video of a subject acting known blend weights
  (:func:`blend_subject`, :func:`expression_schedule`), the puppeteering benchmark's input.

A raw-frame sensor (``synth/sensor.py``) can build on :func:`pose_subject`,
:func:`surface_color` and :func:`random_pose`.
"""

from .population import BakedLight, Variation, draw_variation, make_subject, synthesize_variation
from .scanner import (
    MAX_POSE_DEG,
    MM_PER_UNIT,
    SENSORS,
    SensorModel,
    SynthScan,
    get_sensor,
    pose_subject,
    random_pose,
    rotation_matrix,
    scan_expression,
    scan_subject,
    surface_color,
)
from .sensor import write_session
from .subject import CORE_EXPRESSIONS, Subject, resolve_expression_name
from .webcam import WebcamTake, blend_subject, expression_schedule, head_motion, write_webcam_video
from .writer import SynthResult, get_subject, synthesize, write_scan, write_subject

__all__ = [
    "CORE_EXPRESSIONS", "MAX_POSE_DEG", "MM_PER_UNIT", "SENSORS", "BakedLight", "SensorModel", "Subject",
    "SynthResult", "SynthScan", "Variation", "WebcamTake", "blend_subject", "draw_variation", "expression_schedule",
    "get_sensor", "get_subject", "head_motion", "make_subject", "pose_subject", "random_pose",
    "resolve_expression_name", "rotation_matrix", "scan_expression", "scan_subject", "surface_color", "synthesize",
    "synthesize_variation", "write_scan", "write_session", "write_subject", "write_webcam_video",
]
