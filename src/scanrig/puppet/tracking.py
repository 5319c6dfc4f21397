"""Landmark tracking for ``scanrig puppet``: 2D landmarks per video frame, smoothed over time.

Two trackers, one interface (``tracker(image, anchor) -> (points | None, detected)``):

* :class:`MeshTracker` (the default): MediaPipe's Face Mesh, 478 points (468 on the face's surface
  and 10 on the irises) from a model that ships inside the ``mediapipe`` wheel.  On the issue's
  webcam video of a subject it follows the person where dlib does not (Pearson r of eye openness
  against blink -0.86 against -0.51, inner-lip opening against jawOpen 0.99 against 0.70,
  nose-bridge jitter on still frames 0.24 px against 0.60 px) at 9 ms a frame;
* :class:`LandmarkTracker`: dlib's 68 points, the fallback when mediapipe cannot be imported,
  running dlib's HOG face detector only when tracking is lost, otherwise the 68-point predictor on
  a box placed from the previous frame.

A :class:`LandmarkScheme` says what a tracker's points are: how many, which are the eyes (the
inter-ocular frame the smoothing and the solver scale by) and how much the solver trusts each.
:class:`OneEuroFilter` smooths the landmarks without lag on fast motion.
:class:`scanrig.puppet.VideoPuppeteer` chains a tracker with the pose and expression solve;
:func:`make_tracker` picks one.

Convention: pixel coordinates ``(x, y) = (column, row)``, pixel centres at integers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..core import LID_PAIRS, InputError
from ..landmarks import (
    face_mesh_module,
    face_mesh_points,
    mediapipe_available,
    predictor_model_path,
    quiet_native_stderr,
    shape_plausibility,
)

__all__ = ["DLIB68", "MEDIAPIPE478", "TRACKERS", "LandmarkScheme", "LandmarkTracker", "MeshTracker",
           "OneEuroFilter", "eye_frame", "make_tracker"]


@dataclass(frozen=True, eq=False)
class LandmarkScheme:
    """What a tracker's landmarks are.

    Attributes
    ----------
    name : str
        ``"dlib68"`` or ``"mediapipe478"``.
    count : int
        Landmarks per frame (N).
    right_eye, left_eye : (E,) int arrays
        The points around the subject's right eye (on the image's left in a frontal view) and
        left eye: their centres and the distance between them are the face's frame
        (:func:`eye_frame`).
    confidence : (N,) float64
        The solver's weight per landmark: 1 for points on the skin that a detector places
        well (2 for Face Mesh's eye contours, :data:`MESH_LID_CONFIDENCE`); low for silhouette
        contours (they slide over the face as the head turns, which no fixed 3D landmark model
        follows); 0 for points that are not skin (irises: the gaze is not in the rig).
    lid_pairs : (P, 2) int array
        Facing points of the upper and lower lids, (upper, lower) per row: the eyes' apertures
        (:class:`scanrig.puppet.DenseRefiner`).
    """

    name: str
    count: int
    right_eye: np.ndarray
    left_eye: np.ndarray
    confidence: np.ndarray
    lid_pairs: np.ndarray


def _dlib68() -> LandmarkScheme:
    confidence = np.ones(68)
    # the jaw contour counts 1/50 (in the retargeting benchmark, 0.5 (the chin 1) gave a mean weight
    # error of 0.145 with landmarks alone, 0.1 gave 0.113, 0.02 gave 0.107); the lips see the jaw open
    confidence[0:17] = 0.02
    return LandmarkScheme("dlib68", 68, np.arange(36, 42), np.arange(42, 48), confidence, np.array(LID_PAIRS))


#: Face Mesh points (the topology of ``mediapipe.solutions.face_mesh_connections``): the eye
#: contours, the face oval (a silhouette), the irises.
_MESH_RIGHT_EYE = np.array([7, 33, 133, 144, 145, 153, 154, 155, 157, 158, 159, 160, 161, 163, 173, 246])
_MESH_LEFT_EYE = np.array([249, 263, 362, 373, 374, 380, 381, 382, 384, 385, 386, 387, 388, 390, 398, 466])
_MESH_OVAL = np.array([10, 21, 54, 58, 67, 93, 103, 109, 127, 132, 136, 148, 149, 150, 152, 162, 172, 176, 234,
                       251, 284, 288, 297, 323, 332, 338, 356, 361, 365, 377, 378, 379, 389, 397, 400, 454])
_MESH_IRISES = np.arange(468, 478)
#: Facing upper and lower lid points of the Face Mesh eye contours, three per eye (the middle and
#: either side of it).
_MESH_LID_PAIRS = np.array([[159, 145], [158, 153], [160, 144], [386, 374], [385, 380], [387, 373]])
#: The Face Mesh eye contours' confidence.  The lids are 32 of the 478 points and blink's only
#: evidence besides the flow; at 1 a blink shared its weight with everything that moves the
#: lower lids a little (smile).  Chosen on the subject-video benchmark's tuning seeds 100-105
#: (1 / 1.5 / 2 / 3 / 4: the worst subject's blink correlation 0.81 / 0.85 / 0.86 / 0.83 / 0.70,
#: static columns' MAE 0.027 / 0.029 / 0.026 / 0.026 / 0.032, moving 0.026 / 0.025 / 0.026 /
#: 0.023 / 0.024).
MESH_LID_CONFIDENCE = 2.0


def _mediapipe478() -> LandmarkScheme:
    confidence = np.ones(478)
    confidence[_MESH_OVAL] = 0.02  # as dlib's jaw contour
    confidence[_MESH_IRISES] = 0.0
    confidence[_MESH_RIGHT_EYE] = confidence[_MESH_LEFT_EYE] = MESH_LID_CONFIDENCE
    return LandmarkScheme("mediapipe478", 478, _MESH_RIGHT_EYE, _MESH_LEFT_EYE, confidence, _MESH_LID_PAIRS)


DLIB68 = _dlib68()
MEDIAPIPE478 = _mediapipe478()
#: ``--tracker`` choices: ``auto`` is MediaPipe's Face Mesh when it imports, else dlib.
TRACKERS = ("auto", "mediapipe", "dlib")


def eye_frame(points: np.ndarray, scheme: LandmarkScheme) -> tuple[np.ndarray, float]:
    """The face's frame in an image: the midpoint of the eye centres (2,) and their distance (px, at least 1)."""
    right, left = points[scheme.right_eye].mean(0), points[scheme.left_eye].mean(0)
    return 0.5 * (right + left), max(float(np.linalg.norm(left - right)), 1.0)


def make_tracker(kind: str = "auto", *, static: bool = False):
    """A landmark tracker: ``"mediapipe"`` (:class:`MeshTracker`), ``"dlib"`` (:class:`LandmarkTracker`)
    or ``"auto"`` (MediaPipe when it imports, else dlib).

    ``static``: every image on its own (no tracking from the previous one), for renders that are
    not a video.

    Raises
    ------
    InputError
        An unknown ``kind``, or ``"mediapipe"`` when it cannot be imported (the message says how
        to install it).
    """
    if kind not in TRACKERS:
        raise InputError(None, f"tracker {kind!r}: choose from {', '.join(TRACKERS)}")
    if kind == "dlib" or (kind == "auto" and not mediapipe_available()):
        return LandmarkTracker()
    try:
        face_mesh_module()
    except ImportError as exc:
        raise InputError(None, f"the MediaPipe tracker cannot be imported ({exc}): `make setup` installs it "
                         "(mediapipe 0.10.21 without its declared dependencies), or pass --tracker dlib") from exc
    return MeshTracker(static=static)


class MeshTracker:
    """478 landmarks per video frame from MediaPipe's Face Mesh (legacy solution, model in the wheel).

    In video mode the mesh model runs on a region placed from the previous frame's points and
    the face detector (BlazeFace) only when the face was lost; ``static`` runs the detector on
    every image.  ``refine_landmarks`` (the attention model) places the lips, the lids and the
    irises more precisely: the points the expressions move most.

    Attributes
    ----------
    scheme : LandmarkScheme
        :data:`MEDIAPIPE478`.
    detections, frames : int
        Frames on which the face had to be found afresh (no track from the previous frame), and
        all frames.
    """

    scheme = MEDIAPIPE478
    uses_anchor = False

    def __init__(self, *, static: bool = False, min_detection_confidence: float = 0.5,
                 min_tracking_confidence: float = 0.5):
        self.static = bool(static)
        self.min_detection_confidence = float(min_detection_confidence)
        self.min_tracking_confidence = float(min_tracking_confidence)
        self.previous: np.ndarray | None = None
        self.detections = 0
        self.frames = 0
        self._mesh = None

    def _load(self):
        if self._mesh is None:
            with quiet_native_stderr():
                self._mesh = face_mesh_module().FaceMesh(
                    static_image_mode=self.static, max_num_faces=1, refine_landmarks=True,
                    min_detection_confidence=self.min_detection_confidence,
                    min_tracking_confidence=self.min_tracking_confidence)
        return self._mesh

    def __call__(self, image: np.ndarray, anchor: np.ndarray | None = None) -> tuple[np.ndarray | None, bool]:
        """Landmarks of the face in ``image`` ((H, W, 3) RGB or (H, W) grey, uint8).

        ``anchor`` is ignored (the model tracks its own region).

        Returns
        -------
        (478, 2) float64 or None, bool
            Pixel coordinates (or None: no face), and whether the face had to be found afresh.
        """
        self.frames += 1
        rgb = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB) if image.ndim == 2 else image
        rgb = np.ascontiguousarray(rgb, np.uint8)
        detected = self.static or self.previous is None
        self.detections += int(detected)
        if self.frames == 1:
            with quiet_native_stderr():  # the models load on the first image
                result = self._load().process(rgb)
        else:
            result = self._load().process(rgb)
        pts = face_mesh_points(result, rgb.shape)
        self.previous = pts
        return pts, detected

    def reset(self) -> None:
        self.previous = None

    def close(self) -> None:
        if self._mesh is not None:
            self._mesh.close()
            self._mesh = None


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

    scheme = DLIB68
    uses_anchor = True

    def _load(self):
        if self._models is None:
            import dlib  # heavy: dlib loads its models on first use

            self._models = (dlib.get_frontal_face_detector(), dlib.shape_predictor(str(predictor_model_path())))
        return self._models

    @staticmethod
    def _eye_frame(pts: np.ndarray):
        return eye_frame(pts, DLIB68)

    def _predict(self, gray: np.ndarray, box: tuple[float, float, float, float]) -> np.ndarray:
        import dlib  # heavy: dlib loads its models on first use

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

    def close(self) -> None:
        pass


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
