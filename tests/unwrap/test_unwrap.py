"""Stage 4, unwrap: the cylinder, the cylindrical maps and their EXR files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from _facesurf import grid_faces, head, rigid, rotation, transform
from scanrig import unwrap as U
from scanrig.core import InputError, StageError
from scanrig.scans import Scan

OK = np.ones(68, dtype=bool)


def _cylinder(resolution=256, seed=0):
    rng = np.random.default_rng(seed)
    rot = rotation(rng.normal(size=3), rng.uniform(0, 40))
    return U.Cylinder(origin=rng.normal(size=3) * 20, rotation=rot, theta_range=(-1.9, 1.8),
                      height_range=(-130.0, 110.0), resolution=resolution)


def _grid_scan(verts, grid, faces, *, texture=None, colors=None, name="face"):
    """A Scan of the test head with UVs = normalised (theta, h) grid coordinates."""
    uv = None
    if texture is not None:
        th, h = grid[:, 0], grid[:, 1]
        uv = np.stack([(th - th.min()) / np.ptp(th), (h - h.min()) / np.ptp(h)], axis=1).astype(np.float32)
    return Scan(name=name, path=Path(f"{name}.obj"), vertices=verts, faces=faces, uv=uv, texture=texture,
                vertex_colors=colors)


@pytest.fixture(scope="module")
def tilted_face():
    """Test head (38k vertices) under a 25 deg tilt: vertices, faces, landmarks, grid, motion."""
    v, f, lm, grid = head(nt=200, nh=190)
    m = rigid(rotation([1.0, 0.4, 0.7], 25.0), [12.0, -30.0, 8.0])
    return transform(m, v), f, transform(m, lm), grid, m


# --------------------------------------------------------------------------- the cylinder

def test_to_map_from_map_inverse():
    cyl = _cylinder()
    rng = np.random.default_rng(1)
    pts = cyl.from_map(rng.uniform(-0.5, 255.5, size=(1000, 2)), rng.uniform(20, 150, size=1000))
    xy, r = cyl.to_map(pts)
    np.testing.assert_allclose(cyl.from_map(xy, r), pts, atol=1e-6)
    # and the other way: any point in front of the axis
    local = rng.normal(size=(500, 3)) * [60, 80, 30] + [0, 0, 90]
    pts = local @ cyl.rotation.T + cyl.origin
    xy, r = cyl.to_map(pts)
    np.testing.assert_allclose(cyl.from_map(xy, r), pts, atol=1e-6)
    assert cyl.to_map(pts.reshape(20, 25, 3))[0].shape == (20, 25, 2)


def test_map_convention():
    """Pixel centres at integers, row 0 at the top, columns towards the subject's left."""
    cyl = U.Cylinder(origin=np.zeros(3), rotation=np.eye(3), theta_range=(-1.0, 1.0), height_range=(-50, 50),
                     resolution=100)
    xy, r = cyl.to_map(np.array([[0.0, 0.0, 80.0],                              # straight ahead, axis height 0
                                 [80 * math.sin(1.0), 50.0, 80 * math.cos(1.0)],   # left edge, top edge
                                 [-80 * math.sin(1.0), -50.0, 80 * math.cos(1.0)]]))
    np.testing.assert_allclose(xy, [[49.5, 49.5], [99.5, -0.5], [-0.5, 99.5]], atol=1e-9)
    np.testing.assert_allclose(r, 80.0)
    assert cyl.column_theta(-0.5) == pytest.approx(-1.0) and cyl.row_height(-0.5) == pytest.approx(50.0)


