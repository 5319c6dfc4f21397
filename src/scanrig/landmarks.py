"""Stage 2, scale and landmarks: 68 facial landmarks on each scan, and the scan's unit.

A frontal view of the scan is rendered (orthographic, z-buffered, the scan's own
colours), a 2D landmark detector runs on it (dlib's HOG frontal face detector and
68-point shape predictor by default, anything implementing
:class:`LandmarkDetector` otherwise) and every 2D landmark is lifted onto the
surface through the render's G-buffer.  The distance between the eye corners
then gives the scan's unit (:func:`mm_per_unit`), so every later threshold can be
written in millimetres.

Where detection fails or is wrong, the user writes the landmarks by hand in
``<scan stem>.landmarks.json`` beside the scan; that file always wins
(:func:`load_manual_landmarks`, :func:`landmarks_to_json` writes the same format).

Convention
----------
Landmark indices follow the iBUG 300-W / dlib 68-point order: 0-16 jaw (from
the subject's right to left), 17-21 right brow, 22-26 left brow, 27-35 nose
(30 = tip), 36-41 right eye (36 outer corner, 39 inner), 42-47 left eye (42
inner, 45 outer), 48-67 mouth (48 right corner, 54 left corner).  "Right" is
the **subject's** right, which appears on the left of a (non-mirrored) frontal
image.

The frontal view is an orthographic camera.  ``FrontalView.rotation`` maps scan
coordinates to view coordinates with the OpenCV camera axes: ``x`` to the image
right, ``y`` to the image bottom, ``z`` away from the camera (so smaller ``z`` is
nearer and is the rasteriser's depth).  It is always a proper rotation and the
camera is in front of the face, so the render is never a mirror image.  Image
coordinates are ``xy = scale * (rotation @ p)[:2] + offset`` in pixels, ``x`` =
column, ``y`` = row, pixel centres at integers (see :mod:`scanrig.raster`).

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

Speed (2-core laptop class CPU, 140k triangles, 512 px): a render ~20 ms, dlib
~30 ms, lifting ~2 ms; a y-up or y-down scan takes 2 renders and 2-3
detections, about 110 ms.  A scan without a face costs a few seconds
before the error (every view is tried).
"""

from __future__ import annotations

import importlib.util
import json
import math
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from .errors import InputError, StageError
from .fileio import to_uint8
from .raster import GBuffer, rasterize
from .scans import Scan, shade, uv_to_pixels

#: Number of landmarks (iBUG / dlib 68-point layout).
N_LANDMARKS = 68
#: Index groups of the 68-point layout (subject's right / left).
JAW = tuple(range(0, 17))
RIGHT_BROW = tuple(range(17, 22))
LEFT_BROW = tuple(range(22, 27))
NOSE_BRIDGE = tuple(range(27, 31))
NOSE_BOTTOM = tuple(range(31, 36))
RIGHT_EYE = tuple(range(36, 42))
LEFT_EYE = tuple(range(42, 48))
OUTER_LIPS = tuple(range(48, 60))
INNER_LIPS = tuple(range(60, 68))
NOSE_TIP = 30
#: Outer eye corners (exocanthion) right, left and inner corners (endocanthion).
OUTER_EYE_CORNERS = (36, 45)
INNER_EYE_CORNERS = (39, 42)
MOUTH_CORNERS = (48, 54)

#: Adult outer eye-corner distance, mm (biocular width, about 90-100 mm).
OUTER_EYE_DISTANCE_MM = 95.0
#: Adult inner eye-corner distance, mm (intercanthal width, about 30-35 mm).
INNER_EYE_DISTANCE_MM = 32.5
#: Common units, millimetres per unit.
COMMON_UNITS = {"m": 1000.0, "cm": 10.0, "mm": 1.0, "in": 25.4}
#: An estimate within this factor of a common unit snaps to it.  Neighbouring
#: units (cm, in) are 2.54x apart, so the windows never overlap.
UNIT_SNAP_FACTOR = 1.4

