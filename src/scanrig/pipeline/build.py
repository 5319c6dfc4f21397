"""The build: expression scans to a rig, composing stages 1-8.

``build(scans_dir, out_dir)`` runs, in order:

1. load and validate every scan, landmark and edits file (errors before any
   output is written);
2. neutral: landmarks, unit, cylinder, unwrap, artist mesh, neutral texture;
3. each expression, in parallel (``jobs`` threads; the heavy kernels release
   the GIL): landmarks, rigid alignment, unwrap, correspondence, extraction;
4. outputs into a staging folder inside ``out_dir``, then renamed into place.

Results of steps 2 and 3 are cached by content (:mod:`scanrig.cache`), so a
re-run after adding or editing one scan recomputes only that scan (all of them
when the neutral or a parameter changes).
"""

from __future__ import annotations

import dataclasses
import shutil
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .. import align, correspond, extract, landmarks, masks, mesh, unwrap
from .._version import __version__
from ..core import InputError, ScanrigError, StageError, transform_points
from ..rig import Rig
from ..scans import Scan, find_scans, load_scan
from . import results
from .cache import Cache, digest_files, make_key, scan_inputs
from .outputs import write_outputs
from .results import ExpressionFailure, ExpressionResult, NeutralStage

#: Called as ``progress(description, done, total)`` while the build runs.
ProgressCallback = Callable[[str, int, int], None]

_DETECT_LOCK = threading.Lock()


@dataclass
class BuildOptions:
    """Parameters of a build (all but ``jobs`` and ``use_cache`` enter the cache key)."""

    neutral: str = "neutral"
    resolution: int = 1024
    artist_mesh: Path | None = None
    vertices: int = 12000
    texture_size: int | None = None  # default: the map resolution
    jobs: int = 1
    use_cache: bool = True
    split_symmetric: bool = False
    correspondence: str = "both"  # "landmarks" or "flow": the benchmark's ablations

    def key_params(self, artist_digest: str | None) -> dict:
        return {"resolution": self.resolution, "vertices": self.vertices, "artist": artist_digest,
                "texture_size": self.texture_size or self.resolution, "correspondence": self.correspondence}


def build(scans_dir: str | Path, out_dir: str | Path, *, neutral: str = "neutral", resolution: int = 1024,
          artist_mesh: str | Path | None = None, vertices: int = 12000, texture_size: int | None = None,
          jobs: int = 1, use_cache: bool = True, split_symmetric: bool = False, correspondence: str = "both",
          detector: landmarks.LandmarkDetector | None = None, progress: ProgressCallback | None = None,
          strict: bool = False) -> Rig:
    """Build a blendshape rig from a folder of expression scans.

    Parameters
    ----------
    scans_dir : path-like
        One scan per expression, named after it (``neutral.obj``, ``jawOpen.ply``...),
        optionally with ``<name>.landmarks.json`` and ``<name>.edits.json`` beside.
    out_dir : path-like
        The rig folder (created; must not be the scans folder).
    neutral : str
        Name of the neutral scan, the rig's rest shape and UV space.
    resolution : int
        Side of the cylindrical maps in pixels.
    artist_mesh : path-like, optional
        OBJ in the neutral scan's frame and unit to use as the rig topology;
        by default the neutral face region is decimated to ``vertices``.
    texture_size : int, optional
        Side of the output textures (default ``resolution``).
    jobs : int
        Expressions processed at once.
    use_cache : bool
        Reuse results of unchanged scans from ``out_dir/.cache``.
    split_symmetric : bool
        Split symmetric expressions into ``<name>_L`` and ``<name>_R`` with a
        smooth midline (ARKit-style paired names are always split).
    correspondence : {"both", "landmarks", "flow"}
        "both" is the method; the others are ablations (landmark pre-warp
        only, optical flow only) used by the benchmark.
    detector : LandmarkDetector, optional
        Landmark detector (default dlib's 68-point predictor).
    strict : bool
        Stop at the first expression that fails, writing nothing.  By default
        an expression that fails any stage is left out and reported
        (``rig.metadata["failed"]``, ``rig.json``, ``report.html``) and the rig
        is built from the others.

    Returns
    -------
    Rig
        Also written to ``out_dir`` (see README: output layout).
        ``rig.metadata["failed"]`` maps each left-out expression to
        :meth:`ExpressionFailure.to_dict`; empty when every expression was built.

    Raises
    ------
    InputError
        Bad options, a bad neutral scan, a bad ``masks.json``; with ``strict``,
        any expression's bad input.
    StageError
        The neutral cannot be processed, or no expression could be built (every
        failure is named); with ``strict``, the first expression that fails.
    """

    opts = BuildOptions(neutral=neutral, resolution=int(resolution),
                        artist_mesh=Path(artist_mesh) if artist_mesh else None, vertices=int(vertices),
                        texture_size=texture_size, jobs=max(1, int(jobs)), use_cache=use_cache,
                        split_symmetric=split_symmetric, correspondence=correspondence)
    scans_dir, out_dir = Path(scans_dir), Path(out_dir)
    created = not out_dir.exists()
    try:
        return _build(scans_dir, out_dir, opts, detector=detector, progress=progress, strict=strict)
    except BaseException:
        if created:  # a failed build leaves nothing behind (not even the cache it started)
            shutil.rmtree(out_dir, ignore_errors=True)
        else:
            shutil.rmtree(_spill_dir(out_dir), ignore_errors=True)
        raise


