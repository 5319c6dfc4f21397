"""Stage 2, scale and landmarks: 68 facial landmarks on each scan, and the scan's unit.

A frontal view of the scan is rendered (orthographic, z-buffered, the scan's own
colours), a 2D landmark detector runs on it (dlib's HOG frontal face detector and
68-point shape predictor by default, anything implementing
:class:`LandmarkDetector` otherwise) and every 2D landmark is lifted onto the
surface through the render's G-buffer.  The distance between the eye corners
then gives the scan's unit (:func:`estimate_mm_per_unit`), so every later threshold can be
written in millimetres.

Where detection fails or is wrong, the user writes the landmarks by hand in
``<scan stem>.landmarks.json`` beside the scan; that file always wins
(:func:`load_manual_landmarks`, :func:`landmarks_to_json` writes the same format).

This module is the stage: :class:`Landmarks`, :func:`detect_landmarks`, the
manual JSON (:func:`manual_landmarks_path`, :func:`load_manual_landmarks`,
:func:`landmarks_to_json`), :func:`estimate_mm_per_unit` and :func:`unit_name`.  Its
parts are topic modules, each name re-exported here (``from scanrig.landmarks
import ...`` works for all of them, see ``__all__``):

* :mod:`scanrig.detectors`: the 68-point layout and its index convention, the
  :class:`LandmarkDetector` protocol, :class:`DlibDetector`,
  :func:`shape_plausibility`, :func:`draw_landmarks`;
* :mod:`scanrig.frontal`: :class:`FrontalView` and its camera convention,
  :func:`render_frontal`, :func:`look_rotation`, :func:`mean_normal`,
  :func:`lift_to_surface`;
* :mod:`scanrig.frontal_search`: which way is frontal, the search over views.

Speed (2-core laptop class CPU, 140k triangles, 512 px): a render ~20 ms, dlib
~30 ms, lifting ~2 ms; a y-up or y-down scan takes 2 renders and 2-3
detections, about 110 ms.  A scan without a face costs a few seconds
before the error (every view is tried).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core import INNER_EYE_CORNERS, N_LANDMARKS, OUTER_EYE_CORNERS, InputError, StageError, transform_points
from ..scans import Scan
from .detectors import DlibDetector, LandmarkDetector, MeshDetector, mediapipe_available
from .frontal import FACE_FILL_RANGE, FrontalView, _up_candidates, look_rotation, mean_normal, render_frontal
from .search import REFINE_ANGLE_DEG, _face_frame, _search, detect_in_view

__all__ = [
    "COMMON_UNITS", "INNER_EYE_DISTANCE_MM", "OUTER_EYE_DISTANCE_MM", "UNIT_SNAP_FACTOR", "Landmarks",
    "detect_in_reference_view",
    "detect_landmarks", "landmarks_to_json", "load_manual_landmarks", "manual_landmarks_path", "estimate_mm_per_unit",
    "unit_name",
]

#: Adult outer eye-corner distance, mm (biocular width, about 90-100 mm).
OUTER_EYE_DISTANCE_MM = 95.0
#: Adult inner eye-corner distance, mm (intercanthal width, about 30-35 mm).
INNER_EYE_DISTANCE_MM = 32.5
#: RMS distance (mm) of the 68 landmarks from their centroid: 57.5 median, 51-65 over the tuning
#: population of virtual subjects (seeds 100-111: ICT identity mixes and the built-in head, head
#: scale +-8 %).  Unlike one pair of corners, it does not hang on two points a detector may misplace.
LANDMARK_SPREAD_MM = 57.5
#: Landmarks needed for :data:`LANDMARK_SPREAD_MM` to count (most of the face).
MIN_SPREAD_LANDMARKS = 50
#: Common units, millimetres per unit.
COMMON_UNITS = {"m": 1000.0, "cm": 10.0, "mm": 1.0, "in": 25.4}
#: An estimate within this factor of a common unit snaps to it.  Neighbouring
#: units (cm, in) are 2.54x apart, so the windows never overlap.
UNIT_SNAP_FACTOR = 1.4


# --------------------------------------------------------------------------------------
# Landmarks
# --------------------------------------------------------------------------------------

@dataclass
class Landmarks:
    """68 facial landmarks of one scan.

    Attributes
    ----------
    points : (68, 3) float64
        Scan frame and unit; NaN rows where not valid.
    valid : (68,) bool
        Landmarks found and on the surface (the eye corners and nose points
        also across a small hole of it: :func:`lift_to_surface`,
        ``search.BRIDGED``), or given by hand.
    image_points : (68, 2) float64
        ``(x, y)`` px in ``view``: every detected point, including those that
        fell on a hole of the scan (``valid`` False); NaN where unknown (manual
        landmarks given as ``null``).
    source : str
        ``"manual"`` or the detector's name (``"dlib"``).
    view : FrontalView or None
        The render the landmarks were detected in (or, for manual ones,
        projected into), for the report.
    path : Path or None
        The scan (or manual JSON) they belong to, for messages.
    """

    points: np.ndarray
    valid: np.ndarray
    image_points: np.ndarray
    source: str
    view: FrontalView | None = None
    path: Path | None = field(default=None)


def manual_landmarks_path(scan_path: str | Path) -> Path:
    """``<scan stem>.landmarks.json`` beside the scan."""
    scan_path = Path(scan_path)
    return scan_path.with_name(f"{scan_path.stem}.landmarks.json")


def _manual_hint(scan_path: Path | None) -> str:
    stem = Path(scan_path).stem if scan_path is not None else "<scan stem>"
    return (f"To give landmarks by hand, write {stem}.landmarks.json beside the scan with "
            '{"points": [[x,y,z], ...]} (68 points in the iBUG/dlib order, scan frame and unit; '
            "null for unknown)")


def load_manual_landmarks(path: Path, n_vertices_hint: int | None = None) -> Landmarks:
    """Read hand-given landmarks: ``{"points": [[x, y, z] | null, ... 68 entries]}``.

    Parameters
    ----------
    path : Path
        The JSON file (normally ``<scan stem>.landmarks.json``).
    n_vertices_hint : int, optional
        The scan's vertex count; only used to word the error when an entry
        is a single integer (a vertex index instead of coordinates).

    Returns
    -------
    Landmarks
        ``points`` (68, 3) in the scan's frame and unit as written, NaN for
        ``null``; ``source="manual"``, no view, NaN ``image_points``.

    Raises
    ------
    InputError
        Naming the JSON: unreadable, not JSON, no ``points`` list, not 68
        entries, an entry not ``null`` or three finite numbers, no point at all.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot be read ({exc})") from exc

    def no_constants(name):
        raise ValueError(f"{name} is not a number")

    try:
        data = json.loads(text, parse_constant=no_constants)
    except json.JSONDecodeError as exc:
        raise InputError(path, f"is not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from exc
    except ValueError as exc:
        raise InputError(path, f"holds {exc}: coordinates must be finite numbers (use null for an unknown point)") \
            from exc
    if not isinstance(data, dict) or "points" not in data:
        raise InputError(path, 'must be a JSON object with a "points" list: {"points": [[x,y,z] or null, ...]}')
    entries = data["points"]
    if not isinstance(entries, list):
        raise InputError(path, '"points" must be a list of 68 entries, each [x, y, z] or null')
    if len(entries) != N_LANDMARKS:
        raise InputError(path, f'"points" has {len(entries)} entries; it needs exactly {N_LANDMARKS} '
                         "(the iBUG/dlib order; null for a point you do not know)")
    points = np.full((N_LANDMARKS, 3), np.nan)
    for i, entry in enumerate(entries):
        if entry is None:
            continue
        if isinstance(entry, bool) or not isinstance(entry, list):
            hint = ""
            if (isinstance(entry, int) and not isinstance(entry, bool) and n_vertices_hint is not None
                    and 0 <= entry < n_vertices_hint):
                hint = " (it looks like a vertex index; give that vertex's coordinates instead)"
            raise InputError(path, f"point {i} is {json.dumps(entry)}, not [x, y, z] or null{hint}")
        if len(entry) != 3 or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in entry):
            raise InputError(path, f"point {i} is {json.dumps(entry)}: it must be three numbers [x, y, z] or null")
        try:
            xyz = np.array([float(c) for c in entry], dtype=np.float64)
        except OverflowError:  # an integer too large for a float
            raise InputError(path, f"point {i} has a non-finite coordinate") from None
        if not np.isfinite(xyz).all():
            raise InputError(path, f"point {i} has a non-finite coordinate")
        points[i] = xyz
    valid = np.isfinite(points).all(axis=1)
    if not valid.any():
        raise InputError(path, "every point is null: give at least the eye corners (36, 39, 42, 45)")
    return Landmarks(points=points, valid=valid, image_points=np.full((N_LANDMARKS, 2), np.nan),
                     source="manual", view=None, path=path)


