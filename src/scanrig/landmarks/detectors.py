"""Stage 2's 2D landmark detectors, and the 68-point layout they return.

:func:`scanrig.landmarks.detect_landmarks` runs a detector on frontal renders
of a scan (:mod:`scanrig.frontal`).  This module holds what it runs and what
the detections mean: the iBUG / dlib 68-point index layout, the
:class:`LandmarkDetector` protocol, the default :class:`DlibDetector` (dlib's
HOG frontal face detector and 68-point shape predictor, its model file found
by :func:`predictor_model_path`), :func:`shape_plausibility` (how face-like a
detection is, used to rank detections) and :func:`draw_landmarks` (the report
picture).  Everything here works on 2D images only, so it is kept apart from
the stage, and the puppet tracker and the capture tools use it directly
(``puppet.py``, ``capture*.py``); :mod:`scanrig.landmarks` re-exports every
name.

Convention
----------
Landmark indices follow the iBUG 300-W / dlib 68-point order: 0-16 jaw (from
the subject's right to left), 17-21 right brow, 22-26 left brow, 27-35 nose
(30 = tip), 36-41 right eye (36 outer corner, 39 inner), 42-47 left eye (42
inner, 45 outer), 48-67 mouth (48 right corner, 54 left corner).  "Right" is
the **subject's** right, which appears on the left of a (non-mirrored) frontal
image.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import threading
from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from ..core import (
    CONTOURS,
    INNER_EYE_CORNERS,
    LEFT_BROW,
    LEFT_EYE,
    N_LANDMARKS,
    NOSE_TIP,
    OUTER_EYE_CORNERS,
    OUTER_LIPS,
    RIGHT_BROW,
    RIGHT_EYE,
    StageError,
    to_uint8,
)

__all__ = [
    "MESH_TO_IBUG68",
    "DlibDetector",
    "LandmarkDetector",
    "MeshDetector",
    "draw_landmarks",
    "face_mesh_module",
    "face_mesh_points",
    "mediapipe_available",
    "predictor_model_path",
    "quiet_native_stderr",
    "shape_plausibility",
]

# --------------------------------------------------------------------------------------
# Detector interface
# --------------------------------------------------------------------------------------

@runtime_checkable
class LandmarkDetector(Protocol):
    """Anything that finds 68 iBUG-order landmarks in an RGB image.

    A detector may also provide ``detect_fast(image)``, a cheaper attempt with
    the same contract; :func:`scanrig.landmarks.detect_landmarks` then uses it while searching
    for the frontal view and keeps ``detect`` for the last tries.

    Attributes
    ----------
    name : str
        Recorded as :attr:`scanrig.landmarks.Landmarks.source`.
    """

    name: str

    def detect(self, image: np.ndarray) -> np.ndarray | None:
        """Landmarks of the face in ``image``.

        Parameters
        ----------
        image : (H, W, 3) uint8
            RGB image.

        Returns
        -------
        (68, 2) float or None
            ``(x, y)`` = (column, row) pixel coordinates, pixel centres at
            integers, sub-pixel allowed; ``None`` if no face was found.
        """
        ...


_DLIB_LOCK = threading.Lock()
_DLIB_MODELS: dict[str, tuple] = {}
#: Held while dlib's shared models run: its HOG detector is not safe to call from two threads at
#: once ("concurrent access ... should be protected by a mutex", dlib's object_detector).  Only
#: the dlib calls hold it, so a build's other expression renders, aligns and flows meanwhile.
_DLIB_RUN_LOCK = threading.Lock()


#: dlib's HOG image pyramid: each level is the previous one resized by 5/6 (``pyramid_down<6>``),
#: so a face one level down is 6/5 times as large as the finest level's.
_HOG_PYRAMID_RATE = 6
_HOG_LEVEL_RATIO = _HOG_PYRAMID_RATE / (_HOG_PYRAMID_RATE - 1)
#: Width and height (px) of the frontal face detector's box at the pyramid level it was found at:
#: its 80-px window less the padding, mapped back from HOG cells.  A box found on an image dlib's
#: pyramid has already shrunk ``k`` times is mapped back through this level box, exactly as dlib
#: maps its own (checked by the tests: the same boxes and scores as the full search).
_HOG_LEVEL_BOX_PX = 73


def predictor_model_path() -> Path:
    """Path of dlib's 68-point shape predictor from the ``face-recognition-models`` wheel.

    The file is located beside the package without importing it: the package's
    own ``pose_predictor_model_location()`` imports ``pkg_resources``, which
    recent setuptools no longer ships (and warns about where it does).

    Raises
    ------
    StageError
        If the package or the model file is missing.
    """
    spec = importlib.util.find_spec("face_recognition_models")
    if spec is None or not spec.submodule_search_locations:
        raise StageError(None, "the face-recognition-models package is not installed "
                         "(pip install face-recognition-models); it provides dlib's 68-point "
                         "landmark model")
    path = Path(list(spec.submodule_search_locations)[0]) / "models" / "shape_predictor_68_face_landmarks.dat"
    if not path.is_file():
        raise StageError(path, "dlib's 68-point landmark model is missing (reinstall face-recognition-models)")
    return path


def _dlib_models(predictor_path: Path) -> tuple:
    """(frontal face detector, shape predictor), loaded once per process (~1 s)."""
    key = str(predictor_path)
    with _DLIB_LOCK:
        if key not in _DLIB_MODELS:
            import dlib  # heavy: dlib loads its models on first use

            _DLIB_MODELS[key] = (dlib.get_frontal_face_detector(), dlib.shape_predictor(key))
        return _DLIB_MODELS[key]


class DlibDetector:
    """dlib's HOG frontal face detector and 68-point shape predictor.

    The models are loaded lazily, once per process.  The HOG detector runs at
    upsample 0 (faces of about 80 px and more) and, when that finds nothing, at
    upsample 1 (about 40 px, ~4x slower).  When several boxes are found (false
    positives happen on hair, clothes, backgrounds) the face is chosen by
    landmark plausibility first, then by box area weighted by detector score,
    never by order.  The predictor runs on the image upscaled ``refine_scale``
    times, because dlib returns integer pixel positions: this gives landmarks
    to ``1 / refine_scale`` px.

    Parameters
    ----------
    upsample : tuple of int
        HOG upsampling levels tried in order by :meth:`detect`.
    refine_scale : int
        Upscaling of the image for the shape predictor (1 = none).
    predictor_path : Path, optional
        Another 68-point predictor file; default :func:`predictor_model_path`.
    min_face_px : int
        At upsample 0, look for faces at least about this wide (px) first, and for smaller ones
        only where none is found.  dlib spends most of its time on its pyramid's finest levels,
        which only find small faces (80 px and up): the search then starts that many levels
        down the same pyramid, and finds the same boxes with the same scores (a detection on a
        512-px frontal render: 22 -> 11 ms with 160, the shape predictor included).  0
        (default): search every level.
    """

    name = "dlib"

    def __init__(self, *, upsample: tuple[int, ...] = (0, 1), refine_scale: int = 2,
                 predictor_path: Path | None = None, min_face_px: int = 0):
        self.upsample = tuple(int(u) for u in upsample)
        self.refine_scale = max(1, int(refine_scale))
        self._predictor_path = Path(predictor_path) if predictor_path is not None else None
        if min_face_px < 0:
            raise ValueError(f"min_face_px must be >= 0, got {min_face_px}")
        self.min_face_px = int(min_face_px)
        # pyramid levels that only find faces smaller than min_face_px
        self._skip_levels = max(0, int(np.floor(np.log(max(self.min_face_px, 1) / _HOG_LEVEL_BOX_PX)
                                                / np.log(_HOG_LEVEL_RATIO))))

    def _models(self) -> tuple:
        if self._predictor_path is None:
            self._predictor_path = predictor_model_path()
        return _dlib_models(self._predictor_path)

    def detect(self, image: np.ndarray, *, upsample: tuple[int, ...] | None = None) -> np.ndarray | None:
        """Landmarks of the most face-like detection, see :class:`LandmarkDetector`.

        Parameters
        ----------
        image : (H, W, 3) uint8
            RGB image.
        upsample : tuple of int, optional
            Override of the HOG upsampling levels tried in order.

        Returns
        -------
        (68, 2) float64 or None
            Pixel coordinates ``(x, y)``, or ``None`` if no face was found.
        """
        faces = self.detect_all(image, upsample=upsample)
        return faces[0]["points"] if faces else None

    def detect_fast(self, image: np.ndarray) -> np.ndarray | None:
        """:meth:`detect` at upsample 0 only (faces of about 80 px and more)."""
        return self.detect(image, upsample=(0,))

    def detect_all(self, image: np.ndarray, *, upsample: tuple[int, ...] | None = None) -> list[dict]:
        """Every detection at the first upsampling level that finds any, best first.

        Returns
        -------
        list of dict
            Keys ``points`` ((68, 2) float64 pixel coordinates), ``box``
            ((left, top, right, bottom) px), ``score`` (HOG detector score),
            ``plausibility`` (see :func:`shape_plausibility`).
        """
        import dlib  # heavy: dlib loads its models on first use

        image = np.ascontiguousarray(_as_rgb_uint8(image))
        detector, predictor = self._models()
        with _DLIB_RUN_LOCK:
            return self._detect_all(dlib, detector, predictor, image,
                                    self.upsample if upsample is None else upsample)

    def _detect_all(self, dlib, detector, predictor, image: np.ndarray, levels) -> list[dict]:
        for level in levels:
            rects, scores = self._hog(dlib, detector, image, int(level))
            if len(rects) == 0:
                continue
            big = None
            s = self.refine_scale
            if s > 1:

                big = np.ascontiguousarray(cv2.resize(image, (image.shape[1] * s, image.shape[0] * s),
                                                      interpolation=cv2.INTER_LINEAR))
            found = []
            for rect, score in zip(rects, scores):
                if big is None:
                    shape = predictor(image, rect)
                    pts = np.array([[p.x, p.y] for p in shape.parts()], dtype=np.float64)
                else:
                    # Pixel centre i of the upscaled image is at (i + 0.5) / s - 0.5.
                    big_rect = dlib.rectangle(int(rect.left() * s), int(rect.top() * s),
                                              int(rect.right() * s + s - 1), int(rect.bottom() * s + s - 1))
                    shape = predictor(big, big_rect)
                    pts = (np.array([[p.x, p.y] for p in shape.parts()], dtype=np.float64) + 0.5) / s - 0.5
                box = (rect.left(), rect.top(), rect.right(), rect.bottom())
                found.append({"points": pts, "box": box, "score": float(score),
                              "plausibility": shape_plausibility(pts)})

            def rank(f):
                area = max(f["box"][2] - f["box"][0], 1) * max(f["box"][3] - f["box"][1], 1)
                return (f["plausibility"] >= 0.8, area * (1.0 + min(max(f["score"], 0.0), 3.0)))

            return sorted(found, key=rank, reverse=True)
        return []

    def _hog(self, dlib, detector, image: np.ndarray, level: int) -> tuple[list, list]:
        """The HOG detector's boxes (``image`` pixels) and scores at upsampling ``level``; at
        level 0, on the pyramid's coarser levels first (:attr:`min_face_px`)."""
        k = self._skip_levels
        if level == 0 and k > 0:
            pyramid = dlib.pyramid_down(_HOG_PYRAMID_RATE)
            small = image
            for _ in range(k):
                small = pyramid(small)
            if min(small.shape[:2]) >= _HOG_LEVEL_BOX_PX:
                rects, scores, _ = detector.run(np.ascontiguousarray(small), 0, 0.0)
                boxes = [_hog_box_up(pyramid, r, k) for r in rects]
                if boxes and all(b is not None for b in boxes):
                    return boxes, list(scores)
        rects, scores, _ = detector.run(image, level, 0.0)
        return list(rects), list(scores)


