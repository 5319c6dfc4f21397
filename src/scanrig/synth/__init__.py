"""Virtual subjects and their fused scans, with exact ground truth.

* :mod:`.subject` - the :class:`Subject` type (canonical frame, millimetres).
* :mod:`.builtin` - the procedural head (no external data; ``make demo``).
* :mod:`.ict` - the ICT-FaceKit head (``../shared/data/ict-facekit``).
* :mod:`.albedo` - the astronaut photo, its dlib landmarks, warps and baking.
* :mod:`.scanner` - fused cylindrical-map scans of a posed expression.
* :mod:`.writer` - :func:`synthesize`: scans + ground truth to a folder.

A raw-frame sensor (``synth/sensor.py``) can build on :func:`pose_subject`,
:func:`surface_color` and :func:`random_pose`.
"""

from .scanner import (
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
from .writer import SynthResult, get_subject, synthesize, write_scan, write_subject

__all__ = [
    "CORE_EXPRESSIONS", "MM_PER_UNIT", "SENSORS", "SensorModel", "Subject", "SynthResult", "SynthScan",
    "get_sensor", "get_subject", "pose_subject", "random_pose", "resolve_expression_name", "rotation_matrix",
    "scan_expression", "scan_subject", "surface_color", "synthesize", "write_scan",
    "write_session", "write_subject",
]