def landmarks_to_json(landmarks: Landmarks) -> str:
    """The manual-landmarks JSON for ``landmarks`` (a starting point for hand edits)."""
    pts = [[round(float(c), 6) for c in p] if ok else None for p, ok in zip(landmarks.points, landmarks.valid)]
    return json.dumps({"points": pts}, indent=1) + "\n"


#: A refined view whose "up" is this far (degrees) from the face's is re-rendered upright.
REFINE_ROLL_DEG = 5.0

#: The MediaPipe fallback's detections must have their nose this many inter-ocular distances
#: in front of the eye corners (:func:`scanrig.landmarks.detect_in_view`): MediaPipe's detector
#: takes a ball painted with blobs for a face (0.10-0.12 there; 0.42-0.80 on the tuning
#: subjects' scans).
MESH_MIN_NOSE_DEPTH = 0.25
#: :class:`DlibDetector`'s ``min_face_px`` on this stage's renders: the face fills most of a
#: frontal render (its HOG box 258-372 px wide in a 512-px render on the tuning subjects), so
#: the HOG search starts four pyramid levels down (boxes of 151 px and more) and falls back to
#: the whole pyramid only where that finds nothing; it finds the same boxes either way.
RENDER_MIN_FACE_PX = 160


def detect_landmarks(scan: Scan, *, detector: LandmarkDetector | None = None, size: int = 512) -> Landmarks:
    """68 landmarks of a scan: from ``<stem>.landmarks.json`` when present, else detected.

    Parameters
    ----------
    scan : Scan
    detector : LandmarkDetector, optional
        Default :class:`DlibDetector`, and :class:`MeshDetector` (MediaPipe) when it finds no face
        in any view.
    size : int
        Render size, px (square).

    Returns
    -------
    Landmarks
        Scan frame and unit.  Detected landmarks carry the final frontal view
        they were found in; manual ones a view along their face plane.

    Raises
    ------
    StageError
        Naming the scan when no face is found in any view tried; the message
        says how to give the landmarks by hand.
    InputError
        Naming the JSON when the manual file is malformed or its points lie
        outside the scan.
    """
    manual = manual_landmarks_path(scan.path)
    if manual.is_file():
        return _use_manual(scan, manual, size)
    default = detector is None
    detector = DlibDetector(min_face_px=RENDER_MIN_FACE_PX) if default else detector
    name = str(getattr(detector, "name", type(detector).__name__))

    found, tried, rejected = _search(scan, detector, size)
    nose_check = None
    if found is None and default and mediapipe_available():
        # dlib's HOG detector misses some faces (a holed, noisy scan of a dark face) that
        # MediaPipe's finds; its points are mapped onto dlib's 68 (MESH_TO_IBUG68)
        fallback = MeshDetector()
        found, tried_mesh, rejected_mesh = _search(scan, fallback, size, min_nose_depth=MESH_MIN_NOSE_DEPTH)
        tried, rejected = tried + tried_mesh, rejected + rejected_mesh
        if found is not None:
            detector, name, nose_check = fallback, f"{fallback.name} (dlib found no face)", MESH_MIN_NOSE_DEPTH
        else:
            name = "dlib and mediapipe"
    if found is None:
        why = f"; {rejected} detection(s) rejected (seen from behind or off the surface)" if rejected else ""
        raise StageError(scan.path, f"no face found in the frontal render ({tried} views tried with the "
                         f"{name} detector, along the scan's mean surface normal and its axes, "
                         f"several image rotations each{why}). {_manual_hint(scan.path)}")
    view, xy, points, valid, on_mesh = found
    for _ in range(2):  # refine: view along the face plane, framed on the face
        # from the points on the mesh where there are enough: a corner bridged across a hole has
        # only the hole's plane for its depth, which tilts the face's frame
        frame = _face_frame(points, valid & on_mesh, view.direction) or _face_frame(points, valid, view.direction)
        if frame is None:
            break
        direction, up = frame
        angle = math.degrees(math.acos(float(np.clip(direction @ view.direction, -1.0, 1.0))))
        roll = math.degrees(math.acos(float(np.clip(up @ view.up, -1.0, 1.0))))  # a face found in a turned view
        fill = float(np.ptp(xy[valid], axis=0).max()) / size
        if angle <= REFINE_ANGLE_DEG and roll <= REFINE_ROLL_DEG and FACE_FILL_RANGE[0] <= fill <= FACE_FILL_RANGE[1]:
            break
        new_view = render_frontal(scan, size=size, view_rotation=look_rotation(direction, up),
                                  frame_points=points[valid])
        new = detect_in_view(scan, new_view, detector.detect, min_nose_depth=nose_check)
        if new is None or isinstance(new, str):
            break
        view, xy, points, valid, on_mesh = (new_view, *new)
    # Keep every detected 2D point, also those that missed the surface (a hole
    # in the scan): later stages can still use their image position.
    return Landmarks(points=points, valid=valid, image_points=np.asarray(xy, np.float64), source=name, view=view,
                     path=scan.path)


