"""Stage 5, correspond: dense correspondence from an expression's maps to the neutral's.

For every pixel of the neutral (*target*) map we find the pixel of the
expression (*source*) map that shows the same skin, in three steps (paper,
section 4.3):

1. **pre-warp**: a Delaunay triangulation of the neutral's landmarks (those
   found in both scans, plus pinned points and fixed anchors on the map border)
   maps each neutral triangle affinely onto the expression's triangle, removing
   the large motion (:func:`prewarp_field`).  Landmarks that would fold the map
   over itself, and isolated blunders that a coarse independent flow
   contradicts, are left out first.  Where an open jaw's chin is tracked, the
   triangles interpolate their corners' motion on the head instead, so that the
   jaw's sides move round it (:func:`prewarp_in_3d`);
2. **dense flow**: OpenCV DIS optical flow from the neutral to the pre-warped
   expression, computed on a local-contrast-normalised luminance image that
   keeps skin texture and discards the shading of indoor captures
   (:func:`flow_image`, :func:`dense_flow`).  A forward-backward check and a
   photometric residual give a per-pixel confidence; low-confidence flow (a
   mouth interior the neutral never showed, skin the expression hides, painted
   occlusions) and its immediate neighbourhood are replaced by a smooth
   multi-scale fill from confident neighbours, so the correspondence degrades
   gracefully (stretches) instead of tearing or spiking.  Over an open jaw's chin,
   tracked on the geometry (:func:`scanrig.correspond.track_chin`), the fill holds
   the pre-warp instead: the chin's skin points are measured, its neighbours' flow
   is not.  Where the jaw opens wide, a coarse pass on images blurred by
   :data:`COARSE_BLUR_PX` runs first and carries the motion the pre-warp leaves (the
   cheeks), unless its flow is inconsistent (:data:`COARSE_MAX_INCONSISTENCY_PX`: scans
   too noisy to share the blurred texture); the final displacement is smoothed
   (:data:`SMOOTHING_PX`) as far as the flow's noise calls for, never across the lips' line;
3. **compose and resample**: ``source_xy = prewarp(target_xy + flow)``; the
   expression's position, colour and normal maps are resampled there
   (:func:`warp_maps`), giving the expression in the neutral's UV.  Only
   trusted correspondences are marked valid, so the rig never reads a mouth
   interior as lip.

At 1024x1024 :func:`correspond` takes ~250 ms on 2 cores (see
``Correspondence.stats["timings_ms"]``); the numba loops it uses compile once
and are cached on disk.

Two user aids for hard cases come from an optional ``SCANS_DIR/<name>.edits.json``
(:func:`load_edits`): painted occlusion polygons, blanked out of the flow
images, and pinned point pairs, drawn as small black dots in both flow images
and honoured exactly by the pre-warp.

The steps live in topic modules, whose public names are re-exported here:
:mod:`scanrig.prewarp` (step 1), :mod:`scanrig.flow` (step 2),
:mod:`scanrig.warp` (step 3, resampling) and :mod:`scanrig.edits` (the edits file).
This module is the stage itself: :func:`correspond` and its result,
:class:`Correspondence`.

Convention
----------
Map pixels are ``(x, y) = (column, row)`` with pixel centres at integers; a map
of width ``W`` spans ``[-0.5, W - 0.5]`` (OpenCV ``remap`` convention, see
ARCHITECTURE.md).  Every field returned here is indexed by **target (neutral)**
pixel ``[row, col]`` and holds **source (expression)** map coordinates
``(x, y)`` (or displacements in pixels).  Edits use normalised image coordinates
``u = (x + 0.5) / W``, ``v = (y + 0.5) / H``: fractions of the map's width and
height from its top-left corner (``v`` down), as an image editor reports them.  Sizes that depend on
resolution (blur widths, dot radii, thresholds) are given for a 1024-pixel-wide
map and scale with ``W / 1024``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from ..core import CHIN, JAW, N_LANDMARKS, sample_texture
from ..unwrap import Cylinder, FaceMaps
from .edits import Edits, _draw_dots, _polygon_mask
from .flow import _flow_pass, flow_image, pin_bumps, smooth_displacement
from .jaw import track_chin
from .prewarp import _vet_landmarks, eye_closure_weight, pin_closing_corners, prewarp, prewarp_in_3d, uncross_lids
from .warp import _kernels, _remap, warp_maps

__all__ = ["COARSE_BLUR_PX", "COARSE_LIP_DROP_PX", "COARSE_MAX_INCONSISTENCY_PX", "Correspondence", "LIP_HOLD",
           "SMOOTHING_FROM_PX", "SMOOTHING_FULL_PX", "SMOOTHING_PX", "correspond"]

#: The jaw contour (dlib 0-16): points of the face's outline in a frontal view, not of its skin.  They
#: slide along the skin as the outline changes, and add only noise where the jaw does not move (blink,
#: smile: on the tuning population leaving them out lowers those errors by up to 0.9 mm).  When the jaw
#: opens they carry its motion, but dlib often misses it: on some ICT subjects the chin point "moves" up
#: by a few pixels while its skin moves down by ~35 px at 512, and the pre-warp then crushes the chin
#: between it and the lower lip, where the flow locks onto the crushed field and calls it confident
#: (mean 4 mm, p95 21 mm on jawOpen).  So they are used only when the lower lip drops by more than
#: ``_JAW_OPEN_PX`` (px at 1024) and the chin points drop at least ``_CHIN_FOLLOWS`` of that (the chin is
#: farther from the hinge than the lip; its skin's drop in map rows is 0.4-0.9 of the lip's on the
#: tuning subjects, foreshortened under the chin).  Where the jaw opens and its chin is found on the
#: geometry (:func:`scanrig.correspond.track_chin`), the chin's own skin points pre-warp instead and
#: the contour is left out.
_CONTOUR = np.array(JAW)
_LOWER_LIP = np.array([56, 57, 58])
_JAW_OPEN_PX = 20.0
#: Where the flow is not trusted over the tracked chin patch (and this many px around it, at 1024),
#: the chin's pre-warp holds: the flow's fill takes zero flow there instead of spreading its
#: neighbours' flow over the chin, and the chin counts as trusted (as a closing lid does).  On tuning
#: subject 109 (stubble) the flow's fill had moved the chin 13 px off a pre-warp 3 px from the truth
#: and left it untrusted, the mesh's chin then filled in 24 mm short (jawOpen 2.21 -> 1.05 mm mean,
#: p95 19.0 -> 5.4; tuning seeds 100-111: mean 1.67 -> 1.57 mm; Gaussians of 10-24 px around the
#: patch's points instead of the patch: 1.58).
_CHIN_HOLD_PX = 8.0
_CHIN_FOLLOWS = 0.4
#: Where the jaw opens wide (the lower lip drops by more than ``COARSE_LIP_DROP_PX``, px at 1024), a
#: coarse flow pass runs first, on flow images whose luminance is blurred by ``COARSE_BLUR_PX`` (a
#: Gaussian sigma, px at 1024, :func:`flow_image`'s ``blur_px``): the skin's larger features carry the
#: open jaw's cheeks and chin, 10-25 px past the pre-warp at 512, where the texel-scale texture (and a
#: sensor's noise, different in every scan) leaves the single sharp pass short.  jawOpen's lower lip
#: drops by 82-194 px on the tuning subjects, other expressions' by up to 50 (seed 100's puff); run
#: on 103's sneer (24 px) the coarse pass followed the nose's changing shading (0.60 -> 0.96 mm).
#: With the smoothing below, jawOpen on tuning seeds 100-111 (quick, 512): 1.56 -> 1.42 mm mean,
#: better on 11 of 12; on tuning seeds 112-135, looked at only after the choice: 1.36 -> 1.19, 22 of 24.
COARSE_LIP_DROP_PX = 60.0
COARSE_BLUR_PX = 3.2
#: ... unless its flow is this inconsistent (the median forward-backward error, px at 1024): then the
#: blurred images share too little texture for their flow to be trusted, the coarse pass is dropped
#: and the sharp pass starts from the pre-warp.  The Kinect v1 scans of dark skin of tuning seeds 100
#: and 102: 2.7-3.6 px, where the coarse pass raised blink's error by 0.08-0.16 mm; the other ten
#: subjects (three of them Kinect v1): 0.3-2.1 px.
COARSE_MAX_INCONSISTENCY_PX = 2.4
#: The final correspondence's displacement is smoothed by a Gaussian of this sigma (px at 1024,
#: :func:`smooth_displacement`): the flow's pixel-scale jitter, largest on noisy scans (its local
#: standard deviation 0.8 px at 512 on a Kinect v1 subject, 0.1-0.4 px on the others), slides the
#: skin along the surface without any motion of its own.  Not across the lips' line, which parts when
#: the mouth opens: within ``LIP_HOLD`` sigmas of the neutral's inner lips the field is kept as it is
#: and gives nothing to its neighbours' average (see ``_lip_hold``); nor at pins.  Alone, on six
#: tuning subjects (100, 103, 104, 105, 108, 109): 1.04 -> 1.02 mm mean (6 px at 512; 3 px: 1.03),
#: smile better on the four noisiest; with the lips held, the same means as without and the lips'
#: line kept (``test_jaw_open_does_not_tear_or_fold``).
SMOOTHING_PX = 12.0
LIP_HOLD = 2.0
#: How much of the smoothing a pair gets follows its sharp pass's median forward-backward error (px
#: at 1024): none up to ``SMOOTHING_FROM_PX``, all from ``SMOOTHING_FULL_PX``, a ramp between.  Clean
#: scans' flow is right at the texel scale, and smoothing it blurs their textures' register (the
#: built-in subject's jawOpen, structure sensor: texture PSNR 30.1 -> 30.0 dB, smile 0.174 -> 0.188
#: mm on photogrammetry subject 105); the noisy ones' is not (tuning seeds 100-111: Kinect v1
#: 0.9-1.2 px, the others 0.2-0.9).
SMOOTHING_FROM_PX = 0.4
SMOOTHING_FULL_PX = 1.0


def _lip_drop(source_lm: np.ndarray, target_lm: np.ndarray, ok: np.ndarray) -> float | None:
    """Median drop of the lower lip's landmarks (map rows, pixels); None without them."""
    if len(ok) <= int(_LOWER_LIP.max()):
        return None
    lip = _LOWER_LIP[ok[_LOWER_LIP]]
    return float(np.median(source_lm[lip, 1] - target_lm[lip, 1])) if lip.size else None


