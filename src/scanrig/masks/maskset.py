"""Blendshape masks (method paper, sections 5.1-5.2): localise each expression to the
face regions where it moves, so several expressions combine (blink during a smile).

Equation 3 of the paper, ``f = b0 + sum_k w_k m_k (b_k - b0)``, multiplies each
expression's offsets by a per-vertex mask ``m_k``; the texture is blended the
same way with the mask as an image in UV space.  This module assigns the masks
at build time and stores them in RIG_DIR.  The regions they are made of come
from :mod:`scanrig.regions` and the left/right split of symmetric expressions
lives in :mod:`scanrig.symmetry`; both modules' public names are re-exported
here.

Regions
-------
Four soft regions from the landmarks, ``upper``, ``eye_L``, ``eye_R`` and
``lower``, summing to 1 at every texel (:func:`make_region_masks`, see
:mod:`scanrig.regions`).  A mask made of several regions is their sum.

Assignment
----------
:func:`assign_masks` gives each expression the regions that hold its motion:
region ``r`` is used when it carries at least ``min_share`` of the expression's
displacement energy ``sum_v R_r(v) |b_k(v) - b0(v)|^2`` (``R_r(v)`` is the region
mask sampled at vertex ``v``'s UV).  A user override (expression name to a list
of region names) wins.  The result, :class:`MaskSet`, holds the region images,
the 0/1 assignment matrix and the per-vertex masks.

Files in RIG_DIR (:func:`write_masks` / :func:`load_masks`)
------------------------------------------------------------
``masks/<region>.png``: 16-bit grey PNG per region, in the texture layout (row 0
is ``v = 1``, like ``textures/*.png``).  ``rig.json["masks"]``::

    {"version": 1, "regions": ["upper", "eye_L", "eye_R", "lower"],
     "files": {"upper": "masks/upper.png", ...},
     "size": 512,
     "assignment": {"<expression>": ["lower", ...], ...},
     "shares": {"<expression>": {"upper": 0.01, ...}, ...},
     "overrides": ["<expression>", ...]}

The per-vertex masks are not stored: :func:`load_masks` samples the region
images at the artist UVs, exactly as the GPU does in the viewer.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..core import InputError, sample_texture, write_bytes
from ..extract import repair_folds
from ..scans import uv_to_pixels

__all__ = [
    "MIN_SHARE", "MaskSet", "assign_masks", "load_masks", "load_overrides", "localize_shapes", "sample_image",
    "vertex_masks", "write_masks",
]

#: Share of an expression's displacement energy a region needs to be part of its mask.
MIN_SHARE = 0.08
#: ...or this fraction of the expression's peak motion inside the region: a small region (an eye)
#: that moves as much as the rest holds little of the energy (a smile-and-blink's closing eye: 4 %).
MIN_PEAK = 0.5


def sample_image(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of an (H, W) or (H, W, C) image at OBJ-convention UVs (N, 2), border clamped.

    :func:`scanrig.core.sample_texture` at :func:`scanrig.scans.uv_to_pixels`,
    as the viewer's GPU samples the mask images at the artist UVs.  Returns
    (N,) or (N, C) float32.
    """

    h, w = np.shape(image)[:2]
    return sample_texture(image, uv_to_pixels(np.asarray(uv, dtype=np.float64), w, h))


@dataclass
class MaskSet:
    """The masks of a rig.

    Attributes
    ----------
    regions : list of str
        Region names (R of them, at most 4 for the viewer).
    images : (R, S, S) float32
        Region masks in the texture layout.
    assignment : (K, R) float32
        1 where expression ``k`` uses region ``r``.
    vertex : (K, V) float32
        Per-vertex mask of every expression (``m_k`` of equation 3).
    shares : (K, R) float32
        Each region's share of each expression's displacement energy.
    overridden : list of bool
        Whether expression ``k``'s regions were given by the user.
    """

    regions: list[str]
    images: np.ndarray
    assignment: np.ndarray
    vertex: np.ndarray
    shares: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    overridden: list[bool] = field(default_factory=list)

    def texture_mask(self, k: int, size: int | None = None) -> np.ndarray:
        """Expression ``k``'s mask in the texture layout, (S, S) float32 in [0, 1],
        resized to ``size`` when given."""
        m = np.tensordot(self.assignment[k], self.images, axes=(0, 0))
        m = np.clip(m, 0.0, 1.0).astype(np.float32)
        if size is not None and size != m.shape[0]:

            m = cv2.resize(m, (size, size), interpolation=cv2.INTER_LINEAR)
        return m

    def region_lists(self, names: list[str]) -> dict[str, list[str]]:
        """``{expression: [region, ...]}`` of the assignment."""
        return {n: [r for j, r in enumerate(self.regions) if self.assignment[k, j] > 0.5]
                for k, n in enumerate(names)}

    def subset(self, index: np.ndarray) -> MaskSet:
        """The masks of the expressions ``index`` (in that order)."""
        index = np.asarray(index, dtype=np.int64)
        return MaskSet(regions=list(self.regions), images=self.images, assignment=self.assignment[index],
                       vertex=self.vertex[index],
                       shares=self.shares[index] if len(self.shares) else self.shares,
                       overridden=[self.overridden[i] for i in index] if self.overridden else [])