#: A refined view direction this far (degrees) from the rendered one is re-rendered.
REFINE_ANGLE_DEG = 3.0
#: Fraction of the image the landmarks' extent fills in a refined render, and
#: the range accepted without re-rendering.
FACE_FILL = 0.6
FACE_FILL_RANGE = (0.4, 0.8)
#: Fraction of the image the whole mesh fills in a search render.
MESH_FILL = 0.95
#: A detection needs at least this many landmarks on the surface to be accepted.
MIN_VALID = 34


# --------------------------------------------------------------------------------------
# Detector interface
# --------------------------------------------------------------------------------------

@runtime_checkable
class LandmarkDetector(Protocol):
    """Anything that finds 68 iBUG-order landmarks in an RGB image.

    A detector may also provide ``detect_fast(image)``, a cheaper attempt with
    the same contract; :func:`detect_landmarks` then uses it while searching
    for the frontal view and keeps ``detect`` for the last tries.

    Attributes
    ----------
    name : str
        Recorded as :attr:`Landmarks.source`.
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
            import dlib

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
    """

    name = "dlib"

    def __init__(self, *, upsample: tuple[int, ...] = (0, 1), refine_scale: int = 2,
                 predictor_path: Path | None = None):
        self.upsample = tuple(int(u) for u in upsample)
        self.refine_scale = max(1, int(refine_scale))
        self._predictor_path = Path(predictor_path) if predictor_path is not None else None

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
        import dlib

        image = np.ascontiguousarray(_as_rgb_uint8(image))
        detector, predictor = self._models()
        for level in (self.upsample if upsample is None else upsample):
            rects, scores, _ = detector.run(image, int(level), 0.0)
            if len(rects) == 0:
                continue
            big = None
            s = self.refine_scale
            if s > 1:
                import cv2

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
# Frontal view
# --------------------------------------------------------------------------------------

@dataclass
class FrontalView:
    """An orthographic render of a scan and its projection (see the module Convention).

    Attributes
    ----------
    image : (H, W, 3) uint8
        RGB render (the scan's texture or vertex colours, unlit), black background.
    gbuffer : GBuffer
        Triangle and barycentrics per pixel; ``depth`` is view ``z`` in scan units.
    rotation : (3, 3) float64
        Scan frame to view frame, a proper rotation.  Rows are the image-right,
        image-down and away-from-camera directions in the scan frame.
    scale : float
        Pixels per scan unit.
    offset : (2,) float64
        Pixel position of the scan origin's projection.
    """

    image: np.ndarray
    gbuffer: GBuffer
    rotation: np.ndarray
    scale: float
    offset: np.ndarray

    @property
    def direction(self) -> np.ndarray:
        """(3,) unit vector, scan frame: from the scene towards the camera (the face's forward)."""
        return -self.rotation[2]

    @property
    def up(self) -> np.ndarray:
        """(3,) unit vector, scan frame: the image's up."""
        return -self.rotation[1]

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.image.shape[1], self.image.shape[0]

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scan-frame points (N, 3) to image coordinates (N, 2) px and depth (N,) scan units."""
        q = np.asarray(points, dtype=np.float64) @ self.rotation.T
        return q[:, :2] * self.scale + self.offset, q[:, 2]

    def unproject(self, xy: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Image coordinates (N, 2) px and depth (N,) scan units back to scan-frame points (N, 3)."""
        xy = np.asarray(xy, dtype=np.float64)
        q = np.column_stack([(xy - self.offset) / self.scale, np.asarray(depth, dtype=np.float64)])
        return q @ self.rotation