def _spill_dir(out_dir: Path) -> Path:
    """Where expressions' warped maps wait, written as soon as computed, for the outputs."""
    return out_dir / ".cache" / "maps-in-progress"


def _build(scans_dir: Path, out_dir: Path, opts: BuildOptions, *, detector, progress: ProgressCallback | None,
           strict: bool) -> Rig:
    """:func:`build` once its options are checked; see there."""
    report = progress or (lambda *_: None)
    t_start = time.perf_counter()

    # -- 1. validate every input before anything is computed or written ------
    paths = find_scans(scans_dir)
    _check_out_dir(out_dir, scans_dir)
    if opts.neutral not in paths:
        raise InputError(scans_dir, f"no neutral scan named {opts.neutral!r} (found: {', '.join(paths)}); "
                         "name it neutral.obj or pass --neutral NAME")
    if len(paths) < 2:
        raise InputError(scans_dir, "only the neutral scan is there: a rig needs at least one expression")
    if opts.resolution < 128 or opts.resolution > 8192:
        raise InputError(None, f"--resolution {opts.resolution} is out of range (128..8192)")
    artist_digest = None
    if opts.artist_mesh is not None:
        if not opts.artist_mesh.is_file():
            raise InputError(opts.artist_mesh, "artist mesh not found")
        artist_digest = digest_files([opts.artist_mesh])
    failed: dict[str, ExpressionFailure] = {}

    def fail(name: str, stage: str, exc: Exception) -> None:
        """Leave one expression out (or, with ``strict``, stop the build)."""
        if strict:
            raise exc
        internal = not isinstance(exc, ScanrigError)
        failed[name] = ExpressionFailure(name, stage, f"{type(exc).__name__}: {exc}" if internal else str(exc),
                                         internal=internal)
        report(f"expression {name} failed ({stage})", done, total)

    done, total = 0, len(paths) + 2
    edits = {}
    for name, path in paths.items():
        if name != opts.neutral:
            try:
                edits[name] = _load_edits(path)
            except ScanrigError as exc:
                fail(name, "inputs", exc)
    overrides_path = scans_dir / "masks.json"
    overrides = masks.load_overrides(overrides_path) if overrides_path.is_file() else None
    if overrides:
        _check_overrides(overrides_path, overrides, [n for n in paths if n != opts.neutral])
    digests = {opts.neutral: digest_files(scan_inputs(paths[opts.neutral]))}
    for name, path in paths.items():
        if name not in digests and name not in failed:
            try:
                digests[name] = digest_files(scan_inputs(path))
            except OSError as exc:  # unreadable: the expression's input is bad, not the build
                fail(name, "inputs", InputError(path, f"cannot be read ({exc.strerror or exc})"))
    params = opts.key_params(artist_digest)
    cache = Cache(out_dir / ".cache", enabled=opts.use_cache)
    names = [n for n in paths if n != opts.neutral and n not in failed]
    keys = {n: make_key("expression", digests[n], digests[opts.neutral], params) for n in names}
    neutral_key = make_key("neutral", digests[opts.neutral], params)

    cached_expr = {n: cache.load("expression", n, keys[n]) for n in names}
    cached_expr = {n: c for n, c in cached_expr.items()
                   if c is not None and (out_dir / "maps" / f"{n}.exr").is_file()}
    cached_neutral = cache.load("neutral", opts.neutral, neutral_key)
    to_load = [n for n in [opts.neutral, *names] if n not in cached_expr and not (n == opts.neutral and cached_neutral)]
    # --strict reads every scan before computing anything; otherwise each expression's scan is read by
    # its worker, so at most `jobs` of them are in memory at once
    preload = to_load if strict else [n for n in to_load if n == opts.neutral]
    total = len(preload) + len(names) - len(cached_expr) + 2
    scans: dict[str, Scan] = {}
    t0 = time.perf_counter()
    for n in preload:
        report(f"loading {paths[n].name}", done, total)
        try:
            scans[n] = load_scan(paths[n], name=n)
        except ScanrigError as exc:
            if n == opts.neutral:
                raise
            fail(n, "inputs", exc)
        done += 1
    load_time = time.perf_counter() - t0

    # -- 2. neutral ----------------------------------------------------------
    report("neutral: landmarks, unwrap, artist mesh", done, total)
    if cached_neutral is not None:
        neutral_stage = results.neutral_from_cache(cached_neutral)
    else:
        neutral_stage = _process_neutral(scans[opts.neutral], opts, detector)
        results.neutral_to_cache(cache, opts.neutral, neutral_key, neutral_stage)
    done += 1

    # -- 3. expressions, in parallel ----------------------------------------
    reference = align.prepare_neutral(neutral_stage.maps.position[neutral_stage.maps.valid], None,
                                      neutral_stage.landmarks_mm, neutral_stage.landmarks_valid,
                                      path=paths[opts.neutral])
    regions = align.correspondence_regions(neutral_stage.maps, neutral_stage.landmarks_mm,
                                           neutral_stage.landmarks_valid)
    by_name: dict[str, ExpressionResult] = {}
    for n, entry in cached_expr.items():
        by_name[n] = results.expression_from_cache(n, entry)
    todo = [n for n in names if n not in by_name and n not in failed]

    spill = _spill_dir(out_dir)

    def work(name: str) -> tuple[str, ExpressionResult | None, str, Exception | None]:
        stage = ["inputs"]
        try:
            t = time.perf_counter()
            scan = scans.pop(name, None)
            if scan is None:
                scan = load_scan(paths[name], name=name)
            load_s = time.perf_counter() - t
            stage[0] = "landmarks"
            res = _process_expression(scan, neutral_stage, reference, edits[name], opts, detector,
                                      regions=regions, stage=stage)
            res.timings["load_s"] = load_s
            # the warped maps (40 MB at 1024x1024) wait on disk, not in memory, for the outputs
            stage[0] = "outputs"
            res.maps_file = spill / f"{name}.exr"
            unwrap.write_maps(res.maps_file, res.warped)
            res.warped = None
            return name, res, stage[0], None
        except Exception as exc:  # noqa: BLE001 - one expression's failure, bug or not, must not cost the rig
            return name, None, stage[0], exc

    with ThreadPoolExecutor(max_workers=opts.jobs) as pool:
        try:
            for name, res, stage, exc in pool.map(work, todo):
                done += 1
                if exc is not None:
                    fail(name, stage, exc)
                    continue
                by_name[name] = res
                results.expression_to_cache(cache, name, keys[name], res)
                report(f"expression {name}", done, total)
        except BaseException:  # strict mode's first failure, or Ctrl-C: do not compute the rest
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    if not by_name:
        raise StageError(scans_dir, "no expression could be built: " + "; ".join(
            f"{f.name} ({f.stage}): {f.error}" for f in failed.values()))

    # -- 4. outputs ----------------------------------------------------------
    report("writing the rig", done, total)
    ordered = [by_name[n] for n in names if n in by_name]
    if overrides:  # the overrides of left-out expressions have nothing to apply to
        built = {r.name for r in ordered}
        overrides = {k: v for k, v in overrides.items() if k in built or k[:-2] in built}
    rig = _assemble(neutral_stage, ordered, opts, overrides)
    rig.metadata = _manifest(rig, neutral_stage, ordered, load_time, opts)
    rig.metadata["failed"] = {n: failed[n].to_dict() for n in paths if n in failed}
    write_outputs(out_dir, rig, neutral_stage, ordered, failed=[failed[n] for n in paths if n in failed])
    shutil.rmtree(spill, ignore_errors=True)
    rig.metadata["timings"]["total_s"] = round(time.perf_counter() - t_start, 3)
    report("done", total, total)
    return rig


