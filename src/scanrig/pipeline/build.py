"""The build: expression scans to a rig, composing stages 1-8.

The build is four plain stage functions with small dataclasses between them,
so that :func:`build` (threads in one process), ``scanrig batch`` (Dask tasks)
and other callers compose the same steps:

1. :func:`plan_build` -> :class:`BuildPlan`: options and scan names checked,
   scans found, edits and mask overrides read, inputs hashed into cache keys.
   Fails fast, before any scan is loaded or anything is written.
2. :func:`run_neutral` -> :class:`NeutralStage`: landmarks, unit, cylinder,
   unwrap, artist mesh and neutral texture (cached).
3. :func:`run_expression` -> :class:`ExpressionResult` or :class:`ExpressionFailure`,
   once per expression (``jobs`` threads in :func:`build`; the heavy kernels
   release the GIL): landmarks, rigid alignment, unwrap, correspondence,
   extraction.  Each finished expression is stored in ``RIG_DIR/.cache`` at
   once, maps included, so an interrupted or killed build resumes from it.
4. :func:`write_rig` -> :class:`~scanrig.rig.Rig`: the rig assembled and its
   files written into a staging folder inside ``RIG_DIR``, then renamed into place.

Results of steps 2 and 3 are cached by content (:mod:`.cache`), so a re-run
after adding or editing one scan recomputes only that scan (all of them when
the neutral or a parameter changes).
"""

from __future__ import annotations

import dataclasses
import shutil
import threading
import time
import unicodedata
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .. import align, correspond, extract, landmarks, masks, mesh, unwrap
from .._version import __version__
from ..core import InputError, ScanrigError, StageError, to_uint8, transform_points
from ..rig import SAFE_NAME_PATTERN, Rig
from ..scans import Scan, find_scans, load_scan
from . import results
from .cache import Cache, digest_files, make_key, scan_inputs
from .outputs import write_outputs
from .results import ExpressionFailure, ExpressionResult, NeutralStage

#: Called as ``progress(description, done, total)`` while the build runs: ``done`` counts the
#: steps finished (scan loads, the neutral, each expression computed, the writing), moving by
#: one from 0 to ``total``; ``description`` names the step that runs next or has just finished.
ProgressCallback = Callable[[str, int, int], None]

#: Accepted ranges of the numeric options, inclusive.  Maps under 128 px cannot resolve a face's
#: landmarks; a mesh under 100 vertices or a texture under 64 px is no usable rig; the upper bounds
#: keep one map or texture within a few GB of memory.
OPTION_RANGES = {"resolution": (128, 8192), "vertices": (100, 1_000_000), "texture_size": (64, 8192),
                 "jobs": (1, 256)}
CORRESPONDENCE_METHODS = ("both", "landmarks", "flow")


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
    clean_deltas: bool = True  # extract.clean_shapes: noise floor and fold repair (False: the benchmark's "before")

    def key_params(self, artist_digest: str | None) -> dict:
        return {"resolution": self.resolution, "vertices": self.vertices, "artist": artist_digest,
                "texture_size": self.texture_size or self.resolution, "correspondence": self.correspondence}

    def check(self) -> None:
        """Refuse out-of-range options (see :data:`OPTION_RANGES`) with the CLI flag's name.

        Raises
        ------
        InputError
            Naming the option (as its ``--flag``), the value and the accepted range.
        """
        values = {"resolution": self.resolution, "texture_size": self.texture_size, "jobs": self.jobs,
                  "vertices": None if self.artist_mesh is not None else self.vertices}
        for name, value in values.items():
            lo, hi = OPTION_RANGES[name]
            if value is not None and not lo <= value <= hi:
                raise InputError(None, f"--{name.replace('_', '-')} {value} is out of range ({lo}..{hi})")
        if self.correspondence not in CORRESPONDENCE_METHODS:
            raise InputError(None, f"correspondence {self.correspondence!r} is not one of "
                             f"{', '.join(CORRESPONDENCE_METHODS)}")


@dataclass
class BuildPlan:
    """Everything a build knows before it loads a scan: :func:`plan_build`'s result.

    Read-only for the stages after it (and small: paths, digests and the edits), so it can be
    sent to other processes.
    """

    scans_dir: Path
    out_dir: Path
    options: BuildOptions
    paths: dict[str, Path]  # every scan by name, the neutral included, in the folder's (sorted) order
    names: list[str]  # the expressions to build, in folder order (those whose inputs could be read)
    edits: dict[str, correspond.Edits | None]  # per expression: its edits file, or None
    overrides: dict | None  # masks.json
    digests: dict[str, str]  # per scan: SHA-256 of its input files
    keys: dict[str, str]  # per expression: its cache key
    neutral_key: str
    failed: dict[str, ExpressionFailure] = field(default_factory=dict)  # inputs that could not be read
    strict: bool = False
    detector: landmarks.LandmarkDetector | None = None

    @property
    def neutral(self) -> str:
        return self.options.neutral

    @property
    def cache(self) -> Cache:
        return Cache(self.out_dir / ".cache", enabled=self.options.use_cache)

    def maps_path(self, name: str) -> Path:
        """Where expression ``name``'s warped maps are written as soon as computed: beside its cache
        entry (so a rerun finds them), or, without the cache, in a folder removed after the build."""
        if self.options.use_cache:
            return self.cache.path("expression", name, self.keys[name], suffix=".exr")
        return _spill_dir(self.out_dir) / f"{name}.exr"

    def is_cached(self, name: str) -> bool:
        """Whether expression ``name`` has a complete cache entry (its record and its maps)."""
        return (self.options.use_cache and self.cache.path("expression", name, self.keys[name]).is_file()
                and self.maps_path(name).is_file())


class BuildInterrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) stopped a build; the expressions finished so far are kept in the cache.

    Attributes
    ----------
    kept, total : int
        Expressions with a complete cache entry, and expressions planned.
    cache_dir : Path
        ``RIG_DIR/.cache``; running the same build again resumes from it.
    """

    def __init__(self, kept: int, total: int, cache_dir: Path):
        self.kept, self.total, self.cache_dir = kept, total, cache_dir
        super().__init__(f"interrupted: {kept} of {total} expressions kept in {cache_dir}; "
                         "run the same command again to resume")


def build(scans_dir: str | Path, out_dir: str | Path, *, neutral: str = "neutral", resolution: int = 1024,
          artist_mesh: str | Path | None = None, vertices: int = 12000, texture_size: int | None = None,
          jobs: int = 1, use_cache: bool = True, split_symmetric: bool = False, correspondence: str = "both",
          detector: landmarks.LandmarkDetector | None = None, progress: ProgressCallback | None = None,
          strict: bool = False, clean_deltas: bool = True) -> Rig:
    """Build a blendshape rig from a folder of expression scans.

    :func:`plan_build`, :func:`run_neutral`, :func:`run_expression` for each expression
    (``jobs`` at once) and :func:`write_rig`, in one process.

    Parameters
    ----------
    scans_dir : path-like
        One scan per expression, named after it (``neutral.obj``, ``jawOpen.ply``...),
        optionally with ``<name>.landmarks.json`` and ``<name>.edits.json`` beside.
        Names may use ASCII letters, digits, ``_``, ``.`` and ``-`` (see :data:`scanrig.rig.SAFE_NAME_PATTERN`).
    out_dir : path-like
        The rig folder (created; must not be the scans folder).
    neutral : str
        Name of the neutral scan, the rig's rest shape and UV space.
    resolution : int
        Side of the cylindrical maps in pixels (128..8192).
    artist_mesh : path-like, optional
        OBJ in the neutral scan's frame and unit to use as the rig topology;
        by default the neutral face region is decimated to ``vertices`` (100..1,000,000).
    texture_size : int, optional
        Side of the output textures in pixels (64..8192; default ``resolution``).
    jobs : int
        Expressions processed at once (1..256).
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
    progress : callable, optional
        See :data:`ProgressCallback`.
    clean_deltas : bool
        Clean the deltas (:func:`scanrig.extract.clean_shapes`): exactly zero where the
        skin does not move, no folded triangles.  False keeps them as extracted (the
        benchmark's "before").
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
        Bad options or scan names, a bad neutral scan, a bad ``masks.json``; with ``strict``,
        any expression's bad input.
    StageError
        The neutral cannot be processed, or no expression could be built (every
        failure is named); with ``strict``, the first expression that fails.
    BuildInterrupted
        On Ctrl-C: the running expressions finish and, like every one finished before, stay in
        ``out_dir/.cache``; the pending ones are cancelled and nothing else is written.
    """

    opts = BuildOptions(neutral=neutral, resolution=int(resolution),
                        artist_mesh=Path(artist_mesh) if artist_mesh else None, vertices=int(vertices),
                        texture_size=None if texture_size is None else int(texture_size), jobs=int(jobs),
                        use_cache=use_cache, split_symmetric=split_symmetric, correspondence=correspondence,
                        clean_deltas=clean_deltas)
    out_dir = Path(out_dir)
    created = not out_dir.exists()
    plan = plan_build(scans_dir, out_dir, opts, detector=detector, strict=strict)
    try:
        return _run(plan, progress or (lambda *_: None))
    except KeyboardInterrupt:
        shutil.rmtree(_spill_dir(out_dir), ignore_errors=True)
        kept = sum(plan.is_cached(n) for n in plan.names)
        if created and not any(out_dir.glob(".cache/*.npz")):
            shutil.rmtree(out_dir, ignore_errors=True)
        raise BuildInterrupted(kept, len(plan.names), out_dir / ".cache") from None
    except BaseException:
        if created:  # a failed build leaves nothing behind (not even the cache it started)
            shutil.rmtree(out_dir, ignore_errors=True)
        else:
            shutil.rmtree(_spill_dir(out_dir), ignore_errors=True)
        raise


def _spill_dir(out_dir: Path) -> Path:
    """Where expressions' warped maps wait for the outputs when the cache is off."""
    return out_dir / ".cache" / "maps-in-progress"


def plan_build(scans_dir: str | Path, out_dir: str | Path, options: BuildOptions, *,
               detector: landmarks.LandmarkDetector | None = None, strict: bool = False) -> BuildPlan:
    """Check a build's options and inputs and work out what it will compute; loads no scan.

    Parameters
    ----------
    scans_dir, out_dir : path-like
        As for :func:`build`.
    options : BuildOptions
    detector : LandmarkDetector, optional
        Kept in the plan for the stages (default dlib's).
    strict : bool
        An expression whose edits file or scan cannot be read raises here instead of being
        recorded in :attr:`BuildPlan.failed`.

    Returns
    -------
    BuildPlan

    Raises
    ------
    InputError
        An option out of range, a missing artist mesh, no scans folder, a scan whose name is not
        a plain file name (:data:`scanrig.rig.SAFE_NAME_PATTERN`: the rig could not be loaded),
        no neutral scan of that name (the names found are listed), no expression, a rig folder
        that is (or contains) the scans folder, a bad ``masks.json``.
    """
    scans_dir, out_dir = Path(scans_dir), Path(out_dir)
    opts = options
    opts.check()
    artist_digest = None
    if opts.artist_mesh is not None:
        if not opts.artist_mesh.is_file():
            raise InputError(opts.artist_mesh, "artist mesh not found")
        artist_digest = digest_files([opts.artist_mesh])
    paths = find_scans(scans_dir)
    _check_out_dir(out_dir, scans_dir)
    _check_names(paths)
    if opts.neutral not in paths:
        raise InputError(scans_dir, f"no neutral scan named {opts.neutral!r} (found: {', '.join(paths)}); "
                         "name it neutral.obj or pass --neutral with one of the names found")
    if len(paths) < 2:
        raise InputError(scans_dir, "only the neutral scan is there: a rig needs at least one expression")

    failed: dict[str, ExpressionFailure] = {}

    def fail(name: str, exc: ScanrigError) -> None:
        if strict:
            raise exc
        failed[name] = ExpressionFailure(name, "inputs", str(exc), exception=exc)

    edits = {}
    for name, path in paths.items():
        if name != opts.neutral:
            try:
                edits[name] = _load_edits(path)
            except ScanrigError as exc:
                fail(name, exc)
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
                fail(name, InputError(path, f"cannot be read ({exc.strerror or exc})"))
    params = opts.key_params(artist_digest)
    names = [n for n in paths if n != opts.neutral and n not in failed]
    return BuildPlan(scans_dir=scans_dir, out_dir=out_dir, options=opts, paths=paths, names=names,
                     edits=edits, overrides=overrides or None, digests=digests,
                     keys={n: make_key("expression", digests[n], digests[opts.neutral], params) for n in names},
                     neutral_key=make_key("neutral", digests[opts.neutral], params), failed=failed,
                     strict=strict, detector=detector)


def _check_names(paths: dict[str, Path]) -> None:
    """Refuse scans whose names a rig cannot hold (``Rig.load`` would refuse the rig)."""
    bad = [n for n in paths if not SAFE_NAME_PATTERN.fullmatch(n)]
    if not bad:
        return
    path = paths[bad[0]]
    others = f" ({len(bad) - 1} other scan(s) too: {', '.join(map(repr, bad[1:]))})" if len(bad) > 1 else ""
    raise InputError(path, f"{bad[0]!r} cannot be an expression name: names may use only ASCII letters, "
                     "digits and '_', then also '.' and '-'; rename the scan (and its .landmarks.json / "
                     f".edits.json beside it), e.g. to {suggest_name(bad[0]) + path.suffix!r}{others}")


def suggest_name(name: str) -> str:
    """A plain-file-name spelling of ``name`` (accents dropped, other characters as ``_``).

    >>> suggest_name("big smile é")
    'big_smile_e'
    """
    ascii_name = unicodedata.normalize("NFKD", name).encode("ascii", "ignore").decode()
    out = "".join(c if c.isalnum() or c in "_.-" else "_" for c in ascii_name).lstrip(".-")
    return out or "expression"


def run_neutral(plan: BuildPlan, *, scan: Scan | None = None) -> NeutralStage:
    """The neutral's stage, from the cache or computed (and then cached).

    Parameters
    ----------
    plan : BuildPlan
    scan : Scan, optional
        The neutral scan if already loaded (else it is loaded when the cache misses).

    Returns
    -------
    NeutralStage
        With ``reference``, ``regions``, ``lids`` and ``mm_per_pixel`` prepared for the expressions.

    Raises
    ------
    InputError, StageError
        The neutral scan is bad or cannot be processed.
    """
    cache = plan.cache
    cached = cache.load("neutral", plan.neutral, plan.neutral_key)
    if cached is not None:
        stage = results.neutral_from_cache(cached)
    else:
        if scan is None:
            scan = load_scan(plan.paths[plan.neutral], name=plan.neutral)
        stage = _process_neutral(scan, plan.options, plan.detector)
        results.neutral_to_cache(cache, plan.neutral, plan.neutral_key, stage)
    stage.reference = align.prepare_neutral(stage.maps.position[stage.maps.valid], None, stage.landmarks_mm,
                                            stage.landmarks_valid, path=plan.paths[plan.neutral])
    stage.regions = align.correspondence_regions(stage.maps, stage.landmarks_mm, stage.landmarks_valid)
    if stage.landmarks_source != "manual":  # a person's lid points are theirs
        stage.lids = landmarks.refine_lids(stage.maps.color, stage.maps.valid, stage.landmarks_xy,
                                           stage.landmarks_valid)
    stage.mm_per_pixel = _mm_per_pixel(stage)
    return stage


def cached_expression(plan: BuildPlan, name: str) -> ExpressionResult | None:
    """Expression ``name``'s result from the cache (its maps at ``maps_file``), or None on a miss."""
    if not plan.is_cached(name):
        return None
    entry = plan.cache.load("expression", name, plan.keys[name])
    if entry is None:
        return None
    res = results.expression_from_cache(name, entry)
    res.maps_file = plan.maps_path(name)
    return res


def run_expression(plan: BuildPlan, neutral: NeutralStage, name: str, *,
                   scan: Scan | None = None) -> ExpressionResult | ExpressionFailure:
    """One expression's stages 2-7, or its result from the cache; stored in the cache when done.

    The warped maps are written beside the cache entry (``warped`` is None and ``maps_file`` names
    them in the result) and the entry itself last, each atomically: an entry counts only once
    both exist, so a build killed at any moment resumes from every expression finished before.

    Parameters
    ----------
    plan : BuildPlan
    neutral : NeutralStage
        From :func:`run_neutral` (read only; shared by concurrent calls).
    name : str
        One of ``plan.names``.
    scan : Scan, optional
        The expression's scan if already loaded.

    Returns
    -------
    ExpressionResult or ExpressionFailure
        A failure, bug or bad input, is returned, not raised: one expression's failure must not
        cost the rig (:func:`build` raises it with ``strict``; ``exception`` holds it).
    """
    hit = cached_expression(plan, name)
    if hit is not None:
        return hit
    stage = ["inputs"]
    try:
        t = time.perf_counter()
        if scan is None:
            scan = load_scan(plan.paths[name], name=name)
        load_s = time.perf_counter() - t
        stage[0] = "landmarks"
        prepared = prepare_expression(scan, neutral, detector=plan.detector, stage=stage)
        res = solve_expression(prepared, neutral, edits=plan.edits.get(name), options=plan.options, stage=stage)
        res.correspondence = None  # not kept: the flow fields weigh tens of MB per expression
        res.timings["load_s"] = load_s
        # the warped maps (40 MB at 1024x1024) wait on disk, not in memory, for the outputs
        stage[0] = "outputs"
        res.maps_file = plan.maps_path(name)
        unwrap.write_maps(res.maps_file, res.warped)
        res.warped = None
        results.expression_to_cache(plan.cache, name, plan.keys[name], res)
        return res
    except Exception as exc:  # noqa: BLE001 - one expression's failure, bug or not, must not cost the rig
        internal = not isinstance(exc, ScanrigError)
        return ExpressionFailure(name, stage[0], f"{type(exc).__name__}: {exc}" if internal else str(exc),
                                 internal=internal, exception=exc)


def write_rig(plan: BuildPlan, neutral: NeutralStage, built: list[ExpressionResult],
              failures: list[ExpressionFailure], *, load_s: float = 0.0) -> Rig:
    """Assemble the rig from the built expressions and write it into ``plan.out_dir``.

    Parameters
    ----------
    plan : BuildPlan
    neutral : NeutralStage
    built : list of ExpressionResult
        In any order (the rig follows ``plan.names``); their maps at ``maps_file``.
    failures : list of ExpressionFailure
        The expressions left out (named in ``rig.json`` and ``report.html``); those of
        ``plan.failed`` are added when missing.
    load_s : float
        Seconds spent loading scans before the stages, for the manifest.

    Returns
    -------
    Rig
        As written (:mod:`.outputs`); ``metadata`` is ``rig.json``.

    Raises
    ------
    StageError
        No expression was built (every failure is named).
    """
    failed = {**plan.failed, **{f.name: f for f in failures}}
    by_name = {r.name: r for r in built}
    if not by_name:
        raise StageError(plan.scans_dir, "no expression could be built: " + "; ".join(
            f"{f.name} ({f.stage}): {f.error}" for n in plan.paths if (f := failed.get(n)) is not None))
    ordered = [by_name[n] for n in plan.names if n in by_name]
    overrides = plan.overrides
    if overrides:  # the overrides of left-out expressions have nothing to apply to
        names = {r.name for r in ordered}
        overrides = {k: v for k, v in overrides.items() if k in names or k[:-2] in names}
    rig, cleaning = _assemble(neutral, ordered, plan.options, overrides)
    rig.metadata = _manifest(rig, neutral, ordered, load_s, plan.options)
    for name, entry in cleaning.items():
        rig.metadata["quality"][name].update(entry)
    rig.metadata["failed"] = {n: failed[n].to_dict() for n in plan.paths if n in failed}
    write_outputs(plan.out_dir, rig, neutral, ordered, failed=[failed[n] for n in plan.paths if n in failed],
                  jobs=plan.options.jobs)
    shutil.rmtree(_spill_dir(plan.out_dir), ignore_errors=True)
    return rig


def _run(plan: BuildPlan, report: ProgressCallback) -> Rig:
    """:func:`build` once planned: the stages in this process, expressions on ``jobs`` threads."""
    t_start = time.perf_counter()
    failed: dict[str, ExpressionFailure] = {}
    built = {n: r for n in plan.names if (r := cached_expression(plan, n)) is not None}
    todo = [n for n in plan.names if n not in built]
    neutral_cached = plan.options.use_cache and plan.cache.path("neutral", plan.neutral, plan.neutral_key).is_file()
    # --strict reads every scan before computing anything; otherwise each expression's scan is read by
    # its worker, so at most `jobs` of them are in memory at once
    preload = ([] if neutral_cached else [plan.neutral]) + (todo if plan.strict else [])
    done, total = 0, len(preload) + len(todo) + 2  # loads, the neutral, the expressions, the writing

    scans: dict[str, Scan] = {}
    t0 = time.perf_counter()
    for n in preload:
        report(f"loading {plan.paths[n].name}", done, total)
        scans[n] = load_scan(plan.paths[n], name=n)  # a bad neutral, or any bad scan with --strict, stops here
        done += 1
    load_time = time.perf_counter() - t0

    report("neutral (from the cache)" if neutral_cached else "neutral: landmarks, unwrap, artist mesh", done, total)
    neutral = run_neutral(plan, scan=scans.pop(plan.neutral, None))
    done += 1

    last = ""  # the last expression's report is merged with the writing's (one step, one count)
    if todo:
        report(f"expressions: {len(todo)} to build, {plan.options.jobs} at a time", done, total)
    with ThreadPoolExecutor(max_workers=plan.options.jobs) as pool:
        futures = {pool.submit(run_expression, plan, neutral, n, scan=scans.pop(n, None)): n for n in todo}
        try:
            for future in as_completed(futures):
                out = future.result()
                done += 1
                if isinstance(out, ExpressionFailure):
                    if plan.strict:
                        raise out.exception
                    failed[out.name] = out
                    line = f"expression {out.name} failed ({out.stage})"
                else:
                    built[out.name] = out
                    line = f"expression {out.name}"
                if done < total - 1:
                    report(line, done, total)
                else:
                    last = line + "; "
        except BaseException:  # strict mode's first failure, or Ctrl-C: do not compute the rest
            pool.shutdown(wait=True, cancel_futures=True)
            raise

    report(f"{last}writing the rig", done, total)
    rig = write_rig(plan, neutral, list(built.values()), list(failed.values()), load_s=load_time)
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
              overrides: dict | None) -> tuple[Rig, dict]:
    """The rig in the neutral scan's frame and unit, with its region masks and
    landmark vertices (and symmetric expressions split when asked), and per
    expression what the delta cleaning did (for ``rig.json`` ``quality``).

    The deltas are cleaned (:func:`scanrig.extract.clean_shapes`: zero below the
    noise floor, folds repaired) on all expressions at once, before the split and
    the mask assignment, so both see motion, not noise.  A generated mesh's neutral is
    measured again by every scan where its skin is still (``pool_neutral``); a user's mesh
    keeps its own vertices.
    """
    s = neutral.mm_per_unit
    art = neutral.artist
    neutral_mm = art.vertices
    names = [r.name for r in results]
    shapes_mm = np.stack([r.vertices_mm for r in results]).astype(np.float64)
    cleaning = {}
    if opts.clean_deltas:
        collapsing = _closed_eye_faces(neutral, shapes_mm)
        observed = np.stack([~r.filled for r in results])
        on_the_scan = art.surface is None  # a user's mesh keeps its own neutral
        clean = extract.clean_shapes(art.vertices, art.faces, shapes_mm, source_index=art.source_index,
                                     collapsing=collapsing, pool_neutral=on_the_scan, observed=observed,
                                     jobs=opts.jobs)
        shapes_mm = clean.vertices
        neutral_mm = clean.neutral
        for k, name in enumerate(names):
            cleaning[name] = {"folds_before_cleaning": int(clean.flips_before[k]),
                              "folds": int(clean.flips_after[k]), "folds_in_closed_eyes": int(clean.collapsed[k]),
                              "still_share": round(float(np.mean(clean.weight[k] == 0.0)), 4)}
    disp = np.linalg.norm(shapes_mm - neutral_mm[None], axis=2)
    for k, name in enumerate(names):  # on the rig's mesh as written (not the maps)
        cleaning.setdefault(name, {})["max_displacement_mm"] = float(disp[k].max()) if disp.size else 0.0
    rig_neutral = (neutral_mm / s).astype(np.float32)
    shapes = (shapes_mm / s).astype(np.float32)
    textures = np.stack([r.texture for r in results])  # 8-bit, as in their PNGs (0.2 GB for 62, not 0.8)
    lm_vertices = _landmark_vertices(art.map_xy, neutral.landmarks_xy, neutral.landmarks_valid)
    known = lm_vertices >= 0
    lm_points = np.full((68, 3), np.nan)
    lm_points[known] = rig_neutral[lm_vertices[known]]
    if opts.split_symmetric:
        midline = masks.Midline.from_landmarks(lm_points, known)
        names, shapes, textures, _ = masks.auto_split(names, rig_neutral, shapes, midline, textures=textures,
                                                      neutral_texture=neutral.texture, faces=art.faces, uv=art.uv)
        textures = to_uint8(textures)  # the halves come back as floats
    lm_uv = np.full((68, 2), np.nan)
    lm_uv[known] = art.uv[lm_vertices[known]]
    regions = masks.make_region_masks(lm_uv, known, size=min(512, opts.texture_size or opts.resolution))
    maskset = masks.assign_masks(rig_neutral, shapes, art.uv, regions, names=names, overrides=overrides)
    return Rig(names=names, neutral=rig_neutral, shapes=shapes, faces=art.faces.astype(np.int32),
               uv=art.uv.astype(np.float32), neutral_texture=to_uint8(neutral.texture), textures=textures,
               unit=landmarks.unit_name(s), mm_per_unit=float(s), masks=maskset,
               landmark_vertices=lm_vertices), cleaning