def _lip_hold(target_lm: np.ndarray, ok: np.ndarray, shape: tuple[int, int], radius: float) -> np.ndarray | None:
    """(H, W) float32: 1 within ``radius`` px of the neutral's lip line (its mouth corners and inner lips,
    iBUG 48, 54 and 60-67, those found), falling to 0 over another ``radius / 2``; None without them."""
    idx = [i for i in (48, *range(60, 65), 54, *range(65, 68)) if i < len(ok) and ok[i]]
    if len(idx) < 3:
        return None
    h, w = shape
    line = np.zeros((h, w), np.uint8)
    cv2.fillPoly(line, [np.round(target_lm[idx]).astype(np.int32).reshape(-1, 1, 2)], 1)
    cv2.polylines(line, [np.round(target_lm[idx]).astype(np.int32).reshape(-1, 1, 2)], True, 1)
    dist = cv2.distanceTransform(1 - line, cv2.DIST_L2, 5)
    return np.clip(1.0 - (dist - radius) / max(0.5 * radius, 1e-6), 0.0, 1.0).astype(np.float32)


def _contour_follows_jaw(source_lm: np.ndarray, target_lm: np.ndarray, ok: np.ndarray, scale: float) -> bool:
    """Whether the jaw contour landmarks may pre-warp: the jaw opens and the chin follows the lower lip."""
    lip_drop = _lip_drop(source_lm, target_lm, ok)
    if lip_drop is None or len(ok) <= int(max(CHIN)):
        return False
    chin = np.array(CHIN)[ok[np.array(CHIN)]]
    if chin.size < 2:  # one point of the chin's three does not carry it
        return False
    chin_drop = float(np.median(source_lm[chin, 1] - target_lm[chin, 1]))
    return lip_drop > _JAW_OPEN_PX * scale and chin_drop >= _CHIN_FOLLOWS * lip_drop