def _as_region_stack(region_masks) -> tuple[list[str], np.ndarray]:
    if isinstance(region_masks, MaskSet):
        return list(region_masks.regions), region_masks.images
    if isinstance(region_masks, dict):
        names = list(region_masks)
        return names, np.stack([np.asarray(region_masks[n], dtype=np.float32) for n in names])
    raise TypeError("region_masks must be the dict of make_region_masks or a MaskSet")


def vertex_masks(assignment: np.ndarray, images: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Per-vertex masks (K, V) float32: the assigned regions' images summed at each vertex's UV."""
    per_region = np.stack([sample_image(img, uv) for img in images])  # (R, V)
    return np.clip(np.asarray(assignment, np.float32) @ per_region, 0.0, 1.0).astype(np.float32)


def assign_masks(neutral: np.ndarray, shapes: np.ndarray, uv: np.ndarray, region_masks, *,
                 names: list[str] | None = None, overrides: dict[str, list[str]] | None = None,
                 min_share: float = MIN_SHARE, min_peak: float = MIN_PEAK) -> MaskSet:
    """Give each expression the mask of the regions where its motion lies.

    Parameters
    ----------
    neutral : (V, 3) float
    shapes : (K, V, 3) float
        Absolute positions of each expression.
    uv : (V, 2) float
        Artist UVs (OBJ convention).
    region_masks : dict or MaskSet
        Output of :func:`make_region_masks` (region name -> (S, S) image).
    names : list of str, optional
        Expression names, needed for ``overrides``.
    overrides : dict, optional
        Expression name -> list of region names (or ``"all"``), replacing the
        automatic choice.
    min_share : float
        A region is used when it carries at least this share of the
        expression's displacement energy; the region with the largest share is
        always used.
    min_peak : float
        ...or when the motion inside it (99th percentile over the vertices
        that are mostly in it) reaches this fraction of the motion over the
        whole face (same percentile).

    Returns
    -------
    MaskSet

    Raises
    ------
    ValueError
        On an override naming an unknown expression or region.
    """
    regions, images = _as_region_stack(region_masks)
    neutral = np.asarray(neutral, dtype=np.float64)
    shapes = np.asarray(shapes, dtype=np.float64).reshape(-1, *neutral.shape)
    k = len(shapes)
    per_region = np.stack([sample_image(img, uv) for img in images]).astype(np.float64)  # (R, V)
    energy = np.sum((shapes - neutral[None]) ** 2, axis=2)  # (K, V)
    by_region = energy @ per_region.T  # (K, R)
    total = by_region.sum(axis=1, keepdims=True)
    shares = np.where(total > 0, by_region / np.maximum(total, 1e-300), 1.0 / len(regions))
    motion = np.sqrt(energy)
    peak_all = np.percentile(motion, 99, axis=1)  # (K,)
    peak = np.stack([np.percentile(motion[:, per_region[r] >= 0.5], 99, axis=1) if (per_region[r] >= 0.5).any()
                     else np.zeros(k) for r in range(len(regions))], axis=1)  # (K, R)
    assignment = ((shares >= min_share) | (peak >= min_peak * np.maximum(peak_all, 1e-12)[:, None])).astype(np.float32)
    assignment[np.arange(k), np.argmax(shares, axis=1)] = 1.0
    overridden = [False] * k
    if overrides:
        if names is None:
            raise ValueError("assign_masks: overrides need the expression names")
        index = {n: i for i, n in enumerate(names)}
        for name, wanted in overrides.items():
            if name not in index:
                raise ValueError(f"mask override for {name!r}: no such expression (have: {', '.join(names)})")
            wanted = list(regions) if wanted == "all" or wanted == ["all"] else list(wanted)
            bad = [r for r in wanted if r not in regions]
            if bad or not wanted:
                raise ValueError(f"mask override for {name!r}: unknown region(s) {bad or wanted} "
                                 f"(regions: {', '.join(regions)}, or 'all')")
            row = np.zeros(len(regions), np.float32)
            row[[regions.index(r) for r in wanted]] = 1.0
            assignment[index[name]] = row
            overridden[index[name]] = True
    vert = np.clip(assignment @ per_region.astype(np.float32), 0.0, 1.0).astype(np.float32)
    return MaskSet(regions=list(regions), images=images.astype(np.float32), assignment=assignment,
                   vertex=vert, shares=shares.astype(np.float32), overridden=overridden)


def localize_shapes(neutral: np.ndarray, faces: np.ndarray, shapes: np.ndarray, masks: MaskSet, *,
                    source_index: np.ndarray | None = None) -> np.ndarray:
    """The shapes with each delta multiplied by its expression's mask, and then free of folds.

    ``shape_k = b0 + m_k (b_k - b0)``: the motion an expression has outside
    its regions (noise that passed the noise floor, a mis-matched patch) is
    removed from the target itself, so a client that plays the targets
    without the masks (any glTF or USD player) sees the same localised motion
    as the viewer.  The masks fall off smoothly (:func:`make_region_masks`),
    so the localised delta has no step; the corners of any triangle the
    falloff folds are relaxed by :func:`scanrig.extract.repair_folds`.
    Evaluating a localised rig with its masks multiplies the falloff once
    more (``m_k^2``): the same zeros and ones, a slightly steeper band.

    Parameters
    ----------
    neutral : (V, 3) float
    faces : (F, 3) int
    shapes : (K, V, 3) float
        Each expression's vertices, same frame and unit as ``neutral``.
    masks : MaskSet
        Their masks (``masks.vertex`` is (K, V)).
    source_index : (V,) int, optional
        Copies of one vertex (UV seams), welded in the fold repair.

    Returns
    -------
    (K, V, 3) float64
    """
    neutral = np.asarray(neutral, dtype=np.float64)
    shapes = np.asarray(shapes, dtype=np.float64).reshape(-1, *neutral.shape)
    weight = np.asarray(masks.vertex, dtype=np.float64).reshape(len(shapes), len(neutral))
    w = weight[:, :, None]
    out = np.where(w == 1.0, shapes, neutral[None] + w * (shapes - neutral[None]))  # exact inside the mask
    for k in range(len(out)):
        out[k] = repair_folds(neutral, faces, out[k], source_index=source_index)[0]
    return out


# --------------------------------------------------------------------------------------
# RIG_DIR files
# --------------------------------------------------------------------------------------

def write_masks(rig_dir: str | Path, names: list[str], masks: MaskSet) -> dict:
    """Write ``masks/<region>.png`` (16-bit grey) into ``rig_dir``, atomically.

    Returns
    -------
    dict
        The ``rig.json["masks"]`` entry (see the module docstring); the caller
        stores it in the manifest.
    """

    rig_dir = Path(rig_dir)
    files = {}
    for r, image in zip(masks.regions, masks.images):
        if not re.fullmatch(r"[A-Za-z0-9_\-]+", r):
            raise ValueError(f"mask region name {r!r}: only letters, digits, '_' and '-' are allowed")
        data = np.clip(np.rint(np.asarray(image, np.float64) * 65535.0), 0, 65535).astype(np.uint16)
        ok, buf = cv2.imencode(".png", data)
        if not ok:  # pragma: no cover
            raise OSError(f"{rig_dir / 'masks' / r}.png: PNG encoding failed")
        write_bytes(rig_dir / "masks" / f"{r}.png", buf.tobytes())
        files[r] = f"masks/{r}.png"
    shares = masks.shares if len(masks.shares) else np.zeros((len(names), len(masks.regions)))
    return {
        "version": 1,
        "regions": list(masks.regions),
        "files": files,
        "size": int(masks.images.shape[-1]),
        "assignment": masks.region_lists(names),
        "shares": {n: {r: round(float(shares[k, j]), 4) for j, r in enumerate(masks.regions)}
                   for k, n in enumerate(names)},
        "overrides": [n for n, o in zip(names, masks.overridden) if o],
    }


def load_masks(rig_dir: str | Path, manifest: dict, names: list[str], uv: np.ndarray) -> MaskSet | None:
    """The rig's masks from ``rig.json["masks"]`` and ``masks/*.png``, or None if it has none.

    Raises
    ------
    scanrig.errors.InputError
        If the entry is malformed or a mask image is missing or unreadable.
    """

    entry = manifest.get("masks")
    if not entry:
        return None
    rig_dir = Path(rig_dir)
    where = rig_dir / "rig.json"
    if not isinstance(entry, dict):
        raise InputError(where, f"'masks' must be an object, not {type(entry).__name__} (rebuild the rig)")
    try:
        regions, files, lists = entry["regions"], entry["files"], entry["assignment"]
    except KeyError as exc:
        raise InputError(where, f"'masks' entry is malformed (missing {exc})") from None
    shares_entry = entry.get("shares") or {}
    overrides = entry.get("overrides") or []

    def str_list(value) -> bool:
        return isinstance(value, list) and all(isinstance(x, str) for x in value)

    malformed = ("regions must be a list of names" if not str_list(regions) else
                 "files must map region names to files" if not isinstance(files, dict) else
                 "assignment must map expression names to lists of regions"
                 if not (isinstance(lists, dict) and all(str_list(v) for v in lists.values())) else
                 "overrides must be a list of expression names" if not str_list(overrides) else
                 "shares must map expression names to {region: number}"
                 if not (isinstance(shares_entry, dict) and all(
                     isinstance(v, dict) and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                 for x in v.values()) for v in shares_entry.values())) else None)
    if malformed:
        raise InputError(where, f"'masks' entry is malformed: {malformed} (rebuild the rig)")
    images = []
    for r in regions:
        rel = files.get(r)
        if not isinstance(rel, str) or not re.fullmatch(r"masks/[A-Za-z0-9_\-]+\.png", rel):
            raise InputError(where, f"mask region {r!r}: file must be masks/<name>.png, got {rel!r}")
        path = rig_dir / rel
        data = np.fromfile(path, dtype=np.uint8) if path.is_file() else np.zeros(0, np.uint8)
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
        if img is None or img.ndim != 2:
            raise InputError(path, "missing or not a grey PNG mask (rebuild the rig)")
        scale = 65535.0 if img.dtype == np.uint16 else 255.0
        images.append(img.astype(np.float32) / scale)
    if len({im.shape for im in images}) > 1:
        raise InputError(where, "mask images differ in size")
    assignment = np.zeros((len(names), len(regions)), np.float32)
    for k, n in enumerate(names):
        chosen = lists.get(n, regions)  # an expression without an entry is unmasked
        for r in chosen:
            if r not in regions:
                raise InputError(where, f"masks: expression {n!r} uses unknown region {r!r}")
            assignment[k, regions.index(r)] = 1.0
    stack = np.stack(images) if images else np.zeros((0, 1, 1), np.float32)

    def share(n: str, r: str) -> float:
        try:
            return float(shares_entry.get(n, {}).get(r, 0.0))
        except OverflowError:  # an integer too large for a float: refused below
            return np.inf

    with np.errstate(over="ignore"):  # a share beyond float32 becomes inf, refused below
        shares = np.array([[share(n, r) for r in regions] for n in names], np.float32).reshape(len(names),
                                                                                                len(regions))
    if not np.isfinite(shares).all():
        raise InputError(where, "'masks' entry is malformed: shares must be finite numbers (rebuild the rig)")
    overrides = set(overrides)
    return MaskSet(regions=regions, images=stack, assignment=assignment,
                   vertex=vertex_masks(assignment, stack, uv) if len(regions) else
                   np.ones((len(names), len(uv)), np.float32),
                   shares=shares, overridden=[n in overrides for n in names])


def load_overrides(path: str | Path) -> dict[str, list[str]]:
    """Read a mask override file: JSON ``{"expression": ["eye_L", ...] | "all", ...}``."""

    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:  # JSONDecodeError: also bad UTF-8 BOMs
        raise InputError(path, f"not a readable JSON mask override file ({exc})") from None
    ok = isinstance(data, dict) and all(
        v == "all" or (isinstance(v, list) and all(isinstance(x, str) for x in v)) for v in data.values())
    if not ok:
        raise InputError(path, 'must map expression names to lists of region names or "all", '
                         'e.g. {"eyeBlink_L": ["eye_L"], "jawOpen": "all"}')
    return dict(data)