#: An expression closes an eye, for the fold repair (:func:`_closed_eye_faces`), where the
#: distance between its lid vertices is under this share of the neutral's.  On the quick
#: population's tuning seeds 100-111, 0.6 (the pre-warp's ``CLOSING_EYE_RATIO``) left 110's
#: right eye out (its lid vertices, on the lid skin above the margin, close less than the
#: margin): closure 0.78 -> 0.65 of the truth's.
NARROWED_EYE = 0.8


def _closed_eye_faces(neutral: NeutralStage, shapes_mm: np.ndarray) -> np.ndarray:
    """(K, F) bool: per expression, the triangles of the neutral's openings of the eyes it closes.

    An eye closes in an expression where its lids' vertices (those nearest the neutral's lid
    points, refined where they are) come closer than :data:`NARROWED_EYE` of their distance in
    the neutral (:func:`scanrig.correspond.closing_eyes` on those vertices).  The fold repair
    leaves these triangles folded (:func:`scanrig.extract.clean_shapes`): open-eyed expressions
    have theirs repaired.
    """
    art = neutral.artist
    eyes_xy = neutral.lids.points if neutral.lids is not None else neutral.landmarks_xy
    eyes_known = _neutral_eyes_known(neutral)
    openings = landmarks.in_the_eye_openings(art.map_xy, eyes_xy, eyes_known)  # (2, V)
    opening_faces = openings[:, art.faces].any(axis=2)  # (2, F)
    lids = _landmark_vertices(art.map_xy, eyes_xy, eyes_known)
    known, at = lids >= 0, lids.clip(0)
    out = np.zeros((len(shapes_mm), len(art.faces)), bool)
    for k, shape in enumerate(shapes_mm):
        closes = correspond.closing_eyes(shape[at], art.vertices[at], known, max_ratio=NARROWED_EYE)
        out[k] = (opening_faces & np.array(closes)[:, None]).any(axis=0)
    return out


