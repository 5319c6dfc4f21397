"""Write a virtual subject's fused scans and ground truth to a folder.

Layout of ``OUT``::

    <name>.obj, <name>.mtl, <name>.png     one fused textured scan per expression (scan frame, scan unit)
    groundtruth/<name>.npz                  pose, mm_per_unit, skin_points, triangle, bary, is_skin
    groundtruth/subject.npz                 the subject (neutral, faces, uv, masks, landmarks, expressions)
    groundtruth/albedo.png                  the subject's albedo
    synth.json                              subject, sensor, seed, unit, expressions, per-scan facts, timings
                                            (and, when given, max_pose_deg, hide_above_mm, extra_info's keys)

Every file is written atomically (temporary file + rename).
"""

from __future__ import annotations

import json
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core import atomic_path, jsonable, write_png, write_text
from ..scans import write_textured_obj
from .builtin import builtin_subject
from .ict import ict_npz_path, ict_subject
from .scanner import MAX_POSE_DEG, SynthScan, get_sensor, scan_expression, unit_to_mm
from .subject import Subject

#: Top-level keys :func:`synthesize` writes into ``synth.json`` (``extra_info`` may not reuse them).
_SYNTH_JSON_KEYS = frozenset({"subject", "sensor", "noise", "seed", "unit", "mm_per_unit", "lighting", "expressions",
                              "subject_meta", "scans", "timings", "max_pose_deg", "hide_above_mm"})


@dataclass
class SynthResult:
    """What :func:`synthesize` wrote."""

    out_dir: Path
    subject: str
    sensor: str
    seed: int
    unit: str
    expressions: list[str]
    scans: dict[str, Path]
    groundtruth: dict[str, Path]
    timings: dict = field(default_factory=dict)


def get_subject(subject: str | Subject = "builtin", *, ict_dir=None) -> Subject:
    """A subject by name (``"builtin"`` or ``"ict"``), cached per process."""
    if isinstance(subject, Subject):
        return subject
    if subject == "builtin":

        return builtin_subject()
    if subject == "ict":

        return ict_subject(str(ict_npz_path(ict_dir).parent))
    raise ValueError(f"unknown subject {subject!r}; choose 'builtin' or 'ict'")


def _save_npz(path: Path, *, compress: bool = False, **arrays) -> None:
    """Atomic ``.npz``; ``compress`` uses zlib level 1 (float64 ground truth hardly
    compresses, so scans' files are stored; ``np.load`` reads both)."""

    mode = dict(compression=zipfile.ZIP_DEFLATED, compresslevel=1) if compress else dict(
        compression=zipfile.ZIP_STORED)
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", **mode) as zf:
            for key, value in arrays.items():
                with zf.open(f"{key}.npy", "w", force_zip64=True) as fh:
                    np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)


def write_scan(out_dir: str | Path, scan: SynthScan) -> tuple[Path, Path]:
    """Write one scan's OBJ/MTL/PNG and its ground-truth npz; returns both paths."""
    out_dir = Path(out_dir)
    obj = out_dir / f"{scan.name}.obj"
    write_textured_obj(obj, scan.vertices, scan.faces, scan.uv, scan.texture)
    gt = out_dir / "groundtruth" / f"{scan.name}.npz"
    _save_npz(gt, **scan.groundtruth())
    return obj, gt


def write_subject(out_dir: str | Path, subject: Subject) -> Path:
    """``groundtruth/subject.npz`` and ``groundtruth/albedo.png``."""
    gt_dir = Path(out_dir) / "groundtruth"
    names = list(subject.expressions)
    path = gt_dir / "subject.npz"
    _save_npz(path, compress=True, vertices=subject.vertices, faces=subject.faces, uv=subject.uv, skin=subject.skin,
              face=subject.face, landmarks=subject.landmarks, expression_names=np.array(names),
              expression_vertices=np.stack([subject.expressions[n] for n in names]).astype(np.float32))
    write_png(gt_dir / "albedo.png", subject.albedo)
    return path


