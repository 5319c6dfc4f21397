"""Playing the rig: ``scanrig puppet`` from video, a webcam, weight files or Live Link Face.

* :mod:`.run`: :func:`puppet` and :func:`run_puppet`, one loop over a frame source;
* :mod:`.sources`: the frame sources (:class:`VideoSource`, :class:`WeightFileSource`,
  :class:`LiveSource`), iterators of :class:`SourceFrame`;
* :mod:`.tracking`: landmarks per video frame (MediaPipe's 478, or dlib's 68), One-Euro smoothing;
* :mod:`.pose`: the head :class:`Pose`, its Jacobian, the weights' box QP;
* :mod:`.solver`: :class:`PoseExpressionSolver` (landmarks), :class:`VideoPuppeteer`;
* :mod:`.dense`: :class:`DenseRefiner`, the optical-flow refinement of each frame;
* :mod:`.calibration`: the rig's landmark model as the detector sees it;
* :mod:`.render`: rendering the rig (calibration, benchmarks);
* :mod:`.weight_files`, :mod:`.livelink`, :mod:`.weights`: weights from files (read
  strictly) and live streams (Live Link Face packets checked against their layout), name
  mapping (ARKit / Live Link names onto scan-named rigs), recording (written as it comes).
"""

from .calibration import LandmarkCalibration, calibrate_landmarks, calibration_weights
from .dense import DENSE_APERTURE_WEIGHT, DenseRefiner, aperture_rows
from .livelink import (
    LIVE_LINK_NAMES,
    LIVE_LINK_VERSION,
    LiveFrame,
    LiveListener,
    check_live_link,
    live_link_packet,
    parse_json_message,
    parse_live_link,
)
from .pose import FocalEstimate, Pose, box_qp, pose_jacobian, sparse_box_qp
from .render import RigRenderer, face_axes, head_rotation, inter_ocular_distance, render_rig
from .run import PuppetResult, puppet, recording_glb, run_puppet, sys_stdin_interactive
from .solver import (
    LANDMARK_WEIGHTS,
    FrameResult,
    NeutralAdapter,
    PoseExpressionSolver,
    RestBaseline,
    combination_shares,
    VideoPuppeteer,
)
from .sources import FrameSource, LiveSource, SourceFrame, VideoSource, WeightFileSource
from .tracking import (
    DLIB68,
    MEDIAPIPE478,
    TRACKERS,
    LandmarkScheme,
    LandmarkTracker,
    MeshTracker,
    OneEuroFilter,
    eye_frame,
    make_tracker,
)
from .weight_files import WeightTrack, read_weights
from .weights import NameMap, Recorder, add_weights_animation, arkit_matrix, load_mapping, map_dict

__all__ = [
    "DENSE_APERTURE_WEIGHT", "DLIB68", "MEDIAPIPE478", "TRACKERS", "DenseRefiner", "aperture_rows", "FocalEstimate", "RigRenderer", "FrameResult", "FrameSource", "LANDMARK_WEIGHTS", "LIVE_LINK_NAMES", "LIVE_LINK_VERSION",
    "LandmarkCalibration", "LandmarkScheme", "LandmarkTracker", "MeshTracker", "LiveFrame", "LiveListener", "LiveSource", "NameMap", "NeutralAdapter",
    "OneEuroFilter", "Pose", "PoseExpressionSolver", "PuppetResult", "Recorder", "RestBaseline", "SourceFrame",
    "VideoPuppeteer", "VideoSource", "WeightFileSource", "WeightTrack", "add_weights_animation", "arkit_matrix",
    "box_qp", "calibrate_landmarks", "combination_shares", "calibration_weights", "check_live_link", "eye_frame", "face_axes", "head_rotation", "inter_ocular_distance",
    "live_link_packet", "load_mapping", "make_tracker", "map_dict", "parse_json_message", "parse_live_link", "pose_jacobian",
    "puppet", "read_weights", "recording_glb", "render_rig", "run_puppet", "sparse_box_qp", "sys_stdin_interactive",
]