def _neutral_eyes_known(neutral: NeutralStage) -> np.ndarray:
    """(68,) bool: the neutral's landmarks known, its refined eyes' lid points included (one may
    stand in for a point lost in a hole of the scan: :class:`scanrig.landmarks.Lids`)."""
    if neutral.lids is None or neutral.lids.known is None:
        return neutral.landmarks_valid
    return neutral.landmarks_valid | neutral.lids.known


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


#: New rigid landmarks this close (median, mm) to the old ones leave the expression's alignment as it was.
SAME_RIGID_MM = 1.0
_MESH = []  # one MediaPipe detector for every expression of a mediapipe-landmarked neutral (it locks itself)
_MESH_LOCK = threading.Lock()


def _mesh_detector() -> landmarks.MeshDetector:
    with _MESH_LOCK:
        if not _MESH:
            _MESH.append(landmarks.MeshDetector())
        return _MESH[0]


def _redetect(scan: Scan, vertices_mm: np.ndarray, mm_per_unit: float, lm: landmarks.Landmarks,
              alignment: align.Alignment, neutral: NeutralStage,
              detector) -> tuple[landmarks.Landmarks, align.Alignment]:
    """An aligned expression's landmarks detected again in the neutral's view
    (:func:`scanrig.landmarks.detect_in_reference_view`), and the alignment redone from them.

    The searched detection and its alignment are kept when no face is accepted in that view,
    when the alignment from the new points fails, or when fewer of the new points are usable
    (valid in both scans and not an outlier).  Where the new rigid landmarks (eye corners, nose
    bridge) are within :data:`SAME_RIGID_MM` of the old ones and none of those was an outlier,
    the alignment would start and end the same: it is kept and only the outliers are redone.
    """
    to_head = alignment.matrix @ np.diag([mm_per_unit] * 3 + [1.0])
    frame = neutral.landmarks_mm[neutral.landmarks_valid]
    if detector is None and neutral.landmarks_source.startswith("mediapipe"):
        detector = _mesh_detector()  # the neutral's detector, so both detections mean the same
    new = landmarks.detect_in_reference_view(scan, to_head, neutral.view_rotation, frame, detector=detector)
    if new is None:
        return lm, alignment
    rigid = list(align.RIGID_LANDMARKS)
    both = lm.valid[rigid] & new.valid[rigid]
    old_rigid = transform_points(to_head, np.nan_to_num(lm.points[rigid][both]))
    new_rigid = transform_points(to_head, np.nan_to_num(new.points[rigid][both]))
    if (both.sum() >= 3 and not alignment.landmark_outliers[rigid].any()
            and np.median(np.linalg.norm(new_rigid - old_rigid, axis=1)) <= SAME_RIGID_MM):
        moved = transform_points(to_head, np.nan_to_num(new.points))
        outliers = landmarks.landmark_outliers(moved, neutral.landmarks_mm, new.valid & neutral.landmarks_valid,
                                               rigid=align.RIGID_LANDMARKS)
        redone = dataclasses.replace(alignment, landmark_outliers=outliers)
    else:
        try:
            redone = align.align_to_neutral(vertices_mm, scan.faces, new.points * mm_per_unit, new.valid,
                                            None, None, None, None, path=scan.path, reference=neutral.reference)
        except StageError:
            return lm, alignment

    def usable(points: landmarks.Landmarks, a: align.Alignment) -> int:
        return int((points.valid & neutral.landmarks_valid & ~a.landmark_outliers).sum())

    if usable(new, redone) < usable(lm, alignment):
        return lm, alignment
    return new, redone


