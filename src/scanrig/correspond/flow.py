"""Dense flow of stage 5 (correspond): flow images, DIS, confidence and fill.

Step 2 of :func:`scanrig.correspond.correspond`.  Optical flow runs on a
local-contrast-normalised luminance image (:func:`flow_image`) that keeps skin
texture and discards the shading of indoor captures; :func:`dense_flow` wraps
OpenCV's DIS.  One refinement pass (``_flow_pass``) flows from the neutral to
the pre-warped expression, rates every pixel (forward-backward consistency
times photometric agreement), replaces untrusted flow by a smooth multi-scale
fill from trusted neighbours (``push_pull``) and composes the result with the
pre-warp.

Convention
----------
As :mod:`scanrig.correspond`: map pixels ``(x, y) = (column, row)``, pixel
centres at integers; flows are displacements in pixels indexed by target
(neutral) pixel.  Sizes that depend on resolution are given for a 1024-pixel-wide
map and scale with ``W / 1024``.
"""

from __future__ import annotations

import math
import types

import cv2
import numpy as np

from ..core import lazy_kernels, sample_texture
from ..unwrap import FaceMaps
from .warp import _kernels as _warp_kernels
from .warp import _remap

__all__ = ["NEUTRAL_GREY", "dense_flow", "flow_image", "normalised_grey", "pin_bumps", "smooth_displacement"]

#: Grey level of "no information" in flow images (the mean of a normalised image).
NEUTRAL_GREY = 128
#: Grey levels per local standard deviation in flow images (+-4 sigma fit in uint8).
_GREY_PER_SIGMA = 32.0
#: Luminance contrast below which texture counts as flat (avoids amplifying noise).
_LCN_EPS = 0.005
#: Forward-backward inconsistency at which confidence falls to 1/e: this many times the pair's
#: median inconsistency, at least the minimum (px at 1024).
_FB_TOL_FACTOR = 4.0
_FB_TOL_PX = 1.5
#: Photometric residual (local std units) at which confidence falls to 1/e: this many times
#: the pair's median residual, at least the minimum.
_PHOTO_TOL_FACTOR = 4.0
_PHOTO_TOL_MIN = 0.25
#: Confidence is eroded by this radius (px at 1024): neighbours of untrusted flow are suspect.
_CONF_ERODE_PX = 4.0
#: Flow with confidence below LO is replaced by the smooth fill, above HI kept, blended between.
_BLEND_LO, _BLEND_HI = 0.1, 0.5