def _check_overrides(path: Path, overrides: dict, names: list[str]) -> None:
    """Refuse a ``masks.json`` naming an unknown expression or region before anything is computed.

    An expression may be named as scanned or as one half of its left/right split (``smile_L``).
    """
    known = set(names) | {f"{n}_{side}" for n in names for side in "LR"}
    for name, wanted in overrides.items():
        if name not in known:
            raise InputError(path, f"mask override for {name!r}: no such expression (have: {', '.join(names)})")
        regions = list(masks.REGIONS) if wanted == "all" or wanted == ["all"] else list(wanted)
        bad = [r for r in regions if r not in masks.REGIONS]
        if bad or not regions:
            raise InputError(path, f"mask override for {name!r}: unknown region(s) {bad or regions} "
                             f"(regions: {', '.join(masks.REGIONS)}, or 'all')")


def _assemble(neutral: NeutralStage, results: list[ExpressionResult], opts: BuildOptions,
              overrides: dict | None) -> Rig:
    """The rig in the neutral scan's frame and unit, with its region masks and
    landmark vertices (and symmetric expressions split when asked)."""
    s = neutral.mm_per_unit
    art = neutral.artist
    rig_neutral = (art.vertices / s).astype(np.float32)
    names = [r.name for r in results]
    shapes = np.stack([r.vertices_mm / s for r in results]).astype(np.float32)
    textures = np.stack([r.texture for r in results])
    lm_vertices = _landmark_vertices(art.map_xy, neutral.landmarks_xy, neutral.landmarks_valid)
    known = lm_vertices >= 0
    lm_points = np.full((68, 3), np.nan)
    lm_points[known] = rig_neutral[lm_vertices[known]]
    if opts.split_symmetric:
        midline = masks.Midline.from_landmarks(lm_points, known)
        names, shapes, textures, _ = masks.auto_split(names, rig_neutral, shapes, midline, textures=textures,
                                                      neutral_texture=neutral.texture, faces=art.faces, uv=art.uv)
    lm_uv = np.full((68, 2), np.nan)
    lm_uv[known] = art.uv[lm_vertices[known]]
    regions = masks.make_region_masks(lm_uv, known, size=min(512, opts.texture_size or opts.resolution))
    maskset = masks.assign_masks(rig_neutral, shapes, art.uv, regions, names=names, overrides=overrides)
    return Rig(names=names, neutral=rig_neutral, shapes=shapes, faces=art.faces.astype(np.int32),
               uv=art.uv.astype(np.float32), neutral_texture=neutral.texture, textures=textures,
               unit=landmarks.unit_name(s), mm_per_unit=float(s), masks=maskset, landmark_vertices=lm_vertices)


