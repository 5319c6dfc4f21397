"""Landmark tracking for ``scanrig puppet``: 68 landmarks per video frame, smoothed over time.

:class:`LandmarkTracker` runs dlib's HOG face detector only when tracking is
lost, otherwise the 68-point predictor on a box placed from the previous
frame; :class:`OneEuroFilter` smooths the landmarks without lag on fast
motion.  :class:`scanrig.retarget.VideoPuppeteer` chains the two with the pose
and expression solve of :mod:`scanrig.retarget`; :mod:`scanrig.puppet`
re-exports these names.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..landmarks import predictor_model_path, shape_plausibility

__all__ = ["LandmarkTracker", "OneEuroFilter"]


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
            import dlib  # heavy: dlib loads its models on first use

            self._models = (dlib.get_frontal_face_detector(), dlib.shape_predictor(str(predictor_model_path())))
        return self._models

    @staticmethod
    def _eye_frame(pts: np.ndarray):
        c = 0.5 * (pts[36:42].mean(0) + pts[42:48].mean(0))
        iod = float(np.linalg.norm(pts[42:48].mean(0) - pts[36:42].mean(0)))
        return c, max(iod, 1.0)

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