def synthesize(out_dir: str | Path, *, subject: str | Subject = "builtin", expressions=None,
               sensor: str = "structure", seed: int = 0, unit: str = "mm", lighting: bool = False,
               ict_dir=None, noise: bool = True, max_pose_deg=MAX_POSE_DEG, hide_above_mm: float | None = None,
               extra_info: dict | None = None, progress=None) -> SynthResult:
    """Write fused scans of a virtual subject with ground truth (layout in the module docstring).

    Parameters
    ----------
    out_dir : folder to write (created).
    subject : ``"builtin"`` (procedural, no external data), ``"ict"`` (ICT-FaceKit; ``ict_dir`` or
        ``$SCANRIG_ICT_DIR``), or a :class:`Subject`.
    expressions : names to scan (None: the core ten, ``"all"``: every expression of the subject, e.g. the
        53 ICT shapes too); ICT ``_L``/``_R`` and ARKit ``Left``/``Right`` spellings accepted.
    sensor : ``"ideal"``, ``"photogrammetry"``, ``"structure"``, ``"realsense"`` or ``"kinect1"``.
    seed : makes every scan (pose, sampling, noise) reproducible; each expression has its own stream.
    unit : ``"mm"``, ``"cm"`` or ``"m"`` for the scan coordinates.
    lighting : bake a fixed directional Lambert light (scan frame) into the textures.
    noise : False: exact resampling (no noise, holes, smoothing or colour noise) at the sensor's resolution.
    max_pose_deg : head-pose range (yaw, pitch, roll) in degrees (default :data:`MAX_POSE_DEG`).
    hide_above_mm : canonical height (mm) above which the scans have no geometry (a hair fringe); the ground
        truth keeps the whole subject.  None: nothing hidden.
    extra_info : more JSON-able facts for ``synth.json``, each under its own top-level key (e.g. the
        population's ``variation``); a key ``synthesize`` writes itself is refused.
    progress : optional callable ``progress(name, done, total)`` after each scan.

    Raises
    ------
    scanrig.errors.InputError
        ICT data missing (names the path).
    ValueError
        Unknown subject, sensor, unit or expression; an ``extra_info`` key that ``synth.json`` already has.
    """
    t0 = time.perf_counter()
    clash = sorted(set(extra_info or {}) & _SYNTH_JSON_KEYS)
    if clash:
        raise ValueError(f"extra_info keys {', '.join(clash)} are keys synth.json already has")
    out_dir = Path(out_dir)
    model = get_sensor(sensor, noise=noise)
    mpu = unit_to_mm(unit)
    subj = get_subject(subject, ict_dir=ict_dir)
    t_subject = time.perf_counter() - t0
    names = subj.select(expressions)
    out_dir.mkdir(parents=True, exist_ok=True)
    scans, gts, per_scan = {}, {}, {}
    t_scan = t_write = 0.0
    for i, name in enumerate(names):
        ta = time.perf_counter()
        sc = scan_expression(subj, name, sensor=model, seed=seed, unit=unit, lighting=lighting, noise=noise,
                             max_pose_deg=max_pose_deg, hide_above_mm=hide_above_mm)
        tb = time.perf_counter()
        scans[name], gts[name] = write_scan(out_dir, sc)
        tc = time.perf_counter()
        t_scan += tb - ta
        t_write += tc - tb
        per_scan[name] = dict(vertices=int(len(sc.vertices)), faces=int(len(sc.faces)),
                              texture=list(sc.texture.shape[:2]), **{k: sc.meta[k] for k in
                                                                     ("map_size", "cell_mm", "pose_mm")},
                              seconds=dict(scan=round(tb - ta, 3), write=round(tc - tb, 3)))
        if progress is not None:
            progress(name, i + 1, len(names))
    ts = time.perf_counter()
    write_subject(out_dir, subj)
    t_subj_write = time.perf_counter() - ts
    timings = dict(subject=round(t_subject, 3), scans=round(t_scan, 3), write=round(t_write + t_subj_write, 3),
                   total=round(time.perf_counter() - t0, 3))
    info = dict(subject=subj.name, sensor=model.name, noise=bool(model.noise), seed=int(seed), unit=unit,
                mm_per_unit=mpu, lighting=bool(lighting), expressions=names, subject_meta=jsonable(subj.meta),
                scans=per_scan, timings=timings)
    # the new options are recorded only when set, so a default run's synth.json is what it always was
    if tuple(float(a) for a in max_pose_deg) != MAX_POSE_DEG:
        info["max_pose_deg"] = [float(a) for a in max_pose_deg]
    if hide_above_mm is not None:
        info["hide_above_mm"] = float(hide_above_mm)
    info.update({key: jsonable(value) for key, value in (extra_info or {}).items()})
    write_text(out_dir / "synth.json", json.dumps(info, indent=2) + "\n")
    return SynthResult(out_dir=out_dir, subject=subj.name, sensor=model.name, seed=int(seed), unit=unit,
                       expressions=names, scans=scans, groundtruth=gts, timings=timings)