def test_cylinder_serialisation_and_validation():
    cyl = _cylinder()
    again = U.Cylinder.from_dict(json.loads(json.dumps(cyl.to_dict())))
    assert again == cyl
    np.testing.assert_array_equal(again.rotation, cyl.rotation)
    with pytest.raises(ValueError, match="proper rotation"):
        U.Cylinder(origin=np.zeros(3), rotation=np.diag([1.0, 1.0, -1.0]), theta_range=(-1, 1),
                   height_range=(0, 1), resolution=8)
    with pytest.raises(ValueError, match="theta_range"):
        U.Cylinder(origin=np.zeros(3), rotation=np.eye(3), theta_range=(1, -1), height_range=(0, 1), resolution=8)
    with pytest.raises(ValueError, match="not a cylinder"):
        U.Cylinder.from_dict({"origin": [0, 0, 0]})


def test_fit_cylinder_axis_on_tilted_face(tilted_face):
    v, f, lm, grid, m = tilted_face
    cyl = U.fit_cylinder(v, lm, OK, resolution=512)
    true_x, true_up, true_z = m[:3, 0], m[:3, 1], m[:3, 2]
    up_err = math.degrees(math.acos(np.clip(cyl.axis @ true_up, -1, 1)))
    assert up_err < 2.0, up_err
    assert cyl.rotation[:, 0] @ true_x > 0.99   # x towards the subject's left
    assert cyl.rotation[:, 2] @ true_z > 0.99   # z out of the face
    assert np.isclose(np.linalg.det(cyl.rotation), 1.0)
    # origin behind the face, about a head radius behind the eyes
    eyes = lm[36:48].mean(axis=0)
    depth = (eyes - cyl.origin) @ cyl.rotation[:, 2]
    assert 40.0 < depth < 90.0
    # the map covers the whole face: every landmark falls well inside it
    xy, _ = cyl.to_map(lm)
    assert (xy > 0.05 * 512).all() and (xy < 0.95 * 512).all()
    # like a frontal photo: the subject's right eye on the left, brows above the chin
    assert xy[36, 0] < xy[39, 0] < xy[27, 0] < xy[42, 0] < xy[45, 0]
    assert xy[19, 1] < xy[30, 1] < xy[8, 1]
    # ear to ear and chin to forehead, capped
    t0, t1 = cyl.theta_range
    assert t0 == pytest.approx(-t1) and math.radians(90) < t1 <= math.radians(120)
    h = (lm - cyl.origin) @ cyl.axis
    assert cyl.height_range[0] < h[8] - 10 and cyl.height_range[1] > h[17:27].max() + 50


def test_the_map_has_room_below_the_chin_for_an_open_jaw(tilted_face):
    """A scan seen from the front ends at the chin; the map reaches CHIN_ROOM * s below it anyway."""
    v, f, lm, grid, m = tilted_face
    up = m[:3, 1]
    below_chin = (v - lm[8]) @ up < 0
    cropped = v[~below_chin]  # the neutral as a frontal sensor sees it: nothing under the chin
    s = float(np.linalg.norm(lm[36] - lm[45]))
    cyl = U.fit_cylinder(cropped, lm, OK, resolution=512)
    h = (lm - cyl.origin) @ cyl.axis
    assert cyl.height_range[0] == pytest.approx(h[8] - U.CHIN_ROOM * s, abs=1e-6)
    # an open jaw's chin, 0.47 s lower, falls inside the map, a row or more above its bottom
    xy, _ = cyl.to_map(lm[8:9] - 0.47 * s * cyl.axis)
    assert xy[0, 1] < 512 - 1.5
    # without chin landmarks, the chin is estimated below the mouth
    ok = OK.copy()
    ok[[7, 8, 9]] = False
    no_chin = U.fit_cylinder(cropped, lm, ok, resolution=512)
    h = (lm - no_chin.origin) @ no_chin.axis
    lowest_mouth = h[48:68].min()
    assert no_chin.height_range[0] == pytest.approx(lowest_mouth - (U.CHIN_BELOW_MOUTH + U.CHIN_ROOM) * s, abs=1e-6)


def test_fit_cylinder_needs_landmarks(tilted_face):
    v, f, lm, grid, m = tilted_face
    ok = OK.copy()
    ok[36:48] = False
    with pytest.raises(StageError) as info:
        U.fit_cylinder(v, lm, ok, path="neutral.obj")
    assert str(info.value).startswith("neutral.obj")