@dataclass
class Correspondence:
    """Dense correspondence of one expression to the neutral.

    Attributes
    ----------
    source_xy : (H, W, 2) float32
        For each target (neutral) pixel ``[row, col]``, the source (expression)
        map coordinates ``(x, y)`` of the same skin: the composed warp
        ``prewarp(target_xy + flow)``.  NaN where there is no correspondence
        (the neutral has no data there, or the warp leaves the source map).
    warped : FaceMaps
        The source maps resampled at ``source_xy``: the expression in the
        neutral's UV.  ``warped.valid`` is where the source had data at the
        correspondence and ``confidence >= min_confidence``; elsewhere the maps
        hold zeros.
    confidence : (H, W) float32
        Trust in the correspondence, in [0, 1]: forward-backward flow
        consistency times photometric agreement, zero outside the neutral's
        data, where the source has none and inside painted occlusions.
    landmark_residual_px : float
        RMS over the valid landmarks of ``|source_xy(target landmark) - source
        landmark|`` (pixels).  Landmarks are only an initialisation: a few
        pixels here is detector noise the flow corrected, not an error.
    stats : dict
        ``timings_ms`` per step (and ``total``); ``confidence`` summary over
        the neutral's data (mean, p10, fraction under ``min_confidence``,
        fraction valid); ``fb_error_px`` (median, p95); ``tolerances`` (the
        pair-adaptive photometric and forward-backward tolerances);
        ``flow_px`` (magnitude of the last pass's flow: what the pre-warp left);
        ``pins`` (count, residual max/RMS px, dropped); ``landmarks`` (valid,
        used, ``rejected`` as isolated blunders, ``dropped`` to avoid
        fold-overs, ``jaw_contour`` whether the jaw contour pre-warped, residual
        RMS over all valid and over used ones);
        ``triangles`` of the pre-warp; ``chin`` the open jaw's chin track
        (:meth:`scanrig.correspond.ChinTrack.to_dict`) or None.
    follows_prewarp : (H, W) bool or None
        Where the correspondence is the pre-warp's, not the flow's: the
        closing eyes (:func:`scanrig.correspond.eye_closure_weight` at least
        0.5) and a tracked chin's patch (:meth:`ChinTrack.patch_weight` at least
        0.5); None when neither applies.  Trusted there although the flow is not
        (:func:`scanrig.extract.distrust_rims` spares it).

    Convention
    ----------
    See the module docstring: indexed by target pixel, holding source pixel
    coordinates, pixel centres at integers.
    """

    source_xy: np.ndarray
    warped: FaceMaps
    confidence: np.ndarray
    landmark_residual_px: float
    stats: dict
    follows_prewarp: np.ndarray | None = None


