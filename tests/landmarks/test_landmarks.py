"""Stage 2: frontal render, landmark detection and lifting, manual landmarks, unit.

The test subject is the public-domain ``skimage.data.astronaut()`` portrait
mapped (through UVs) onto a gently curved height field with a nose bump, so the
photo's pixel grid maps linearly to the mesh's x and y: dlib's landmarks on the
photo itself are ground truth for the lifted 3D landmarks.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from scanrig import landmarks as L
from scanrig.core import InputError, StageError, sample_texture
from scanrig.scans import Scan, uv_to_pixels

# The photo's outer eye corners are 60 px apart: 95 mm, an adult's.
MM_PER_PX = 95.0 / 60.0
CROP = (40, 240, 140, 300)  # rows r0:r1, cols c0:c1 of the 512x512 photo around the face
NOSE_PX = (127.0, 225.0)  # (row, col) of the nose tip in the photo: the mesh origin


def photo() -> np.ndarray:
    import skimage.data

    return skimage.data.astronaut()


def face_scan(path: Path, nx: int = 120, ny: int = 150, *, vertex_colors: bool = False,
              crop: tuple[int, int, int, int] = CROP) -> Scan:
    """The portrait on a height field, mm, y up, face towards +z, x = subject's left (glTF-like).

    Triangles are counter-clockwise seen from the front.  ``crop`` (rows r0:r1, cols c0:c1)
    is the part of the photo used.
    """
    r0, r1, c0, c1 = crop
    tex = photo()[r0:r1, c0:c1].astype(np.float32) / 255.0
    h, w = tex.shape[:2]
    cc, rr = np.meshgrid(np.linspace(-0.5, w - 0.5, nx), np.linspace(-0.5, h - 0.5, ny))
    x = (cc + c0 - NOSE_PX[1]) * MM_PER_PX
    y = -(rr + r0 - NOSE_PX[0]) * MM_PER_PX
    xc, yc = x - x.mean(), y - y.mean()
    z = -xc**2 / 220.0 - yc**2 / 520.0 + 18.0 * np.exp(-(x**2 / 162.0 + (y - 12.0) ** 2 / 512.0))
    vertices = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    uv = np.column_stack([(cc.ravel() + 0.5) / w, 1.0 - (rr.ravel() + 0.5) / h]).astype(np.float32)
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.column_stack([a, c, b]), np.column_stack([b, c, d])]).astype(np.int64)
    if vertex_colors:
        colors = sample_texture(tex, uv_to_pixels(uv, w, h))
        return Scan(name=path.stem, path=path, vertices=vertices, faces=faces, vertex_colors=colors)
    return Scan(name=path.stem, path=path, vertices=vertices, faces=faces, uv=uv, texture=tex)


def posed(scan: Scan, rotation: np.ndarray, translation, scale: float, path: Path, *,
          flip_winding: bool = False) -> Scan:
    """``scan`` moved to another frame and unit: ``p' = scale * R p + t``."""
    vertices = scale * scan.vertices @ np.asarray(rotation).T + np.asarray(translation, dtype=float)
    faces = scan.faces[:, ::-1].copy() if flip_winding else scan.faces
    return Scan(name=path.stem, path=path, vertices=vertices, faces=faces, uv=scan.uv, texture=scan.texture,
                vertex_colors=scan.vertex_colors)


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("scans")


@pytest.fixture(scope="module")
def base(folder) -> Scan:
    return face_scan(folder / "neutral.obj")


@pytest.fixture(scope="module")
def base_landmarks(base) -> L.Landmarks:
    return L.detect_landmarks(base)


@pytest.fixture(scope="module")
def photo_truth() -> np.ndarray:
    """(68, 2) mm: dlib's landmarks on the photo itself, mapped to the mesh's (x, y)."""
    p = L.DlibDetector().detect(photo())
    assert p is not None
    return np.column_stack([(p[:, 0] - NOSE_PX[1]) * MM_PER_PX, -(p[:, 1] - NOSE_PX[0]) * MM_PER_PX])


# --------------------------------------------------------------------------------------
# Detection and lifting
# --------------------------------------------------------------------------------------