# --------------------------------------------------------------------------- unwrap

@pytest.fixture(scope="module")
def unwrapped(tilted_face):
    v, f, lm, grid, m = tilted_face
    cyl = U.fit_cylinder(v, lm, OK, resolution=512)
    # analytic texture: R = u, G = v, B = sin pattern in u (1024 x 1024)
    n = 1024
    x = (np.arange(n) + 0.5) / n
    u_img, v_img = np.meshgrid(x, 1.0 - x)
    tex = np.dstack([u_img, v_img, 0.5 + 0.4 * np.sin(2 * np.pi * 3 * u_img)]).astype(np.float32)
    scan = _grid_scan(v, grid, f, texture=tex)
    maps = U.unwrap(scan, v, cyl)
    return scan, cyl, maps


def test_positions_reproject_onto_their_pixel_centres(unwrapped):
    scan, cyl, maps = unwrapped
    assert maps.position.dtype == np.float32 and maps.valid.dtype == bool
    assert maps.valid.mean() > 0.6
    rows, cols = np.nonzero(maps.valid)
    xy, _ = cyl.to_map(maps.position[maps.valid].astype(np.float64))
    err = np.abs(xy - np.stack([cols, rows], axis=1)).max()
    assert err < 0.01, err
    assert (maps.position[~maps.valid] == 0).all() and (maps.normal[~maps.valid] == 0).all()


def test_positions_lie_on_the_mesh(unwrapped):
    import trimesh

    scan, cyl, maps = unwrapped
    mesh = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
    pts = maps.position[maps.valid].astype(np.float64)
    sample = pts[np.random.default_rng(0).choice(len(pts), 300, replace=False)]
    _, dist, _ = trimesh.proximity.closest_point(mesh, sample)
    assert dist.max() < 1e-3, dist.max()  # float32 storage: ~1e-5 mm


def test_normals_unit_and_outward(unwrapped):
    scan, cyl, maps = unwrapped
    n = maps.normal[maps.valid]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    local = cyl.local(maps.position[maps.valid].astype(np.float64))
    radial = local * [1, 0, 1]
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    outward = np.einsum("ij,ij->i", n @ cyl.rotation, radial)
    assert (outward > 0).mean() > 0.999


def test_colour_matches_analytic_texture():
    """Untilted head, cylinder = the head's own frame: pixel (theta, h) maps to a known UV."""
    v, f, lm, grid = head(nt=200, nh=190)
    th, h = grid[:, 0], grid[:, 1]
    n = 512
    x = (np.arange(n) + 0.5) / n
    u_img, v_img = np.meshgrid(x, 1.0 - x)
    tex = np.dstack([u_img, v_img, 0.5 + 0.4 * np.sin(2 * np.pi * 2 * u_img)]).astype(np.float32)
    scan = _grid_scan(v, grid, f, texture=tex)
    cyl = U.Cylinder(origin=np.zeros(3), rotation=np.eye(3), theta_range=(-1.8, 1.8), height_range=(-125, 105),
                     resolution=384)
    maps = U.unwrap(scan, v, cyl)
    rows, cols = np.nonzero(maps.valid)
    # the surface point at pixel (theta, h) has grid coordinates (theta, h) up to the flat-triangle error,
    # so its UV is the normalised (theta, h)
    u = (cyl.column_theta(cols) - th.min()) / np.ptp(th)
    vv = (cyl.row_height(rows) - h.min()) / np.ptp(h)
    c = maps.color[maps.valid]
    np.testing.assert_allclose(c[:, 0], u, atol=2e-3)
    np.testing.assert_allclose(c[:, 1], vv, atol=2e-3)
    np.testing.assert_allclose(c[:, 2], 0.5 + 0.4 * np.sin(2 * np.pi * 2 * u), atol=5e-3)
    assert (maps.color[~maps.valid] == 0).all()