def look_rotation(direction: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) scan -> view looking at a face whose forward is ``direction``.

    Parameters
    ----------
    direction : (3,) float
        Scan frame: from the face towards the camera.
    up : (3,) float
        Scan frame: what should point up in the image (made orthogonal to
        ``direction``; must not be parallel to it).

    Returns
    -------
    (3, 3) float64
        Rows: image right, image down, away from the camera; determinant +1.
    """
    d = _unit(direction)
    u = np.asarray(up, dtype=np.float64)
    u = u - (u @ d) * d
    if np.linalg.norm(u) < 1e-9:
        raise ValueError("view up is parallel to the view direction")
    z = -d
    y = -_unit(u)
    x = np.cross(y, z)
    return np.stack([x, y, z])


def render_frontal(scan: Scan, *, size: int = 512, view_rotation: np.ndarray | None = None,
                   frame_points: np.ndarray | None = None, fill: float | None = None) -> FrontalView:
    """Render an orthographic view of a scan.

    Parameters
    ----------
    scan : Scan
    size : int
        Width and height of the square image, px.
    view_rotation : (3, 3) float, optional
        Scan -> view rotation (see :class:`FrontalView`; must be proper).
        Default: along the scan's mean surface normal, up along
        ``normal x (+x)`` (see the module docstring).
    frame_points : (M, 3) float, optional
        Scan-frame points to centre and fit in the image (default: all
        vertices).
    fill : float, optional
        Fraction of the image the framed points' larger extent spans (default
        0.95 for the whole mesh, 0.6 for ``frame_points``).

    Returns
    -------
    FrontalView
    """
    if view_rotation is None:
        direction, _ = mean_normal(scan)
        view_rotation = look_rotation(direction, _up_candidates(direction)[0])
    rot = np.asarray(view_rotation, dtype=np.float64)
    if rot.shape != (3, 3) or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
        raise ValueError("view_rotation must be a proper 3x3 rotation (a reflection would mirror the face)")
    if fill is None:
        fill = MESH_FILL if frame_points is None else FACE_FILL
    q = scan.vertices @ rot.T
    fq = q if frame_points is None else np.asarray(frame_points, dtype=np.float64).reshape(-1, 3) @ rot.T
    lo, hi = fq[:, :2].min(0), fq[:, :2].max(0)
    extent = float(max(hi - lo))
    scale = fill * size / extent if extent > 0 else 1.0
    offset = np.full(2, (size - 1) / 2.0) - scale * (lo + hi) / 2
    xy = q[:, :2] * scale + offset
    gbuffer = rasterize(xy, q[:, 2], scan.faces, width=size, height=size)
    image = to_uint8(_shade(scan, gbuffer))
    return FrontalView(image=image, gbuffer=gbuffer, rotation=rot, scale=float(scale), offset=offset)


def _shade(scan: Scan, gbuffer: GBuffer) -> np.ndarray:
    """Colour (H, W, 3) float32 of ``scan`` in ``gbuffer`` (as :func:`scanrig.scans.shade`), zeros where empty.

    Interpolates with a small numba loop (~2 ms at 512x512 against ~20 ms for
    :func:`scanrig.raster.interpolate`) and samples the texture with (H, W)
    maps in one cv2.remap (a flattened (H*W, 1) map fails beyond 32767 pixels).
    """
    import cv2

    if scan.has_texture:
        th, tw = scan.texture.shape[:2]
        attributes = uv_to_pixels(scan.uv, tw, th).astype(np.float32)
    else:
        attributes = np.asarray(scan.vertex_colors, dtype=np.float32)
    out = np.zeros(gbuffer.face.shape + (attributes.shape[1],), dtype=np.float32)
    _interp_kernel()(gbuffer.face, gbuffer.bary, np.ascontiguousarray(scan.faces, dtype=np.int64),
                     np.ascontiguousarray(attributes), out)
    if not scan.has_texture:
        return out
    color = cv2.remap(np.ascontiguousarray(scan.texture, dtype=np.float32), np.ascontiguousarray(out[..., 0]),
                      np.ascontiguousarray(out[..., 1]), interpolation=cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REPLICATE)
    color[gbuffer.face < 0] = 0.0
    return color


_INTERP = None


def _interp_kernel():
    """Per-pixel barycentric interpolation of vertex attributes (numba, compiled once, cached on disk)."""
    global _INTERP
    if _INTERP is None:
        import numba

        @numba.njit(cache=True, nogil=True)
        def kernel(face, bary, faces, attributes, out):
            h, w = face.shape
            nc = attributes.shape[1]
            for r in range(h):
                for c in range(w):
                    f = face[r, c]
                    if f < 0:
                        continue
                    i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
                    b0, b1, b2 = bary[r, c, 0], bary[r, c, 1], bary[r, c, 2]
                    for k in range(nc):
                        out[r, c, k] = b0 * attributes[i0, k] + b1 * attributes[i1, k] + b2 * attributes[i2, k]

        _INTERP = kernel
    return _INTERP


def mean_normal(scan: Scan, *, max_faces: int = 30000) -> tuple[np.ndarray, float]:
    """Area-weighted mean surface normal, each triangle's normal turned away from the centroid.

    Parameters
    ----------
    scan : Scan
    max_faces : int
        Larger meshes use every k-th triangle (speed).

    Returns
    -------
    direction : (3,) float64
        Unit vector, scan frame (``+z`` if the mean is zero).
    strength : float
        Length of the mean of unit normals, 0 (closed or flat-symmetric
        surface: no preferred side) to 1 (a flat sheet).
    """
    v = scan.vertices
    faces = scan.faces
    if len(faces) > max_faces:  # an evenly spread subset gives the same mean to well under a degree
        faces = faces[:: int(math.ceil(len(faces) / max_faces))]
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    n = np.cross(b - a, c - a)  # 2 x area, along the winding normal
    area = np.linalg.norm(n, axis=1)
    total = float(area.sum())
    if total <= 0:
        return np.array([0.0, 0.0, 1.0]), 0.0
    centres = (a + b + c) / 3
    centroid = (centres * area[:, None]).sum(0) / total
    side = np.sign(np.einsum("ij,ij->i", centres - centroid, n))
    s = (n * side[:, None]).sum(0)
    norm = float(np.linalg.norm(s))
    if norm <= 1e-12 * total:
        return np.array([0.0, 0.0, 1.0]), 0.0
    return s / norm, norm / total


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
        Landmarks found and on the surface (or given by hand).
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
        xyz = np.array(entry, dtype=np.float64)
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


def lift_to_surface(scan: Scan, view: FrontalView, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lift image points onto the rendered surface.

    Each point is intersected (along the orthographic view ray) with the
    visible triangle containing it among those seen at the nearest pixel and
    its 2x2 neighbourhood, so the result lies exactly on the mesh.

    Parameters
    ----------
    scan : Scan
    view : FrontalView
        A render of ``scan``.
    xy : (N, 2) float
        Image coordinates, px (sub-pixel).

    Returns
    -------
    points : (N, 3) float64
        Scan frame; NaN where invalid.
    valid : (N,) bool
        False where the point is outside the image or its nearest pixel is empty.
    face_ids : (N,) int64
        Triangle hit, ``-1`` where invalid.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    n = len(xy)
    points = np.full((n, 3), np.nan)
    valid = np.zeros(n, dtype=bool)
    face_ids = np.full(n, -1, dtype=np.int64)
    fb = view.gbuffer.face
    h, w = fb.shape
    for i, (x, y) in enumerate(xy):
        if not (np.isfinite(x) and np.isfinite(y)):
            continue
        c, r = int(np.floor(x + 0.5)), int(np.floor(y + 0.5))
        if not (0 <= r < h and 0 <= c < w) or fb[r, c] < 0:
            continue
        cands = [int(fb[r, c])]
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        for rr in (y0, y0 + 1):
            for cc in (x0, x0 + 1):
                if 0 <= rr < h and 0 <= cc < w and fb[rr, cc] >= 0 and int(fb[rr, cc]) not in cands:
                    cands.append(int(fb[rr, cc]))
        tris = scan.faces[cands]  # (K, 3)
        txy, tz = view.project(scan.vertices[tris.ravel()])
        txy, tz = txy.reshape(-1, 3, 2), tz.reshape(-1, 3)
        best, best_depth, best_bary = None, np.inf, None
        for k in range(len(cands)):
            bary = _barycentric(txy[k], np.array([x, y]))
            if bary is None:
                continue
            if bary.min() >= -1e-6:
                z = float(bary @ tz[k])
                if z < best_depth:
                    best, best_depth, best_bary = k, z, bary
        if best is None:  # on an edge between pixels of different triangles: stay on the nearest one
            bary = _barycentric(txy[0], np.array([x, y]))
            if bary is None:
                continue
            bary = np.clip(bary, 0.0, None)
            best, best_bary = 0, bary / bary.sum()
        best_bary = np.clip(best_bary, 0.0, None)
        best_bary /= best_bary.sum()
        points[i] = best_bary @ scan.vertices[tris[best]]
        valid[i] = True
        face_ids[i] = cands[best]
    return points, valid, face_ids


def _barycentric(tri: np.ndarray, p: np.ndarray) -> np.ndarray | None:
    a, b, c = tri
    area2 = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    if abs(area2) < 1e-12:
        return None
    w0 = ((b[0] - p[0]) * (c[1] - p[1]) - (b[1] - p[1]) * (c[0] - p[0])) / area2
    w1 = ((c[0] - p[0]) * (a[1] - p[1]) - (c[1] - p[1]) * (a[0] - p[0])) / area2
    return np.array([w0, w1, 1.0 - w0 - w1])


def detect_landmarks(scan: Scan, *, detector: LandmarkDetector | None = None, size: int = 512) -> Landmarks:
    """68 landmarks of a scan: from ``<stem>.landmarks.json`` when present, else detected.

    Parameters
    ----------
    scan : Scan
    detector : LandmarkDetector, optional
        Default :class:`DlibDetector`.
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
    detector = DlibDetector() if detector is None else detector
    name = str(getattr(detector, "name", type(detector).__name__))

    found, tried, rejected = _search(scan, detector, size)
    if found is None:
        why = f"; {rejected} detection(s) rejected (seen from behind or off the surface)" if rejected else ""
        raise StageError(scan.path, f"no face found in the frontal render ({tried} views tried with the "
                         f"{name} detector, along the scan's mean surface normal and its axes, "
                         f"several image rotations each{why}). {_manual_hint(scan.path)}")
    view, xy, points, valid = found
    for _ in range(2):  # refine: view along the face plane, framed on the face
        frame = _face_frame(points, valid, view.direction)
        if frame is None:
            break
        direction, up = frame
        angle = math.degrees(math.acos(float(np.clip(direction @ view.direction, -1.0, 1.0))))
        fill = float(np.ptp(xy[valid], axis=0).max()) / size
        if angle <= REFINE_ANGLE_DEG and FACE_FILL_RANGE[0] <= fill <= FACE_FILL_RANGE[1]:
            break
        new_view = render_frontal(scan, size=size, view_rotation=look_rotation(direction, up),
                                  frame_points=points[valid])
        new = _try(scan, new_view, detector.detect)
        if new is None or isinstance(new, str):
            break
        view, xy, points, valid = (new_view, *new)
    # Keep every detected 2D point, also those that missed the surface (a hole
    # in the scan): later stages can still use their image position.
    return Landmarks(points=points, valid=valid, image_points=np.asarray(xy, np.float64), source=name, view=view,
                     path=scan.path)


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


