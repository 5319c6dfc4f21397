"""Tests of the rigid refinement from the dense correspondence (align.refine_with_correspondence).

The maps are built directly on a cylinder (no scanning, no optical flow): the
neutral's position map samples a surface, the "warped" map holds, at each
neutral pixel, the expression's point of the same skin -- the same surface
point moved by a known rigid error (and, for raised brows, slid along the
surface first).  Scan noise is modelled as in the virtual sensors: a
low-frequency depth error along each map ray, independent in the two scans,
and a small correlated error across the ray (the flow's).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from _facesurf import head, rigid, rotation, surface_points, transform
from scanrig import align
from scanrig.core import rigid_from_points, rotation_angle_deg
from scanrig.unwrap import Cylinder, FaceMaps

RES = 256


def _cylinder(res=RES, theta=(-1.6, 1.6), height=(-130.0, 110.0)) -> Cylinder:
    return Cylinder(origin=np.zeros(3), rotation=np.eye(3), theta_range=theta, height_range=height,
                    resolution=res)


def _pixel_angles(cyl: Cylinder):
    n = cyl.resolution
    th = cyl.column_theta(np.arange(n))
    hh = cyl.row_height(np.arange(n))
    return np.meshgrid(th, hh)  # (n, n) theta, h; row 0 at the top


def _normals(pos: np.ndarray) -> np.ndarray:
    """Outward unit normals of an (n, n, 3) position map (columns towards the left ear, rows down)."""
    du = np.gradient(pos, axis=1)
    dv = np.gradient(pos, axis=0)
    n = np.cross(dv, du)
    return n / np.linalg.norm(n, axis=2, keepdims=True)


def _maps(pos: np.ndarray, valid: np.ndarray | None = None) -> FaceMaps:
    valid = np.ones(pos.shape[:2], bool) if valid is None else valid
    nrm = np.where(valid[..., None], _normals(np.asarray(pos, dtype=np.float64)), 0.0).astype(np.float32)
    pos = np.where(valid[..., None], pos, 0.0).astype(np.float32)
    return FaceMaps(position=pos, color=np.zeros_like(pos), normal=nrm, valid=valid)


def _smooth_noise(rng, shape, sigma_px, amplitude):
    n = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), sigma_px)
    return amplitude * n / n.std()


def _ray(pos: np.ndarray) -> np.ndarray:
    r = pos.copy()
    r[..., 1] = 0.0
    return r / np.linalg.norm(r, axis=-1, keepdims=True)


def _noisy(pos: np.ndarray, rng, *, depth_mm: float, across_mm: float) -> np.ndarray:
    """``pos`` with a low-frequency (~18 mm) depth error along the map rays and a correlated
    (~2 mm, like a flow's) error across them."""
    ray = _ray(pos)
    out = pos + _smooth_noise(rng, pos.shape[:2], 40.0, depth_mm)[..., None] * ray
    if across_mm:
        e = np.stack([_smooth_noise(rng, pos.shape[:2], 3.0, across_mm) for _ in range(3)], axis=-1)
        e -= np.sum(e * ray, axis=-1, keepdims=True) * ray
        out = out + e
    return out


def _error_mm(delta: np.ndarray, err: np.ndarray, points: np.ndarray) -> float:
    """Mean distance (mm) between ``delta @ err`` and the identity over ``points``."""
    return float(np.linalg.norm(transform(delta @ err, points) - points, axis=1).mean())


@pytest.fixture(scope="module")
def face():
    """Neutral maps of the procedural test head, its landmarks and the refinement regions."""
    cyl = _cylinder()
    th, hh = _pixel_angles(cyl)
    pos = surface_points(th, hh)
    _, _, lms, _ = head(nt=60, nh=60)
    maps = _maps(pos)
    texture, depth = align.correspondence_regions(maps, lms, None)
    return cyl, th, hh, pos, maps, lms, texture, depth


def _error_motion(deg=(0.6, -1.0, 0.8), trans=(0.3, -0.8, 0.5)):
    """A rigid error like the ICP's on noisy scans: ~1 deg about each axis, ~1 mm."""
    r = rotation([1, 0, 0], deg[0]) @ rotation([0, 1, 0], deg[1]) @ rotation([0, 0, 1], deg[2])
    return rigid(r, np.asarray(trans, dtype=np.float64))


# --------------------------------------------------------------------------- regions and helpers

def test_regions_on_the_face(face):
    cyl, th, hh, pos, maps, lms, texture, depth = face
    assert depth.any() and (texture & depth).sum() == depth.sum()  # depth region inside the texture one
    up = align.upper_face_mask(pos.reshape(-1, 3), lms, None).reshape(depth.shape)
    assert np.array_equal(depth, up)
    mid = align.mid_face_mask(pos.reshape(-1, 3), lms, None).reshape(depth.shape)
    assert not (mid & up).any()
    sides = align.skull_sides_mask(pos.reshape(-1, 3), lms, None).reshape(depth.shape)
    assert np.array_equal(texture, mid | up | sides)

    def frac(mask, t0, h0, dt=0.05, dh=3.0):
        sel = (np.abs(th - t0) < dt) & (np.abs(hh - h0) < dh)
        return mask[sel].mean()

    assert frac(mid, 0.0, -38.0) > 0.9          # nose tip
    assert frac(up, 0.0, -24.0) > 0.9           # nose bridge (the upper face's nose strip)
    assert frac(mid, -0.4, -30.0) > 0.9         # right cheekbone
    assert frac(mid, 0.4, -30.0) > 0.9          # left cheekbone
    assert frac(texture, -0.37, 0.0) == 0.0     # right eye
    assert frac(texture, 0.37, 0.0) == 0.0      # left eye
    assert frac(texture, 0.0, -72.0) == 0.0     # mouth
    assert frac(texture, 0.0, -104.0) == 0.0    # chin


def test_mid_face_mask_needs_eyes(face):
    *_, lms, _, _ = face
    lm = lms.copy()
    lm[36:42] = np.nan
    with pytest.raises(ValueError, match="eyes"):
        align.mid_face_mask(np.zeros((5, 3)), lm, None)


def test_transform_maps(face):
    cyl, th, hh, pos, maps, *_ = face
    valid = maps.valid.copy()
    valid[:10] = False
    m = _maps(pos, valid)
    motion = _error_motion((3.0, 5.0, -2.0), (10.0, -4.0, 2.0))
    out = align.transform_maps(motion, m)
    assert out.color is m.color and out.valid is m.valid
    np.testing.assert_allclose(out.position[valid], transform(motion, m.position[valid].astype(np.float64)),
                               atol=1e-3)
    np.testing.assert_allclose(out.normal[valid], m.normal[valid] @ motion[:3, :3].T, atol=1e-5)
    assert not out.position[~valid].any() and not out.normal[~valid].any()
    assert out.position.dtype == np.float32


# --------------------------------------------------------------------------- accuracy

def test_exact_pairs_recover_a_small_rigid_error(face):
    """No noise: the correction is the inverse of the error, to numerical precision."""
    cyl, th, hh, pos, maps, lms, texture, depth = face
    err = _error_motion()
    warped = _maps(transform(err, pos))
    delta, stats = align.refine_with_correspondence(maps, warped, texture, depth_region=depth, cylinder=cyl)
    pts = pos[texture]
    assert stats["applied"], stats
    assert _error_mm(np.eye(4), err, pts) > 1.0  # the error to remove is ~1.5 mm
    assert _error_mm(delta, err, pts) < 0.01
    assert abs(np.linalg.det(delta[:3, :3]) - 1.0) < 1e-9
    assert stats["inlier_fraction"] > 0.95


def test_identity_when_already_aligned(face):
    cyl, th, hh, pos, maps, lms, texture, depth = face
    delta, stats = align.refine_with_correspondence(maps, maps, texture, depth_region=depth, cylinder=cyl)
    assert stats["applied"]
    assert _error_mm(delta, np.eye(4), pos[texture]) < 1e-3


def _sphere_maps(rng, err, *, depth_mm, across_mm, radius=90.0):
    """A forehead-sized patch of a sphere about the cylinder's axis (ICP-degenerate: rotations about
    its centre slide it along itself), neutral and warped, with independent scan noise."""
    cyl = _cylinder(theta=(-1.2, 1.2), height=(-70.0, 70.0))
    th, hh = _pixel_angles(cyl)
    r = np.sqrt(radius ** 2 - hh ** 2)
    pos = np.stack([r * np.sin(th), hh, r * np.cos(th)], axis=-1)
    region = (np.abs(th) < 0.75) & (hh > -25.0) & (hh < 45.0)  # ~110 x 70 mm
    neutral = _maps(_noisy(pos, rng, depth_mm=depth_mm, across_mm=0.0))
    warped = _maps(transform(err, _noisy(pos, rng, depth_mm=depth_mm, across_mm=across_mm)))
    return cyl, pos, region, neutral, warped


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_degenerate_surface_with_low_frequency_depth_noise(seed):
    """Rotations about a sphere's centre (point-to-plane ICP cannot see them) are recovered from the
    pairs, despite a 0.3 mm low-frequency depth error (the structure sensor's) in both scans."""
    rng = np.random.default_rng(seed)
    # 1 deg yaw and 0.8 deg roll about the sphere's centre: a purely tangential error of ~1.5 mm
    err = rigid(rotation([0, 1, 0], 1.0) @ rotation([0, 0, 1], 0.8), np.zeros(3))
    cyl, pos, region, neutral, warped = _sphere_maps(rng, err, depth_mm=0.3, across_mm=0.1)
    pts = pos[region]
    # the error slides the sphere along itself (no point-to-plane residual) by ~1.5 mm
    assert np.abs(np.linalg.norm(transform(err, pts), axis=1) - 90.0).max() < 1e-9
    assert _error_mm(np.eye(4), err, pts) > 1.0
    delta, stats = align.refine_with_correspondence(neutral, warped, region, cylinder=cyl)
    assert stats["applied"], stats
    assert _error_mm(delta, err, pts) < 0.08, stats
    # without the cylinder the depth direction is taken to be the normal, which is up to 30 deg off the
    # rays the noise is along here: part of the depth error then counts as texture error
    delta_n, _ = align.refine_with_correspondence(neutral, warped, region)
    assert _error_mm(delta_n, err, pts) < 0.25


def _brow_slide(th, hh, peak_mm=7.0):
    """Upward slide (mm along the surface) of the skin above the brows when they rise: largest just
    above each brow, ~0.5 mm near the hairline, nothing below the brows or on the mid face."""
    above = np.clip((hh - 12.0) / 4.0, 0.0, 1.0)
    decay = np.exp(-(np.clip(hh - 18.0, 0.0, None) / 30.0) ** 2)
    across = np.maximum(np.exp(-0.5 * ((th - 0.35) / 0.3) ** 2), np.exp(-0.5 * ((th + 0.35) / 0.3) ** 2))
    return peak_mm * above * decay * across


@pytest.mark.parametrize("seed", [0, 1])
def test_brows_up_slide_does_not_bias(face, seed):
    """Raised brows slide most of the forehead's skin up (tangentially, so the point-to-plane ICP does
    not mind).  The refinement must not read that slide as a rigid motion."""
    cyl, th, hh, pos, maps, lms, texture, depth = face
    rng = np.random.default_rng(10 + seed)
    slide = _brow_slide(th, hh)
    moved = surface_points(th, hh + slide)  # the skin seen at each neutral pixel, slid up along the surface
    assert (slide[depth] > 0.4).mean() > 0.5  # most of the upper face moves
    err = _error_motion()
    neutral = _maps(_noisy(pos, rng, depth_mm=0.25, across_mm=0.0))
    warped = _maps(transform(err, _noisy(moved, rng, depth_mm=0.25, across_mm=0.1)))
    pts = pos[texture]

    delta, stats = align.refine_with_correspondence(neutral, warped, texture, depth_region=depth, cylinder=cyl)
    assert stats["applied"], stats
    assert _error_mm(delta, err, pts) < 0.25, stats
    assert stats["inlier_fraction"] < 0.8  # the slid skin was recognised as such

    # what a plain least-squares fit of the same pairs makes of it (the bias the kernel avoids)
    ok = texture & warped.valid
    naive = rigid_from_points(warped.position[ok], neutral.position[ok])
    assert _error_mm(naive, err, pts) > 4 * _error_mm(delta, err, pts)

    # an exact scan: the slide alone biases the correction by less than 0.1 mm
    warped_exact = _maps(transform(err, moved))
    delta_x, _ = align.refine_with_correspondence(maps, warped_exact, texture, depth_region=depth, cylinder=cyl)
    assert _error_mm(delta_x, err, pts) < 0.1


def test_weights_discount_an_area(face):
    """A pixel with zero prior weight is not used: a region half of which is garbage still works
    when the garbage is weighted out."""
    cyl, th, hh, pos, maps, lms, texture, depth = face
    err = _error_motion()
    bad = pos + np.where((th > 0)[..., None], np.array([0.0, 12.0, 0.0]), 0.0)  # left half slid by 12 mm
    warped = _maps(transform(err, bad))
    weights = np.where(th > 0, 0.0, 1.0)
    delta, stats = align.refine_with_correspondence(maps, warped, texture, depth_region=depth, cylinder=cyl,
                                                    weights=weights)
    assert stats["applied"]
    assert _error_mm(delta, err, pos[texture]) < 0.01


# --------------------------------------------------------------------------- refusals

def test_too_few_pixels_is_identity(face):
    cyl, th, hh, pos, maps, lms, texture, depth = face
    tiny = np.zeros_like(texture)
    tiny[120:125, 120:125] = True
    warped = _maps(transform(_error_motion(), pos))
    delta, stats = align.refine_with_correspondence(maps, warped, tiny, cylinder=cyl)
    assert not stats["applied"] and "usable pixels" in stats["reason"]
    np.testing.assert_array_equal(delta, np.eye(4))


def test_low_confidence_pixels_are_ignored(face):
    cyl, th, hh, pos, maps, lms, texture, depth = face
    warped = _maps(transform(_error_motion(), pos))
    conf = np.full(texture.shape, 0.1, np.float32)
    delta, stats = align.refine_with_correspondence(maps, warped, texture, confidence=conf, cylinder=cyl)
    assert not stats["applied"]
    np.testing.assert_array_equal(delta, np.eye(4))


def test_implausibly_large_correction_is_refused(face):
    cyl, th, hh, pos, maps, lms, texture, depth = face
    err = rigid(np.eye(3), np.array([0.0, 25.0, 0.0]))
    warped = _maps(transform(err, pos))
    delta, stats = align.refine_with_correspondence(maps, warped, texture, depth_region=depth, cylinder=cyl)
    assert not stats["applied"] and "correspondence is suspect" in stats["reason"]
    assert stats["correction_mm"] > align.REFINE_MAX_CORRECTION_MM
    np.testing.assert_array_equal(delta, np.eye(4))
    # with a larger allowance it is applied, and right
    delta, stats = align.refine_with_correspondence(maps, warped, texture, depth_region=depth, cylinder=cyl,
                                                    max_correction_mm=40.0)
    assert stats["applied"] and _error_mm(delta, err, pos[texture]) < 0.01


# --------------------------------------------------------------------------- real size

def test_real_size_maps_are_subsampled():
    """1024 x 1024 maps: the region is subsampled to ~REFINE_MAX_POINTS pairs on a regular grid and the
    result is as accurate (timing belongs to the benchmarks: ~15 ms here on one core)."""
    rng = np.random.default_rng(5)
    cyl = _cylinder(res=1024)
    th, hh = _pixel_angles(cyl)
    pos = surface_points(th, hh)
    _, _, lms, _ = head(nt=60, nh=60)
    maps = _maps(pos)
    texture, depth = align.correspondence_regions(maps, lms, None)
    err = _error_motion()
    warped = _maps(transform(err, _noisy(pos, rng, depth_mm=0.25, across_mm=0.1)))
    conf = np.ones(texture.shape, np.float32)
    delta, stats = align.refine_with_correspondence(maps, warped, texture, confidence=conf, depth_region=depth,
                                                    cylinder=cyl)
    assert stats["applied"], stats
    assert stats["stride"] > 1 and 0.5 * align.REFINE_MAX_POINTS <= stats["points"] <= 1.2 * align.REFINE_MAX_POINTS
    assert _error_mm(delta, err, pos[texture]) < 0.1


# --------------------------------------------------------------------------- skin that moves over the face

def _smoothstep(x, a, b):
    t = np.clip((x - a) / (b - a), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _sneer_slide(th, hh):
    """Slide (mm, up positive, along the surface) of a strong sneer with lowered brows: the brows and
    the forehead above them pulled down (5 mm at the brows, still 1 mm at the top of the forehead
    band), the nose bridge wrinkled up (3 mm) and the cheeks lifted (3 mm).  The temples, the sides
    of the head and the top of the forehead stay; most of the upper face and the mid face move."""
    at = np.abs(th)
    brows = -5.0 * _smoothstep(hh, 8.0, 16.0) * (1.0 - 0.8 * _smoothstep(hh, 30.0, 80.0)) \
        * (1.0 - _smoothstep(at, 0.6, 0.75))
    nose = 3.0 * (1.0 - _smoothstep(at, 0.1, 0.2)) * _smoothstep(hh, -48.0, -40.0) * (1.0 - _smoothstep(hh, 8.0, 16.0))
    cheeks = 3.0 * _smoothstep(at, 0.15, 0.25) * (1.0 - _smoothstep(at, 0.6, 0.75)) \
        * _smoothstep(hh, -62.0, -50.0) * (1.0 - _smoothstep(hh, -14.0, -6.0))
    return brows + nose + cheeks


def test_regions_reach_the_skull_fixed_temples(face):
    cyl, th, hh, pos, maps, lms, texture, depth = face
    sides = align.skull_sides_mask(pos.reshape(-1, 3), lms, None).reshape(texture.shape)
    assert (texture & sides).sum() == sides.sum()
    assert (sides & ~depth).any()  # the temples' depth is not used
    # temples (beyond the outer eye corners, at and above eye level) and the top of the forehead: in
    assert sides[(np.abs(th) > 0.8) & (np.abs(th) < 1.1) & (hh > 5.0) & (hh < 60.0)].all()
    assert sides[(np.abs(th) < 0.3) & (hh > 50.0) & (hh < 70.0)].all()
    # eyes, brows, cheeks, mouth: not
    for t0, h0 in ((-0.37, 0.0), (0.37, 0.0), (0.35, 18.0), (-0.4, -30.0), (0.0, -72.0)):
        assert not sides[(np.abs(th - t0) < 0.05) & (np.abs(hh - h0) < 3.0)].any(), (t0, h0)


@pytest.mark.parametrize("seed", [0, 1])
def test_sneer_moving_most_of_the_face_does_not_bias(face, seed):
    """A sneer with lowered brows moves ~85 % of the upper and mid face (brows and forehead down, nose
    bridge and cheeks up): on those regions alone the largest rigid consensus is the moving skin
    (~2 deg off).  With the skull-fixed temples and top of the forehead in the region the
    correction holds to a small fraction of the 0.2 deg / 0.3 mm targets."""
    cyl, th, hh, pos, maps, lms, texture, depth = face
    rng = np.random.default_rng(20 + seed)
    slide = _sneer_slide(th, hh)
    face_only = (align.upper_face_mask(pos.reshape(-1, 3), lms, None)
                 | align.mid_face_mask(pos.reshape(-1, 3), lms, None)).reshape(texture.shape)
    assert (np.abs(slide[face_only]) > 0.3).mean() > 0.8  # most of the face moves
    err = _error_motion()
    neutral = _maps(_noisy(pos, rng, depth_mm=0.25, across_mm=0.0))
    warped = _maps(transform(err, _noisy(surface_points(th, hh + slide), rng, depth_mm=0.25, across_mm=0.1)))
    pts = pos[texture]

    delta, stats = align.refine_with_correspondence(neutral, warped, texture, depth_region=depth, cylinder=cyl)
    assert stats["applied"], stats
    assert rotation_angle_deg((delta @ err)[:3, :3]) < 0.1, stats
    assert _error_mm(delta, err, pts) < 0.1, stats

    # the face regions alone (today's fixed region before the temples): the moving skin wins
    delta_f, _ = align.refine_with_correspondence(neutral, warped, face_only, depth_region=depth, cylinder=cyl)
    assert rotation_angle_deg((delta_f @ err)[:3, :3]) > 0.5