def _frontal_image(lm: landmarks.Landmarks) -> np.ndarray:
    if lm.view is None:
        return np.zeros((8, 8, 3), np.uint8)
    return landmarks.draw_landmarks(lm.view.image, lm.image_points, lm.valid)


def _process_neutral(scan: Scan, opts: BuildOptions, detector) -> NeutralStage:
    timings = {}
    t = time.perf_counter()
    lm = landmarks.detect_landmarks(scan, detector=detector)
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
    holes = None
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
                        texture_region=texture_region, timings=timings,
                        view_rotation=None if lm.view is None else lm.view.rotation.copy(), bridged=holes)


@dataclass
class PreparedExpression:
    """One expression after stages 2-4 (landmarks, rigid alignment, unwrap): what its edits file
    cannot change.  :func:`prepare_expression`'s result, :func:`solve_expression`'s input (the
    correspondence editor prepares once and solves after every edit)."""

    scan: Scan
    landmarks: landmarks.Landmarks  # as detected (or read from its landmarks file), scan frame and unit
    mm_per_unit: float  # the scan's unit, in mm (estimated, or taken as the neutral's)
    alignment: align.Alignment  # scan (mm) -> head frame, before the refinement by the correspondence
    maps: unwrap.FaceMaps  # the expression unwrapped into the neutral's cylinder (its own UV), head frame, mm
    landmarks_xy: np.ndarray  # (68, 2) map pixels of the aligned landmarks (meaningless where not usable)
    usable: np.ndarray  # (68,) bool: found in both scans and not an alignment outlier (the pre-warp's)
    # the pre-warp's pairs ((68, 2) expression and neutral map pixels) and the eyes whose lids were
    # refined on both maps (landmarks.paired_lids); landmarks_xy and the neutral's when not given
    prewarp_xy: tuple[np.ndarray, np.ndarray, tuple[bool, bool]] | None = None
    timings: dict = field(default_factory=dict)