def _search(scan: Scan, detector: LandmarkDetector, size: int):
    """Try views until a face is accepted: ((view, xy, points, valid), tries, rejected)."""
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
            result = _try(scan, view, fn)
            if isinstance(result, str):
                rejected += 1
            elif result is not None:
                return (view, *result), tried, rejected
    return None, tried, rejected


def _try(scan: Scan, view: FrontalView, detect):
    """Detect in one view: (xy, points, valid), None (no face) or "rejected"."""
    xy = detect(view.image)
    if xy is None:
        return None
    xy = np.asarray(xy, dtype=np.float64)
    if xy.shape != (N_LANDMARKS, 2):
        raise ValueError(f"landmark detector returned shape {xy.shape}, expected ({N_LANDMARKS}, 2)")
    points, valid, face_ids = lift_to_surface(scan, view, xy)
    # Scans often have holes at the eyes (dark, shiny): one eye corner may miss the surface.
    corners = list(OUTER_EYE_CORNERS + INNER_EYE_CORNERS)
    if valid.sum() < MIN_VALID or not valid[NOSE_TIP] or valid[corners].sum() < 3:
        return "rejected"
    if not _seen_from_front(scan, view, points, face_ids):
        return "rejected"
    return xy, points, valid


def _seen_from_front(scan: Scan, view: FrontalView, points: np.ndarray, face_ids: np.ndarray) -> bool:
    """Is the camera in front of the face (not behind an open scan, which mirrors it)?

    The nose tip is nearer to the camera than the eye corners on a face seen
    from the front; when the relief is too small to tell (a flat scan), the
    triangle winding (counter-clockwise = outward, the OBJ/glTF convention) at
    the nose tip decides.
    """
    _, depth = view.project(np.nan_to_num(points))
    corners = [i for i in OUTER_EYE_CORNERS + INNER_EYE_CORNERS if np.isfinite(points[i]).all()]
    eyes = float(np.mean(depth[corners]))
    width = float(np.ptp(points[corners], axis=0).max())
    relief = (eyes - depth[NOSE_TIP]) / max(width, 1e-12)
    if abs(relief) > 0.05:
        return relief > 0
    a, b, c = scan.vertices[scan.faces[face_ids[NOSE_TIP]]]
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