def test_landmarks_found_on_the_surface_where_the_face_is(base, base_landmarks, photo_truth):
    lm = base_landmarks
    assert lm.source == "dlib"
    assert lm.valid.all() and lm.points.shape == (68, 3) and np.isfinite(lm.points).all()
    # on the mesh
    mesh = trimesh.Trimesh(base.vertices, base.faces, process=False)
    _, dist, _ = trimesh.proximity.closest_point(mesh, lm.points)
    assert dist.max() < 1e-6
    # consistent with the render they were found in: the orthographic ray through each image point
    xy, _ = lm.view.project(lm.points)
    np.testing.assert_allclose(xy, lm.image_points, atol=1e-6)
    # where the features are: the photo's own landmarks, mapped linearly onto the mesh
    err = np.linalg.norm(lm.points[:, :2] - photo_truth, axis=1)
    assert np.median(err) < 1.5, err
    assert err[17:].max() < 4.0, err  # brows, nose, eyes, mouth
    # not mirrored: the subject's right eye (36-41) is at -x in this frame, the left (42-47) at +x
    assert lm.points[36, 0] < -30 and lm.points[45, 0] > 30
    assert lm.points[39, 0] < lm.points[42, 0]
    # the render is frontal: view along +z, image up along +y, within a few degrees
    assert lm.view.direction @ np.array([0, 0, 1.0]) > np.cos(np.radians(10))
    assert lm.view.up @ np.array([0, 1.0, 0]) > np.cos(np.radians(10))


POSES = {
    # RGB-D camera frame: y down, z forward, the face looks towards -z, 60 cm away
    "opencv_camera_mm": (np.diag([1.0, -1.0, -1.0]), [10.0, -20.0, 600.0], 1.0),
    "y_up_metres": (np.eye(3), [0.1, 1.6, 0.0], 0.001),
    "rotated_20deg_about_y": (Rotation.from_euler("y", 20, degrees=True).as_matrix(), [5.0, 0.0, -3.0], 1.0),
    "z_up_cm": (Rotation.from_euler("x", 90, degrees=True).as_matrix(), [0.0, 0.0, 150.0], 0.1),
    "arbitrary_inches": (Rotation.random(random_state=3).as_matrix(), [2.0, -1.0, 7.0], 1 / 25.4),
}
UNITS = {"opencv_camera_mm": 1.0, "y_up_metres": 1000.0, "rotated_20deg_about_y": 1.0, "z_up_cm": 10.0,
         "arbitrary_inches": 25.4}


@pytest.mark.parametrize("pose", sorted(POSES))
def test_landmarks_consistent_across_frames_and_units(pose, base, base_landmarks, folder):
    rotation, translation, scale = POSES[pose]
    scan = posed(base, rotation, translation, scale, folder / f"{pose}.obj")
    lm = L.detect_landmarks(scan)
    assert lm.valid.sum() >= 66
    back = ((lm.points - np.asarray(translation)) / scale) @ rotation  # to the base frame, mm
    err = np.linalg.norm(back - base_landmarks.points, axis=1)[lm.valid]
    assert np.median(err) < 1.0, err  # ~0.5 mm per render pixel
    assert err.max() < 4.0, err
    assert L.estimate_mm_per_unit(lm) == UNITS[pose]
    assert L.unit_name(L.estimate_mm_per_unit(lm)) == {1.0: "mm", 1000.0: "m", 10.0: "cm", 25.4: "in"}[UNITS[pose]]