def _landmark_vertices(map_xy: np.ndarray, landmarks_xy: np.ndarray, valid: np.ndarray,
                       *, max_px: float = 12.0) -> np.ndarray:
    """(68,) int64: the artist vertex nearest (in the neutral map) to each valid
    landmark, -1 where the landmark is invalid or no vertex is within ``max_px``."""

    out = np.full(68, -1, np.int64)
    dist, idx = cKDTree(map_xy).query(np.nan_to_num(landmarks_xy))
    ok = valid & (dist <= max_px)
    out[ok] = idx[ok]
    return out


def _check_out_dir(out_dir: Path, scans_dir: Path) -> None:
    out, src = out_dir.resolve(), scans_dir.resolve()
    if out == src or src.is_relative_to(out):
        raise InputError(out_dir, "the rig folder must not be (or contain) the scans folder: "
                         "scanrig never writes over its inputs")
    if out.exists() and not out.is_dir():
        raise InputError(out_dir, "exists and is not a folder")


def _load_edits(scan_path: Path) -> correspond.Edits | None:
    path = scan_path.with_name(scan_path.stem + ".edits.json")
    return correspond.load_edits(path) if path.is_file() else None


def _detect(scan: Scan, detector) -> landmarks.Landmarks:
    if detector is None:
        with _DETECT_LOCK:  # dlib's models are shared by the threads
            return landmarks.detect_landmarks(scan)
    return landmarks.detect_landmarks(scan, detector=detector)


