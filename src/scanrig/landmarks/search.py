"""Stage 2's view search: which way a scan's face looks, found by trying views.

:func:`scanrig.landmarks.detect_landmarks` calls :func:`_search` for the
first view with an accepted face, then refines the view along
:func:`_face_frame` of the 3D landmarks, re-detecting with :func:`detect_in_view`.  The
schedule of views, the test that accepts a detection (enough landmarks on the
surface, the face seen from the front) and the face frame are one topic, kept
apart from the stage module so it stays short; the names are re-exported by
:mod:`scanrig.landmarks` (``landmarks.detect_in_view`` is used by the tests).

Which way is frontal
--------------------
Scans arrive in any frame (an RGB-D camera's: ``y`` down, face towards ``-z``;
glTF tools': ``y`` up, face towards ``+z``; photogrammetry: anything).  The face
is assumed to look roughly along the scan's area-weighted mean surface normal
(normals oriented away from the centroid, so the triangle winding does not
matter).  Views along it (and its opposite, and the frame's axes when the mean
normal is weak, as for a closed head) are tried with the image's "up" along
``direction x (+x)`` (exactly up in the glTF, OpenCV and Blender conventions
alike), its opposite, the scan's ``+y``, ``-y``, ``+z``, ``-z``, ``+x``, ``-x``
(projected onto the image plane) and then at 45 degree steps, until a face is found whose nose is nearer to
the camera than its eye corners (a face seen from behind through an open scan
is a mirror image and is rejected).  The view is then refined from the 3D
landmarks (normal of the eye-corner/mouth plane, eye-to-mouth "up", framing on
the face) and the face detected again, so the final render is truly frontal.
Per direction the detector's cheap variant (``detect_fast``: dlib without
upsampling) sweeps every rotation before the full one (upsampling, for small
faces) retries the four axis-aligned ones.
"""

from __future__ import annotations

import math

import numpy as np

from ..core import INNER_EYE_CORNERS, MOUTH_CORNERS, N_LANDMARKS, NOSE_TIP, OUTER_EYE_CORNERS

#: The nose points that tell the front of a face from its back (the tip first; a scan may have a
#: hole under the tip, or the detector put it a little off the surface, as in ICT's noseSneer_L).
NOSE_POINTS = (NOSE_TIP, 33, 29, 32, 34)
from ..scans import Scan
from .detectors import LandmarkDetector
from .frontal import FrontalView, _unit, _up_candidates, lift_to_surface, look_rotation, mean_normal, render_frontal

__all__ = ["MIN_VALID", "REFINE_ANGLE_DEG"]

#: A refined view direction this far (degrees) from the rendered one is re-rendered.
REFINE_ANGLE_DEG = 3.0
#: A detection needs at least this many landmarks on the surface to be accepted.
MIN_VALID = 34
#: The landmarks lifted across a small hole of the scan when they fall on one
#: (:func:`scanrig.landmarks.lift_to_surface`): the eye corners and nose points that decide
#: whether a face is accepted and give the unit (an RGB-D scan's holes are at dark, shiny eyes).
#: The others stay invalid on a hole, as the later stages expect.
BRIDGED = OUTER_EYE_CORNERS + INNER_EYE_CORNERS + NOSE_POINTS


def _search(scan: Scan, detector: LandmarkDetector, size: int, *, min_nose_depth: float | None = None):
    """Try views until a face is accepted: ((view, xy, points, valid, on_mesh), tries, rejected).

    ``min_nose_depth``: see :func:`detect_in_view`."""
    direction, strength = mean_normal(scan)
    directions = [direction, -direction]
    if strength < 0.25:  # closed or nearly symmetric surface: also try the frame's axes
        for axis in (np.eye(3)[2], -np.eye(3)[2], -np.eye(3)[1], np.eye(3)[1], np.eye(3)[0], -np.eye(3)[0]):
            if all(axis @ d < math.cos(math.radians(30)) for d in directions):
                directions.append(axis)
    fast = getattr(detector, "detect_fast", None)
    # (detect function, direction index, up indices).  The natural up of the likeliest direction is
    # tried with the full detector before any rotated view: a fast sweep of rotated views can return
    # a false face (dlib at upsample 0 sometimes misses a real one that upsample 1 finds).  Then a
    # fast sweep of all image rotations, the full detector on the four axis-aligned ones (a small
    # face needs upsampling), the same for the opposite direction, then a fast sweep of the axes.
    if callable(fast):
        schedule = [(fast, 0, range(1)), (detector.detect, 0, range(1)), (fast, 0, range(1, 8)),
                    (detector.detect, 0, range(1, 4)), (fast, 1, range(8)), (detector.detect, 1, range(4))]
        schedule += [(fast, i, range(8)) for i in range(2, len(directions))]
    else:
        schedule = [(detector.detect, i, range(8)) for i in range(len(directions))]
    cache: dict[int, dict[int, FrontalView]] = {}  # renders of the axis-aligned ups, reused by the full pass
    tried = rejected = 0
    for fn, di, up_indices in schedule:
        d = directions[di]
        views = cache.setdefault(di, {})
        ups = _up_candidates(d)
        for ui in up_indices:
            if ui >= len(ups):
                break
            view = views.get(ui)
            if view is None:
                view = render_frontal(scan, size=size, view_rotation=look_rotation(d, ups[ui]))
                if ui < 4:
                    views[ui] = view
            tried += 1
            result = detect_in_view(scan, view, fn, min_nose_depth=min_nose_depth)
            if isinstance(result, str):
                rejected += 1
            elif result is not None:
                return (view, *result), tried, rejected
    return None, tried, rejected


