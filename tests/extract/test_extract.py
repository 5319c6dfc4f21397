"""Stages 6-7 (extract.py): artist mesh, shape extraction, hole filling, texture baking.

The maps come from a procedural head on a stand-in cylinder (``unwrap.py``'s
``Cylinder``/``FaceMaps`` are used only through their documented fields and
``to_map``), so every expected value is known exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from scanrig.core import InputError, read_obj, sample_map, sample_map_valid
from scanrig.extract import bake_texture, extract_shape
from scanrig.mesh import face_region, load_artist_mesh, make_artist_mesh

# ---------------------------------------------------------------------------
# Stand-ins for unwrap.FaceMaps / unwrap.Cylinder
# ---------------------------------------------------------------------------

@dataclass
class Maps:
    position: np.ndarray
    color: np.ndarray
    normal: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True)
class Cyl:
    origin: np.ndarray
    rotation: np.ndarray
    theta_range: tuple
    height_range: tuple
    resolution: tuple  # (W, H)

    def to_map(self, points):
        local = (np.asarray(points, float) - self.origin) @ self.rotation
        theta = np.arctan2(local[:, 0], local[:, 2])
        radius = np.hypot(local[:, 0], local[:, 2])
        (t0, t1), (h0, h1), (w, h) = self.theta_range, self.height_range, self.resolution
        x = (theta - t0) / (t1 - t0) * w - 0.5
        y = (h1 - local[:, 1]) / (h1 - h0) * h - 0.5
        return np.stack([x, y], 1), radius

    def from_map(self, xy, radius):
        xy = np.asarray(xy, float)
        (t0, t1), (h0, h1), (w, h) = self.theta_range, self.height_range, self.resolution
        theta = t0 + (xy[:, 0] + 0.5) / w * (t1 - t0)
        hh = h1 - (xy[:, 1] + 0.5) / h * (h1 - h0)
        local = np.stack([radius * np.sin(theta), hh, radius * np.cos(theta)], 1)
        return local @ self.rotation.T + self.origin


def head_radius(theta, hh):
    """A head-sized cylinder with a nose-like bump and some cheek relief (mm)."""
    return (90.0 + 18.0 * np.exp(-((theta / 0.22) ** 2 + ((hh + 5) / 28.0) ** 2))
            + 4 * np.cos(3 * theta) * np.exp(-(hh / 80) ** 2))


def color_fn(xs, ys):
    return np.stack([0.5 + 0.4 * np.sin(xs / 9.0), 0.5 + 0.4 * np.cos(ys / 7.0),
                     0.5 + 0.3 * np.sin((xs + ys) / 13.0)], -1)


def make_maps(size=256, *, hole=True):
    c, s = np.cos(0.2), np.sin(0.2)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    cyl = Cyl(np.array([1.0, 2.0, -3.0]), rot, (-1.6, 1.6), (-120.0, 120.0), (size, size))
    ys, xs = np.mgrid[0:size, 0:size].astype(float)
    xy = np.stack([xs.ravel(), ys.ravel()], 1)
    (t0, t1), (h0, h1) = cyl.theta_range, cyl.height_range
    theta = t0 + (xy[:, 0] + 0.5) / size * (t1 - t0)
    hh = h1 - (xy[:, 1] + 0.5) / size * (h1 - h0)
    pos = cyl.from_map(xy, head_radius(theta, hh)).reshape(size, size, 3)
    valid = ((xs / size - 0.5) / 0.42) ** 2 + ((ys / size - 0.5) / 0.45) ** 2 < 1
    if hole:  # an unscanned patch (e.g. an eye) inside the face
        valid &= ((xs - 0.4 * size) ** 2 + (ys - 0.4 * size) ** 2) > (0.03 * size) ** 2
    n = np.cross(np.gradient(pos, axis=0), np.gradient(pos, axis=1))
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    outward = (pos - cyl.origin) @ rot
    outward[..., 1] = 0
    if (n * (outward @ rot.T)).sum() < 0:
        n = -n
    color = color_fn(xs, ys)
    pos[~valid] = 0
    color[~valid] = 0
    n[~valid] = 0
    return Maps(pos.astype(np.float32), color.astype(np.float32), n.astype(np.float32), valid), cyl


def landmarks68(size):
    """A plausible 68-point (iBUG order) layout of a frontal face in map pixels."""
    jaw = np.stack([-np.cos(np.linspace(0, np.pi, 17)), 0.1 + np.sin(np.linspace(0, np.pi, 17)) * 1.1], 1)
    bx = np.linspace(-0.8, -0.15, 5)
    brow_r = np.stack([bx, -0.45 - 0.1 * np.sin(np.linspace(0, np.pi, 5))], 1)
    brow_l = brow_r[::-1] * [-1, 1]
    nose = np.concatenate([np.stack([np.zeros(4), np.linspace(-0.3, 0.25, 4)], 1),
                           np.stack([np.linspace(-0.25, 0.25, 5), np.full(5, 0.35)], 1)])
    t = np.linspace(0, 2 * np.pi, 7)[:-1]
    eye_r = np.stack([-0.45 - 0.2 * np.cos(t), -0.2 - 0.07 * np.sin(t)], 1)
    eye_l = eye_r * [-1, 1]
    t = np.linspace(0, 2 * np.pi, 13)[:-1]
    mouth_o = np.stack([-0.45 * np.cos(t), 0.7 - 0.15 * np.sin(t)], 1)
    t = np.linspace(0, 2 * np.pi, 9)[:-1]
    mouth_i = np.stack([-0.3 * np.cos(t), 0.7 - 0.06 * np.sin(t)], 1)
    pts = np.concatenate([jaw, brow_r, brow_l, nose, eye_r, eye_l, mouth_o, mouth_i])
    assert len(pts) == 68
    return pts * (0.2 * size) + [0.5 * size, 0.48 * size]


def signed_areas(xy, faces):
    a, b, c = xy[faces[:, 0]], xy[faces[:, 1]], xy[faces[:, 2]]
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


def write_obj(path, vertices, faces, uv=None, face_uv=None):
    lines = [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in vertices]
    if uv is not None:
        lines += [f"vt {u:.9f} {v:.9f}" for u, v in uv]
        fu = faces if face_uv is None else face_uv
        lines += [f"f {a + 1}/{p + 1} {b + 1}/{q + 1} {c + 1}/{r + 1}" for (a, b, c), (p, q, r) in zip(faces, fu)]
    else:
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def head():
    return make_maps(256)


@pytest.fixture(scope="module")
def artist(head):
    maps, _ = head
    return make_artist_mesh(maps, target_vertices=2000)


# ---------------------------------------------------------------------------
# Sampling
# ---------------------------------------------------------------------------

def test_sample_map_is_exact_bilinear():
    rng = np.random.default_rng(1)
    img = rng.random((20, 30, 3))
    ys, xs = np.mgrid[0:20, 0:30]
    lin = np.stack([2 * xs + 3 * ys, xs - ys, 0.5 * xs], -1).astype(float)
    xy = rng.uniform([0, 0], [29, 19], size=(100, 2))
    expected = np.stack([2 * xy[:, 0] + 3 * xy[:, 1], xy[:, 0] - xy[:, 1], 0.5 * xy[:, 0]], 1)
    np.testing.assert_allclose(sample_map(lin, xy), expected, atol=1e-10)
    # pixel centres return the pixel exactly; grey images work too
    np.testing.assert_array_equal(sample_map(img, np.array([[4.0, 7.0]]))[0], img[7, 4])
    assert sample_map(img[..., 0], xy).shape == (100,)


def test_sample_map_valid_needs_only_weighted_taps():
    img = np.arange(12, dtype=float).reshape(3, 4, 1)
    valid = np.ones((3, 4), bool)
    valid[1, 2] = False
    xy = np.array([[1.0, 1.0],    # on a valid pixel next to the invalid one: fine
                   [1.5, 1.0],    # interpolates towards the invalid pixel: hole
                   [3.0, 2.0],    # last pixel exactly: fine
                   [3.2, 2.0],    # outside: hole
                   [np.nan, 0.0]])
    vals, ok = sample_map_valid(img, valid, xy)
    assert ok.tolist() == [True, False, True, False, False]
    assert vals[0, 0] == 5.0 and vals[2, 0] == 11.0


# ---------------------------------------------------------------------------
# Stage 6: region and artist mesh
# ---------------------------------------------------------------------------

def test_face_region_covers_the_face_and_nothing_thin(head):
    import cv2

    maps, _ = head
    lm = landmarks68(256)
    valid = maps.valid.copy()
    valid[200:, 10:250:9] = False  # thin invalid stripes near the chin: slivers between them
    region = face_region(maps, lm, valid)
    assert region.dtype == bool and region.shape == valid.shape
    assert not (region & ~valid).any()
    n, _ = cv2.connectedComponents(region.astype(np.uint8), connectivity=4)
    assert n == 2  # background + one component
    # every landmark is inside (or on the invalid eye patch), forehead above the brows kept
    inside = region[np.round(lm[:, 1]).astype(int), np.round(lm[:, 0]).astype(int)]
    assert inside.mean() > 0.9
    brow_top = lm[17:27, 1].min()
    assert region[int(brow_top - 0.3 * (lm[8, 1] - brow_top)), 128]
    # far corners and the hair above the forehead are not
    assert not region[5, 5] and not region[int(brow_top - 1.0 * (lm[8, 1] - brow_top)), 128]
    # wider than the jaw landmarks (towards the ears)
    row = int(round(lm[0, 1]))
    cols = np.flatnonzero(region[row])
    assert cols.min() < lm[0, 0] and cols.max() > lm[16, 0]
    # no slivers: an opening with a 3x3 kernel changes almost nothing
    opened = cv2.morphologyEx(region.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0
    assert (region ^ opened).sum() < 0.002 * region.sum()


def test_make_artist_mesh_count_surface_and_map(head):
    maps, _ = head
    region = face_region(maps, landmarks68(256))
    for target in (500, 2000):
        a = make_artist_mesh(maps, region=region, target_vertices=target)
        assert abs(len(a.vertices) - target) <= 0.05 * target
        assert a.faces.dtype == np.int64 and a.faces.shape[1] == 3 and a.faces.max() < len(a.vertices)
        assert not a.own_layout and a.map_shape == (256, 256)
        # every vertex is a valid region pixel of the map and lies on the surface
        xi, yi = np.round(a.map_xy).astype(int).T
        assert region[yi, xi].all()
        np.testing.assert_array_less(np.abs(sample_map(maps.position, a.map_xy) - a.vertices), 0.05)
        # uv is the map convention
        np.testing.assert_allclose(a.uv[:, 0], (a.map_xy[:, 0] + 0.5) / 256, atol=1e-6)
        np.testing.assert_allclose(a.uv[:, 1], 1 - (a.map_xy[:, 1] + 0.5) / 256, atol=1e-6)
        # no triangle folded over in the map (UV), all facing outwards
        ar = signed_areas(a.map_xy, a.faces)
        assert (ar < 0).all() or (ar > 0).all()
        v, f = a.vertices, a.faces
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        ref = sample_map(maps.normal, a.map_xy[f].mean(axis=1))
        assert ((n * ref).sum(1) > 0).mean() > 0.99
        # every vertex is used, the mesh approximates the surface well
        assert np.unique(f).size == len(v)
        surf, ok = sample_map_valid(maps.position, maps.valid, a.map_xy[f].mean(1))
        centroid_err = np.linalg.norm(v[f].mean(1) - surf, axis=1)[ok]
        assert ok.mean() > 0.99 and centroid_err.max() < 1.0


def test_make_artist_mesh_drops_depth_discontinuities():
    maps, _ = make_maps(128, hole=False)
    pos = maps.position.copy()
    pos[:, 64:] += np.array([0, 0, 40.0], np.float32)  # a 40 mm step: not skin
    a = make_artist_mesh(Maps(pos, maps.color, maps.normal, maps.valid), target_vertices=600)
    e = np.linalg.norm(a.vertices[a.faces] - a.vertices[np.roll(a.faces, 1, axis=1)], axis=2)
    assert e.max() < 30.0


def test_make_artist_mesh_rejects_empty_region(head):
    maps, _ = head
    with pytest.raises(ValueError):
        make_artist_mesh(maps, region=np.zeros(maps.valid.shape, bool))


# ---------------------------------------------------------------------------
# Stage 7: shapes
# ---------------------------------------------------------------------------

def displaced(maps, disp, valid=None):
    return Maps(maps.position + disp.astype(np.float32), maps.color, maps.normal,
                maps.valid if valid is None else valid)


def smooth_disp(size):
    ys, xs = np.mgrid[0:size, 0:size].astype(float)
    return np.stack([3 * np.sin(xs / 20), 2 * np.cos(ys / 15), 1.5 + 0.01 * xs], -1)


def test_identity_warp_returns_the_neutral(head, artist):
    maps, _ = head
    verts, filled = extract_shape(artist, maps)
    assert np.abs(verts - artist.vertices).max() < 1e-4
    assert not filled.any()


def test_known_displacement_field(head, artist):
    maps, _ = head
    ys, xs = np.mgrid[0:256, 0:256].astype(float)
    lin = np.stack([0.05 * xs, -0.03 * ys, 2.0 + 0.01 * (xs + ys)], -1)  # bilinear-exact
    verts, filled = extract_shape(artist, displaced(maps, lin))
    x, y = artist.map_xy.T
    expected = artist.vertices + np.stack([0.05 * x, -0.03 * y, 2.0 + 0.01 * (x + y)], 1)
    assert not filled.any()
    assert np.abs(verts - expected).max() < 1e-4
    disp = smooth_disp(256)
    verts, _ = extract_shape(artist, displaced(maps, disp))
    np.testing.assert_allclose(verts - artist.vertices, sample_map(disp, artist.map_xy), atol=1e-4)


def test_holes_are_filled_smoothly_and_counted(head, artist):
    maps, _ = head
    disp = smooth_disp(256)
    ys, xs = np.mgrid[0:256, 0:256]
    hole = (xs - 150) ** 2 + (ys - 140) ** 2 < 18 ** 2
    warped = displaced(maps, disp, maps.valid & ~hole)
    warped.position[hole] = 0.0  # "0 invalid": garbage the extractor must not use
    verts, filled = extract_shape(artist, warped)
    inside = hole[np.round(artist.map_xy[:, 1]).astype(int), np.round(artist.map_xy[:, 0]).astype(int)]
    assert filled.sum() >= inside.sum() > 20
    assert not filled[~inside].any() or filled.sum() - inside.sum() < 0.02 * len(filled)
    d = verts - artist.vertices
    # known vertices are untouched
    np.testing.assert_allclose(d[~filled], sample_map(disp, artist.map_xy[~filled]), atol=1e-4)
    # filled ones stay within the range of the displacement around the hole (no spikes)
    near = ~filled & ((artist.map_xy[:, 0] - 150) ** 2 + (artist.map_xy[:, 1] - 140) ** 2 < 26 ** 2)
    lo, hi = d[near].min(axis=0), d[near].max(axis=0)
    assert (d[filled] >= lo - 1e-9).all() and (d[filled] <= hi + 1e-9).all()
    # and close to the true smooth field (harmonic fill flattens the field's curvature
    # over a hole a third of its wavelength wide: ~1 mm at most on a 3 mm wave)
    truth = sample_map(disp, artist.map_xy[filled])
    err = np.abs(d[filled] - truth)
    assert err.mean() < 0.3 and err.max() < 1.5


def test_hole_without_any_known_data_gets_zero_displacement(head, artist):
    maps, _ = head
    warped = displaced(maps, smooth_disp(256), np.zeros_like(maps.valid))
    verts, filled = extract_shape(artist, warped)
    assert filled.all()
    np.testing.assert_allclose(verts, artist.vertices)


# ---------------------------------------------------------------------------
# User artist meshes
# ---------------------------------------------------------------------------

def test_user_mesh_without_uvs(tmp_path, head, artist):
    maps, cyl = head
    mm_per_unit = 10.0  # the scan is in cm
    rng = np.random.default_rng(3)
    offset = rng.normal(0, 0.3, artist.vertices.shape)  # hand-made: floats a little off the scan
    obj = write_obj(tmp_path / "artist.obj", (artist.vertices + offset) / mm_per_unit, artist.faces)
    user = load_artist_mesh(obj, cylinder=cyl, neutral_maps=maps, mm_per_unit=mm_per_unit)
    assert not user.own_layout and user.source_index is None
    assert len(user.vertices) == len(artist.vertices)
    np.testing.assert_allclose(user.vertices, artist.vertices + offset, atol=1e-5)
    # map_xy from the projection; uv is the map convention
    expected_xy, _ = cyl.to_map(artist.vertices + offset)
    np.testing.assert_allclose(user.map_xy, expected_xy, atol=1e-9)
    np.testing.assert_allclose(user.uv[:, 0], (user.map_xy[:, 0] + 0.5) / 256, atol=1e-6)
    # identity: the user's own vertices; a displacement moves them with the skin
    verts, filled = extract_shape(user, maps)
    assert np.abs(verts - user.vertices).max() < 1e-4
    disp = smooth_disp(256)
    verts, _ = extract_shape(user, displaced(maps, disp))
    ok = ~filled
    assert ok.mean() > 0.95
    np.testing.assert_allclose((verts - user.vertices)[ok], sample_map(disp, user.map_xy[ok]), atol=1e-4)


def test_user_mesh_with_the_real_cylinder(tmp_path, head, artist):
    """unwrap.Cylinder (when present) projects exactly like the stand-in."""
    unwrap = pytest.importorskip("scanrig.unwrap")
    maps, cyl = head
    real = unwrap.Cylinder(origin=cyl.origin, rotation=cyl.rotation, theta_range=cyl.theta_range,
                           height_range=cyl.height_range, resolution=cyl.resolution[0])
    obj = write_obj(tmp_path / "artist.obj", artist.vertices, artist.faces)
    user = load_artist_mesh(obj, cylinder=real, neutral_maps=maps, mm_per_unit=1.0)
    np.testing.assert_allclose(user.map_xy, artist.map_xy, atol=1e-4)  # float32 map positions


def two_island_layout(artist):
    """Cut the mesh at map x = 128 into two UV islands, each an affine image of the map."""
    xy = artist.map_xy
    left_face = xy[artist.faces].mean(axis=1)[:, 0] < 128
    a_left = (np.array([[0.0016, 0.0], [0.0, -0.0016]]), np.array([0.02, 0.9]))
    a_right = (np.array([[0.0, -0.0016], [-0.0016, 0.0]]), np.array([0.95, 0.6]))
    uv_left = xy @ a_left[0].T + a_left[1]
    uv_right = xy @ a_right[0].T + a_right[1]
    uv = np.concatenate([uv_left, uv_right])
    n = len(xy)
    face_uv = np.where(left_face[:, None], artist.faces, artist.faces + n)
    return uv, face_uv, (a_left, a_right), left_face


def test_user_mesh_with_own_uvs_and_seams(tmp_path, head, artist):
    maps, cyl = head
    uv, face_uv, _, _ = two_island_layout(artist)
    obj = write_obj(tmp_path / "artist_uv.obj", artist.vertices, artist.faces, uv, face_uv)
    user = load_artist_mesh(obj, cylinder=cyl, neutral_maps=maps, mm_per_unit=1.0)
    assert user.own_layout
    # seam vertices are split: more vertices than the OBJ, each copy remembers its OBJ vertex
    assert len(user.vertices) > len(artist.vertices)
    assert user.source_index is not None and np.array_equal(np.unique(user.source_index),
                                                            np.arange(len(artist.vertices)))
    # the OBJ order is kept: vertex i's first copy comes before vertex i+1's
    assert (np.diff(user.source_index) >= 0).all()
    np.testing.assert_allclose(user.vertices, artist.vertices[user.source_index], atol=1e-7)
    # the faces still describe the same triangles
    np.testing.assert_array_equal(user.source_index[user.faces], artist.faces)
    # a hole across the seam: both copies of a seam vertex get the same shape (no crack)
    ys, xs = np.mgrid[0:256, 0:256]
    hole = (xs - 128) ** 2 + (ys - 150) ** 2 < 15 ** 2
    verts, filled = extract_shape(user, displaced(maps, smooth_disp(256), maps.valid & ~hole))
    assert filled.any()
    seam_dupes = np.flatnonzero(np.bincount(user.source_index) > 1)
    for s in seam_dupes:
        copies = np.flatnonzero(user.source_index == s)
        np.testing.assert_array_equal(verts[copies[0]], verts[copies[1]])


def test_bake_own_layout_reproduces_a_known_texture(tmp_path, head, artist):
    maps, cyl = head
    uv, face_uv, (a_left, a_right), left_face = two_island_layout(artist)
    obj = write_obj(tmp_path / "artist_uv.obj", artist.vertices, artist.faces, uv, face_uv)
    user = load_artist_mesh(obj, cylinder=cyl, neutral_maps=maps, mm_per_unit=1.0)
    size = 512
    ys, xs = np.mgrid[0:256, 0:256].astype(float)
    known = color_fn(xs, ys).astype(np.float32)  # defined everywhere on the map
    tex = bake_texture(user, known, size=size, dilate=4)
    assert tex.shape == (size, size, 3) and tex.dtype == np.float32
    # rasterise the islands to know which texels they cover
    from scanrig.core import rasterize
    from scanrig.scans import uv_to_pixels

    gb = rasterize(uv_to_pixels(user.uv, size, size), np.zeros(len(user.uv)), user.faces, width=size, height=size)
    ty, tx = np.nonzero(gb.mask)
    face_left = left_face[gb.face[ty, tx]]
    # texel centre -> uv -> map position through the island's affine map
    tuv = np.stack([(tx + 0.5) / size, 1 - (ty + 0.5) / size], 1)
    expected_xy = np.where(face_left[:, None],
                           np.linalg.solve(a_left[0], (tuv - a_left[1]).T).T,
                           np.linalg.solve(a_right[0], (tuv - a_right[1]).T).T)
    expected = color_fn(expected_xy[:, 0], expected_xy[:, 1])
    err = np.abs(tex[ty, tx] - expected)
    assert np.median(err) < 0.01 and np.percentile(err, 99) < 0.05
    # a dilated band around the islands, black far away
    from scipy.ndimage import binary_dilation

    band = binary_dilation(gb.mask, iterations=3) & ~gb.mask
    assert (tex[band].sum(axis=1) > 0).mean() > 0.95
    far = ~binary_dilation(gb.mask, iterations=8)
    assert far.any() and (tex[far] == 0).all()


def test_bake_default_layout_is_the_map(head, artist):
    maps, _ = head
    same = bake_texture(artist, maps.color, size=256)
    np.testing.assert_array_equal(same, maps.color)
    big = bake_texture(artist, maps.color, size=512)
    assert big.shape == (512, 512, 3)
    # texel (x, y) at 512 is map point ((x+0.5)/2-0.5, (y+0.5)/2-0.5)
    np.testing.assert_allclose(big[201, 301], sample_map(maps.color, np.array([[150.25, 100.25]]))[0], atol=1e-5)
    small = bake_texture(artist, maps.color, size=128)
    assert small.shape == (128, 128, 3)
    # invalid pixels are filled from their neighbours when the mask is given
    filled = bake_texture(artist, maps.color, size=256, valid=maps.valid)
    assert (filled[~maps.valid].sum(axis=1) > 0).all()
    np.testing.assert_array_equal(filled[maps.valid], maps.color[maps.valid])


# ---------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------

def test_bad_artist_mesh_files_name_the_file(tmp_path, head, artist):
    maps, cyl = head
    kw = dict(cylinder=cyl, neutral_maps=maps, mm_per_unit=1.0)
    missing = tmp_path / "nope.obj"
    with pytest.raises(InputError, match="nope.obj"):
        load_artist_mesh(missing, **kw)
    nofaces = tmp_path / "points.obj"
    nofaces.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(InputError, match="points.obj.*no faces"):
        load_artist_mesh(nofaces, **kw)
    garbage = tmp_path / "garbage.obj"
    garbage.write_text("v 0 0 zero\nf 1 2 3\n")
    with pytest.raises(InputError, match="garbage.obj.*line 1"):
        load_artist_mesh(garbage, **kw)
    badidx = tmp_path / "badidx.obj"
    badidx.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    with pytest.raises(InputError, match="badidx.obj"):
        load_artist_mesh(badidx, **kw)
    # wrong unit: the mesh is in metres while the scan is in mm
    wrong_unit = write_obj(tmp_path / "metres.obj", artist.vertices / 1000.0, artist.faces)
    with pytest.raises(InputError, match="metres.obj.*frame and unit"):
        load_artist_mesh(wrong_unit, **kw)
    # lying 20 mm off the scanned surface
    n = sample_map(maps.normal, artist.map_xy)
    off = write_obj(tmp_path / "floating.obj", artist.vertices + 20.0 * n, artist.faces)
    with pytest.raises(InputError, match="floating.obj.*off the neutral"):
        load_artist_mesh(off, **kw)


def test_read_obj_polygons_and_relative_indices(tmp_path):
    p = tmp_path / "quad.obj"
    p.write_text("# quad\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
                 "vn 0 0 1\nf -4/-4/1 -3/-3/1 -2/-2/1 -1/-1/1\n")
    v, f, t, ft = read_obj(p)
    assert v.shape == (4, 3) and f.tolist() == [[0, 1, 2], [0, 2, 3]] and ft.tolist() == f.tolist()
    mixed = tmp_path / "mixed.obj"
    mixed.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1\nf 1 3 4\n")
    with pytest.raises(InputError, match="mixed.obj.*texture coordinates"):
        read_obj(mixed)


def test_distrust_rims_drops_a_band_around_large_holes_only():
    from scanrig.extract import distrust_rims

    valid = np.ones((1024, 1024), bool)
    valid[:, :200] = False  # outside the scan's coverage: a large hole
    valid[600:604, 600:604] = False  # a speck of noise
    out = distrust_rims(valid)
    assert not out[:, :216].any() and out[:, 217:].any()  # 16 px band beside the large hole
    assert out[598, 598] and out[606, 606]  # the speck keeps its rim
    assert not (out & ~valid).any()
    # an island of flow inside the distrusted sea is dropped whole; one big enough to be skin is kept
    valid[:, :200] = False
    valid[100:140, 50:100] = True  # 40 x 50 px: a mis-match island
    valid[400:600, 20:190] = True  # 200 x 170 px: skin seen on its own
    out = distrust_rims(valid)
    assert not out[100:140, 50:100].any() and out[450:550, 60:150].all()
    # pixels whose correspondence is the pre-warp's (a closing eye) are kept wherever they are valid
    spare = np.zeros_like(valid)
    spare[100:140, 50:100] = spare[:, 205:210] = True
    spared = distrust_rims(valid, spare=spare)
    assert spared[100:140, 50:100].all() and spared[:, 205:210].all()
    np.testing.assert_array_equal(spared & ~spare, out & ~spare)  # nothing else changes
    assert not (spared & ~valid).any()


def test_fill_from_neutral_continues_the_colour_offset_smoothly():
    from scanrig.extract import fill_from_neutral

    rng = np.random.default_rng(0)
    neutral = rng.uniform(0.2, 0.8, (128, 128, 3)).astype(np.float32)
    expr = np.clip(neutral + 0.05, 0, 1)  # a brighter capture of the same skin
    valid = np.ones((128, 128), bool)
    valid[40:80, 40:80] = False
    filled, ok = fill_from_neutral(expr, valid, neutral, np.ones_like(valid))
    assert ok.all()
    assert np.array_equal(filled[valid], expr[valid])
    # inside the hole: the neutral's texture, shifted by the offset seen around it
    assert np.abs(filled[~valid] - (neutral[~valid] + 0.05)).max() < 1e-3


def test_fill_neutral_holes_spans_small_enclosed_holes_only():
    """Eyes and slivers get a smooth membrane; the mouth, big holes and the outside do not."""
    import cv2

    from _synthrig import template_landmarks
    from scanrig.mesh import fill_neutral_holes
    from scanrig.unwrap import FaceMaps

    size = 512
    mm = template_landmarks()
    lm = np.stack([size / 2 + 3.0 * mm[:, 0], size / 2 - 3.0 * mm[:, 1]], 1)
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
    position = np.stack([xs * 0.3, -ys * 0.3, 40.0 - 0.001 * ((xs - 256) ** 2 + (ys - 256) ** 2)], -1)
    color = np.stack([0.8 + 0 * xs, 0.6 + 0.1 * np.sin(xs / 9), 0.5 + 0 * xs], -1).astype(np.float32)
    normal = np.zeros_like(position)
    normal[..., 2] = 1.0
    valid = np.ones((size, size), bool)
    valid[:, :20] = False  # outside the face: never filled
    eye = np.zeros((size, size), np.uint8)
    cv2.fillPoly(eye, [np.rint(lm[42:48]).astype(np.int32)], 1)
    valid[eye.astype(bool)] = False  # the left eyeball: lost by the scanner
    valid[180:200, 330:333] = False  # a sliver
    mouth = np.zeros((size, size), np.uint8)
    cv2.fillPoly(mouth, [np.rint(lm[60:68]).astype(np.int32)], 1)
    valid[mouth.astype(bool)] = False  # parted lips: must stay open
    valid[300:400, 60:160] = False  # a big hole in the cheek: no membrane that large
    maps = FaceMaps(position=position.astype(np.float32), color=color, normal=normal.astype(np.float32), valid=valid)
    filled, holes = fill_neutral_holes(maps, lm)
    assert holes[eye.astype(bool)].all() and holes[180:200, 330:333].all()
    assert not holes[mouth.astype(bool)].any() and not holes[300:400, 60:160].any() and not holes[:, :20].any()
    assert (filled.valid == (valid | holes)).all() and maps.valid is valid  # the input is untouched
    # the membrane interpolates its rim: the plane's position, within a fraction of a pixel's size
    err = np.linalg.norm(filled.position[holes] - position[holes], axis=1)
    assert err.max() < 0.5
    assert np.allclose(np.linalg.norm(filled.normal[holes], axis=1), 1.0, atol=1e-4)


# ---------------------------------------------------------------------------
# onto_surface: filled vertices put back onto the expression's surface
# ---------------------------------------------------------------------------

def _round_surface(radius_mm: float = 80.0, n: int = 256):
    """A cylinder of ``radius_mm`` around the unwrap cylinder's own axis, unwrapped into it:
    every map ray meets it at that radius, its normal pointing out along the ray."""
    from scanrig.unwrap import Cylinder, FaceMaps

    cyl = Cylinder(origin=np.zeros(3), rotation=np.eye(3), theta_range=(-1.0, 1.0), height_range=(-60.0, 60.0),
                   resolution=n)
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float64)
    xy = np.stack([xx, yy], axis=-1)
    position = cyl.from_map(xy, np.full((n, n), radius_mm))
    normal = position.copy()
    normal[..., 1] = 0.0
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    valid = np.ones((n, n), bool)
    valid[:, : n // 8] = False  # a hole in the scan: no surface on those rays
    maps = FaceMaps(position=position.astype(np.float32), color=np.zeros((n, n, 3), np.float32),
                    normal=normal.astype(np.float32), valid=valid)
    return cyl, maps


def test_onto_surface_moves_filled_vertices_along_the_normal_onto_the_surface():
    from scanrig.extract import onto_surface

    cyl, maps = _round_surface()
    theta = np.array([-0.5, 0.0, 0.3, 0.6, -0.95])
    height = np.array([-20.0, 0.0, 10.0, 30.0, 0.0])
    radius = np.array([82.0, 78.5, 80.0, 90.0, 83.0])  # 2 mm out, 1.5 in, on it, 10 out, over the hole
    vertices = np.stack([radius * np.sin(theta), height, radius * np.cos(theta)], axis=1)
    which = np.array([True, True, True, True, True])
    out = onto_surface(vertices, which, maps, cyl, max_mm=5.0)
    r_out = np.hypot(out[:, 0], out[:, 2])
    np.testing.assert_allclose(r_out[:3], 80.0, atol=0.02)  # onto the surface...
    np.testing.assert_allclose(np.arctan2(out[:3, 0], out[:3, 2]), theta[:3], atol=1e-4)  # ...along the normal
    np.testing.assert_allclose(out[:3, 1], height[:3], atol=1e-4)
    np.testing.assert_array_equal(out[3:], vertices[3:])  # too far from it, or no surface: left alone
    # vertices not asked for stay where they are
    np.testing.assert_array_equal(onto_surface(vertices, ~which, maps, cyl), vertices)


def test_onto_surface_works_in_the_vertices_frame():
    """The maps were made before the alignment's refinement: ``frame`` takes their head frame to the
    vertices'; the result is the same surface point, seen in the vertices' frame."""
    from scipy.spatial.transform import Rotation

    from scanrig.extract import onto_surface

    cyl, maps = _round_surface()
    theta, height = np.array([-0.4, 0.2]), np.array([-10.0, 25.0])
    vertices = np.stack([82.0 * np.sin(theta), height, 82.0 * np.cos(theta)], axis=1)
    frame = np.eye(4)
    frame[:3, :3] = Rotation.from_rotvec([0.01, -0.02, 0.015]).as_matrix()
    frame[:3, 3] = [0.8, -0.5, 1.2]
    moved = vertices @ frame[:3, :3].T + frame[:3, 3]
    out = onto_surface(moved, np.ones(2, bool), maps, cyl, frame=frame)
    expected = onto_surface(vertices, np.ones(2, bool), maps, cyl) @ frame[:3, :3].T + frame[:3, 3]
    np.testing.assert_allclose(out, expected, atol=1e-6)
    back = (out - frame[:3, 3]) @ frame[:3, :3]
    np.testing.assert_allclose(np.hypot(back[:, 0], back[:, 2]), 80.0, atol=0.02)