def _frontal_image(lm: landmarks.Landmarks) -> np.ndarray:
    if lm.view is None:
        return np.zeros((8, 8, 3), np.uint8)
    return landmarks.draw_landmarks(lm.view.image, lm.image_points, lm.valid)


def _process_neutral(scan: Scan, opts: BuildOptions, detector) -> NeutralStage:
    timings = {}
    t = time.perf_counter()
    lm = _detect(scan, detector)
    s = landmarks.estimate_mm_per_unit(lm)
    timings["landmarks_s"] = time.perf_counter() - t
    vertices_mm = scan.vertices * s
    points_mm = lm.points * s
    t = time.perf_counter()
    cyl = unwrap.fit_cylinder(vertices_mm, points_mm, lm.valid, resolution=opts.resolution)
    maps = unwrap.unwrap(scan, vertices_mm, cyl)
    timings["unwrap_s"] = time.perf_counter() - t
    lm_xy, _ = cyl.to_map(np.where(lm.valid[:, None], points_mm, 0.0))
    t = time.perf_counter()
    all_xy = _complete_landmarks(lm.image_points, lm_xy, lm.valid)
    region = mesh.face_region(maps, all_xy)
    if opts.artist_mesh is not None:
        mesh_maps = maps
        artist = mesh.load_artist_mesh(opts.artist_mesh, cylinder=cyl, neutral_maps=maps, mm_per_unit=s)
    else:
        # the generated mesh spans the scan's small holes (eyeballs, slivers); see fill_neutral_holes
        mesh_maps, holes = mesh.fill_neutral_holes(maps, all_xy)
        artist = mesh.make_artist_mesh(mesh_maps, region=mesh.face_region(mesh_maps, all_xy),
                                          target_vertices=opts.vertices, bridge=holes)
    size = opts.texture_size or opts.resolution
    texture = extract.bake_texture(artist, mesh_maps.color, size=size, valid=mesh_maps.valid)
    texture_region = extract.bake_texture(artist, np.repeat(region[..., None], 3, 2).astype(np.float32),
                                          size=size)[..., 0] > 0.5
    timings["artist_mesh_s"] = time.perf_counter() - t
    return NeutralStage(scan_name=scan.name, mm_per_unit=s, landmarks_source=lm.source, cylinder=cyl,
                        maps=maps, landmarks_mm=points_mm, landmarks_xy=lm_xy, landmarks_valid=lm.valid.copy(),
                        frontal=_frontal_image(lm), artist=artist, region=region, texture=texture,
                        texture_region=texture_region, timings=timings)