def _up_candidates(direction: np.ndarray) -> list[np.ndarray]:
    """Image "up" directions to try for a view along ``direction``, likeliest first.

    First ``direction x (+x)`` and its opposite: in a right-handed frame whose
    ``x`` runs to the subject's left this is exactly up, whatever the
    convention (glTF/OpenGL: face +z, up +y; OpenCV camera: face -z, up -y;
    Blender: face -y, up +z).  Then the scan's +y, -y, +z, -z, +x, -x
    projected onto the image plane, skipping those nearly parallel to the
    view and duplicates (at most four in all), then the first one turned by
    45, 135, 225 and 315 degrees.
    """
    d = _unit(direction)
    ups: list[np.ndarray] = []
    eye = np.eye(3)
    natural = np.cross(d, eye[0])
    for axis in (natural, -natural, eye[1], -eye[1], eye[2], -eye[2], eye[0], -eye[0]):
        p = axis - (axis @ d) * d
        if np.linalg.norm(p) < 0.35:
            continue
        p = _unit(p)
        if any(p @ q > math.cos(math.radians(20)) for q in ups):
            continue
        ups.append(p)
        if len(ups) == 4:
            break
    first, side = ups[0], np.cross(d, ups[0])
    for k in range(4):
        a = math.radians(45 + 90 * k)
        p = math.cos(a) * first + math.sin(a) * side
        if all(p @ q < math.cos(math.radians(20)) for q in ups):
            ups.append(p)
    return ups


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