def detect_in_reference_view(scan: Scan, to_reference: np.ndarray, view_rotation: np.ndarray,
                             frame_points: np.ndarray, *, detector: LandmarkDetector | None = None,
                             size: int = 512) -> Landmarks | None:
    """Landmarks of an aligned expression, detected in the view its neutral's were.

    :func:`detect_landmarks` searches for a view of each scan on its own.  On a
    face turned away from the sensor, or a wide-open jaw, the search can settle
    on an oblique view (one population subject's jawOpen: 40 degrees off, its
    points 38 map pixels from the truth against 11 for its neutral's), and a
    detector places the jaw line, lids and lips differently in different views.
    Once the expression is rigidly aligned, the neutral's own final view is
    known for it too: rendered there, with the same framing, the same detector
    sees it as it saw the neutral, so what differs between the two detections
    is what the face did.

    Parameters
    ----------
    scan : Scan
        The expression, in its own frame and unit.
    to_reference : (4, 4) float
        Its scan coordinates to the reference (neutral's) frame, unit included (a similarity).
    view_rotation : (3, 3) float
        The neutral's final view (:attr:`FrontalView.rotation`), reference frame.
    frame_points : (M, 3) float
        The neutral's valid landmarks, reference frame: what that view was framed on.
    detector : LandmarkDetector, optional
        Default :class:`DlibDetector`.
    size : int
        Render size, px (the neutral's).

    Returns
    -------
    Landmarks or None
        In the expression's own frame and unit, ``view`` the render (reference
        frame); None when no face is accepted in that view
        (:func:`detect_in_view`), and the caller keeps the searched detection.
    """
    m = np.asarray(to_reference, dtype=np.float64)
    moved = dataclasses.replace(scan, vertices=transform_points(m, scan.vertices))
    detector = DlibDetector(min_face_px=RENDER_MIN_FACE_PX) if detector is None else detector
    view = render_frontal(moved, size=size, view_rotation=view_rotation, frame_points=frame_points)
    # framed as the neutral's face was, the face is large: the detector's cheap variant suffices
    found = detect_in_view(moved, view, getattr(detector, "detect_fast", detector.detect),
                           min_nose_depth=MESH_MIN_NOSE_DEPTH if isinstance(detector, MeshDetector) else None)
    if found is None or isinstance(found, str):
        return None
    xy, points, valid, _ = found
    own = np.where(valid[:, None], transform_points(np.linalg.inv(m), np.nan_to_num(points)), np.nan)
    name = str(getattr(detector, "name", type(detector).__name__))
    return Landmarks(points=own, valid=valid.copy(), image_points=np.asarray(xy, np.float64),
                     source=f"{name}, neutral's view", view=view, path=scan.path)