def test_an_aligned_scan_is_detected_in_its_reference_view(base, base_landmarks, folder):
    """detect_in_reference_view renders the scan where the reference's landmarks were found."""
    rotation, translation, scale = POSES["arbitrary_inches"]
    scan = posed(base, rotation, translation, scale, folder / "aligned.obj")
    to_base = np.eye(4)  # the inverse of p' = scale R p + t: the alignment of scan onto base
    to_base[:3, :3] = rotation.T / scale
    to_base[:3, 3] = -rotation.T @ np.asarray(translation) / scale
    ref = base_landmarks
    lm = L.detect_in_reference_view(scan, to_base, ref.view.rotation, ref.points[ref.valid])
    assert lm is not None and lm.source == "dlib, neutral's view" and lm.path == scan.path
    assert lm.valid.sum() >= 66
    # the render the reference's were found in (framed alike): the same points within about a render
    # pixel (0.5 mm here; the searched detection of the same scan: median 1, max 4 mm)
    np.testing.assert_allclose(lm.view.rotation, ref.view.rotation)
    back = ((lm.points - np.asarray(translation)) / scale) @ rotation  # the scan's frame -> base's, mm
    err = np.linalg.norm(back - ref.points, axis=1)[lm.valid & ref.valid]
    assert np.median(err) < 0.6 and err.max() < 2.0, err
    # the points are the scan's own: on its surface, in its unit
    mesh = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
    _, dist, _ = trimesh.proximity.closest_point(mesh, lm.points[lm.valid])
    assert dist.max() < 1e-6
    # a view of the back of the face finds nothing, and the caller keeps its own detection
    behind = np.diag([-1.0, 1.0, -1.0]) @ ref.view.rotation
    assert L.detect_in_reference_view(scan, to_base, behind, ref.points[ref.valid]) is None


def test_winding_and_vertex_colours_do_not_matter(base, base_landmarks, folder):
    # an RGB-D-like scan: vertex colours, clockwise triangles, camera frame
    coloured = face_scan(folder / "rgbd.ply", vertex_colors=True)
    rotation, translation = np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 500.0])
    scan = posed(coloured, rotation, translation, 1.0, folder / "rgbd.ply", flip_winding=True)
    assert not scan.has_texture
    lm = L.detect_landmarks(scan)
    back = (lm.points - translation) @ rotation
    err = np.linalg.norm(back - base_landmarks.points, axis=1)[lm.valid]
    assert lm.valid.sum() >= 66 and np.median(err) < 2.0, err


def test_a_hole_under_the_nose_tip_does_not_hide_the_face(base, base_landmarks, folder):
    """The nose tip on a hole (as in ICT's noseSneer_L): the face is found, the tip is bridged
    across the hole (a little behind the true tip: the plane of the rim), or, without bridging,
    another nose point tells the front."""
    tip = base_landmarks.points[L.NOSE_POINTS[0]]
    centres = base.vertices[base.faces].mean(axis=1)
    kept = np.linalg.norm(centres - tip, axis=1) > 4.0
    holed = Scan(name="holed", path=folder / "holed.obj", vertices=base.vertices, faces=base.faces[kept],
                 uv=base.uv, texture=base.texture, vertex_colors=base.vertex_colors)
    lm = L.detect_landmarks(holed)
    assert lm.valid[L.NOSE_POINTS[0]] and lm.valid.sum() >= 66
    err = np.linalg.norm(lm.points - base_landmarks.points, axis=1)[lm.valid & base_landmarks.valid]
    assert np.median(err) < 1.0 and err.max() < 3.0, err
    view = lm.view
    points, valid, face_ids = L.lift_to_surface(holed, view, lm.image_points)
    assert not valid[L.NOSE_POINTS[0]] and valid[list(L.NOSE_POINTS[1:])].any()
    assert L.detect_in_view(holed, view, lambda image: lm.image_points) not in (None, "rejected")


def test_eye_corners_on_holes_are_bridged(base, base_landmarks, folder):
    """An RGB-D scan's holes at two eye corners (dark, shiny): without bridging the face would be
    refused (three of the four corners are needed); bridged, the corners land within 2 mm of
    where the whole scan has them (dlib itself moves them by about 1 mm when the image has a
    hole), and the unit is still found."""
    centres = base.vertices[base.faces].mean(axis=1)
    kept = np.ones(len(centres), dtype=bool)
    for i in (36, 42):
        kept &= np.linalg.norm(centres - base_landmarks.points[i], axis=1) > 3.0
    holed = Scan(name="eyeholes", path=folder / "eyeholes.obj", vertices=base.vertices, faces=base.faces[kept],
                 uv=base.uv, texture=base.texture, vertex_colors=base.vertex_colors)
    view = L.render_frontal(holed, view_rotation=base_landmarks.view.rotation,
                            frame_points=base_landmarks.points[base_landmarks.valid])
    xy = L.DlibDetector().detect(view.image)
    _, unbridged, _ = L.lift_to_surface(holed, view, xy)
    assert not unbridged[36] and not unbridged[42]
    points, valid, face_ids = L.lift_to_surface(holed, view, xy, bridge=[36, 42])
    assert valid[[36, 42]].all() and (face_ids[[36, 42]] == -1).all()
    lm = L.detect_landmarks(holed)
    assert lm.valid[[36, 39, 42, 45]].all()
    err = np.linalg.norm(lm.points[[36, 42]] - base_landmarks.points[[36, 42]], axis=1)
    assert err.max() < 2.0, err
    assert L.estimate_mm_per_unit(lm) == 1.0