def prepare_expression(scan: Scan, neutral: NeutralStage, *, detector: landmarks.LandmarkDetector | None = None,
                       points: landmarks.Landmarks | None = None,
                       stage: list[str] | None = None) -> PreparedExpression:
    """Stages 2-4 of one expression: landmarks, unit, rigid alignment to the neutral, unwrap.

    Parameters
    ----------
    scan : Scan
    neutral : NeutralStage
        From :func:`run_neutral` (``reference`` prepared).
    detector : LandmarkDetector, optional
        Default dlib's (or the scan's landmarks file).
    points : Landmarks, optional
        Use these landmarks (scan frame and unit) instead of detecting them.
    stage : list of one str, optional
        ``stage[0]`` is set to the stage running, for failure reports.

    Raises
    ------
    InputError, StageError
        Naming the scan: no face found, the scan cannot be aligned.
    """
    stage = stage if stage is not None else [""]
    timings = {}
    stage[0] = "landmarks"
    t = time.perf_counter()
    lm = points if points is not None else landmarks.detect_landmarks(scan, detector=detector)
    s = expression_scale(landmarks.estimate_mm_per_unit(lm), neutral.mm_per_unit)
    timings["landmarks_s"] = time.perf_counter() - t

    stage[0] = "align"
    t = time.perf_counter()
    vertices_mm = scan.vertices * s
    points_mm = lm.points * s
    alignment = align.align_to_neutral(vertices_mm, scan.faces, points_mm, lm.valid, None, None, None, None,
                                       path=scan.path, reference=neutral.reference)
    if points is None and lm.source != "manual" and neutral.view_rotation is not None:
        lm, alignment = _redetect(scan, vertices_mm, s, lm, alignment, neutral, detector)
        points_mm = lm.points * s
    aligned = transform_points(alignment.matrix, vertices_mm)
    aligned_points = transform_points(alignment.matrix, np.where(lm.valid[:, None], points_mm, 0.0))
    timings["align_s"] = time.perf_counter() - t

    stage[0] = "unwrap"
    t = time.perf_counter()
    maps = unwrap.unwrap(scan, aligned, neutral.cylinder)
    lm_xy, _ = neutral.cylinder.to_map(aligned_points)
    usable = lm.valid & neutral.landmarks_valid & ~alignment.landmark_outliers  # never pre-warp on an outlier
    lids = None
    if points is None and lm.source != "manual" and neutral.lids is not None:
        lids = landmarks.refine_lids(maps.color, maps.valid, lm_xy, usable, neutral=neutral.lids)
    prewarp_xy = landmarks.paired_lids(lids, neutral.lids, lm_xy, neutral.landmarks_xy)
    usable |= landmarks.lid_points_of(prewarp_xy[2])  # read on both maps, whatever the detector made of them
    timings["unwrap_s"] = time.perf_counter() - t
    return PreparedExpression(scan=scan, landmarks=lm, mm_per_unit=float(s), alignment=alignment, maps=maps,
                              landmarks_xy=lm_xy, usable=usable, timings=timings, prewarp_xy=prewarp_xy)