def _use_manual(scan: Scan, manual: Path, size: int) -> Landmarks:
    lm = load_manual_landmarks(manual, len(scan.vertices))
    lo, hi = scan.vertices.min(0), scan.vertices.max(0)
    margin = 0.25 * float(np.linalg.norm(hi - lo))
    p = lm.points[lm.valid]
    outside = ((p < lo - margin) | (p > hi + margin)).any(axis=1)
    if outside.any():
        idx = np.flatnonzero(lm.valid)[outside]
        raise InputError(manual, f"points {', '.join(map(str, idx[:8]))}{'...' if len(idx) > 8 else ''} lie far "
                         f"outside the scan {scan.path.name} (bounding box {np.round(lo, 4).tolist()} to "
                         f"{np.round(hi, 4).tolist()}): they must be in the scan's own frame and unit")
    direction, _ = mean_normal(scan)
    frame = _face_frame(lm.points, lm.valid, direction)
    if frame is None:
        rot = look_rotation(direction, _up_candidates(direction)[0])
        view = render_frontal(scan, size=size, view_rotation=rot)
    else:
        view = render_frontal(scan, size=size, view_rotation=look_rotation(*frame), frame_points=p)
    xy, _ = view.project(np.where(lm.valid[:, None], lm.points, 0.0))
    lm.image_points = np.where(lm.valid[:, None], xy, np.nan)
    lm.view = view
    return lm


