"""Stage 5, correspond: recover known warps of synthetic face maps.

Each test builds a neutral (target) map with skin-like texture, warps it by a
known non-rigid map into an "expression" (source), and asserts that the
recovered correspondence stays within a bound of the truth (scikit-image
style).  Sizes are the product's: 1024x1024 maps.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from scanrig import correspond as cs
from scanrig.core import InputError, sample_texture
from scanrig.unwrap import FaceMaps

N = 1024


# --------------------------------------------------------------------------- synthetic maps


def _grid(h=N, w=N):
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    return xx, yy


def face_landmarks(n=N) -> np.ndarray:
    """68 iBUG-ordered landmarks of a frontal face laid out on an n x n map."""
    s = n / 1024.0
    pts = []
    ang = np.linspace(np.pi, 0, 17)  # jaw: right ear -> chin -> left ear (image left to right)
    pts += [(512 + 330 * np.cos(a), 470 + 400 * np.sin(a)) for a in ang]
    for x0 in (250, 574):  # brows
        pts += [(x0 + 50 * i, 335 - 25 * np.sin(np.pi * i / 4)) for i in range(5)]
    pts += [(512, 390 + 45 * i) for i in range(4)]  # nose bridge
    pts += [(452 + 30 * i, 585 + 10 * (1 - abs(i - 2) / 2)) for i in range(5)]  # nostrils
    for cx in (360, 664):  # eyes
        a = np.deg2rad([180, 120, 60, 0, -60, -120])
        pts += [(cx + 55 * np.cos(t), 430 - 22 * np.sin(t)) for t in a]
    a = np.deg2rad(np.linspace(180, -150, 12))  # outer lips
    pts += [(512 + 120 * np.cos(t), 700 - 45 * np.sin(t)) for t in a]
    a = np.deg2rad([180, 135, 90, 45, 0, -45, -90, -135])  # inner lips
    pts += [(512 + 80 * np.cos(t), 700 - 10 * np.sin(t)) for t in a]
    return np.array(pts, dtype=np.float64) * s


def skin_texture(n=N, *, seed=0, fine=1.0) -> np.ndarray:
    """(n, n, 3) float32 albedo: the astronaut's face stretched over the map plus skin-like noise."""
    from skimage import data

    rng = np.random.default_rng(seed)
    face = data.astronaut()[53:188, 152:302].astype(np.float32) / 255.0  # eyes and mouth near the landmarks
    base = cv2.resize(face, (n, n), interpolation=cv2.INTER_CUBIC)
    s = n / 1024.0

    def noise(sigma, amp):
        z = cv2.GaussianBlur(rng.standard_normal((n, n)).astype(np.float32), (0, 0), sigma * s)
        return amp * z / z.std()

    lum = 1.0 + noise(1.2, 0.035 * fine) + noise(4.0, 0.04) + noise(25.0, 0.05)
    freckles = np.clip(noise(1.8, 1.0) - 2.6, 0, None)  # sparse dark spots
    tex = base * lum[..., None] * (1.0 - 0.25 * freckles[..., None])
    return np.clip(tex, 0.0, 1.0).astype(np.float32)


def neutral_maps(n=N, *, seed=0, fine=1.0) -> FaceMaps:
    xx, yy = _grid(n, n)
    s = n / 1024.0
    valid = ((xx - 512 * s) / (430 * s)) ** 2 + ((yy - 500 * s) / (500 * s)) ** 2 <= 1.0
    mm = 0.2 / s
    x = (xx - 512 * s) * mm
    y = (500 * s - yy) * mm
    z = 60.0 * np.exp(-((x / 70.0) ** 2 + (y / 90.0) ** 2)) + 8.0 * np.exp(-((x / 8) ** 2 + ((y + 15) / 14) ** 2))
    position = np.stack([x, y, z], 2).astype(np.float32)
    gy, gx = np.gradient(z, mm)
    normal = np.stack([gx, -gy, np.ones_like(z)], 2)  # d/drow is -d/dy
    normal /= np.linalg.norm(normal, axis=2, keepdims=True)
    color = skin_texture(n, seed=seed, fine=fine)
    m = valid[..., None]
    return FaceMaps(position=np.where(m, position, 0).astype(np.float32),
                    color=np.where(m, color, 0).astype(np.float32),
                    normal=np.where(m, normal, 0).astype(np.float32), valid=valid)


def smooth_warp(n=N, *, amp=6.0, bump=20.0) -> np.ndarray:
    """(n, n, 2) displacement D: target pixel p shows the skin at source pixel p + D(p).

    A +-``amp`` px sinusoid over the whole map plus a ``bump`` px landmark-level
    displacement around the mouth and jaw (down and outwards, like a smile/jaw
    drop), vanishing towards the map border.
    """
    xx, yy = _grid(n, n)
    s = n / 1024.0
    dx = amp * np.sin(2 * np.pi * yy / (330 * s)) * np.cos(2 * np.pi * xx / (410 * s))
    dy = amp * np.cos(2 * np.pi * xx / (370 * s) + 0.7) * np.sin(2 * np.pi * yy / (450 * s) + 0.3)
    g = np.exp(-(((xx - 512 * s) / (170 * s)) ** 2 + ((yy - 720 * s) / (140 * s)) ** 2))
    dx = dx + 0.5 * bump * g * (xx - 512 * s) / (170 * s)
    dy = dy + bump * g
    return np.stack([dx, dy], 2).astype(np.float32)


