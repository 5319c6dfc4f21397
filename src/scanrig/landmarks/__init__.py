"""Stage 2, landmarks and scale: 68 facial landmarks on each scan, and the scan's unit.

A frontal view of the scan is rendered, a 2D landmark detector runs on it and
every 2D landmark is lifted onto the surface through the render's G-buffer;
the eye corners' distance then gives the scan's unit in millimetres.

* :mod:`.detect`: the stage: :class:`Landmarks`, :func:`detect_landmarks`, the
  manual ``<scan>.landmarks.json`` (always wins), :func:`estimate_mm_per_unit`;
* :mod:`.detectors`: the :class:`LandmarkDetector` protocol, :class:`DlibDetector`,
  :class:`MeshDetector` (MediaPipe's Face Mesh, the fallback when dlib finds no face),
  :func:`shape_plausibility`, :func:`draw_landmarks`;
* :mod:`.frontal`: :class:`FrontalView` and its camera convention, :func:`render_frontal`,
  :func:`lift_to_surface`;
* :mod:`.search`: which way is frontal, the search over views (:func:`detect_in_view`);
* :mod:`.outliers`: which of an expression's landmarks disagree with the others once aligned
  (:func:`landmark_outliers`);
* :mod:`.lids`: the lid points refined on the unwrapped colour map from the sclera that shows
  (:func:`refine_lids`, :func:`paired_lids`), so that a closing eye's pre-warp closes it, and
  the zone around the eyes (:func:`near_the_eyes`) and their openings (:func:`in_the_eye_openings`).

The 68-point layout itself is :mod:`scanrig.core.face68`.
"""

from .detect import (
    COMMON_UNITS,
    INNER_EYE_DISTANCE_MM,
    OUTER_EYE_DISTANCE_MM,
    UNIT_SNAP_FACTOR,
    Landmarks,
    detect_in_reference_view,
    detect_landmarks,
    estimate_mm_per_unit,
    landmarks_to_json,
    load_manual_landmarks,
    manual_landmarks_path,
    unit_name,
)
from .detectors import (
    MESH_TO_IBUG68,
    DlibDetector,
    LandmarkDetector,
    MeshDetector,
    draw_landmarks,
    face_mesh_module,
    face_mesh_points,
    mediapipe_available,
    predictor_model_path,
    quiet_native_stderr,
    shape_plausibility,
)
from .frontal import (
    FACE_FILL,
    FACE_FILL_RANGE,
    HOLE_BRIDGE_FRACTION,
    MESH_FILL,
    FrontalView,
    lift_to_surface,
    look_rotation,
    mean_normal,
    render_frontal,
)
from .lids import (CLOSED_GAP_PX, EYE_LIDS, EYE_ZONE, LIGHT_MIN_SEPARATION, LIGHT_MIN_THRESHOLD, MAX_HOLE_FRACTION,
                   MIN_SEPARATION, MIN_THRESHOLD, UPPER_LID_INSET, Lids, in_the_eye_openings, lid_points_of,
                   near_the_eyes, paired_lids, refine_lids)
from .outliers import MAX_NEIGHBOUR_DEVIATION_MM, MAX_RIGID_DISPLACEMENT_MM, landmark_outliers
from .search import MIN_VALID, NOSE_POINTS, REFINE_ANGLE_DEG, detect_in_view

__all__ = [
    "MAX_NEIGHBOUR_DEVIATION_MM", "MAX_RIGID_DISPLACEMENT_MM", "landmark_outliers", "detect_in_reference_view",
    "CLOSED_GAP_PX", "HOLE_BRIDGE_FRACTION", "Lids", "MAX_HOLE_FRACTION", "MIN_SEPARATION", "MIN_THRESHOLD",
    "LIGHT_MIN_SEPARATION", "LIGHT_MIN_THRESHOLD", "UPPER_LID_INSET",
    "paired_lids", "refine_lids", "EYE_LIDS", "EYE_ZONE", "lid_points_of", "in_the_eye_openings", "near_the_eyes",
    "COMMON_UNITS", "DlibDetector", "MESH_TO_IBUG68", "MeshDetector", "face_mesh_module", "face_mesh_points",
    "mediapipe_available",
    "quiet_native_stderr", "FACE_FILL", "FACE_FILL_RANGE", "FrontalView", "INNER_EYE_DISTANCE_MM",
    "LandmarkDetector", "Landmarks", "MESH_FILL", "MIN_VALID", "NOSE_POINTS", "OUTER_EYE_DISTANCE_MM", "REFINE_ANGLE_DEG",
    "UNIT_SNAP_FACTOR", "detect_in_view", "detect_landmarks", "draw_landmarks", "landmarks_to_json",
    "lift_to_surface", "load_manual_landmarks", "look_rotation", "manual_landmarks_path", "mean_normal",
    "estimate_mm_per_unit", "predictor_model_path", "render_frontal", "shape_plausibility", "unit_name",
]