def _hog_box_up(pyramid, rect, levels: int):
    """``rect``, a HOG detection on an image ``pyramid`` shrank ``levels`` times, in the original
    image's pixels as dlib's own search maps it: from its box at the level it was found at
    (:data:`_HOG_LEVEL_BOX_PX` wide), up through all the levels at once.  ``None`` if no level
    holds that box (another detector model: the caller then searches the full pyramid)."""
    guess = int(round(np.log(max(rect.width(), 1) / _HOG_LEVEL_BOX_PX) / np.log(_HOG_LEVEL_RATIO)))
    for j in (guess, guess - 1, guess + 1):
        if j < 0:
            continue
        at_level = pyramid.rect_down(rect, j)
        if (at_level.width() == _HOG_LEVEL_BOX_PX and at_level.height() == _HOG_LEVEL_BOX_PX
                and pyramid.rect_up(at_level, j) == rect):
            return pyramid.rect_up(at_level, j + levels)
    return None


# --------------------------------------------------------------------------------------
# MediaPipe's Face Mesh
# --------------------------------------------------------------------------------------

#: The Face Mesh point closest, on average, to each of dlib's 68 (iBUG order), measured on the
#: frontal views of the 27 scans of the population's tuning subjects 100, 101 and 103 (dlib
#: and Face Mesh on the same images; mean distance 0.03 inter-ocular distances at the eyes,
#: 0.04-0.06 at the nose, 0.04-0.09 at the lips and brows, 0.10-0.17 along the jaw, where dlib's
#: contour is a silhouette of its own).
MESH_TO_IBUG68 = np.array([
    127, 234, 177, 58, 172, 136, 149, 148, 152, 377, 378, 379, 397, 435, 401, 447, 356,  # jaw
    70, 63, 105, 66, 107, 336, 296, 334, 293, 300,  # brows
    168, 197, 195, 4, 240, 97, 164, 326, 460,  # nose
    33, 160, 158, 133, 153, 144, 382, 385, 387, 263, 390, 380,  # eyes
    43, 74, 72, 11, 302, 304, 291, 406, 313, 18, 83, 182,  # outer lips
    62, 82, 13, 312, 307, 316, 15, 86,  # inner lips
])