def test_view_from_behind_is_rejected(base):
    """Through an open scan the face seen from behind is a mirror image: dlib finds it with
    left and right swapped; it must not be accepted."""
    detector = L.DlibDetector()
    behind = L.render_frontal(base, view_rotation=L.look_rotation([0, 0, -1.0], [0, 1.0, 0]))
    xy = detector.detect(behind.image)
    assert xy is not None  # dlib does see a (mirrored) face...
    assert L.detect_in_view(base, behind, detector.detect) == "rejected"  # ...which is refused
    front = L.render_frontal(base, view_rotation=L.look_rotation([0, 0, 1.0], [0, 1.0, 0]))
    accepted = L.detect_in_view(base, front, detector.detect)
    assert not isinstance(accepted, str) and accepted is not None


def test_render_frontal_projection(base):
    view = L.render_frontal(base, size=256)
    assert view.image.shape == (256, 256, 3) and view.image.dtype == np.uint8
    assert np.allclose(view.rotation @ view.rotation.T, np.eye(3)) and np.linalg.det(view.rotation) > 0
    assert view.gbuffer.mask.mean() > 0.5 and view.image[view.gbuffer.mask].mean() > 40
    assert (view.image[~view.gbuffer.mask] == 0).all()
    pts = base.vertices[::97]
    xy, depth = view.project(pts)
    np.testing.assert_allclose(view.unproject(xy, depth), pts, atol=1e-9)
    # the mesh fills the image (95 % of its larger extent) and is centred
    assert 0.9 * 256 < np.ptp(view.project(base.vertices)[0], axis=0).max() < 256
    with pytest.raises(ValueError, match="proper"):
        L.render_frontal(base, view_rotation=np.diag([-1.0, 1.0, 1.0]))


def test_small_face_in_a_large_scan_is_reframed(folder, photo_truth):
    """The whole photo (astronaut, suit, shuttle): the face spans ~1/6 of the first render; the
    final one is framed on it."""
    scan = face_scan(folder / "body.obj", 160, 160, crop=(0, 512, 0, 512))
    scan.vertices[:, 2] *= 0.1  # a flat-ish sheet: the paraboloid is meant for a face-sized crop
    first = L.render_frontal(scan)
    lm = L.detect_landmarks(scan)
    extent_first = np.ptp(first.project(lm.points)[0], axis=0).max()
    extent = np.ptp(lm.image_points, axis=0).max()
    assert extent_first < 0.25 * 512
    assert abs(extent / 512 - L.FACE_FILL) < 0.05
    err = np.linalg.norm(lm.points[:, :2] - photo_truth, axis=1)
    assert np.median(err) < 2.0, err
    assert L.estimate_mm_per_unit(lm) == 1.0