@pytest.mark.parametrize("textured", [True, False])
def test_colour_is_what_shade_gives(tilted_face, textured):
    """The fused colour pass agrees with scanrig.scans.shade on the (exact) G-buffer."""
    from scanrig.scans import shade

    v, f, lm, grid, m = tilted_face
    cyl = U.fit_cylinder(v, lm, OK, resolution=256)
    rng = np.random.default_rng(0)
    if textured:
        scan = _grid_scan(v, grid, f, texture=rng.random((300, 200, 3), dtype=np.float32))
    else:
        scan = _grid_scan(v, grid, f, colors=rng.random((len(v), 3), dtype=np.float32))
    maps, gb = U.unwrap_with_gbuffer(scan, v, cyl)
    np.testing.assert_array_equal(gb.mask, maps.valid)
    # float64 vs float32 UV interpolation, then cv2.remap's 1/32-pixel weight quantisation
    np.testing.assert_allclose(maps.color, np.clip(shade(scan, gb), 0, 1), atol=2e-4)


def test_vertex_colours_and_inverted_winding(tilted_face):
    v, f, lm, grid, m = tilted_face
    cyl = U.fit_cylinder(v, lm, OK, resolution=256)
    lo, hi = v.min(axis=0), v.max(axis=0)
    colors = ((v - lo) / (hi - lo)).astype(np.float32)  # linear in position
    a = U.unwrap(_grid_scan(v, grid, f, colors=colors), v, cyl)
    b = U.unwrap(_grid_scan(v, grid, f[:, ::-1], colors=colors), v, cyl)
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_allclose(a.position, b.position, atol=1e-4)
    np.testing.assert_allclose(a.normal, b.normal, atol=1e-5)  # outward whatever the winding
    expected = (a.position[a.valid] - lo) / (hi - lo)
    np.testing.assert_allclose(a.color[a.valid], expected, atol=1e-4)


def _patch(radius, t_range, h_range, nt, nh, *, hole=None, inward=False):
    """A cylindrical patch of the given radius around the y axis (local = head frame)."""
    t = np.linspace(*t_range, nt)
    hh = np.linspace(h_range[1], h_range[0], nh)
    T, H = np.meshgrid(t, hh)
    verts = np.stack([radius * np.sin(T.ravel()), H.ravel(), radius * np.cos(T.ravel())], axis=1)
    faces = grid_faces(nh, nt)
    if hole is not None:
        (ta, tb), (ha, hb) = hole
        cen_t = T.ravel()[faces].mean(axis=1)
        cen_h = H.ravel()[faces].mean(axis=1)
        faces = faces[~((cen_t > ta) & (cen_t < tb) & (cen_h > ha) & (cen_h < hb))]
    if inward:
        faces = faces[:, ::-1]
    return verts, faces


def _combine(*parts):
    verts, faces, off = [], [], 0
    for v, f in parts:
        verts.append(v)
        faces.append(f + off)
        off += len(v)
    return np.concatenate(verts), np.concatenate(faces)


def test_outermost_surface_wins_and_backfaces_are_dropped():
    cyl = U.Cylinder(origin=np.zeros(3), rotation=np.eye(3), theta_range=(-1.2, 1.2), height_range=(-60, 60),
                     resolution=240)
    outer = _patch(100.0, (-1.0, 1.0), (-50, 50), 81, 81, hole=((-0.2, 0.2), (-10, 10)))
    inner = _patch(80.0, (-0.5, 0.5), (-30, 30), 41, 41)                 # e.g. a mouth interior
    flap = _patch(120.0, (0.5, 0.7), (20, 40), 9, 9, inward=True)         # faces the axis: dropped
    v, f = _combine(outer, inner, flap)
    scan = Scan(name="layers", path=Path("layers.obj"), vertices=v, faces=f,
                vertex_colors=np.full((len(v), 3), 0.5, dtype=np.float32))
    maps = U.unwrap(scan, v, cyl)
    xy, r = cyl.to_map(maps.position.reshape(-1, 3).astype(np.float64))
    r = r.reshape(maps.valid.shape)
    cols, rows = np.meshgrid(np.arange(240), np.arange(240))
    theta, h = cyl.column_theta(cols), cyl.row_height(rows)
    in_hole = (np.abs(theta) < 0.17) & (np.abs(h) < 8)
    on_outer = (np.abs(theta) < 0.95) & (np.abs(h) < 48) & ~((np.abs(theta) < 0.23) & (np.abs(h) < 12))
    assert maps.valid[in_hole].all() and np.allclose(r[in_hole], 80.0, atol=0.05)
    assert maps.valid[on_outer].all() and np.allclose(r[on_outer], 100.0, atol=0.05)
    assert (r[maps.valid] < 100.1).all()  # the back-facing flap at radius 120 never shows