# --------------------------------------------------------------------------------------
# Unit
# --------------------------------------------------------------------------------------

def estimate_mm_per_unit(landmarks: Landmarks) -> float:
    """Millimetres per scan unit, from the face's size.

    The outer (36-45, about 95 mm in adults) and inner (39-42, about 32.5 mm)
    eye-corner distances and, with at least :data:`MIN_SPREAD_LANDMARKS` known
    landmarks, their spread (:data:`LANDMARK_SPREAD_MM`) each give an
    estimate; their weighted geometric mean (outer corners and spread count
    twice) snaps to the nearest of m (1000), cm (10), mm (1) and inch (25.4)
    when within a factor :data:`UNIT_SNAP_FACTOR`; otherwise the continuous
    estimate is returned (a scan in an arbitrary unit).

    Parameters
    ----------
    landmarks : Landmarks
        Scan frame and unit.

    Returns
    -------
    float
        mm per scan unit.

    Raises
    ------
    StageError
        If neither pair of eye corners is valid (naming the landmarks' scan).
    """
    logs, weights = [], []
    for (i, j), mm, weight in ((OUTER_EYE_CORNERS, OUTER_EYE_DISTANCE_MM, 2.0),
                               (INNER_EYE_CORNERS, INNER_EYE_DISTANCE_MM, 1.0)):
        if landmarks.valid[i] and landmarks.valid[j]:
            dist = float(np.linalg.norm(landmarks.points[i] - landmarks.points[j]))
            if dist > 0 and np.isfinite(dist):
                logs.append(math.log(mm / dist))
                weights.append(weight)
    known = landmarks.points[landmarks.valid & np.isfinite(landmarks.points).all(axis=1)]
    if logs and len(known) >= MIN_SPREAD_LANDMARKS:
        spread = float(np.sqrt(np.mean(np.sum((known - known.mean(axis=0)) ** 2, axis=1))))
        if spread > 0:
            logs.append(math.log(LANDMARK_SPREAD_MM / spread))
            weights.append(2.0)
    if not logs:
        raise StageError(landmarks.path, "cannot infer the scan's unit: the eye corners (landmarks 36, 39, 42, 45) "
                         f"are not known. {_manual_hint(landmarks.path)}")
    estimate = math.exp(float(np.average(logs, weights=weights)))
    best = min(COMMON_UNITS.values(), key=lambda u: abs(math.log(estimate / u)))
    if abs(math.log(estimate / best)) <= math.log(UNIT_SNAP_FACTOR):
        return float(best)
    return estimate


def unit_name(mm_per_unit: float) -> str:
    """``"m"``, ``"cm"``, ``"mm"``, ``"in"`` for those exact scales, else ``"unit"``."""
    for name, value in COMMON_UNITS.items():
        if math.isclose(mm_per_unit, value, rel_tol=1e-9):
            return name
    return "unit"