def solve_expression(prepared: PreparedExpression, neutral: NeutralStage, *, edits: correspond.Edits | None = None,
                     options: BuildOptions | None = None, stage: list[str] | None = None) -> ExpressionResult:
    """Stages 5-7 of one prepared expression: correspondence (with its ``edits``), the rigid
    refinement from it, extraction of the shape and texture, and the quality figures.

    ``ExpressionResult.correspondence`` holds the :class:`scanrig.correspond.Correspondence`
    (flow, confidence) for callers that show it; it is not cached.
    """
    opts = options or BuildOptions()
    stage = stage if stage is not None else [""]
    timings = dict(prepared.timings)
    maps, lm, alignment, s = prepared.maps, prepared.landmarks, prepared.alignment, prepared.mm_per_unit
    cyl = neutral.cylinder
    stage[0] = "correspond"
    t = time.perf_counter()
    src_xy, tgt_xy, refined_eyes = prepared.prewarp_xy or (prepared.landmarks_xy, neutral.landmarks_xy,
                                                           (False, False))
    known = neutral.landmarks_valid | landmarks.lid_points_of(refined_eyes)  # paired lids: read on both maps
    tgt_xy = np.where(known[:, None], tgt_xy, np.nan)  # what the neutral lacks is unknown
    corr = correspond.correspond(maps, neutral.maps, src_xy, tgt_xy, prepared.usable, edits=edits,
                                 method=opts.correspondence, refined_eyes=refined_eyes,
                                 target_bridged=neutral.bridged, pin_corners=lm.source != "manual",
                                 cylinder=neutral.cylinder)
    timings["correspond_s"] = time.perf_counter() - t

    # rigid refinement from the texture correspondence (ICP on the forehead is blind to yaw, roll, slide)
    stage[0] = "refine"
    t = time.perf_counter()
    regions = neutral.regions
    if regions is None:
        regions = align.correspondence_regions(neutral.maps, neutral.landmarks_mm, neutral.landmarks_valid)
    delta, refine = align.refine_with_correspondence(neutral.maps, corr.warped, regions[0], depth_region=regions[1],
                                                     confidence=corr.confidence, cylinder=cyl)
    corr.warped = align.transform_maps(delta, corr.warped)  # the alignment is now delta @ alignment.matrix
    timings["refine_s"] = time.perf_counter() - t

    stage[0] = "extract"
    t = time.perf_counter()
    trusted = dataclasses.replace(corr.warped, valid=extract.distrust_rims(corr.warped.valid,
                                                                           spare=corr.follows_prewarp))
    shape_mm, filled = extract.extract_shape(neutral.artist, trusted)
    off_the_eyes = ~landmarks.near_the_eyes(neutral.artist.map_xy, neutral.landmarks_xy, neutral.landmarks_valid)
    shape_mm = extract.onto_surface(shape_mm, filled & off_the_eyes, maps, cyl, frame=delta)
    color, color_valid = extract.fill_from_neutral(corr.warped.color, corr.warped.valid, neutral.maps.color,
                                                   neutral.maps.valid)
    texture = extract.bake_texture(neutral.artist, color, size=opts.texture_size or opts.resolution,
                                   valid=color_valid)
    timings["extract_s"] = time.perf_counter() - t

    region = neutral.region & trusted.valid & neutral.maps.valid
    disp = np.full(region.shape, np.nan, np.float32)
    disp[region] = np.linalg.norm(corr.warped.position[region] - neutral.maps.position[region], axis=1)
    mm_per_px = neutral.mm_per_pixel if neutral.mm_per_pixel is not None else _mm_per_pixel(neutral)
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
        # the rigid alignment as applied: the expression scan (its unit scaled to mm) -> head frame (mm)
        "alignment_mm": np.round(delta @ alignment.matrix, 9).tolist(),
        "landmark_residual_px": float(corr.landmark_residual_px),
        "landmark_residual_mm": float(corr.landmark_residual_px * mm_per_px),
        # an open jaw's chin, tracked on the geometry (scanrig.correspond.track_chin), or None
        "chin_track": corr.stats.get("chin"),
        # the coarse flow pass (run where the jaw opens wide; used unless its flow was inconsistent),
        # and the share of the final smoothing the flow's noise called for (scanrig.correspond)
        "coarse_flow": corr.stats.get("coarse"),
        "flow_smoothing": corr.stats.get("smoothing"),
        "flow_confidence": float(conf.mean()) if conf.size else 0.0,
        "filled_vertices": int(filled.sum()),
        "filled_fraction": float(filled.mean()),
        "max_displacement_mm": float(np.nanmax(disp)) if np.isfinite(disp).any() else 0.0,
        "texture_psnr_db": psnr(texture, neutral.texture, neutral.texture_region),
    }
    return ExpressionResult(name=prepared.scan.name, vertices_mm=shape_mm, filled=filled, texture=to_uint8(texture),
                            warped=corr.warped, frontal=_frontal_image(lm), displacement=disp.astype(np.float16),
                            quality=quality, timings={**timings, **{
                                f"correspond_{k}_s": v / 1000.0
                                for k, v in corr.stats.get("timings_ms", {}).items()}},
                            correspondence=corr)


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