@lazy_kernels
def _kernels() -> types.SimpleNamespace:
    """Numba loops of the flow, compiled on first use (once per process, cached on disk).

    Each fuses what would be several full-image numpy passes (each ~5-15 ms at
    1024x1024) into one: the flow-image quantisation, the confidence and the
    push-pull blend.  ``nogil`` lets expressions run in parallel threads.
    """
    import numba  # heavy: numba compiles on first use

    jit = numba.njit(cache=True, nogil=True, fastmath=False)

    @jit
    def lcn_grey(image, moments, valid, eps2, gain, neutral, out):
        h, w = image.shape
        for i in range(h):
            for j in range(w):
                norm = moments[i, j, 2]
                if not valid[i, j] or norm < 1e-3:
                    out[i, j] = neutral
                    continue
                mean = moments[i, j, 0] / norm
                var = max(moments[i, j, 1] / norm - mean * mean, 0.0)
                g = neutral + gain * (image[i, j] - mean) / np.sqrt(var + eps2) + 0.5
                out[i, j] = min(max(g, 0.0), 255.0)

    @jit
    def dark_weight(image, level, valid, dark, out):
        # 1 for ordinary pixels, ramping to 0 from dark to dark / 2 of the local level
        h, w = image.shape
        for i in range(h):
            for j in range(w):
                if not valid[i, j]:
                    out[i, j] = 0.0
                    continue
                lv = level[i, j, 0] / max(level[i, j, 1], 1e-6)
                r = image[i, j] / max(lv, 1e-6)
                out[i, j] = min(max(2.0 * r / dark - 1.0, 0.0), 1.0) if dark > 0 else 1.0

    @jit
    def fb_photo(fwd, atq, tgt_img, inv_gain, fb, resid):
        h, w = fb.shape
        for i in range(h):
            for j in range(w):
                ex = fwd[i, j, 0] + atq[i, j, 0]
                ey = fwd[i, j, 1] + atq[i, j, 1]
                fb[i, j] = np.sqrt(ex * ex + ey * ey)
                resid[i, j] = abs(np.float32(tgt_img[i, j]) - atq[i, j, 2]) * inv_gain

    @jit
    def confidence(fb, resid, atq, tgt_ok, tau_fb, tau_p, conf):
        # outside the neutral's data: 1 for now, so that the erosion that follows does not eat
        # into the rim of the data (``ramp`` zeroes it afterwards)
        h, w = fb.shape
        for i in range(h):
            for j in range(w):
                c = 1.0
                if tgt_ok[i, j]:
                    data = min(max((atq[i, j, 3] - 0.5) * 2.0, 0.0), 1.0)
                    a = fb[i, j] / tau_fb
                    b = resid[i, j] / tau_p
                    c = np.exp(-(a * a) - (b * b)) * data
                conf[i, j] = c

    @jit
    def ramp(conf, tgt_ok, lo, hi, blend):
        h, w = conf.shape
        for i in range(h):
            for j in range(w):
                if not tgt_ok[i, j]:
                    conf[i, j] = 0.0
                blend[i, j] = min(max((conf[i, j] - lo) / (hi - lo), 0.0), 1.0)

    @jit
    def premultiply(values, weight, out):
        h, w, c = values.shape
        for i in range(h):
            for j in range(w):
                for k in range(c):
                    out[i, j, k] = values[i, j, k] * weight[i, j]

    @jit
    def pull(p, wt, up, out):
        h, w, c = p.shape
        for i in range(h):
            for j in range(w):
                a = min(2.0 * wt[i, j], 1.0)
                inv = 1.0 / max(wt[i, j], 1e-8)
                for k in range(c):
                    out[i, j, k] = a * p[i, j, k] * inv + (1.0 - a) * up[i, j, k]

    return types.SimpleNamespace(lcn_grey=lcn_grey, dark_weight=dark_weight, fb_photo=fb_photo, confidence=confidence,
                                 ramp=ramp, premultiply=premultiply, pull=pull)


# --------------------------------------------------------------------------- flow images


def _luminance(color: np.ndarray) -> np.ndarray:
    c = np.ascontiguousarray(color, dtype=np.float32)
    return cv2.cvtColor(c, cv2.COLOR_RGB2GRAY) if c.ndim == 3 else c