def _process_expression(scan: Scan, neutral: NeutralStage, reference: align.NeutralReference, edits,
                        opts: BuildOptions, detector,
                        regions: tuple[np.ndarray, np.ndarray] | None = None,
                        stage: list[str] | None = None) -> ExpressionResult:
    """Stages 2-7 for one expression; ``stage[0]`` names the stage running (for failure reports)."""
    stage = stage if stage is not None else [""]
    timings = {}
    t = time.perf_counter()
    lm = _detect(scan, detector)
    s = expression_scale(landmarks.estimate_mm_per_unit(lm), neutral.mm_per_unit)
    timings["landmarks_s"] = time.perf_counter() - t

    stage[0] = "align"
    t = time.perf_counter()
    vertices_mm = scan.vertices * s
    points_mm = lm.points * s
    cyl = neutral.cylinder
    alignment = align.align_to_neutral(vertices_mm, scan.faces, points_mm, lm.valid, None, None, None, None,
                                       path=scan.path, reference=reference)
    aligned = transform_points(alignment.matrix, vertices_mm)
    aligned_points = transform_points(alignment.matrix, np.where(lm.valid[:, None], points_mm, 0.0))
    timings["align_s"] = time.perf_counter() - t

    stage[0] = "unwrap"
    t = time.perf_counter()
    maps = unwrap.unwrap(scan, aligned, cyl)
    lm_xy, _ = cyl.to_map(aligned_points)
    timings["unwrap_s"] = time.perf_counter() - t

    stage[0] = "correspond"
    t = time.perf_counter()
    both = lm.valid & neutral.landmarks_valid & ~alignment.landmark_outliers  # never pre-warp on an outlier
    corr = correspond.correspond(maps, neutral.maps, lm_xy, neutral.landmarks_xy, both, edits=edits,
                                 method=opts.correspondence)
    timings["correspond_s"] = time.perf_counter() - t

    # rigid refinement from the texture correspondence (ICP on the forehead is blind to yaw, roll, slide)
    stage[0] = "refine"
    t = time.perf_counter()
    if regions is None:
        regions = align.correspondence_regions(neutral.maps, neutral.landmarks_mm, neutral.landmarks_valid)
    delta, refine = align.refine_with_correspondence(neutral.maps, corr.warped, regions[0], depth_region=regions[1],
                                                     confidence=corr.confidence, cylinder=cyl)
    corr.warped = align.transform_maps(delta, corr.warped)  # the alignment is now delta @ alignment.matrix
    timings["refine_s"] = time.perf_counter() - t

    stage[0] = "extract"
    t = time.perf_counter()
    trusted = dataclasses.replace(corr.warped, valid=extract.distrust_rims(corr.warped.valid))
    shape_mm, filled = extract.extract_shape(neutral.artist, trusted)
    color, color_valid = extract.fill_from_neutral(corr.warped.color, corr.warped.valid, neutral.maps.color,
                                                   neutral.maps.valid)
    texture = extract.bake_texture(neutral.artist, color, size=opts.texture_size or opts.resolution,
                                   valid=color_valid)
    timings["extract_s"] = time.perf_counter() - t

    region = neutral.region & trusted.valid & neutral.maps.valid
    disp = np.full(region.shape, np.nan, np.float32)
    disp[region] = np.linalg.norm(corr.warped.position[region] - neutral.maps.position[region], axis=1)
    mm_per_px = _mm_per_pixel(neutral)
    conf = corr.confidence[neutral.region]
    quality = {
        "unit_mm_per_unit": float(s),
        "landmarks": lm.source,
        "landmarks_found": int(lm.valid.sum()),
        "alignment_residual_mm": float(alignment.residual_mm),
        "alignment_landmark_rms_mm": float(alignment.landmark_rms_mm),
        "alignment_inlier_fraction": float(alignment.inlier_fraction),
        "landmarks_rejected": np.flatnonzero(alignment.landmark_outliers).tolist(),
        "alignment_refined": bool(refine["applied"]),
        "alignment_correction_mm": float(refine["correction_mm"]),
        "alignment_correction_deg": float(refine["rotation_deg"]),
        "alignment_static_fraction": float(refine["inlier_fraction"]),
        "landmark_residual_px": float(corr.landmark_residual_px),
        "landmark_residual_mm": float(corr.landmark_residual_px * mm_per_px),
        "flow_confidence": float(conf.mean()) if conf.size else 0.0,
        "filled_vertices": int(filled.sum()),
        "filled_fraction": float(filled.mean()),
        "max_displacement_mm": float(np.nanmax(disp)) if np.isfinite(disp).any() else 0.0,
        "texture_psnr_db": psnr(texture, neutral.texture, neutral.texture_region),
    }
    return ExpressionResult(name=scan.name, vertices_mm=shape_mm, filled=filled, texture=texture,
                            warped=corr.warped, frontal=_frontal_image(lm), displacement=disp,
                            quality=quality, timings={**timings, **{
                                f"correspond_{k}_s": v / 1000.0
                                for k, v in corr.stats.get("timings_ms", {}).items()}})