# --------------------------------------------------------------------------------------
# Unit
# --------------------------------------------------------------------------------------

def mm_per_unit(landmarks: Landmarks) -> float:
    """Millimetres per scan unit, from the eye-corner distances.

    The outer (36-45, about 95 mm in adults) and inner (39-42, about 32.5 mm)
    eye-corner distances each give an estimate; their weighted geometric mean
    (outer counts twice) snaps to the nearest of m (1000), cm (10), mm (1) and
    inch (25.4) when within a factor :data:`UNIT_SNAP_FACTOR`; otherwise the
    continuous estimate is returned (a scan in an arbitrary unit).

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


# --------------------------------------------------------------------------------------
# Report drawing
# --------------------------------------------------------------------------------------

_CONTOURS = (JAW, RIGHT_BROW, LEFT_BROW, NOSE_BRIDGE, NOSE_BOTTOM)
_LOOPS = (RIGHT_EYE, LEFT_EYE, OUTER_LIPS, INNER_LIPS)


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
    import cv2

    out = np.ascontiguousarray(_as_rgb_uint8(image)).copy()
    pts = np.asarray(points2d, dtype=np.float64)
    ok = np.isfinite(pts).all(axis=1)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    shift = 4
    fixed = np.round(np.nan_to_num(pts) * (1 << shift)).astype(np.int64)
    radius = max(2, round(min(out.shape[:2]) / 200))
    thick = max(1, radius // 2)
    for group, closed in [(g, False) for g in _CONTOURS] + [(g, True) for g in _LOOPS]:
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