def mediapipe_available() -> bool:
    """Whether MediaPipe's Face Mesh (``mediapipe.solutions.face_mesh``) can be imported."""
    try:
        face_mesh_module()
    except ImportError:
        return False
    return True


def face_mesh_module():
    """``mediapipe.solutions.face_mesh``, imported with MediaPipe's C++ logging turned down.

    Raises
    ------
    ImportError
        mediapipe is not installed (``make setup`` installs it).
    """
    os.environ.setdefault("GLOG_minloglevel", "2")
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    from mediapipe.python.solutions import face_mesh  # heavy: loads the TF Lite runtime

    return face_mesh


def face_mesh_points(result, image_shape: tuple[int, ...]) -> np.ndarray | None:
    """The first face of a Face Mesh ``process`` result as (478, 2) float64 pixels, or None.

    MediaPipe gives coordinates normalised to the image's edges; these are pixel centres at
    integers (the module's convention).
    """
    if not result.multi_face_landmarks:
        return None
    h, w = image_shape[:2]
    marks = result.multi_face_landmarks[0].landmark
    return np.array([(m.x, m.y) for m in marks], np.float64) * [w, h] - 0.5


@contextlib.contextmanager
def quiet_native_stderr():
    """File descriptor 2 to /dev/null for the duration: MediaPipe's C++ side (TF Lite, absl)
    prints a few warnings when a graph starts that no logging setting silences."""
    try:
        saved = os.dup(2)
    except OSError:  # no stderr to silence
        yield
        return
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