def test_seam_triangles_are_dropped():
    """A closed tube unwrapped over the full circle: no triangle smears across the map."""
    cyl = U.Cylinder(origin=np.zeros(3), rotation=np.eye(3), theta_range=(-math.pi, math.pi),
                     height_range=(-50, 50), resolution=200)
    nt, nh = 90, 30
    t = np.linspace(-math.pi, math.pi, nt, endpoint=False) + 0.013
    hh = np.linspace(45, -45, nh)
    T, H = np.meshgrid(t, hh)
    v = np.stack([90 * np.sin(T.ravel()), H.ravel(), 90 * np.cos(T.ravel())], axis=1)
    idx = np.arange(nh * nt).reshape(nh, nt)
    a, b = idx[:-1], np.roll(idx, -1, axis=1)[:-1]  # wraps around: the last column joins the first
    c, d = idx[1:], np.roll(idx, -1, axis=1)[1:]
    f = np.concatenate([np.stack([a.ravel(), c.ravel(), b.ravel()], 1), np.stack([b.ravel(), c.ravel(), d.ravel()], 1)])
    scan = Scan(name="tube", path=Path("tube.obj"), vertices=v, faces=f,
                vertex_colors=np.full((len(v), 3), 0.5, dtype=np.float32))
    maps = U.unwrap(scan, v, cyl)
    _, r = cyl.to_map(maps.position[maps.valid].astype(np.float64))
    assert np.abs(r - 90.0).max() < 0.6  # chord sag of the polygonal tube, nothing stretched
    rows, cols = np.nonzero(maps.valid)
    xy, _ = cyl.to_map(maps.position[maps.valid].astype(np.float64))
    assert np.abs(xy - np.stack([cols, rows], 1)).max() < 0.01
    band = maps.valid[40:160]
    assert band[:, 5:-5].all()  # covered all the way round except at the seam's own column(s)


def test_unwrap_rejects_mismatched_vertices(unwrapped):
    scan, cyl, _ = unwrapped
    with pytest.raises(ValueError, match="vertices"):
        U.unwrap(scan, scan.vertices[:-1], cyl)


# --------------------------------------------------------------------------- EXR files

def _random_maps(h=64, w=80, seed=0):
    rng = np.random.default_rng(seed)
    valid = np.zeros((h, w), dtype=bool)
    valid[10:50, 7:70] = rng.random((40, 63)) > 0.1
    pos = (rng.normal(size=(h, w, 3)) * 100).astype(np.float32)
    col = rng.random((h, w, 3), dtype=np.float32)
    nrm = rng.normal(size=(h, w, 3)).astype(np.float32)
    nrm /= np.linalg.norm(nrm, axis=2, keepdims=True)
    for a in (pos, col, nrm):
        a[~valid] = 0.0
    pos[12, 9] = [np.float32(1e-42), -0.0, np.float32(3.4e38)]  # subnormal, negative zero, huge
    return U.FaceMaps(position=pos, color=col, normal=nrm, valid=valid)