def invert(disp: np.ndarray, iters=40) -> np.ndarray:
    """Inverse displacement: E with q + E(q) = p for p + D(p) = q (fixed point)."""
    xx, yy = _grid(*disp.shape[:2])
    e = -disp.copy()
    for _ in range(iters):
        d = cv2.remap(disp, xx + e[..., 0], yy + e[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        e = -d
    return e


def resample(maps: FaceMaps, xy: np.ndarray) -> FaceMaps:
    """maps resampled at xy, validity by nearest neighbour (ground-truth helper, not the code under test)."""
    mx, my = xy[..., 0], xy[..., 1]
    lin = lambda a: cv2.remap(a, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)  # noqa: E731
    valid = cv2.remap(maps.valid.astype(np.uint8), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT) > 0
    m = valid[..., None]
    return FaceMaps(position=lin(maps.position) * m, color=lin(maps.color) * m, normal=lin(maps.normal) * m,
                    valid=valid)


def make_pair(*, amp=6.0, bump=20.0, lm_noise=1.0, seed=0, fine=1.0, n=N):
    """(source, target, source_lm, target_lm, valid, truth) with truth = p + D(p) (source px per target px)."""
    target = neutral_maps(n, seed=seed, fine=fine)
    disp = smooth_warp(n, amp=amp, bump=bump)
    xx, yy = _grid(n, n)
    inv = invert(disp)
    source = resample(target, np.stack([xx + inv[..., 0], yy + inv[..., 1]], 2))
    truth = np.stack([xx + disp[..., 0], yy + disp[..., 1]], 2)
    t_lm = face_landmarks(n)
    s_lm = sample_texture(truth, t_lm, outside="nan").astype(np.float64)
    s_lm += np.random.default_rng(seed + 1).normal(0, lm_noise, s_lm.shape)
    return source, target, s_lm, t_lm, np.ones(68, bool), truth


def epe(result: cs.Correspondence, truth: np.ndarray, region: np.ndarray) -> np.ndarray:
    e = np.linalg.norm(result.source_xy - truth, axis=2)[region]
    assert np.isfinite(e).all(), "NaN correspondence inside the evaluated region"
    return e


def interior(target: FaceMaps, truth: np.ndarray, source: FaceMaps, margin=6) -> np.ndarray:
    """Target pixels with data whose true source point has data, away from the data's rim."""
    k = np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)
    t_in = cv2.erode(target.valid.astype(np.uint8), k) > 0
    s_in = cv2.erode(source.valid.astype(np.uint8), k)
    s_at = cv2.remap(s_in, truth[..., 0], truth[..., 1], cv2.INTER_NEAREST) > 0
    return t_in & s_at


def spikes(source_xy: np.ndarray, region: np.ndarray, k=5) -> np.ndarray:
    """|source_xy - its k x k median| over ``region`` (an outlier that its neighbours disagree with)."""
    xy = np.nan_to_num(source_xy, nan=0.0).astype(np.float32)
    med = np.stack([cv2.medianBlur(np.ascontiguousarray(xy[..., c]), k) for c in range(2)], 2)
    return np.linalg.norm(xy - med, axis=2)[region]


@pytest.fixture(scope="module")
def pair():
    return make_pair()


@pytest.fixture(scope="module")
def result(pair):
    source, target, s_lm, t_lm, valid, _ = pair
    return cs.correspond(source, target, s_lm, t_lm, valid)


# --------------------------------------------------------------------------- (1) pre-warp


def test_prewarp_maps_points_exactly_and_is_affine_per_triangle():
    rng = np.random.default_rng(3)
    t_lm = np.rint(face_landmarks())  # integer pixels: the field is sampled at pixel centres
    s_lm = t_lm + rng.uniform(-12, 12, t_lm.shape) + np.array([3.0, 15.0])
    field, info = cs.prewarp(s_lm, t_lm, shape=(N, N), anchors=8)
    assert info["dropped"].size == 0  # nothing folds with these displacements
    assert np.array_equal(field, cs.prewarp_field(s_lm, t_lm, shape=(N, N)))
    ix, iy = t_lm[:, 0].astype(int), t_lm[:, 1].astype(int)
    assert np.abs(field[iy, ix] - s_lm).max() < 1e-3
    # anchors do not move: the map border is fixed
    xx, yy = _grid()
    for b in (np.s_[0, :], np.s_[-1, :], np.s_[:, 0], np.s_[:, -1]):
        assert np.abs(field[b][..., 0] - xx[b]).max() < 1e-3 and np.abs(field[b][..., 1] - yy[b]).max() < 1e-3
    # affine in each triangle: the field equals the affine map fitted through the triangle's corners
    pts, tri, label = info["points"], info["triangles"], info["label"]
    assert (label >= 0).all()  # the triangulation covers the map
    worst = 0.0
    for t, (a, b, c) in enumerate(tri):
        tg = pts[[a, b, c], 1]
        sr = pts[[a, b, c], 0]
        affine = np.linalg.solve(np.c_[tg, np.ones(3)], sr)  # (3, 2): [x y 1] @ affine
        m = label == t
        if not m.any():
            continue
        pred = np.c_[xx[m], yy[m], np.ones(m.sum())] @ affine
        worst = max(worst, np.abs(pred - field[m]).max())
    assert worst < 1e-3


def test_prewarp_drops_a_landmark_that_would_fold_the_map():
    t_lm = face_landmarks()
    s_lm = t_lm.copy()
    s_lm[30] += (0.0, 120.0)  # nose tip detected below the mouth: its triangles flip
    field, info = cs.prewarp(s_lm, t_lm, shape=(N, N))
    assert 30 in info["dropped"] and len(info["dropped"]) <= 2
    # no fold: the Jacobian determinant of the field stays positive everywhere
    dxdx = np.diff(field[..., 0], axis=1)[:-1]
    dydy = np.diff(field[..., 1], axis=0)[:, :-1]
    dxdy = np.diff(field[..., 0], axis=0)[:, :-1]
    dydx = np.diff(field[..., 1], axis=1)[:-1]
    assert (dxdx * dydy - dxdy * dydx).min() > 0


# --------------------------------------------------------------------------- (2) known smooth warp


def test_recovers_a_known_smooth_nonrigid_warp(pair, result):
    source, target, s_lm, t_lm, valid, truth = pair
    region = interior(target, truth, source)
    e = epe(result, truth, region)
    prewarp_only = np.linalg.norm(cs.prewarp_field(s_lm, t_lm, shape=(N, N)) - truth, axis=2)[region]
    assert prewarp_only.mean() > 2.0  # the flow has real work to do
    assert e.mean() < 0.5 and np.percentile(e, 95) < 1.5, (e.mean(), np.percentile(e, 95))
    # what the rig reads: positions at neutral UV within a fraction of a mm, colours matching the neutral
    w = result.warped
    m = region & w.valid
    assert m.mean() > 0.97 * region.mean()
    mm = np.linalg.norm(w.position - target.position, axis=2)[m]
    assert mm.mean() < 0.2 and np.percentile(mm, 95) < 0.5
    psnr = 10 * np.log10(1.0 / np.mean((w.color - target.color)[m] ** 2))
    assert psnr >= 30.0, psnr
    assert result.landmark_residual_px < 3.0  # 1 px detector noise per axis
    assert result.confidence[region].mean() > 0.8
    assert set(result.stats["timings_ms"]) >= {"prewarp_field", "flow_forward", "warp_maps", "total"}


def test_isolated_landmark_blunders_are_rejected(pair):
    source, target, s_lm, t_lm, valid, truth = pair
    bad = s_lm.copy()
    bad[30] += (0.0, 120.0)  # nose tip found below the mouth (its triangles fold: dropped)
    bad[48] += (-60.0, 40.0)  # mouth corner 14 mm off (nothing folds: only the vetting sees it)
    r = cs.correspond(source, target, bad, t_lm, valid)
    assert set(r.stats["landmarks"]["rejected"]) | set(r.stats["landmarks"]["dropped"]) == {30, 48}
    e = epe(r, truth, interior(target, truth, source))
    assert e.mean() < 0.5 and e.max() < 5.0, (e.mean(), e.max())
    assert r.stats["landmarks"]["residual_rms_used_px"] < 3.0 < r.landmark_residual_px


# --------------------------------------------------------------------------- (3) shading


def shading(kind: str) -> np.ndarray:
    """(N, N) gain fields of indoor light: 0.6 .. 1.2, smooth or with a soft cast shadow."""
    xx, yy = _grid()
    if kind == "smooth":
        return 0.9 + 0.3 * np.sin(2 * np.pi * xx / 900 + 0.4) * np.cos(2 * np.pi * yy / 700)
    gain = 0.9 + 0.3 * np.sin(2 * np.pi * xx / 260 + 0.4) * np.cos(2 * np.pi * yy / 200)
    shadow = 1.0 - 0.4 * 0.5 * (1.0 + np.tanh((xx - 560) / 12.0))  # the nose's shadow edge, ~20 px wide
    return gain * shadow


@pytest.mark.parametrize("kind", ["smooth", "shadow"])
def test_robust_to_shading_differences(pair, kind):
    source, target, s_lm, t_lm, valid, truth = pair
    tint = np.array([1.0, 0.93, 0.85], np.float32)  # warmer light on the expression
    shaded = FaceMaps(position=source.position, normal=source.normal, valid=source.valid,
                      color=np.clip(source.color * shading(kind)[..., None] * tint, 0, 1).astype(np.float32))
    r = cs.correspond(shaded, target, s_lm, t_lm, valid)
    region = interior(target, truth, source)
    e = epe(r, truth, region)
    assert e.mean() < 1.0 and np.percentile(e, 95) < 1.2, (e.mean(), np.percentile(e, 95))
    assert (r.warped.valid & region).sum() > 0.9 * region.sum()  # and it knows it is right


# --------------------------------------------------------------------------- (4) disocclusions


def _dark_patch(maps: FaceMaps, centre, axes, *, seed=5) -> tuple[FaceMaps, np.ndarray]:
    """maps with a dark, faintly textured ellipse (a mouth interior) painted over its skin."""
    xx, yy = _grid()
    patch = ((xx - centre[0]) / axes[0]) ** 2 + ((yy - centre[1]) / axes[1]) ** 2 <= 1
    rng = np.random.default_rng(seed)
    dark = 0.04 + 0.015 * cv2.GaussianBlur(rng.standard_normal((N, N)).astype(np.float32), (0, 0), 2.0)
    color = maps.color.copy()
    color[patch] = np.clip(dark[patch, None] * np.array([1.0, 0.5, 0.5]), 0, 1)
    position = maps.position.copy()
    position[patch, 2] -= 10.0  # recessed
    return FaceMaps(position=position, color=color, normal=maps.normal, valid=maps.valid), patch


@pytest.mark.parametrize("side", ["source", "target"])
def test_region_seen_on_one_side_only_degrades_gracefully(pair, side):
    source, target, s_lm, t_lm, valid, truth = pair
    xx, yy = _grid()
    if side == "source":  # the expression shows an interior the neutral never had
        source, patch_s = _dark_patch(source, sample_texture(truth, [[512, 700]], outside="nan")[0], (110, 45))
        patch_t = cv2.remap(patch_s.astype(np.uint8), truth[..., 0], truth[..., 1], cv2.INTER_NEAREST) > 0
    else:  # the neutral shows something the expression hides
        target, patch_t = _dark_patch(target, (512, 700), (110, 45))
    r = cs.correspond(source, target, s_lm, t_lm, valid)
    region = interior(target, truth, source)
    # no spikes anywhere: each correspondence agrees with its neighbourhood's median
    assert spikes(r.source_xy, region).max() < 2.0
    # inside the patch the correspondence is a smooth fill, close to the (smooth) truth ...
    e_in = epe(r, truth, region & patch_t)
    assert e_in.mean() < 2.0 and e_in.max() < 6.0, (e_in.mean(), e_in.max())
    # ... flagged as untrusted, so the rig does not read the interior as skin
    assert r.confidence[patch_t].mean() < 0.3
    assert r.warped.valid[patch_t].mean() < 0.3
    # and the rest of the face is unaffected
    ring = cv2.dilate(patch_t.astype(np.uint8), np.ones((41, 41), np.uint8)) == 0
    e_out = epe(r, truth, region & ring)
    assert e_out.mean() < 0.5 and np.percentile(e_out, 95) < 1.5


def jaw_open_pair(*, gap_up=8.0, gap_down=18.0, seed=0):
    """A neutral with closed lips and an expression whose mouth opens onto a dark interior.

    Returns (source, target, s_lm, t_lm, valid, truth, seam) where ``seam`` marks the
    neutral's lip line (the true correspondence jumps across it, from the upper lip's
    edge to the lower lip's) and ``truth`` is the source pixel of every neutral pixel.
    """
    y0, xc, half = 700.0, 512.0, 85.0  # the lips part between the inner mouth corners (512 +- 80)
    target = neutral_maps(seed=seed)
    xx, yy = _grid()
    prof = np.clip(1 - ((xx - xc) / half) ** 2, 0, None) ** 2  # opening along the lips, 0 at the corners
    gu, gd = gap_up * prof, gap_down * prof
    su, sd = 60.0, 140.0  # how far above / below the lips the skin follows

    def up_disp(y):
        return -gu * np.exp(-(((y0 - y) / su) ** 2))

    def down_disp(y):
        return gd * np.exp(-(((y - y0) / sd) ** 2))

    upper = yy < y0
    truth = np.stack([xx, yy + np.where(upper, up_disp(yy), down_disp(yy))], 2).astype(np.float32)
    # invert per branch (the displacement is vertical and monotone on each side of the seam)
    yu, yd = yy.copy(), yy.copy()
    for _ in range(40):
        yu = np.minimum(yy - up_disp(yu), y0)
        yd = np.maximum(yy - down_disp(yd), y0)
    top, bottom = y0 + up_disp(y0), y0 + down_disp(y0)  # source rows of the two lip edges
    inside = (yy > top) & (yy < bottom) & (prof > 0)
    src_y = np.where(yy <= top, yu, yd).astype(np.float32)
    source = resample(target, np.stack([xx, src_y], 2))
    rng = np.random.default_rng(seed + 7)
    dark = 0.05 + 0.02 * cv2.GaussianBlur(rng.standard_normal((N, N)).astype(np.float32), (0, 0), 2.0)
    source.color[inside] = np.clip(dark[inside, None] * np.array([1.0, 0.45, 0.45]), 0, 1)
    source.position[inside, 2] -= 12.0  # the interior is recessed
    t_lm = face_landmarks()
    t_lm[60:68, 1] = y0 + np.array([0, -1, -1, -1, 0, 1, 1, 1])  # closed lips: inner lips meet
    s_lm = np.array([sample_texture(truth, p[None], outside="nan")[0] for p in t_lm], dtype=np.float64)
    lip_up = [61, 62, 63]  # the inner upper lip sits on the upper side of the seam
    s_lm[lip_up] = np.array([[x, y0 + up_disp(y0)[0, int(x)] - 1] for x in t_lm[lip_up, 0]])
    s_lm += np.random.default_rng(seed + 1).normal(0, 1.0, s_lm.shape)
    seam = (np.abs(yy - y0) < 1.0) & (gu + gd > 2.0)  # where the lips part by more than 2 px
    return source, target, s_lm, t_lm, np.ones(68, bool), truth, seam


def test_jaw_open_does_not_tear_or_fold():
    source, target, s_lm, t_lm, valid, truth, seam = jaw_open_pair()
    r = cs.correspond(source, target, s_lm, t_lm, valid)
    region = interior(target, truth, source)
    band = cv2.dilate(seam.astype(np.uint8), np.ones((9, 1), np.uint8)) > 0  # the lip line +-4 rows
    mouth = cv2.dilate(seam.astype(np.uint8), np.ones((61, 61), np.uint8)) > 0
    # the lips either side of the line are found (the truth jumps by up to 26 px across it)
    e = epe(r, truth, region & mouth & ~band)
    assert e.mean() < 0.6 and np.percentile(e, 95) < 1.5, (e.mean(), np.percentile(e, 95))
    assert spikes(r.source_xy, region & ~band).max() < 1.0
    # across the line the map stretches over the opening monotonically: no fold, no spike
    dy = np.diff(r.source_xy[..., 1], axis=0)[mouth[:-1]]
    assert np.nanmin(dy) > 0.0
    # what lands in the opening (the interior) is not trusted, so the rig never reads it as lip
    assert not r.warped.valid[seam].any()
    ok = r.warped.valid & mouth
    assert ok.sum() > 0.6 * mouth.sum()
    mm = np.linalg.norm(r.warped.position - target.position, axis=2)[ok]
    # the interior is 12 mm deep, so a leak shows; only the 1-px sliver at the mouth corners,
    # sampled half a pixel off, may bleed in
    assert mm.mean() < 0.15 and (mm > 1.0).mean() < 0.01, (mm.mean(), (mm > 1.0).mean())



def test_jaw_contour_landmarks_that_slide_do_not_crush_the_chin():
    """The jaw contour (0-16) is the face's outline, not skin: when the jaw drops it may slide.

    Here the skin around the mouth and chin moves down by up to 40 px (the
    ``bump``) while the detected chin outline "moves" up by 12 px (as dlib's
    contour does on some ICT subjects' jawOpen); pre-warping on it would crush
    the chin between it and the lower lip, and the flow cannot undo a 40 px
    error.  A chin that does not follow the lower lip leaves the contour out
    of the pre-warp, and the flow follows the chin.
    """
    source, target, s_lm, t_lm, valid, truth = make_pair(n=512, bump=40.0, amp=3.0)
    slid = s_lm.copy()
    slid[0:17] = t_lm[0:17] + (0.0, -12.0)
    region = interior(target, truth, source)
    xx, yy = _grid(512, 512)
    chin = region & ((xx - 256) ** 2 + ((yy - 420) * 1.6) ** 2 < 80 ** 2)
    r = cs.correspond(source, target, slid, t_lm, valid)
    trusted = chin & r.warped.valid
    e = epe(r, truth, trusted)
    assert trusted.sum() > 0.5 * chin.sum(), (trusted.sum(), chin.sum())
    assert e.mean() < 1.0 and np.percentile(e, 95) < 3.0, (e.mean(), np.percentile(e, 95))
    assert np.percentile(epe(r, truth, chin), 95) < 3.0  # the untrusted rest is filled close to the truth
    assert not r.stats["landmarks"]["jaw_contour"]
    assert r.stats["landmarks"]["used"] <= int(valid.sum()) - 17
    # a chin that follows the lower lip down is used (the contour carries the jaw's motion)
    follows = s_lm.copy()
    follows[0:17] += (0.0, 0.8 * np.median(s_lm[56:59, 1] - t_lm[56:59, 1]))
    assert cs.correspond(source, target, follows, t_lm, valid).stats["landmarks"]["jaw_contour"]
    # the ablation that pre-warps on the contour is what the default avoids: most of the chin is lost
    # (untrusted, to be filled from the still skin around it) and what is filled is far off
    r_jaw = cs.correspond(source, target, slid, t_lm, valid, jaw_contour=True)
    assert (chin & r_jaw.warped.valid).sum() < 0.5 * trusted.sum()
    assert np.percentile(epe(r_jaw, truth, chin), 95) > 10.0

# --------------------------------------------------------------------------- (5) pins and occlusions


def test_pins_are_honoured_even_against_the_texture(pair):
    source, target, s_lm, t_lm, valid, truth = pair
    t_pin = np.array([[300.0, 600.0], [700.0, 380.0]])
    s_pin = sample_texture(truth, t_pin, outside="nan") + np.array([[4.0, -3.0], [-3.5, 2.5]])  # the user knows better
    pins = np.stack([s_pin, t_pin], 1) / N  # normalised (u, v)
    r = cs.correspond(source, target, s_lm, t_lm, valid, edits=cs.Edits(pins=pins))
    residual = np.linalg.norm(sample_texture(r.source_xy, t_pin, outside="nan") - s_pin, axis=1)
    assert residual.max() < 1.0, residual
    assert r.stats["pins"]["count"] == 2 and r.stats["pins"]["residual_max_px"] < 1.0
    assert r.stats["pins"]["dropped"] == 0
    # the pins bend the correspondence locally only
    xx, yy = _grid()
    far = np.min([np.hypot(xx - x, yy - y) for x, y in t_pin], axis=0) > 80
    e = epe(r, truth, interior(target, truth, source) & far)
    assert e.mean() < 0.5


def test_painted_occlusions_are_filled_smoothly_and_untrusted(pair):
    source, target, s_lm, t_lm, valid, truth = pair
    source, patch_s = _dark_patch(source, sample_texture(truth, [[512, 700]], outside="nan")[0], (110, 45))
    patch_t = cv2.remap(patch_s.astype(np.uint8), truth[..., 0], truth[..., 1], cv2.INTER_NEAREST) > 0
    box_t = np.array([[380, 640], [644, 640], [644, 760], [380, 760]], float)  # painted a little wider
    box_s = sample_texture(truth, box_t, outside="nan")
    edits = cs.Edits(occlusion_source=[box_s / N], occlusion_target=[box_t / N])
    # inside the painted box only the pre-warp decides; this pair's jaw contour points are exact skin
    # points (a detector's are outline points, left out of the pre-warp unless the jaw opens), so use them
    r = cs.correspond(source, target, s_lm, t_lm, valid, edits=edits, sigma=None, jaw_contour=True)
    inside = np.zeros((N, N), np.uint8)
    cv2.fillPoly(inside, [box_t.astype(np.int32)], 1)
    inside = inside > 0
    assert r.confidence[inside].max() == 0.0 and not r.warped.valid[inside].any()
    region = interior(target, truth, source)
    e = epe(r, truth, region & inside)
    assert e.mean() < 2.5 and e.max() < 8.0, (e.mean(), e.max())
    assert spikes(r.source_xy, region).max() < 2.0
    assert patch_t.any()


# --------------------------------------------------------------------------- (6) edits file


def test_load_edits_reads_a_valid_file(tmp_path):
    doc = {"occlusion": {"source": [[[0.4, 0.6], [0.6, 0.6], [0.5, 0.7]]], "target": []},
           "pins": [{"source": [0.25, 0.5], "target": [0.3, 0.52]}]}
    path = tmp_path / "jawOpen.edits.json"
    path.write_text(json.dumps(doc))
    e = cs.load_edits(path)
    assert len(e.occlusion_source) == 1 and e.occlusion_source[0].shape == (3, 2) and e.occlusion_target == []
    assert e.pins.shape == (1, 2, 2) and np.allclose(e.pins[0], [[0.25, 0.5], [0.3, 0.52]])
    assert cs.find_edits(tmp_path, "jawOpen").pins.shape == (1, 2, 2)
    assert cs.find_edits(tmp_path, "smile") is None
    (tmp_path / "empty.edits.json").write_text("{}")
    assert cs.load_edits(tmp_path / "empty.edits.json").is_empty


@pytest.mark.parametrize("text, expected", [
    ("{oops", "invalid JSON at line 1"),
    ("[]", "top level: expected an object"),
    ('{"pinz": []}', "unknown key(s) 'pinz'"),
    ('{"occlusion": {"source": [[[0.1, 0.1], [0.2, 0.2]]]}}', "occlusion.source[0]: a polygon needs"),
    ('{"occlusion": {"target": [[[0.1, 0.1], [0.2, 0.2], [1.2, 0.5]]]}}',
     "occlusion.target[0][2]: point [1.2, 0.5] is outside"),
    ('{"occlusion": {"source": [[[0.1, 0.1], [0.2, true], [0.3, 0.5]]]}}', "occlusion.source[0][1]: expected a point"),
    ('{"occlusion": [1]}', "occlusion: expected an object"),
    ('{"pins": [{"source": [0.1, 0.2]}]}', "pins[0]: missing 'target' point"),
    ('{"pins": [{"source": [0.1, 0.2], "target": [0.1, 0.2], "weight": 2}]}', "pins[0]: unknown key(s) 'weight'"),
    ('{"pins": {"source": [0.1, 0.2]}}', "pins: expected a list"),
    ('{"pins": [{"source": [0.1, NaN], "target": [0.1, 0.2]}]}', "pins[0].source: point"),
])
def test_load_edits_errors_name_the_file_and_the_entry(tmp_path, text, expected):
    path = tmp_path / "smile.edits.json"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        cs.load_edits(path)
    message = str(info.value)
    assert message.startswith(str(path)) and expected in message, message


def test_load_edits_missing_file(tmp_path):
    with pytest.raises(InputError, match="smile.edits.json: edits file not found"):
        cs.load_edits(tmp_path / "smile.edits.json")


# --------------------------------------------------------------------------- (7) resampling


def test_warp_maps_never_mixes_invalid_into_valid():
    rng = np.random.default_rng(11)
    n = 256
    xx, yy = _grid(n, n)
    valid = ((xx // 16 + yy // 16) % 2 == 0) & (rng.random((n, n)) > 0.1)
    position = np.stack([xx, yy, np.full_like(xx, 5.0)], 2)
    color = np.stack([xx / n, yy / n, np.full_like(xx, 0.5)], 2)
    normal = np.dstack([np.zeros((n, n, 2)), np.ones((n, n))]).astype(np.float32)
    poison = ~valid[..., None]
    maps = FaceMaps(position=np.where(poison, 1e6, position).astype(np.float32),  # garbage where invalid
                    color=np.where(poison, 50.0, color).astype(np.float32),
                    normal=np.where(poison, -7.0, normal).astype(np.float32), valid=valid)
    xy = rng.uniform(-3, n + 2, (n, n, 2)).astype(np.float32)
    xy[:8] = np.nan
    out = cs.warp_maps(maps, xy)
    v = out.valid
    assert not v[:8].any() and v.mean() > 0.3
    # valid outputs are convex combinations of valid samples only: inside the valid value range
    assert np.abs(out.position[v]).max() < n + 1 and np.all(out.position[v][:, 2] == pytest.approx(5.0, abs=1e-4))
    assert out.color[v].max() <= 1.0 and np.allclose(np.linalg.norm(out.normal[v], axis=1), 1, atol=1e-4)
    assert np.allclose(out.normal[v], [0, 0, 1], atol=1e-4)
    # exact reference: bilinear weights renormalised over the valid neighbours
    idx = rng.choice(np.flatnonzero(v), 300)
    px, py = xy.reshape(-1, 2)[idx].T
    x0, y0 = np.floor(px).astype(int), np.floor(py).astype(int)
    fx, fy = px - x0, py - y0
    num = np.zeros((len(idx), 2))
    den = np.zeros(len(idx))
    for dx, dy, wgt in [(0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)]:
        cx, cy = x0 + dx, y0 + dy
        inside = (cx >= 0) & (cx < n) & (cy >= 0) & (cy < n)
        ok = np.zeros(len(idx), bool)
        ok[inside] = valid[cy[inside], cx[inside]]
        num += (wgt * ok)[:, None] * np.stack([cx, cy], 1)
        den += wgt * ok
    assert (den >= 0.5 - 1 / 32).all()
    assert np.abs(out.position.reshape(-1, 3)[idx, :2] - num / den[:, None]).max() < 0.05  # 1/32 px fixed point
    # invalid outputs are zeros
    assert not out.position[~v].any() and not out.color[~v].any() and not out.normal[~v].any()


def test_ablation_methods(pair):
    source, target, s_lm, t_lm, valid, truth = pair
    r = cs.correspond(source, target, s_lm, t_lm, valid, method="landmarks")
    pre = cs.prewarp_field(s_lm, t_lm, shape=(N, N))
    m = target.valid & np.isfinite(r.source_xy).all(2)
    assert np.abs(r.source_xy[m] - pre[m]).max() < 1e-3  # the pre-warp alone
    r = cs.correspond(source, target, s_lm, t_lm, valid, method="flow")
    assert r.stats["landmarks"]["used"] == 0
    with pytest.raises(ValueError, match="method"):
        cs.correspond(source, target, s_lm, t_lm, valid, method="magic")


def _face_landmarks(size: int = 512) -> np.ndarray:
    """The procedural 68-point layout of tests/_synthrig.py, in pixels of a size x size map (y down)."""
    from _synthrig import template_landmarks

    mm = template_landmarks()
    return np.stack([size / 2 + 3.0 * mm[:, 0], size / 2 - 3.0 * mm[:, 1]], 1)


def test_eye_closure_weight_covers_a_closing_eye_and_its_lid_only():
    from scanrig.correspond import eye_closure_weight

    tgt = _face_landmarks()
    src = tgt.copy()
    usable = np.ones(68, bool)
    assert eye_closure_weight(src, tgt, usable, shape=(512, 512)) is None  # eyes open: nothing
    src[[43, 44]] = src[[47, 46]] - [0.0, 1.0]  # the left eye's upper lid down onto the lower one
    w = eye_closure_weight(src, tgt, usable, shape=(512, 512))
    assert w is not None and w.dtype == np.float32
    left, right = tgt[42:48].mean(0), tgt[36:42].mean(0)
    from scanrig.correspond import DETECTED_LID_BAND, LID_BAND

    up = lambda share: 0.5 * (tgt[43] + tgt[44]) + [0.0, -share * (tgt[43, 1] - tgt[23, 1])]  # noqa: E731
    at = lambda p: float(w[int(round(p[1])), int(round(p[0]))])  # noqa: E731
    assert at(left) == 1.0 and at(up(0.8 * DETECTED_LID_BAND)) == 1.0  # the eye, most of its lid
    # lids refined on the maps: the pre-warp only just above the eye; higher up, the flow's
    refined = eye_closure_weight(src, tgt, usable, shape=(512, 512), refined_eyes=(False, True))
    at_refined = lambda p: float(refined[int(round(p[1])), int(round(p[0]))])  # noqa: E731
    assert at_refined(left) == 1.0 and at_refined(up(0.5 * LID_BAND)) == 1.0
    assert at_refined(up(0.8 * DETECTED_LID_BAND)) < 0.5
    assert at(right) == 0.0 and at(tgt[57]) == 0.0 and at(tgt[24]) < 0.5  # other eye, mouth, brow
    # a lid landmark lost on a hole of the neutral is replaced by its partner, mirrored
    usable[44] = usable[46] = False
    w2 = eye_closure_weight(src, tgt, usable, shape=(512, 512))
    assert w2 is not None and float(w2[int(tgt[44, 1]) + 2, int(tgt[44, 0])]) == 1.0
    # corners the pre-warp left out (outliers of the expression's detection) are the neutral's...
    usable[[42, 45]] = False
    w3 = eye_closure_weight(src, tgt, usable, shape=(512, 512))
    assert w3 is not None and float(w3[int(round(left[1])), int(round(left[0]))]) == 1.0
    # ...but an eye whose corners the neutral lacks too is left alone
    unknown = tgt.copy()
    unknown[[42, 45]] = np.nan
    assert eye_closure_weight(src, unknown, usable, shape=(512, 512)) is None


def test_a_closing_eyes_corners_prewarp_where_the_neutral_has_them():
    from scanrig.correspond import closing_eyes, pin_closing_corners

    tgt = _face_landmarks()
    src = tgt + [1.5, -0.5]  # an expression whose eyes do not close: nothing moves
    usable = np.ones(68, bool)
    out, ok = pin_closing_corners(src, tgt, usable)
    np.testing.assert_array_equal(out, src)
    np.testing.assert_array_equal(ok, usable)
    # the left eye closes; its detected corners slid along the lashes, one of them left out
    src[[43, 44]] = src[[47, 46]] - [0.0, 1.0]
    src[42] += [6.0, 3.0]
    src[45] += [-5.0, 4.0]
    usable[45] = False
    assert closing_eyes(src, tgt, usable) == (False, True)
    out, ok = pin_closing_corners(src, tgt, usable)
    np.testing.assert_array_equal(out[[42, 45]], tgt[[42, 45]])
    assert ok[45] and ok.sum() == 68
    np.testing.assert_array_equal(np.delete(out, [42, 45], axis=0), np.delete(src, [42, 45], axis=0))
    # a corner the neutral lacks stays the expression's, and as usable as it was
    unknown = tgt.copy()
    unknown[45] = np.nan
    out, ok = pin_closing_corners(src, unknown, usable)
    np.testing.assert_array_equal(out[45], src[45])
    assert not ok[45] and np.array_equal(out[42], tgt[42])
    # the input arrays are not changed
    assert usable.sum() == 67


def test_closed_lids_meet_without_crossing_so_the_prewarp_keeps_them():
    from scanrig.correspond import CLOSED_LID_GAP_PX, uncross_lids

    tgt = _face_landmarks()
    src = tgt.copy()
    src[[43, 44]] = src[[47, 46]] + [0.0, 0.8]  # a closed left eye, detected a little below its lower lid
    usable = np.ones(68, bool)
    out = uncross_lids(src, usable, width=512)
    gap = CLOSED_LID_GAP_PX * 512 / 1024
    np.testing.assert_allclose(out[[43, 44], 1], src[[47, 46], 1] - gap)
    np.testing.assert_array_equal(np.delete(out, [43, 44], axis=0), np.delete(src, [43, 44], axis=0))
    np.testing.assert_array_equal(uncross_lids(tgt, usable, width=512), tgt)  # open eyes: unchanged
    # crossed, the pre-warp folds there and drops the lid points; uncrossed, it keeps them
    _, crossed = cs.prewarp(src, tgt, shape=(512, 512))
    _, kept = cs.prewarp(out, tgt, shape=(512, 512))
    assert {43, 44} & set(crossed["dropped"].tolist())
    assert not {43, 44} & set(kept["dropped"].tolist())
    assert not np.shares_memory(src, out)  # a copy: the caller's landmarks stay as detected


def test_parse_edits_checks_a_document_as_the_file_would_be_checked(tmp_path):
    path = tmp_path / "smile.edits.json"  # named in the errors, never read or written
    doc = {"pins": [{"source": [0.4, 0.7], "target": [0.41, 0.69]}]}
    np.testing.assert_allclose(cs.parse_edits(doc, path).pins, [[[0.4, 0.7], [0.41, 0.69]]])
    with pytest.raises(InputError) as info:
        cs.parse_edits({"pins": [{"source": [0.4, 7], "target": [0.4, 0.7]}]}, path)
    assert str(info.value).startswith(str(path)) and "pins[0].source" in str(info.value)
    assert not path.exists()


# --------------------------------------------------------------------------- (9) noisy scans


def _recoloured(maps: FaceMaps, color: np.ndarray) -> FaceMaps:
    return FaceMaps(position=maps.position, normal=maps.normal, valid=maps.valid,
                    color=(np.clip(color, 0, 1) * maps.valid[..., None]).astype(np.float32))


def test_noisy_scans_are_smoothed_and_the_smoothing_follows_the_truth():
    # a sensor's colour noise (12 % per texel, different in each scan) over a 70 px drop of the lower
    # face (an open jaw: the lower lip drops), whose other mouth and jaw landmarks were not found:
    # the pre-warp leaves most of it to the flow (8.4 px mean error)
    source, target, s_lm, t_lm, valid, truth = make_pair(bump=70.0)
    valid = valid.copy()
    valid[[i for i in list(range(0, 17)) + list(range(48, 68)) if i not in (56, 57, 58)]] = False
    rng = np.random.default_rng(7)
    source = _recoloured(source, source.color + rng.normal(0, 0.12, source.color.shape))
    target = _recoloured(target, target.color + rng.normal(0, 0.12, target.color.shape))
    region = interior(target, truth, source)
    r = cs.correspond(source, target, s_lm, t_lm, valid)
    assert r.stats["coarse"]["used"] and r.stats["smoothing"] > 0.2  # the flow's noise calls for some
    assert {"smooth", "flow_forward_coarse"} <= set(r.stats["timings_ms"])
    plain = cs.correspond(source, target, s_lm, t_lm, valid, coarse_blur_px=0, smoothing_px=0)
    smoothed = cs.correspond(source, target, s_lm, t_lm, valid, coarse_blur_px=0)
    e0, e = epe(plain, truth, region), epe(smoothed, truth, region)
    assert e.mean() < 0.95 * e0.mean(), (e.mean(), e0.mean())  # 0.70 against 0.76 px when written
    assert e.mean() < 0.8 and np.percentile(e, 95) < 1.8, (e.mean(), np.percentile(e, 95))
    # The coarse pass does not pay on this pair (1.01 px alone, 0.86 with the smoothing): its
    # texture is strong at every scale, and the sharp flow alone follows the drop.  It pays on the
    # population's open jaws (benchmarks/README.md), which a unit test does not reproduce.
    assert epe(r, truth, region).mean() < 1.0


def test_a_clean_pair_is_not_smoothed(result):
    assert result.stats["smoothing"] == 0.0 and "smooth" not in result.stats["timings_ms"]


def test_the_coarse_pass_is_dropped_where_the_scans_share_no_texture():
    source, target, s_lm, t_lm, valid, truth = make_pair(bump=70.0)  # an open jaw's drop
    rng = np.random.default_rng(11)
    grey = [np.repeat(0.5 + 0.05 * rng.standard_normal((N, N, 1)), 3, axis=2) for _ in range(2)]
    source, target = _recoloured(source, grey[0]), _recoloured(target, grey[1])
    r = cs.correspond(source, target, s_lm, t_lm, valid, smoothing_px=0)
    assert not r.stats["coarse"]["used"]
    assert r.stats["coarse"]["inconsistency_px"] > cs.COARSE_MAX_INCONSISTENCY_PX
    without = cs.correspond(source, target, s_lm, t_lm, valid, coarse_blur_px=0, smoothing_px=0)
    np.testing.assert_array_equal(r.source_xy, without.source_xy)  # as if it had never run
    assert without.stats["coarse"] is None


def test_the_coarse_pass_runs_only_when_the_jaw_opens():
    for bump, opens in ((10.0, False), (70.0, True)):  # the lower lip drops by 11 / 67 px at 1024
        source, target, s_lm, t_lm, valid, truth = make_pair(bump=bump)
        r = cs.correspond(source, target, s_lm, t_lm, valid)
        assert (r.stats["coarse"] is not None and r.stats["coarse"]["used"]) == opens
        e = epe(r, truth, interior(target, truth, source))
        assert e.mean() < 0.5, (bump, e.mean())


def test_smoothing_takes_the_jitter_out_and_leaves_what_is_held():
    h = w = 256
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    rng = np.random.default_rng(5)
    step = np.where(yy < 128, -6.0, 6.0).astype(np.float32)  # the lips part along row 128
    truth = np.stack([xx + 0.02 * xx, yy + step], axis=-1)  # a stretch and a step
    jittered = truth + rng.normal(0, 0.8, truth.shape).astype(np.float32)
    valid = np.ones((h, w), bool)
    valid[:, :20] = False  # the map's rim: keeps its values, gives none
    jittered[:, :20] = np.nan
    hold = (np.abs(yy - 127.5) < 24).astype(np.float32)
    out = cs.smooth_displacement(jittered, valid, 6.0, hold=hold)
    assert out.dtype == jittered.dtype and not np.shares_memory(out, jittered)
    free = valid & (hold == 0)
    before = np.linalg.norm(jittered - truth, axis=2)[free]
    after = np.linalg.norm(out - truth, axis=2)[free]
    assert after.mean() < 0.25 * before.mean(), (after.mean(), before.mean())  # the stretch passes through
    np.testing.assert_array_equal(out[hold == 1], jittered[hold == 1])
    assert np.isnan(out[:, :20]).all()
    np.testing.assert_array_equal(cs.smooth_displacement(jittered, valid, 0.0), jittered)
    with pytest.raises(ValueError, match=r"xy \(256, 256, 2\), valid \(128, 256\)"):
        cs.smooth_displacement(jittered, valid[:128], 6.0)