class MeshDetector:
    """MediaPipe's Face Mesh on single images, its points reduced to the 68 of iBUG (:data:`MESH_TO_IBUG68`).

    :func:`scanrig.landmarks.detect_landmarks` falls back on it when dlib finds no face in any
    view of a scan (a noisy, holed Kinect-v1 scan of a dark face, for one): its detector
    (BlazeFace) and mesh model find faces that dlib's HOG detector misses.  dlib stays the
    first choice because the later stages were tuned on its points.  One graph per detector,
    used under a lock (a graph is not thread-safe).
    """

    name = "mediapipe"

    def __init__(self, *, min_detection_confidence: float = 0.5):
        self.min_detection_confidence = float(min_detection_confidence)
        self._mesh = None
        self._lock = threading.Lock()

    def detect(self, image: np.ndarray) -> np.ndarray | None:
        """68 landmarks of the face in ``image`` ((H, W, 3) uint8 RGB), see :class:`LandmarkDetector`."""
        rgb = np.ascontiguousarray(_as_rgb_uint8(image))
        with self._lock:
            with quiet_native_stderr():
                if self._mesh is None:
                    self._mesh = face_mesh_module().FaceMesh(
                        static_image_mode=True, max_num_faces=1, refine_landmarks=True,
                        min_detection_confidence=self.min_detection_confidence)
                result = self._mesh.process(rgb)
        pts = face_mesh_points(result, rgb.shape)
        return None if pts is None else pts[MESH_TO_IBUG68]

    def close(self) -> None:
        with self._lock:
            if self._mesh is not None:
                self._mesh.close()
                self._mesh = None