def _assert_round_trip(read, written):
    """Position bit-exact; colour and normal exact to float16 rounding (stored as half floats)."""
    for name, dtype in (("position", np.float32), ("color", np.float16), ("normal", np.float16)):
        x, y = getattr(read, name), getattr(written, name)
        assert x.dtype == y.dtype == np.float32 and x.shape == y.shape
        np.testing.assert_array_equal(x.view(np.uint32), y.astype(dtype).astype(np.float32).view(np.uint32))
    np.testing.assert_array_equal(read.valid, written.valid)


def test_exr_round_trip_exact_to_the_stored_precision(tmp_path):
    maps = _random_maps()
    path = tmp_path / "maps" / "smile.exr"
    U.write_maps(path, maps)
    _assert_round_trip(U.read_maps(path), maps)
    # non-zero data where invalid (not what unwrap writes) survives too: the data window is not cropped then
    maps.color[0, 0] = [0.25, 0.5, 1.0]
    maps.position[-1, -1, 2] = -0.0
    U.write_maps(path, maps)
    _assert_round_trip(U.read_maps(path), maps)
    # an empty map
    empty = U.FaceMaps(*(np.zeros((8, 8, 3), np.float32) for _ in range(3)), valid=np.zeros((8, 8), bool))
    U.write_maps(path, empty)
    _assert_round_trip(U.read_maps(path), empty)
    assert sorted(p.name for p in path.parent.iterdir()) == ["smile.exr"]


def test_exr_round_trip_of_real_maps(unwrapped, tmp_path):
    import OpenEXR

    _, _, maps = unwrapped
    path = tmp_path / "neutral.exr"
    U.write_maps(path, maps)
    back = U.read_maps(path)
    _assert_round_trip(back, maps)
    assert np.abs(back.color - maps.color).max() <= 2.5e-4  # far below an 8-bit level (3.9e-3)
    assert np.abs(back.normal - maps.normal).max() <= 2.5e-4
    f = OpenEXR.File(str(path))
    assert f.header()["compression"] == OpenEXR.RLE_COMPRESSION
    raw = sum(a.nbytes for a in (maps.position, maps.color, maps.normal)) + maps.valid.size * 2
    assert path.stat().st_size < 0.5 * raw  # half-float colour and normal, lossless compression


def test_exr_write_is_atomic(tmp_path, monkeypatch):
    import OpenEXR

    path = tmp_path / "smile.exr"
    U.write_maps(path, _random_maps(seed=1))
    before = path.read_bytes()

    class Failing:
        def __init__(self, header, channels):
            pass

        def write(self, filename):
            Path(filename).write_bytes(b"\x76\x2f\x31\x01partial")  # a half-written file, then a crash
            raise OSError("disk full")

    monkeypatch.setattr(OpenEXR, "File", Failing)
    with pytest.raises(OSError, match="disk full"):
        U.write_maps(path, _random_maps(seed=2))
    with pytest.raises(OSError, match="disk full"):
        U.write_maps(tmp_path / "new.exr", _random_maps(seed=3))
    monkeypatch.undo()
    assert path.read_bytes() == before  # the old map is intact
    assert [p.name for p in tmp_path.iterdir()] == ["smile.exr"]  # no partial new.exr, no temporary file
    _assert_round_trip(U.read_maps(path), _random_maps(seed=1))


def test_read_maps_rejects_non_maps(tmp_path):
    import OpenEXR

    missing = tmp_path / "nope.exr"
    with pytest.raises(InputError) as info:
        U.read_maps(missing)
    assert str(info.value).startswith(str(missing))
    text = tmp_path / "text.exr"
    text.write_text("not an image")
    with pytest.raises(InputError) as info:
        U.read_maps(text)
    assert str(info.value).startswith(str(text)) and "OpenEXR" in str(info.value)
    other = tmp_path / "photo.exr"
    rgb = {c: np.zeros((4, 4), np.float32) for c in "RGB"}
    OpenEXR.File({"compression": OpenEXR.NO_COMPRESSION, "type": OpenEXR.scanlineimage}, rgb).write(str(other))
    with pytest.raises(InputError) as info:
        U.read_maps(other)
    assert str(info.value).startswith(str(other)) and "P.X" in str(info.value)