def test_lift_marks_empty_pixels_invalid(base, base_landmarks):
    view = base_landmarks.view
    empty = np.argwhere(~view.gbuffer.mask)
    r, c = empty[len(empty) // 2]
    xy = np.array([[c, r], [-5.0, 10.0], [np.nan, 3.0], base_landmarks.image_points[30]], dtype=float)
    points, valid, face_ids = L.lift_to_surface(base, view, xy)
    assert valid.tolist() == [False, False, False, True]
    assert np.isnan(points[:3]).all() and (face_ids[:3] == -1).all()
    np.testing.assert_allclose(points[3], base_landmarks.points[30], atol=1e-9)


# --------------------------------------------------------------------------------------
# Detector
# --------------------------------------------------------------------------------------

def test_dlib_detector_chooses_the_face_not_the_first_box():
    import cv2

    face = photo()[CROP[0]:CROP[1], CROP[2]:CROP[3]]
    canvas = np.full((480, 640, 3), 90, np.uint8)
    small_at, big_at = (140, 20), (20, 330)
    canvas[small_at[0]:small_at[0] + face.shape[0], small_at[1]:small_at[1] + face.shape[1]] = face
    big = cv2.resize(face, None, fx=1.6, fy=1.6)
    canvas[big_at[0]:big_at[0] + big.shape[0], big_at[1]:big_at[1] + big.shape[1]] = big
    detector = L.DlibDetector()
    faces = detector.detect_all(canvas)
    assert len(faces) >= 2
    pts = detector.detect(canvas)
    assert pts.shape == (68, 2)
    assert (pts[:, 0] > big_at[1]).all()  # landmarks in the larger face
    assert 80 < pts[45, 0] - pts[36, 0] < 110  # its 60 px eye corners at 1.6x
    assert detector.detect(np.zeros((300, 300, 3), np.uint8)) is None


@pytest.mark.parametrize("face_width", [130, 250, 330])
def test_dlib_min_face_search_finds_what_the_full_search_finds(face_width, base_landmarks):
    """Starting dlib's HOG search down its pyramid (``min_face_px``) must find the boxes, scores
    and landmarks of the full search: on faces larger than the minimum (found there), smaller
    (found by the fallback to the full pyramid) and on a frontal render of a scan."""
    import cv2

    face = photo()[CROP[0]:CROP[1], CROP[2]:CROP[3]]
    scale = face_width / face.shape[1]
    face = cv2.resize(face, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    canvas = np.full((512, 512, 3), 70, np.uint8)
    top, left = (512 - face.shape[0]) // 3, (512 - face.shape[1]) // 2
    canvas[top:top + face.shape[0], left:left + face.shape[1]] = face[:512 - top]
    full, fast = L.DlibDetector(), L.DlibDetector(min_face_px=160)
    hog, predictor = fast._models()
    searched = []  # the image sizes the fast detector's HOG search ran on

    class Recording:
        def run(self, image, *args):
            searched.append(image.shape[1])
            return hog.run(image, *args)

    fast._models = lambda: (Recording(), predictor)
    for image in (canvas, base_landmarks.view.image):
        searched.clear()
        a, b = full.detect_all(image, upsample=(0,)), fast.detect_all(image, upsample=(0,))
        assert len(a) >= 1 and len(a) == len(b)
        for x, y in zip(a, b):
            assert x["box"] == y["box"] and x["score"] == y["score"]
            np.testing.assert_array_equal(x["points"], y["points"])
        box_width = a[0]["box"][2] - a[0]["box"][0] + 1
        # four levels down dlib's pyramid (512 -> 245 px): faces of 151 px and more
        assert searched[0] == 245
        assert (len(searched) == 1) == (box_width >= 151), (box_width, searched)
    with pytest.raises(ValueError, match="min_face_px"):
        L.DlibDetector(min_face_px=-1)


def test_shape_plausibility(photo_truth):
    p = L.DlibDetector().detect(photo())
    assert L.shape_plausibility(p) == 1.0
    assert L.shape_plausibility(np.random.default_rng(0).permutation(p)) < 0.5
    assert L.shape_plausibility(p[::-1] * [1, -1]) < 0.5  # upside down, reversed order


class RecordingDetector:
    """Another detector plugged in: dlib behind a different name, counting calls."""

    name = "recorder"

    def __init__(self):
        self.inner = L.DlibDetector()
        self.calls = 0

    def detect(self, image):
        self.calls += 1
        assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
        return self.inner.detect(image)


class BlindDetector:
    name = "blind"

    def __init__(self):
        self.calls = 0

    def detect(self, image):
        self.calls += 1
        return None


def test_custom_detector_is_used(base, base_landmarks):
    assert isinstance(RecordingDetector(), L.LandmarkDetector)
    recorder = RecordingDetector()
    lm = L.detect_landmarks(base, detector=recorder)
    assert lm.source == "recorder" and recorder.calls >= 1
    np.testing.assert_allclose(lm.points, base_landmarks.points, atol=1e-6)
    blind = BlindDetector()
    with pytest.raises(StageError, match="blind detector"):
        L.detect_landmarks(base, detector=blind)
    assert blind.calls >= 8  # several views and image rotations were tried


def test_no_face_fails_with_instructions(folder):
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=100.0)
    vertices = np.asarray(sphere.vertices)
    colors = (0.5 + 0.4 * np.sin(vertices / 15.0)).astype(np.float32)
    scan = Scan(name="ball", path=folder / "ball.ply", vertices=vertices,
                faces=np.asarray(sphere.faces, dtype=np.int64), vertex_colors=colors)
    with pytest.raises(StageError) as info:
        L.detect_landmarks(scan)
    message = str(info.value)
    assert message.startswith(str(folder / "ball.ply"))
    assert "no face found" in message and "ball.landmarks.json" in message and '"points"' in message


# --------------------------------------------------------------------------------------
# Manual landmarks
# --------------------------------------------------------------------------------------

def test_manual_landmarks_win(base, base_landmarks, folder):
    scan = posed(base, np.eye(3), [0.0, 0.0, 0.0], 1.0, folder / "manual.obj")
    given = base_landmarks.points + [1.0, -2.0, 0.5]  # different from what dlib would find
    entries = [p.tolist() for p in given]
    entries[0] = None
    path = L.manual_landmarks_path(scan.path)
    assert path == folder / "manual.landmarks.json"
    path.write_text(json.dumps({"points": entries}))
    try:
        lm = L.detect_landmarks(scan, detector=BlindDetector())  # no detection needed
    finally:
        path.unlink()
    assert lm.source == "manual" and lm.path == path
    assert not lm.valid[0] and lm.valid[1:].all() and np.isnan(lm.points[0]).all()
    np.testing.assert_allclose(lm.points[1:], given[1:])
    assert lm.view is not None
    xy, _ = lm.view.project(lm.points[1:])
    np.testing.assert_allclose(lm.image_points[1:], xy)
    assert ((xy > 0) & (xy < 511)).all()
    assert L.estimate_mm_per_unit(lm) == 1.0


def test_landmarks_json_round_trip(base_landmarks, tmp_path):
    path = tmp_path / "x.landmarks.json"
    path.write_text(L.landmarks_to_json(base_landmarks))
    lm = L.load_manual_landmarks(path)
    np.testing.assert_allclose(lm.points, base_landmarks.points, atol=1e-6)
    assert lm.valid.all() and lm.source == "manual"


def _points(n=68):
    return [[float(i), 2.0 * i, 3.0] for i in range(n)]


@pytest.mark.parametrize("text, expected", [
    ("{not json", "not valid JSON"),
    (json.dumps([[0, 0, 0]] * 68), '"points"'),
    (json.dumps({"points": _points(67)}), "67 entries"),
    (json.dumps({"points": _points()[:10] + [[1, "a", 2]] + _points()[11:]}), "point 10"),
    (json.dumps({"points": _points()[:5] + [[1, 2]] + _points()[6:]}), "point 5"),
    (json.dumps({"points": _points()[:5] + [[1, True, 2]] + _points()[6:]}), "point 5"),
    (json.dumps({"points": _points()[:7] + [12] + _points()[8:]}), "vertex index"),
    ('{"points": [' + ", ".join(["[1, 2, NaN]"] + ["[1, 2, 3]"] * 67) + "]}", "NaN"),
    (json.dumps({"points": [None] * 68}), "every point is null"),
])
def test_manual_landmarks_validated(tmp_path, text, expected):
    path = tmp_path / "smile.landmarks.json"
    path.write_text(text)
    with pytest.raises(InputError, match=expected) as info:
        L.load_manual_landmarks(path, n_vertices_hint=1000)
    assert str(info.value).startswith(str(path))


def test_manual_landmarks_outside_the_scan_rejected(base, base_landmarks, folder):
    scan = posed(base, np.eye(3), [0.0, 0.0, 0.0], 1.0, folder / "wrongunit.obj")
    path = L.manual_landmarks_path(scan.path)
    path.write_text(json.dumps({"points": (base_landmarks.points * 1000).tolist()}))  # metres given as mm
    try:
        with pytest.raises(InputError, match="frame and unit") as info:
            L.detect_landmarks(scan)
    finally:
        path.unlink()
    assert str(info.value).startswith(str(path))


# --------------------------------------------------------------------------------------
# Unit
# --------------------------------------------------------------------------------------

def _scaled(lm: L.Landmarks, factor: float) -> L.Landmarks:
    return L.Landmarks(points=lm.points * factor, valid=lm.valid.copy(), image_points=lm.image_points,
                       source=lm.source, view=None)


def test_mm_per_unit_snaps_and_estimates(base_landmarks):
    assert L.estimate_mm_per_unit(base_landmarks) == 1.0
    assert L.estimate_mm_per_unit(_scaled(base_landmarks, 1e-3)) == 1000.0
    assert L.estimate_mm_per_unit(_scaled(base_landmarks, 0.1)) == 10.0
    assert L.estimate_mm_per_unit(_scaled(base_landmarks, 1 / 25.4)) == 25.4
    assert L.estimate_mm_per_unit(_scaled(base_landmarks, 1.15)) == 1.0  # a larger face, still mm
    # an arbitrary unit (say, the head normalised to ~1) is estimated, not snapped
    odd = L.estimate_mm_per_unit(_scaled(base_landmarks, 1 / 180.0))
    assert 150 < odd < 215 and L.unit_name(odd) == "unit"
    # only the inner corners known
    inner = _scaled(base_landmarks, 1e-3)
    inner.valid[[36, 45]] = False
    assert L.estimate_mm_per_unit(inner) == 1000.0
    # the outer corners unknown and the inner ones misplaced 1.55x apart (a Kinect v1 scan in metres):
    # the whole face's spread keeps the estimate on the unit
    wrong = _scaled(base_landmarks, 1e-3)
    wrong.valid[[36, 45]] = False
    mid = 0.5 * (wrong.points[39] + wrong.points[42])
    wrong.points[[39, 42]] = mid + 1.55 * (wrong.points[[39, 42]] - mid)
    assert L.estimate_mm_per_unit(wrong) == 1000.0
    none = _scaled(base_landmarks, 1.0)
    none.valid[[36, 39, 42, 45]] = False
    with pytest.raises(StageError, match="landmarks.json"):
        L.estimate_mm_per_unit(none)


def test_unit_name():
    assert [L.unit_name(v) for v in (1000.0, 10.0, 1.0, 25.4, 3.7)] == ["m", "cm", "mm", "in", "unit"]


# --------------------------------------------------------------------------------------
# Report drawing and speed
# --------------------------------------------------------------------------------------

def test_draw_landmarks(base_landmarks, tmp_path):
    from scanrig.core import write_png

    image = base_landmarks.view.image
    before = image.copy()
    drawn = L.draw_landmarks(image, base_landmarks.image_points, base_landmarks.valid)
    assert drawn.shape == image.shape and drawn.dtype == np.uint8
    assert (image == before).all()  # input untouched
    changed = (drawn != image).any(axis=2)
    assert changed.sum() > 500
    # drawn where the landmarks are, not elsewhere
    r, c = np.rint(base_landmarks.image_points[30, ::-1]).astype(int)
    assert changed[r - 2:r + 3, c - 2:c + 3].any()
    assert not changed[:20, :20].any()
    nothing = L.draw_landmarks(image, base_landmarks.image_points, np.zeros(68, bool))
    assert (nothing == image).all()
    write_png(tmp_path / "landmarks.png", drawn)


def test_dense_140k_triangle_scan(folder):
    """Real-sized scans work (their speed is measured in benchmarks/, not here)."""
    scan = face_scan(folder / "dense.obj", nx=250, ny=283)
    assert 130_000 < len(scan.faces) < 150_000
    lm = L.detect_landmarks(scan)
    assert lm.valid.sum() >= 66