def _blur_moments(channels: list[np.ndarray], sigma: float) -> np.ndarray:
    """(H, W, C) float32 Gaussian blur of the stacked channels, computed at reduced resolution.

    The moments are low-pass, so they are blurred on a copy downsampled by a
    power of two (at most ``sigma / 3``) and upsampled linearly: a few ms
    instead of ~40 ms at 1024x1024 for sigma 12.
    """
    h, w = channels[0].shape
    stack = cv2.merge([np.asarray(c, dtype=np.float32) for c in channels])
    f = 1
    while f * 2 <= sigma / 3.0 and min(h, w) // (f * 2) >= 16:
        f *= 2
    small = cv2.resize(stack, (max(w // f, 1), max(h // f, 1)), interpolation=cv2.INTER_AREA) if f > 1 else stack
    small = cv2.GaussianBlur(small, (0, 0), sigma / f, borderType=cv2.BORDER_REFLECT)
    out = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR) if f > 1 else small
    return out.reshape(h, w, len(channels))


def _local_moments(image: np.ndarray, weight: np.ndarray, sigma: float) -> np.ndarray:
    """(H, W, 3) Gaussian-weighted sums of (w I, w I^2, w): local statistics over weighted pixels."""
    wi = image * weight
    return _blur_moments([wi, wi * image, weight], sigma)


def _local_normalise(image: np.ndarray, weight: np.ndarray, sigma: float) -> np.ndarray:
    """Float (I - local mean) / local std over weighted pixels (normalised convolution)."""
    mom = _local_moments(image, weight.astype(np.float32), sigma)
    norm = np.maximum(mom[..., 2], 1e-6)
    mean = mom[..., 0] / norm
    var = np.maximum(mom[..., 1] / norm - mean * mean, 0.0)
    return (image - mean) / np.sqrt(var + _LCN_EPS**2)


def flow_image(maps: FaceMaps, *, sigma: float | None = None, dark: float = 0.35,
               exclude: np.ndarray | None = None, geometry_weight: float = 0.0, blur_px: float = 0.0) -> np.ndarray:
    """The image optical flow runs on: locally normalised luminance, uint8.

    Luminance minus its Gaussian local mean, divided by its local standard
    deviation (both over valid pixels only: normalised convolution), so skin
    texture survives and the slowly varying shading and white balance of
    indoor captures cancel out.  ``NEUTRAL_GREY`` (128) is the local mean; one
    local standard deviation is 32 grey levels (contrast under 0.5 % of full
    scale is not amplified).  Pixels without data (and ``exclude``: painted
    occlusions) are 128: no texture, no edge.

    Small openings much darker than the skin around them (a mouth interior,
    nostrils) are left out of their neighbours' statistics, so the skin next to
    an opening that only one scan has is normalised the same way in both
    scans; they themselves come out black, like the paper's painted masks.
    "Darker" is relative to the luminance averaged over ~5 ``sigma``, so it
    does not change under smooth shading, and the weight ramps softly so a
    pixel near the threshold is not in one scan and out in the other.

    Parameters
    ----------
    maps : FaceMaps
    sigma : float, optional
        Gaussian width of the local statistics in pixels (default 12 at a
        1024-wide map, scaled with the width).
    dark : float
        Pixels under ``dark / 2`` times the surrounding luminance are left out
        of the statistics, ramping back in up to ``dark`` times (0 disables).
    exclude : (H, W) bool, optional
        Pixels to treat as having no data.
    geometry_weight : float
        Mix in ``geometry_weight`` of the locally normalised shading of the
        normal map under a fixed frontal light (a texture-free cue; off by
        default because the shape, unlike the skin texture, changes between
        expressions).
    blur_px : float
        Gaussian sigma (pixels) by which the luminance is first blurred, over
        valid pixels only (normalised convolution): the coarse flow pass's
        image, in which a sensor's texel noise, different in every scan, is
        averaged away and the skin's larger features remain (0: none).

    Returns
    -------
    (H, W) uint8
    """
    k = _kernels()
    valid = np.ascontiguousarray(maps.valid, dtype=bool)
    h, w = valid.shape
    if sigma is None:
        sigma = 12.0 * w / 1024.0
    if exclude is not None:
        valid = np.ascontiguousarray(valid & ~np.asarray(exclude, dtype=bool))
    lum = _luminance(maps.color)
    m = valid.astype(np.float32)
    if blur_px > 0:
        sums = _blur_moments([lum * m, m], float(blur_px))
        lum = np.where(valid, sums[..., 0] / np.maximum(sums[..., 1], 1e-6), lum).astype(np.float32)
    if dark > 0:
        level = _blur_moments([lum * m, m], 5.0 * sigma)
        weight = np.empty((h, w), np.float32)
        k.dark_weight(lum, level, valid, float(dark), weight)
    else:
        weight = m
    if geometry_weight > 0:
        light = np.array([0.3, 0.4, 0.866], dtype=np.float32)
        shade = np.asarray(maps.normal, dtype=np.float32) @ light
        norm = ((1.0 - geometry_weight) * _local_normalise(lum, weight, sigma)
                + geometry_weight * _local_normalise(shade, weight, sigma))
        grey = np.where(valid, NEUTRAL_GREY + _GREY_PER_SIGMA * norm, NEUTRAL_GREY)
        return np.clip(grey + 0.5, 0, 255).astype(np.uint8)
    return normalised_grey(lum, weight, valid, sigma)


def normalised_grey(luminance: np.ndarray, weight: np.ndarray, valid: np.ndarray, sigma: float) -> np.ndarray:
    """Locally normalised ``luminance`` (H, W) float32 in [0, 1] as a uint8 flow image.

    The local mean and standard deviation are Gaussian (``sigma`` pixels)
    averages over ``weight``; the mean maps to ``NEUTRAL_GREY``, one standard
    deviation to 32 grey levels, and pixels not ``valid`` are ``NEUTRAL_GREY``.
    The last step of :func:`flow_image`, shared with the puppet's dense
    refinement (render against video frame).
    """
    lum = np.ascontiguousarray(luminance, dtype=np.float32)
    weight = np.ascontiguousarray(weight, dtype=np.float32)
    out = np.empty(lum.shape, dtype=np.uint8)
    _kernels().lcn_grey(lum, _local_moments(lum, weight, sigma), np.ascontiguousarray(valid, dtype=bool),
                        _LCN_EPS**2, _GREY_PER_SIGMA, float(NEUTRAL_GREY), out)
    return out


# --------------------------------------------------------------------------- flow


def smooth_displacement(xy: np.ndarray, valid: np.ndarray, sigma_px: float, *,
                        hold: np.ndarray | None = None, strength: float = 1.0) -> np.ndarray:
    """The correspondence ``xy`` (H, W, 2) with its displacement from the pixel grid Gaussian-smoothed.

    A normalised convolution over the pixels that are ``valid`` (H, W) and finite, so the map's rim
    and holes pull nothing in; other pixels keep their value.  ``hold`` (H, W, in [0, 1]) keeps the
    unsmoothed field in that proportion and gives its pixels that much less weight in their
    neighbours' average: where the field has an edge of its own (the lips parting) or was put there
    (a pin), nothing is averaged across it.  ``strength`` (in [0, 1]) takes only that share of the
    smoothing's change.  Returns a new (H, W, 2) array of ``xy``'s dtype.
    """
    h, w = np.shape(valid)
    if np.shape(xy) != (h, w, 2) or (hold is not None and np.shape(hold) != (h, w)):
        raise ValueError(f"smooth_displacement: xy {np.shape(xy)}, valid {np.shape(valid)}"
                         f"{'' if hold is None else f', hold {np.shape(hold)}'}: expected (H, W, 2), (H, W), (H, W)")
    if sigma_px <= 0 or strength <= 0:
        return xy
    gy, gx = np.mgrid[0:h, 0:w].astype(np.float32)
    grid = np.stack([gx, gy], axis=-1)
    disp = xy.astype(np.float32) - grid
    use = np.isfinite(disp).all(axis=-1) & np.asarray(valid, dtype=bool)
    keep = np.zeros((h, w), np.float32) if hold is None else np.clip(np.asarray(hold, dtype=np.float32), 0.0, 1.0)
    weight = np.where(use, 1.0 - keep, 0.0).astype(np.float32)
    zeroed = np.where(use[..., None], disp, 0.0).astype(np.float32) * weight[..., None]
    sums = cv2.GaussianBlur(cv2.merge([zeroed[..., 0], zeroed[..., 1], weight]), (0, 0), float(sigma_px),
                            borderType=cv2.BORDER_REFLECT)
    reached = sums[..., 2:] > 1e-3  # a pixel amid held ones keeps its own field
    smooth = np.where(reached, grid + sums[..., :2] / np.maximum(sums[..., 2:], 1e-6), disp + grid)
    change = (1.0 - keep[..., None]) * float(min(strength, 1.0)) * (smooth - (disp + grid))
    return np.where(use[..., None], disp + grid + change, xy).astype(xy.dtype)


def push_pull(values: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Fill ``values`` (H, W, C) where ``weight`` (H, W, in [0, 1]) is low, smoothly.

    Multi-scale normalised convolution ("push-pull"): weighted averages are
    pushed down a pyramid until the holes close, then pulled back up, each
    level keeping its own estimate where it has enough weight and taking the
    coarser one elsewhere.  Pixels with ``weight >= 0.5`` keep their value;
    holes of any size get a smooth interpolation of their rim.
    """
    k = _kernels()
    values = np.ascontiguousarray(values, dtype=np.float32)
    if values.ndim == 2:
        return push_pull(values[..., None], weight)[..., 0]
    wt = np.ascontiguousarray(weight, dtype=np.float32)
    p = np.empty_like(values)
    k.premultiply(values, wt, p)
    levels = []
    while min(wt.shape) > 4:
        levels.append((p, wt))
        size = ((wt.shape[1] + 1) // 2, (wt.shape[0] + 1) // 2)
        p = cv2.resize(p, size, interpolation=cv2.INTER_AREA).reshape(size[1], size[0], -1)
        wt = cv2.resize(wt, size, interpolation=cv2.INTER_AREA)
    est = p / np.maximum(wt, 1e-8)[..., None]
    est[wt <= 1e-8] = 0.0
    for p, wt in reversed(levels):
        up = cv2.resize(est, (wt.shape[1], wt.shape[0]), interpolation=cv2.INTER_LINEAR).reshape(p.shape)
        est = np.empty_like(p)
        k.pull(p, wt, up, est)
    return est


def dense_flow(source_img, target_img, *, mask=None, finest_scale: int = 1, patch_size: int = 8,
               patch_stride: int = 4, refine_iterations: int = 5) -> np.ndarray:
    """DIS optical flow from target pixels to source pixels.

    Parameters
    ----------
    source_img, target_img : (H, W) uint8
        Flow images (:func:`flow_image`); the source is normally already
        pre-warped onto the target.
    mask : (H, W) bool, optional
        Target pixels whose flow may be trusted; elsewhere the flow is
        replaced by a smooth fill from the masked-in neighbours.
    finest_scale : int
        Finest DIS pyramid level (0 = full resolution).  OpenCV's presets use
        2 (a quarter of the resolution); 1 is ~4x slower and ~4x more accurate
        (0.07 px against 0.29 px on a +-3 px test warp, ~90 ms at 1024x1024).
    patch_size, patch_stride, refine_iterations : int
        DIS patch size and stride, variational refinement iterations.

    Returns
    -------
    (H, W, 2) float32
        ``flow[row, col] = (dx, dy)`` such that ``target(p) ~ source(p + flow(p))``.

    Convention
    ----------
    Map pixels, ``(x, y) = (col, row)``, pixel centres at integers.
    """
    src = np.ascontiguousarray(source_img)
    tgt = np.ascontiguousarray(target_img)
    if src.dtype != np.uint8 or tgt.dtype != np.uint8 or src.ndim != 2 or src.shape != tgt.shape:
        raise ValueError("dense_flow needs two single-channel uint8 images of the same shape "
                         f"(got {src.dtype}{src.shape} and {tgt.dtype}{tgt.shape})")
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    dis.setFinestScale(int(finest_scale))
    dis.setPatchSize(int(patch_size))
    dis.setPatchStride(int(patch_stride))
    dis.setGradientDescentIterations(16)
    dis.setVariationalRefinementIterations(int(refine_iterations))
    dis.setUseMeanNormalization(True)
    dis.setUseSpatialPropagation(True)
    flow = dis.calc(tgt, src, None)
    if mask is not None:
        flow = push_pull(flow, np.asarray(mask, dtype=np.float32))
    return flow


def pin_bumps(pins: np.ndarray, dot_radius: float, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) float32: 1 at each pin's target pixel, falling off as a Gaussian of 1.5 dot radii.

    Where the pins hold: the flow is zeroed under them (the pre-warp, which
    passes through every pin, decides there) and their correspondence is
    trusted whatever the flow's confidence (the user placed them).
    """
    h, w = shape
    out = np.zeros((h, w), np.float32)
    reach = int(math.ceil(4 * dot_radius))
    for tx, ty in np.asarray(pins, dtype=np.float64).reshape(-1, 2):
        x0, x1 = max(int(tx) - reach, 0), min(int(tx) + reach + 1, w)
        y0, y1 = max(int(ty) - reach, 0), min(int(ty) + reach + 1, h)
        if x0 >= x1 or y0 >= y1:
            continue
        gy, gx = np.mgrid[y0:y1, x0:x1]
        bump = np.exp(-((gx - tx) ** 2 + (gy - ty) ** 2) / (2 * (1.5 * dot_radius) ** 2)).astype(np.float32)
        np.maximum(out[y0:y1, x0:x1], bump, out=out[y0:y1, x0:x1])
    return out


def _flow_pass(src_img, tgt_img, src_ok, tgt_ok, xy, xy_disp, *, finest_scale, pin_weight, lap, suffix="",
               hold_weight=None):
    """One dense-flow refinement of the correspondence ``xy`` (target px -> source px, (H, W, 2)).

    Warps the source flow image by ``xy``, computes the forward flow (and a
    cheaper backward flow for the consistency check), rates it, replaces
    untrusted flow by a smooth fill and composes: ``xy'(p) = xy(p + flow(p))``.
    ``xy_disp`` is ``xy`` minus the pixel grid; ``pin_weight`` is :func:`pin_bumps`
    of the pins (None without pins); ``hold_weight`` (H, W, in [0, 1], or None) where the
    pre-warp is measured and holds wherever the flow is not trusted: the fill takes zero
    flow there, in that proportion.  Returns ``(xy', xy' - grid, confidence,
    fb_error, flow, tolerances)``.
    """
    k = _kernels()
    wk = _warp_kernels()  # composing coordinate fields
    h, w = tgt_img.shape
    scale = w / 1024.0
    # pre-warp the source flow image and its usable-data mask (one remap)
    stack = cv2.merge([src_img.astype(np.float32), src_ok.astype(np.float32)])
    warped_src = _remap(stack, xy)
    src_img_w = np.clip(warped_src[..., 0] + 0.5, 0, 255).astype(np.uint8)
    lap("prewarp_images" + suffix)

    # forward flow (accurate) and backward flow (one level coarser, only for the consistency check)
    fwd = dense_flow(src_img_w, tgt_img, finest_scale=finest_scale)
    lap("flow_forward" + suffix)
    bwd = dense_flow(tgt_img, src_img_w, finest_scale=finest_scale + 1)
    lap("flow_backward" + suffix)

    # confidence: forward-backward consistency x photometric agreement x data on both sides
    q = np.empty_like(fwd)
    wk.add_grid(fwd, q)
    warped_src[..., 0] = src_img_w  # the quantised image DIS saw
    at_q = _remap(cv2.merge([bwd, warped_src]), q)  # (bwd x, bwd y, source image, source data)
    fb_err = np.empty((h, w), np.float32)
    resid = np.empty((h, w), np.float32)
    k.fb_photo(fwd, at_q, tgt_img, 1.0 / _GREY_PER_SIGMA, fb_err, resid)
    resid = cv2.GaussianBlur(resid, (0, 0), 3.0 * scale)
    # photometric tolerance relative to this pair's typical residual (captures differ in noise and
    # texture change), never below a quarter of a local standard deviation
    both = (tgt_ok & (at_q[..., 3] > 0.99))[::4, ::4]
    typical = float(np.median(resid[::4, ::4][both])) if both.any() else 0.0
    tau_p = max(_PHOTO_TOL_MIN, _PHOTO_TOL_FACTOR * typical)
    # likewise the forward-backward tolerance follows this pair's typical inconsistency
    typical_fb = float(np.median(fb_err[::4, ::4][both])) if both.any() else 0.0
    tau_fb = max(_FB_TOL_PX * scale, _FB_TOL_FACTOR * typical_fb)
    conf = np.empty((h, w), np.float32)
    k.confidence(fb_err, resid, at_q, tgt_ok, tau_fb, tau_p, conf)
    # a correspondence next to an untrusted one is suspect too (DIS patches straddle the border);
    # the rim of the neutral's own data is not a disocclusion, so it does not erode
    radius = max(1, int(round(_CONF_ERODE_PX * scale)))
    conf = cv2.erode(conf, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1)))
    blend = np.empty((h, w), np.float32)
    k.ramp(conf, tgt_ok, _BLEND_LO, _BLEND_HI, blend)
    lap("confidence" + suffix)

    # replace untrusted flow by a smooth fill from trusted neighbours; pins keep zero flow
    if hold_weight is not None:  # where the flow is not trusted, the pre-warp holds (zero flow)
        fill_weight = blend + (1.0 - blend) * hold_weight
        flow = push_pull(fwd * (blend / np.maximum(fill_weight, 1e-6))[..., None], fill_weight)
    else:
        flow = push_pull(fwd, blend)
    if pin_weight is not None:
        flow *= (1.0 - pin_weight)[..., None]
    lap("fill" + suffix)

    # compose: xy'(p) = xy(p + flow(p)), the displacement being 0 past the border (fixed anchors)
    wk.add_grid(flow, q)
    disp_q = sample_texture(xy_disp, q)
    out = np.empty_like(q)
    out_disp = np.empty_like(q)
    wk.compose(q, disp_q, out, out_disp)
    lap("compose" + suffix)
    return out, out_disp, conf, fb_err, flow, {"photometric": tau_p, "fb_px": tau_fb, "typical_fb_px": typical_fb}