def correspond(source: FaceMaps, target: FaceMaps, source_landmarks, target_landmarks, valid, *,
               edits: Edits | None = None, method: str = "both", anchors=8, finest_scale: int | None = None,
               passes: int = 1, min_confidence: float = 0.2, sigma: float | None = None,
               jaw_contour: bool | None = None, refined_eyes=(False, False),
               target_bridged: np.ndarray | None = None, pin_corners: bool = True, cylinder: Cylinder | None = None,
               coarse_blur_px: float = COARSE_BLUR_PX, smoothing_px: float = SMOOTHING_PX) -> Correspondence:
    """Dense correspondence of an expression (source) to the neutral (target).

    Parameters
    ----------
    source, target : FaceMaps
        Expression and neutral maps, rigidly aligned, same (H, W).
    source_landmarks, target_landmarks : (68, 2) float
        Landmarks in map pixels ``(x, y)``; NaN where unknown.  A closing
        eye's upper lid points are kept above the lower ones
        (:func:`scanrig.correspond.uncross_lids`), and its corners are the
        neutral's (``pin_corners``).
    valid : (68,) bool
        Landmarks found in both maps; only these are used.
    edits : Edits, optional
        Occlusion polygons and pins (:func:`load_edits`).
    method : {"both", "landmarks", "flow"}
        ``"both"`` is the method; the others are ablations for the benchmark:
        ``"landmarks"`` the pre-warp alone (pins included; confidence is then
        only "the source has data there"), ``"flow"`` the flow alone (no
        landmarks; pins and border anchors still pre-warp).
    anchors : int or (A, 2) float
        Border anchors of the pre-warp (:func:`prewarp_field`).
    finest_scale : int, optional
        Finest DIS level of the forward flow (:func:`dense_flow`); default 1
        for maps wider than 640 px (half resolution: ~60 ms at 1024), else 0.
    passes : int
        Sharp flow passes; a second one, starting from the first's correspondence,
        helps large non-rigid stretch (a wide-open jaw) for ~100 ms more.
    coarse_blur_px : float
        Where the lower lip drops by more than :data:`COARSE_LIP_DROP_PX`, a coarse
        pass before them on flow images blurred by this (px at 1024; 0: none),
        kept unless its flow is inconsistent (:data:`COARSE_MAX_INCONSISTENCY_PX`);
        ``stats["coarse"]`` says whether it ran and was kept (None: it did not run).
    smoothing_px : float
        The final displacement's Gaussian smoothing (px at 1024; 0: none; see
        :data:`SMOOTHING_PX`), applied in the share ``stats["smoothing"]`` that
        the sharp pass's inconsistency calls for (:data:`SMOOTHING_FROM_PX`).
    min_confidence : float
        ``warped.valid`` needs at least this confidence.
    sigma : float, optional
        Local-normalisation width of the flow images (:func:`flow_image`).
    refined_eyes : (bool, bool)
        Eyes (subject's right, left) whose lid landmarks were refined on both
        maps (:func:`scanrig.landmarks.paired_lids`): a closing one follows the
        pre-warp over less of its lid (:func:`eye_closure_weight`).
    jaw_contour : bool, optional
        Pre-warp on the jaw contour landmarks (0-16) too.  By default only when
        the jaw opens, the chin is not found on the geometry and the detected
        chin follows the lower lip: they are outline points, not skin points,
        and slide along the skin (see ``_CONTOUR``).  When the jaw opens (the
        lower lip drops by more than 20 px at 1024) the chin patch is tracked on
        the maps' geometry (:func:`scanrig.correspond.track_chin`) and its skin
        points pre-warp instead; otherwise the flow follows the jaw and chin.
        Always with ``method="landmarks"``, where there is no flow.
    target_bridged : (H, W) bool, optional
        Pixels where the target (neutral) has no data but the rig's mesh
        does (its small holes spanned by a membrane,
        :func:`scanrig.mesh.fill_neutral_holes`).  Inside a closing eye they
        keep the pre-warp's correspondence: a scan often loses the lid margin
        with the wet eyeball, and a lid whose margin had no correspondence
        would close only as far as the smooth fill of the skin around it (the
        population's tuning subject 109: 0-1 % of the truth's closure).
    pin_corners : bool
        A closing eye's corners pre-warp where the neutral has them
        (:func:`scanrig.correspond.pin_closing_corners`), not where the
        expression's detector put them; False keeps landmarks a person placed.
    cylinder : Cylinder, optional
        The maps' cylinder (the neutral's).  Given, an open jaw's pre-warp (its chin tracked)
        interpolates its points' motion on the head (:func:`scanrig.correspond.prewarp_in_3d`):
        on tuning seeds 100-111 and six like the sealed population's worst subject (quick, 512),
        jawOpen's mean error 1.63 -> 1.44 mm, p95 5.8 -> 4.6 mm.  None: the map's interpolation.

    Returns
    -------
    Correspondence

    Convention
    ----------
    Landmarks, pins and ``source_xy`` in map pixels ``(x, y) = (col, row)``,
    pixel centres at integers; edits in normalised ``(u, v) = (x / W, y / H)``.
    """
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    clock = [t_start]

    def lap(name: str) -> None:
        now = time.perf_counter()
        timings[name] = round((now - clock[0]) * 1e3, 2)
        clock[0] = now

    if method not in ("both", "landmarks", "flow"):
        raise ValueError(f"method must be 'both', 'landmarks' or 'flow', got {method!r}")
    h, w = target.valid.shape
    if source.valid.shape != (h, w):
        raise ValueError(f"source maps {source.valid.shape} and target maps {(h, w)} differ in size")
    scale = w / 1024.0
    if finest_scale is None:
        finest_scale = 1 if w > 640 else 0
    src_lm = np.asarray(source_landmarks, dtype=np.float64).reshape(-1, 2)
    tgt_lm = np.asarray(target_landmarks, dtype=np.float64).reshape(-1, 2)
    lm_ok = np.asarray(valid, dtype=bool).reshape(-1)
    if not (src_lm.shape == tgt_lm.shape and lm_ok.shape == (len(src_lm),)):
        raise ValueError(f"landmark shapes disagree: source {src_lm.shape}, target {tgt_lm.shape}, valid {lm_ok.shape}")
    lm_ok = lm_ok & np.isfinite(src_lm).all(1) & np.isfinite(tgt_lm).all(1)
    if len(lm_ok) == N_LANDMARKS:
        src_lm = uncross_lids(src_lm, lm_ok, width=w)
        if pin_corners:
            src_lm, lm_ok = pin_closing_corners(src_lm, tgt_lm, lm_ok)
    edits = edits if edits is not None else Edits()
    pins_px = np.asarray(edits.pins, dtype=np.float64).reshape(-1, 2, 2) * np.array([w, h], dtype=np.float64) - 0.5
    n_pins = len(pins_px)

    # 1. flow images, with painted occlusions blanked out (as no data) and pins drawn as black dots
    occ_src = _polygon_mask(edits.occlusion_source, (h, w)) if edits.occlusion_source else None
    occ_tgt = _polygon_mask(edits.occlusion_target, (h, w)) if edits.occlusion_target else None
    src_img = flow_image(source, sigma=sigma, exclude=occ_src)
    tgt_img = flow_image(target, sigma=sigma, exclude=occ_tgt)
    src_ok = np.ascontiguousarray(source.valid if occ_src is None else source.valid & ~occ_src, dtype=bool)
    tgt_ok = np.ascontiguousarray(target.valid if occ_tgt is None else target.valid & ~occ_tgt, dtype=bool)
    dot_radius = max(2.0, 2.5 * scale)
    if n_pins:
        _draw_dots(src_img, pins_px[:, 0], dot_radius)
        _draw_dots(tgt_img, pins_px[:, 1], dot_radius)
    lap("flow_images")

    # 2. vet the landmarks against a coarse independent flow, then the pre-warp field from
    #    pins (protected) + landmarks + border anchors
    prewarp_ok = lm_ok.copy()
    chin = None
    drop = _lip_drop(src_lm, tgt_lm, lm_ok) if len(lm_ok) == N_LANDMARKS else None
    jaw_opens = drop is not None and drop > _JAW_OPEN_PX * scale
    if jaw_contour is None and method == "both" and len(lm_ok) == N_LANDMARKS:
        if jaw_opens:  # an open jaw: its chin, on the geometry
            chin = track_chin(source, target, src_lm, tgt_lm, lm_ok)
            if chin is None and not _contour_follows_jaw(src_lm, tgt_lm, lm_ok, scale):
                chin = track_chin(source, target, src_lm, tgt_lm, lm_ok, turning=True)  # nothing else would
            if chin is not None:  # the chin's skin points replace the outline, which slides over it
                jaw_contour = False
        lap("track_chin")
    if jaw_contour is None:  # without the flow (the ablation) nothing else would follow the jaw
        jaw_contour = method == "landmarks" or _contour_follows_jaw(src_lm, tgt_lm, lm_ok, scale)
    if not jaw_contour:
        prewarp_ok[_CONTOUR[_CONTOUR < len(prewarp_ok)]] = False
    lm_idx = np.flatnonzero(prewarp_ok) if method != "flow" else np.zeros(0, dtype=np.int64)
    rejected = _vet_landmarks(src_img, tgt_img, src_lm[lm_idx], tgt_lm[lm_idx])
    rejected_idx = lm_idx[rejected]
    lm_idx = lm_idx[~rejected]
    lap("vet_landmarks")
    no_chin = np.zeros((0, 2))
    pts_src = np.concatenate([pins_px[:, 0], src_lm[lm_idx], chin.source_xy if chin is not None else no_chin])
    pts_tgt = np.concatenate([pins_px[:, 1], tgt_lm[lm_idx], chin.target_xy if chin is not None else no_chin])
    pre, info = prewarp(pts_src, pts_tgt, shape=(h, w), anchors=anchors, n_protected=n_pins)
    if chin is not None and cylinder is not None:  # an open jaw's sides move round the head
        pre = prewarp_in_3d(pre, info, source, target, cylinder)
        gy, gx = np.mgrid[0:h, 0:w].astype(np.float32)
        info["displacement"] = pre - np.stack([gx, gy], axis=-1)
    lap("prewarp_field")

    # 3.-8. flow passes: pre-warp, forward/backward flow, confidence, fill, compose
    k = _kernels()
    xy, xy_disp = pre, info["displacement"]
    pin_weight = pin_bumps(pins_px[:, 1], dot_radius, (h, w)) if n_pins else None  # where the pins hold
    chin_hold = chin.patch_weight((h, w), _CHIN_HOLD_PX * scale) if chin is not None else None
    if method == "landmarks":  # ablation: no flow; trust = the source has data there
        data = _remap(src_ok.astype(np.float32), pre)
        conf = np.where(tgt_ok & (data >= 0.5), np.float32(1.0), np.float32(0.0))
        fb_err = np.zeros((h, w), np.float32)
        flow = np.zeros((h, w, 2), np.float32)
        tolerances = {"photometric": float("nan"), "fb_px": float("nan")}
    coarse = None
    if method != "landmarks" and coarse_blur_px > 0 and drop is not None and drop > COARSE_LIP_DROP_PX * scale:
        blur = coarse_blur_px * scale
        coarse_xy, coarse_disp, _, _, _, coarse_tol = _flow_pass(
            flow_image(source, sigma=sigma, exclude=occ_src, blur_px=blur),
            flow_image(target, sigma=sigma, exclude=occ_tgt, blur_px=blur), src_ok, tgt_ok, xy, xy_disp,
            finest_scale=finest_scale, pin_weight=pin_weight, lap=lap, suffix="_coarse", hold_weight=chin_hold)
        inconsistency = coarse_tol["typical_fb_px"]
        coarse = {"used": bool(inconsistency <= COARSE_MAX_INCONSISTENCY_PX * scale),
                  "inconsistency_px": round(float(inconsistency), 3)}
        if coarse["used"]:
            xy, xy_disp = coarse_xy, coarse_disp
    for p in range(max(1, int(passes)) if method != "landmarks" else 0):
        xy, xy_disp, conf, fb_err, flow, tolerances = _flow_pass(
            src_img, tgt_img, src_ok, tgt_ok, xy, xy_disp, finest_scale=finest_scale,
            pin_weight=pin_weight, lap=lap, suffix="" if p == 0 else f"_{p + 1}", hold_weight=chin_hold)
    smoothing = 0.0
    if method != "landmarks" and smoothing_px > 0:
        lo, hi = SMOOTHING_FROM_PX * scale, SMOOTHING_FULL_PX * scale
        smoothing = float(np.clip((tolerances["typical_fb_px"] - lo) / (hi - lo), 0.0, 1.0))
    if smoothing > 0:
        hold = _lip_hold(tgt_lm, lm_ok, (h, w), LIP_HOLD * smoothing_px * scale)
        if pin_weight is not None:
            hold = pin_weight if hold is None else np.maximum(hold, pin_weight)
        xy = smooth_displacement(xy, target.valid, smoothing_px * scale, hold=hold, strength=smoothing)
        lap("smooth")
    if chin_hold is not None and method != "landmarks":
        conf = np.where(chin_hold >= 0.5, np.maximum(conf, np.float32(min_confidence)), conf)
    if pin_weight is not None and method != "landmarks":  # a pin holds whatever the flow made around it
        conf = np.maximum(conf, pin_weight)
    eyes = None
    if method == "both":
        # closing eyes: the lid stretches over the eyeball, which the flow cannot follow and the
        # landmarks' pre-warp can (see eye_closure_weight)
        usable = np.zeros(len(lm_ok), bool)
        usable[lm_idx] = True
        eyes = eye_closure_weight(src_lm, tgt_lm, usable, shape=(h, w), refined_eyes=tuple(refined_eyes))
        if eyes is not None:
            a = eyes[..., None]
            xy = np.where(np.isfinite(pre), (1.0 - a) * xy + a * pre, xy).astype(xy.dtype)
            conf = np.where(eyes >= 0.5, np.maximum(conf, np.float32(min_confidence)), conf)
    has_target = np.asarray(target.valid, dtype=bool)
    if eyes is not None and target_bridged is not None:
        has_target = has_target | (np.asarray(target_bridged, dtype=bool) & (eyes >= 0.5))
    source_xy = np.empty_like(xy)
    k.mask_xy(xy, np.ascontiguousarray(has_target), source_xy)

    # 9. resample the expression into the neutral's UV, keeping trusted correspondences only
    warped = warp_maps(source, source_xy, keep=conf >= min_confidence)
    lap("warp_maps")

    # 10. diagnostics
    all_idx = np.flatnonzero(lm_ok)
    lm_res = np.linalg.norm(sample_texture(source_xy, tgt_lm[all_idx], outside="nan") - src_lm[all_idx], axis=1)
    fin = np.isfinite(lm_res)
    landmark_rms = float(np.sqrt(np.mean(lm_res[fin] ** 2))) if fin.any() else float("nan")
    used = fin & ~np.isin(all_idx, rejected_idx) & prewarp_ok[all_idx]
    used_rms = float(np.sqrt(np.mean(lm_res[used] ** 2))) if used.any() else float("nan")
    pin_res = (np.linalg.norm(sample_texture(source_xy, pins_px[:, 1], outside="nan") - pins_px[:, 0], axis=1)
               if n_pins else np.zeros(0))
    sub = (slice(None, None, 4), slice(None, None, 4))  # summaries on a 1/16 subsample
    tv = np.asarray(target.valid, dtype=bool)[sub]
    cv = conf[sub][tv]
    fe = fb_err[sub][tv]
    fm = np.linalg.norm(flow[sub], axis=2)[tv]
    dropped_points = info["dropped"][(info["dropped"] >= n_pins) & (info["dropped"] < n_pins + len(lm_idx))]
    dropped = lm_idx[dropped_points - n_pins].tolist()
    lap("diagnostics")
    timings["total"] = round((time.perf_counter() - t_start) * 1e3, 2)
    stats = {
        "timings_ms": timings,
        "confidence": {
            "mean": float(cv.mean()) if cv.size else 0.0,
            "p10": float(np.percentile(cv, 10)) if cv.size else 0.0,
            "low_fraction": float((cv < min_confidence).mean()) if cv.size else 1.0,
            "valid_fraction": float(warped.valid[sub][tv].mean()) if cv.size else 0.0,
        },
        "tolerances": tolerances,
        "fb_error_px": {"median": float(np.median(fe)) if fe.size else 0.0,
                        "p95": float(np.percentile(fe, 95)) if fe.size else 0.0},
        "flow_px": {"mean": float(fm.mean()) if fm.size else 0.0,
                    "p95": float(np.percentile(fm, 95)) if fm.size else 0.0},
        "pins": {"count": n_pins,
                 "residual_max_px": float(np.nanmax(pin_res)) if n_pins else 0.0,
                 "residual_rms_px": float(np.sqrt(np.nanmean(pin_res**2))) if n_pins else 0.0,
                 "dropped": int(n_pins - np.count_nonzero(info["kept"] < n_pins))},
        "landmarks": {"valid": int(lm_ok.sum()),
                      "used": int(np.count_nonzero((info["kept"] >= n_pins) & (info["kept"] < n_pins + len(lm_idx)))),
                      "rejected": rejected_idx.tolist(), "dropped": dropped, "jaw_contour": bool(jaw_contour),
                      "residual_rms_px": landmark_rms, "residual_rms_used_px": used_rms},
        "triangles": int(len(info["triangles"])),
        "chin": chin.to_dict() if chin is not None else None,
        "coarse": coarse,
        "smoothing": round(smoothing, 3),
    }
    return Correspondence(source_xy=source_xy, warped=warped, confidence=conf,
                          landmark_residual_px=landmark_rms, stats=stats,
                          follows_prewarp=_follows_prewarp(eyes, chin_hold))


def _follows_prewarp(*weights) -> np.ndarray | None:
    """(H, W) bool where any of the (H, W) weights given (None: absent) is at least 0.5, or None."""
    parts = [a >= 0.5 for a in weights if a is not None]
    return np.logical_or.reduce(parts) if parts else None