def detect_in_view(scan: Scan, view: FrontalView, detect, *, min_nose_depth: float | None = None):
    """Detect in one view: (xy, points, valid, on_mesh), None (no face) or "rejected".

    ``on_mesh`` (68,) bool: the valid points that lie on a triangle, not bridged across a hole
    (:data:`BRIDGED`).

    ``min_nose_depth``: also reject a detection whose nose tip (lifted onto the surface) is
    less than this many inter-ocular distances in front of its eye corners, towards the camera
    (faces: 0.4-0.8; a ball painted with blobs, which MediaPipe's detector may take for a face:
    0.1).  None: no such test (dlib's detections are ranked by :func:`shape_plausibility`).
    """
    xy = detect(view.image)
    if xy is None:
        return None
    xy = np.asarray(xy, dtype=np.float64)
    if xy.shape != (N_LANDMARKS, 2):
        raise ValueError(f"landmark detector returned shape {xy.shape}, expected ({N_LANDMARKS}, 2)")
    points, valid, face_ids = lift_to_surface(scan, view, xy, bridge=BRIDGED)
    # Scans often have holes at the eyes (dark, shiny): one eye corner may miss the surface.
    corners = list(OUTER_EYE_CORNERS + INNER_EYE_CORNERS)
    nose = next((i for i in NOSE_POINTS if valid[i]), None)
    if valid.sum() < MIN_VALID or nose is None or valid[corners].sum() < 3:
        return "rejected"
    if not _seen_from_front(scan, view, points, face_ids, nose):
        return "rejected"
    if min_nose_depth is not None and not _nose_depth(view, points, valid, nose) >= min_nose_depth:
        return "rejected"
    return xy, points, valid, face_ids >= 0


def _nose_depth(view: FrontalView, points: np.ndarray, valid: np.ndarray, nose: int) -> float:
    """How far the nose point is in front of the eye corners, towards the camera, in
    inter-ocular distances (NaN without an eye corner on each side)."""
    right = [i for i in (36, 39) if valid[i]]
    left = [i for i in (42, 45) if valid[i]]
    if not right or not left:
        return float("nan")
    iod = float(np.linalg.norm(points[left].mean(0) - points[right].mean(0)))
    eyes = points[right + left].mean(0)
    towards_camera = np.asarray(view.direction, np.float64) / np.linalg.norm(view.direction)  # out of the face
    return float((points[nose] - eyes) @ towards_camera / max(iod, 1e-12))


def _seen_from_front(scan: Scan, view: FrontalView, points: np.ndarray, face_ids: np.ndarray, nose: int) -> bool:
    """Is the camera in front of the face (not behind an open scan, which mirrors it)?

    The nose (landmark ``nose``: the tip, else the first of :data:`NOSE_POINTS`
    on the surface) is nearer to the camera than the eye corners on a face seen
    from the front; when the relief is too small to tell (a flat scan), the
    triangle winding (counter-clockwise = outward, the OBJ/glTF convention) at
    that nose point decides.
    """
    _, depth = view.project(np.nan_to_num(points))
    corners = [i for i in OUTER_EYE_CORNERS + INNER_EYE_CORNERS if np.isfinite(points[i]).all()]
    eyes = float(np.mean(depth[corners]))
    width = float(np.ptp(points[corners], axis=0).max())
    relief = (eyes - depth[nose]) / max(width, 1e-12)
    if abs(relief) > 0.05:
        return relief > 0
    on_mesh = [i for i in (nose, *NOSE_POINTS) if face_ids[i] >= 0]  # not bridged across a hole
    if not on_mesh:
        return relief > 0
    a, b, c = scan.vertices[scan.faces[face_ids[on_mesh[0]]]]
    return float(np.cross(b - a, c - a) @ view.direction) >= 0


def _face_frame(points: np.ndarray, valid: np.ndarray, towards: np.ndarray):
    """(forward, up) of a face from its eye corners and mouth corners, or None.

    ``forward`` is the normal of the eye-corner / mouth-corner plane, on the
    side of ``towards``; ``up`` runs from the mouth to the eyes, orthogonal to it.
    """
    right_eye = [i for i in (36, 39) if valid[i]]
    left_eye = [i for i in (42, 45) if valid[i]]
    mouth = [i for i in MOUTH_CORNERS + (51, 57) if valid[i]]
    if not right_eye or not left_eye or not mouth:
        return None
    r, l = points[right_eye].mean(0), points[left_eye].mean(0)
    m = points[mouth].mean(0)
    across = l - r
    up = (r + l) / 2 - m
    forward = np.cross(across, up)
    if np.linalg.norm(forward) < 1e-12 * max(np.linalg.norm(across) * np.linalg.norm(up), 1e-300):
        return None
    forward = _unit(forward)
    if forward @ towards < 0:
        forward = -forward
    up = up - (up @ forward) * forward
    if np.linalg.norm(up) < 1e-12:
        return None
    return forward, _unit(up)