def shape_plausibility(points2d: np.ndarray) -> float:
    """How face-like a 68-point configuration is, 0 (not at all) to 1.

    Six loose checks in the frame of the eye line, in units of the distance
    between the eye centres (about 63 mm), wide enough for +-45 degrees of yaw
    or pitch: nose tip, mouth and chin below the eyes and centred, brows above,
    jaw width.

    Parameters
    ----------
    points2d : (68, 2) float
        Image coordinates.

    Returns
    -------
    float
        Fraction of the checks passed.
    """
    p = np.asarray(points2d, dtype=np.float64)
    if p.shape != (N_LANDMARKS, 2) or not np.isfinite(p).all():
        return 0.0
    right, left = p[list(RIGHT_EYE)].mean(0), p[list(LEFT_EYE)].mean(0)
    e = left - right
    d = float(np.hypot(*e))
    if d < 1e-6:
        return 0.0
    u = e / d
    v = np.array([-u[1], u[0]])  # image "down" of an upright face
    loc = (p - (left + right) / 2) @ np.stack([u, v]).T / d
    mouth = loc[list(OUTER_LIPS)].mean(0)
    brows = loc[list(RIGHT_BROW + LEFT_BROW)].mean(0)
    checks = [
        0.3 <= loc[NOSE_TIP, 1] <= 1.4 and abs(loc[NOSE_TIP, 0]) < 0.4,
        0.6 <= mouth[1] <= 2.0 and abs(mouth[0]) < 0.4,
        1.1 <= loc[8, 1] <= 3.2 and abs(loc[8, 0]) < 0.5,
        -1.0 <= brows[1] <= -0.05,
        1.3 <= float(np.hypot(*(p[16] - p[0]))) / d <= 3.2,
        loc[NOSE_TIP, 1] < mouth[1] < loc[8, 1],
    ]
    return float(np.mean(checks))


# --------------------------------------------------------------------------------------
# Report drawing
# --------------------------------------------------------------------------------------

def draw_landmarks(image: np.ndarray, points2d: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Draw landmarks and their contours on a copy of an image (for the report).

    Parameters
    ----------
    image : (H, W, 3) uint8, or float in [0, 1]
        RGB.
    points2d : (68, 2) float
        ``(x, y)`` px, sub-pixel.
    valid : (68,) bool, optional
        Points to draw (default: the finite ones).

    Returns
    -------
    (H, W, 3) uint8
        RGB copy with contours (cyan) and points (green, eye corners used for
        the unit in magenta).
    """

    out = np.ascontiguousarray(_as_rgb_uint8(image)).copy()
    pts = np.asarray(points2d, dtype=np.float64)
    ok = np.isfinite(pts).all(axis=1)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    shift = 4
    fixed = np.round(np.nan_to_num(pts) * (1 << shift)).astype(np.int64)
    radius = max(2, round(min(out.shape[:2]) / 200))
    thick = max(1, radius // 2)
    for group, closed in CONTOURS:
        idx = list(group) + ([group[0]] if closed else [])
        for a, b in zip(idx[:-1], idx[1:]):
            if ok[a] and ok[b]:
                cv2.line(out, tuple(map(int, fixed[a])), tuple(map(int, fixed[b])), (0, 220, 255), thick,
                         cv2.LINE_AA, shift)
    for i in np.flatnonzero(ok):
        color = (255, 0, 255) if i in OUTER_EYE_CORNERS + INNER_EYE_CORNERS else (0, 255, 0)
        cv2.circle(out, tuple(map(int, fixed[i])), radius << shift, color, -1, cv2.LINE_AA, shift)
    return out


def _as_rgb_uint8(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype.kind == "f":
        image = to_uint8(image)
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.shape[2] == 4:
        image = image[:, :, :3]
    return image.astype(np.uint8, copy=False)