def _complete_landmarks(image_points: np.ndarray, map_xy: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(68, 2) map landmarks with the invalid ones (on a hole of the scan, or
    unknown) estimated by an affine fit from the frontal render to the map over
    the valid ones; landmarks with no image position take the valid ones' mean."""
    if valid.all():
        return map_xy
    src = np.c_[image_points[valid], np.ones(valid.sum())]
    affine, *_ = np.linalg.lstsq(src, map_xy[valid], rcond=None)
    out = map_xy.copy()
    out[~valid] = np.c_[image_points[~valid], np.ones((~valid).sum())] @ affine
    unknown = ~np.isfinite(out).all(axis=1)
    out[unknown] = map_xy[valid].mean(axis=0)
    return out


def expression_scale(estimate: float, neutral_scale: float) -> float:
    """Millimetres per unit of an expression scan.

    A snapped unit (m, cm, mm, in) is exact and used as is; an unknown unit's
    continuous estimate moves a little with the expression (the eye corners
    move), so when it is within 20 % of the neutral's, the scans are taken to
    share the neutral's unit.
    """
    if landmarks.unit_name(estimate) != "unit" or abs(np.log(estimate / neutral_scale)) > np.log(1.2):
        return estimate
    return neutral_scale


def _mm_per_pixel(neutral: NeutralStage) -> float:
    """Typical surface distance between neighbouring map pixels on the face, mm."""
    p, v = neutral.maps.position, neutral.maps.valid & neutral.region
    dx = np.linalg.norm(p[:, 1:] - p[:, :-1], axis=2)[v[:, 1:] & v[:, :-1]]
    return float(np.median(dx)) if dx.size else 1.0


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """PSNR (dB, peak 1) between two (S, S, 3) textures over the (S, S) ``mask``."""
    if not mask.any():
        return 0.0
    mse = float(np.mean((a[mask] - b[mask]) ** 2))
    return float(10 * np.log10(1.0 / max(mse, 1e-12)))


def _manifest(rig: Rig, neutral: NeutralStage, results: list[ExpressionResult], load_time: float,
              opts: BuildOptions) -> dict:

    stage_names = ("landmarks_s", "align_s", "unwrap_s", "correspond_s", "extract_s")
    per_expr = {r.name: {k: round(v, 4) for k, v in r.timings.items()} for r in results if not r.cached}
    medians = {k: float(np.median([t[k] for t in per_expr.values()])) for k in stage_names if per_expr}
    return {
        "scanrig_version": __version__,
        "neutral": neutral.scan_name,
        "expressions": rig.names,
        "vertex_count": int(len(rig.neutral)),
        "face_count": int(len(rig.faces)),
        "unit": rig.unit,
        "mm_per_unit": rig.mm_per_unit,
        "scale_to_metres": rig.mm_per_unit / 1000.0,
        "resolution": opts.resolution,
        "texture_size": opts.texture_size or opts.resolution,
        "artist_mesh": str(opts.artist_mesh) if opts.artist_mesh else f"decimated neutral ({opts.vertices})",
        "cylinder": neutral.cylinder.to_dict(),
        "landmark_vertices": [int(i) if i >= 0 else None for i in rig.landmark_vertices],
        "quality": {r.name: {**r.quality, "cached": r.cached} for r in results},
        "timings": {
            "load_s": round(load_time, 3),
            "neutral": {k: round(v, 4) for k, v in neutral.timings.items()},
            "per_expression": per_expr,
            "median_per_expression_s": {k: round(v, 4) for k, v in medians.items()},
        },
    }
