"""Blendshape masks (method paper, sections 5.1-5.2): localise each expression to the
face regions where it moves, so several expressions combine (blink during a smile).

Equation 3 of the paper, ``f = b0 + sum_k w_k m_k (b_k - b0)``, multiplies each
expression's offsets by a per-vertex mask ``m_k``; the texture is blended the
same way with the mask as an image in UV space.  This module makes the masks at
build time and splits symmetric expressions into left and right halves.

Regions
-------
Four soft regions, made from the 68 landmarks in the texture's UV space by
:func:`make_region_masks`: ``upper`` (forehead, brows), ``eye_L`` and ``eye_R``
(the subject's left and right eye with their lids) and ``lower`` (nose to chin,
cheeks).  They form a **partition of unity**: at every texel the four values sum
to 1, with a smooth fall-off (a few millimetres) between regions.  A mask made
of several regions is their sum, so an expression that uses all four is not
masked at all (equation 1).

Assignment
----------
:func:`assign_masks` gives each expression the regions that hold its motion:
region ``r`` is used when it carries at least ``min_share`` of the expression's
displacement energy ``sum_v R_r(v) |b_k(v) - b0(v)|^2`` (``R_r(v)`` is the region
mask sampled at vertex ``v``'s UV).  A user override (expression name to a list
of region names) wins.  The result, :class:`MaskSet`, holds the region images,
the 0/1 assignment matrix and the per-vertex masks.

Sides
-----
Left and right are the **subject's**, decided from the landmarks (iBUG order:
36-41 is the right eye, 42-47 the left), never from an axis of the file frame.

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

import numpy as np

#: Region names, in the order of :attr:`MaskSet.regions` (and of the RGBA channels the viewer packs).
REGIONS = ("upper", "eye_L", "eye_R", "lower")
#: Share of an expression's displacement energy a region needs to be part of its mask.
MIN_SHARE = 0.08

_RIGHT_EYE = slice(36, 42)
_LEFT_EYE = slice(42, 48)
_RIGHT_BROW = slice(17, 22)
_LEFT_BROW = slice(22, 27)
#: Landmarks on the face's midline (nose bridge and tip, philtrum, lips' centre, chin).
MIDLINE_LANDMARKS = (27, 28, 29, 30, 33, 51, 57, 62, 66, 8)


# --------------------------------------------------------------------------------------
# Region masks in UV space
# --------------------------------------------------------------------------------------

def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@dataclass(frozen=True)
class FaceFrame2D:
    """The face's layout in an image, from landmarks (pixel coordinates).

    ``axis`` is the unit vector from the subject's right eye to the left eye,
    ``up`` the unit vector towards the brows, ``iod`` the distance between the
    eye centres, in pixels.
    """

    eye_r: np.ndarray
    eye_l: np.ndarray
    axis: np.ndarray
    up: np.ndarray
    iod: float
    eye_half_width: float
    eye_half_height: float
    brow_height: float

    @classmethod
    def from_landmarks(cls, points: np.ndarray, valid: np.ndarray | None = None) -> FaceFrame2D:
        pts = np.asarray(points, dtype=np.float64).reshape(68, 2)
        ok = np.isfinite(pts).all(axis=1)
        if valid is not None:
            ok &= np.asarray(valid, dtype=bool).reshape(68)

        def centre(sl: slice) -> np.ndarray | None:
            idx = np.arange(68)[sl][ok[sl]]
            return pts[idx].mean(axis=0) if len(idx) >= 2 else None

        er, el = centre(_RIGHT_EYE), centre(_LEFT_EYE)
        mid_idx = [i for i in MIDLINE_LANDMARKS if ok[i]]
        if er is None and el is None:
            raise ValueError("landmarks: neither eye has two valid points; cannot place the face regions")
        if er is None or el is None:
            # Mirror the known eye through the midline (nose and mouth landmarks).
            if len(mid_idx) < 2:
                raise ValueError("landmarks: one eye and the midline are missing; cannot place the face regions")
            m = pts[mid_idx]
            c = m.mean(axis=0)
            d = np.linalg.svd(m - c)[2][0]  # midline direction
            known = er if er is not None else el
            off = known - c
            mirrored = c + 2 * d * (off @ d) - off
            er, el = (known, mirrored) if er is not None else (mirrored, known)
        iod = float(np.linalg.norm(el - er))
        if not iod > 0:
            raise ValueError("landmarks: the two eye centres coincide")
        axis = (el - er) / iod
        up = np.array([axis[1], -axis[0]])  # image y grows downwards: +90 degrees on screen
        brows = np.concatenate([np.arange(17, 27)[ok[17:27]]])
        mc = 0.5 * (er + el)
        if len(brows):
            if float(np.mean((pts[brows] - mc) @ up)) < 0:
                up = -up  # a layout flipped vertically: trust the brows
            brow_h = float(np.mean((pts[brows] - mc) @ up))
        else:
            brow_h = 0.33 * iod
        widths = []
        for sl in (_RIGHT_EYE, _LEFT_EYE):
            corners = [i for i in (sl.start, sl.start + 3) if ok[i]]
            if len(corners) == 2:
                widths.append(abs(float((pts[corners[1]] - pts[corners[0]]) @ axis)))
        eye_w = float(np.median(widths)) if widths else 0.45 * iod
        eye_w = float(np.clip(eye_w, 0.3 * iod, 0.7 * iod))
        brow_h = float(np.clip(brow_h, 0.15 * iod, 0.7 * iod))
        return cls(eye_r=er, eye_l=el, axis=axis, up=up, iod=iod, eye_half_width=0.5 * eye_w,
                   eye_half_height=0.2 * iod, brow_height=brow_h)


def region_values(frame: FaceFrame2D, xy: np.ndarray, *, falloff: float = 0.35) -> np.ndarray:
    """Soft region membership of image points, (R, N) float32 summing to 1 over R.

    Parameters
    ----------
    frame : FaceFrame2D
    xy : (N, 2) float
        Points in the same pixel coordinates as the landmarks.
    falloff : float
        Width of the transitions, relative to the eye region's radius.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    # Eye regions: ellipses around the eyes, raised slightly (the upper lid travels furthest),
    # wide enough for the lids and crow's feet, reaching up to just below the brows.
    a = frame.eye_half_width + 0.3 * frame.iod
    b = 0.85 * frame.brow_height + 0.04 * frame.iod
    eyes = []
    for c in (frame.eye_l, frame.eye_r):
        d = xy - (c + frame.up * 0.08 * frame.brow_height)
        r = np.sqrt(((d @ frame.axis) / a) ** 2 + ((d @ frame.up) / b) ** 2)
        eyes.append(1.0 - _smoothstep(1.0 - falloff, 1.0 + falloff, r))
    e_l, e_r = eyes
    total = e_l + e_r
    over = total > 1.0
    e_l = np.where(over, e_l / np.maximum(total, 1e-12), e_l)
    e_r = np.where(over, e_r / np.maximum(total, 1e-12), e_r)
    rest = 1.0 - e_l - e_r
    # Upper face: above a line between the eyes and the brows.
    h = (xy - 0.5 * (frame.eye_l + frame.eye_r)) @ frame.up
    h0 = 0.5 * frame.brow_height
    w = 0.12 * frame.iod
    up = _smoothstep(h0 - w, h0 + w, h)
    out = np.stack([rest * up, e_l, e_r, rest * (1.0 - up)])
    return out.astype(np.float32)


def make_region_masks(landmarks_uv: np.ndarray, valid: np.ndarray | None = None, *, size: int = 512,
                      falloff: float = 0.35) -> dict[str, np.ndarray]:
    """Soft face-region masks in the texture's UV layout.

    Parameters
    ----------
    landmarks_uv : (68, 2) float
        The neutral's landmarks in OBJ-convention UV (``u`` right, ``v`` up);
        NaN rows are ignored.
    valid : (68,) bool, optional
        Landmarks to use (default: every finite one).
    size : int
        Side of the mask images.
    falloff : float
        Transition width relative to the eye regions' radius.

    Returns
    -------
    dict
        ``{"upper", "eye_L", "eye_R", "lower"}`` -> (size, size) float32 in
        [0, 1], row 0 at ``v = 1`` (like the textures); the four sum to 1 at
        every texel.

    Raises
    ------
    ValueError
        If the eyes cannot be located from the valid landmarks.
    """
    from .scans import uv_to_pixels

    lm = np.asarray(landmarks_uv, dtype=np.float64).reshape(68, 2)
    xy_lm = uv_to_pixels(lm, size, size)
    frame = FaceFrame2D.from_landmarks(xy_lm, valid)
    ys, xs = np.mgrid[0:size, 0:size]
    grid = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    vals = region_values(frame, grid, falloff=falloff).reshape(len(REGIONS), size, size)
    return {name: vals[i] for i, name in enumerate(REGIONS)}


# --------------------------------------------------------------------------------------
# Assignment of regions to expressions
# --------------------------------------------------------------------------------------

def sample_image(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of a (S, S) or (S, S, C) image at OBJ-convention UVs (N, 2)."""
    from .scans import sample_texture, uv_to_pixels

    img = np.asarray(image, dtype=np.float32)
    squeeze = img.ndim == 2
    if squeeze:
        img = img[..., None]
    h, w = img.shape[:2]
    out = sample_texture(img, uv_to_pixels(np.asarray(uv, dtype=np.float64), w, h))
    return out[..., 0] if squeeze else out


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
            import cv2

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
                 min_share: float = MIN_SHARE) -> MaskSet:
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
    assignment = (shares >= min_share).astype(np.float32)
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
    import cv2

    from .fileio import write_bytes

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
    import cv2

    from .errors import InputError

    entry = manifest.get("masks")
    if not entry:
        return None
    rig_dir = Path(rig_dir)
    where = rig_dir / "rig.json"
    try:
        regions = list(entry["regions"])
        files = dict(entry["files"])
        lists = dict(entry["assignment"])
    except (KeyError, TypeError) as exc:
        raise InputError(where, f"'masks' entry is malformed (missing {exc})") from None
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
    shares_entry = entry.get("shares") or {}
    shares = np.array([[float(shares_entry.get(n, {}).get(r, 0.0)) for r in regions] for n in names],
                      np.float32).reshape(len(names), len(regions))
    overrides = set(entry.get("overrides") or [])
    return MaskSet(regions=regions, images=stack, assignment=assignment,
                   vertex=vertex_masks(assignment, stack, uv) if len(regions) else
                   np.ones((len(names), len(uv)), np.float32),
                   shares=shares, overridden=[n in overrides for n in names])


def load_overrides(path: str | Path) -> dict[str, list[str]]:
    """Read a mask override file: JSON ``{"expression": ["eye_L", ...] | "all", ...}``."""
    from .errors import InputError

    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(path, f"not a readable JSON mask override file ({exc})") from None
    if not isinstance(data, dict) or not all(isinstance(v, (list, str)) for v in data.values()):
        raise InputError(path, 'must map expression names to lists of regions, e.g. {"eyeBlink_L": ["eye_L"]}')
    return {k: (v if isinstance(v, str) else [str(x) for x in v]) for k, v in data.items()}


# --------------------------------------------------------------------------------------
# Left / right split of symmetric expressions
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Midline:
    """The face's plane of symmetry.

    ``normal`` points to the **subject's left**; ``width`` is the half-width of
    the smooth transition across the plane (same unit as the positions).
    """

    point: np.ndarray
    normal: np.ndarray
    width: float

    @classmethod
    def from_landmarks(cls, landmarks: np.ndarray, valid: np.ndarray | None = None, *,
                       width: float | None = None) -> Midline:
        """The midline plane from 3D landmarks (68, 3) in the shapes' frame.

        The normal is the right-to-left eye direction (iBUG: 36-41 right eye,
        42-47 left eye), the plane passes through the mean of the midline
        landmarks (nose, lips' centre, chin).  ``width`` defaults to 12 % of the
        distance between the eye centres (about 8 mm).
        """
        pts = np.asarray(landmarks, dtype=np.float64).reshape(68, 3)
        ok = np.isfinite(pts).all(axis=1)
        if valid is not None:
            ok &= np.asarray(valid, dtype=bool).reshape(68)
        right = pts[36:42][ok[36:42]]
        left = pts[42:48][ok[42:48]]
        if len(right) < 2 or len(left) < 2:
            raise ValueError("midline: both eyes need at least two valid landmarks to tell left from right")
        el, er = left.mean(axis=0), right.mean(axis=0)
        iod = float(np.linalg.norm(el - er))
        normal = (el - er) / iod
        mids = [i for i in MIDLINE_LANDMARKS if ok[i]]
        point = pts[mids].mean(axis=0) if mids else 0.5 * (el + er)
        # Keep the plane between the eyes even if the midline landmarks are off-centre.
        point = point - normal * float((point - 0.5 * (el + er)) @ normal) * 0.5
        return cls(point=point, normal=normal, width=float(width if width is not None else 0.12 * iod))

    def left_weight(self, points: np.ndarray) -> np.ndarray:
        """(N,) float32 in [0, 1]: 1 on the subject's left, 0 on the right, smooth across the midline."""
        s = (np.asarray(points, dtype=np.float64) - self.point) @ self.normal
        return _smoothstep(-self.width, self.width, s).astype(np.float32)


def split_left_right(neutral: np.ndarray, shape: np.ndarray, midline: Midline) -> tuple[np.ndarray, np.ndarray]:
    """Split an expression into its left and right halves with a smooth midline.

    ``shape_L = b0 + s (b - b0)`` and ``shape_R = b0 + (1 - s)(b - b0)`` with
    ``s`` the :meth:`Midline.left_weight` of each neutral vertex, so
    ``shape_L + shape_R - b0 == shape``: the two halves at full weight give
    back the scanned expression.

    Returns
    -------
    shape_L, shape_R : (V, 3) float32
        Left (subject's left) and right halves.
    """
    neutral = np.asarray(neutral, dtype=np.float64)
    delta = np.asarray(shape, dtype=np.float64) - neutral
    s = midline.left_weight(neutral)[:, None].astype(np.float64)
    return (neutral + s * delta).astype(np.float32), (neutral + (1.0 - s) * delta).astype(np.float32)


def side_weight_image(midline: Midline, neutral: np.ndarray, faces: np.ndarray, uv: np.ndarray,
                      size: int) -> np.ndarray:
    """The left weight of :meth:`Midline.left_weight` as a (size, size) image in the texture layout.

    Rasterised through the artist UVs (works for any UV layout); texels outside
    every triangle take the nearest covered texel's value.
    """
    from .extract import fill_invalid
    from .raster import interpolate, rasterize
    from .scans import uv_to_pixels

    w = midline.left_weight(neutral).astype(np.float64)
    xy = uv_to_pixels(np.asarray(uv, np.float64), size, size)
    gb = rasterize(xy, np.zeros(len(xy)), np.asarray(faces), width=size, height=size)
    img = interpolate(gb, np.asarray(faces), w[:, None])[..., 0].astype(np.float32)
    if gb.mask.any() and not gb.mask.all():
        img = fill_invalid(img[..., None], gb.mask)[..., 0]
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def split_texture(neutral_texture: np.ndarray, texture: np.ndarray, left: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split an expression texture like its shape: ``T0 + s (T - T0)`` and ``T0 + (1 - s)(T - T0)``.

    ``left`` is :func:`side_weight_image` at the texture's size.
    """
    t0 = np.asarray(neutral_texture, np.float32)
    d = np.asarray(texture, np.float32) - t0
    s = np.asarray(left, np.float32)[..., None]
    return t0 + s * d, t0 + (1.0 - s) * d


#: ARKit expressions that come in subject-left/right pairs (the base name, without the side).
ARKIT_BILATERAL = ("eyeBlink", "eyeLookDown", "eyeLookIn", "eyeLookOut", "eyeLookUp", "eyeSquint", "eyeWide",
                   "mouthSmile", "mouthFrown", "mouthDimple", "mouthStretch", "mouthPress", "mouthLowerDown",
                   "mouthUpperUp", "browDown", "browOuterUp", "cheekSquint", "noseSneer")
#: ARKit expressions on the midline, never split.
ARKIT_CENTRAL = ("jawForward", "jawOpen", "jawLeft", "jawRight", "mouthClose", "mouthFunnel", "mouthPucker",
                 "mouthLeft", "mouthRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower",
                 "mouthShrugUpper", "browInnerUp", "cheekPuff", "tongueOut")

_SIDE_SUFFIX = re.compile(r"(_L|_R|Left|Right|_left|_right|\.L|\.R)$")


def symmetry(neutral: np.ndarray, shape: np.ndarray, midline: Midline) -> dict:
    """How mirror-symmetric and how lateral an expression's motion is.

    Returns
    -------
    dict
        ``symmetry``: 1 for motion that mirrors exactly across the midline, 0
        for motion on one side only or unrelated on the two sides;
        ``central``: share of the displacement energy within twice the
        midline's transition half-width (about 16 mm) of the midline; ``left``: share of the energy on the subject's left.
    """
    from scipy.spatial import cKDTree

    neutral = np.asarray(neutral, dtype=np.float64)
    delta = np.asarray(shape, dtype=np.float64) - neutral
    n = midline.normal
    s = (neutral - midline.point) @ n
    mirrored = neutral - 2.0 * s[:, None] * n[None]
    _, j = cKDTree(neutral).query(mirrored)
    d_mirror = delta[j] - 2.0 * (delta[j] @ n)[:, None] * n[None]  # mirrored motion of the partner vertex
    energy = np.sum(delta ** 2, axis=1)
    total = float(energy.sum())
    if total <= 0:
        return {"symmetry": 1.0, "central": 1.0, "left": 0.5}
    err = float(np.sum((delta - d_mirror) ** 2))
    sym = max(0.0, 1.0 - err / (2.0 * total))
    return {"symmetry": sym, "central": float(energy[np.abs(s) < 2.0 * midline.width].sum() / total),
            "left": float(energy[s > 0].sum() / total)}


def split_names(name: str) -> tuple[str, str] | None:
    """The names of the halves of ``name`` (``smile`` -> ``smile_L``, ``smile_R``), or None if
    ``name`` already names a side."""
    if _SIDE_SUFFIX.search(name):
        return None
    return f"{name}_L", f"{name}_R"


def should_split(name: str, neutral: np.ndarray, shape: np.ndarray, midline: Midline, *,
                 min_symmetry: float = 0.6, max_central: float = 0.35) -> bool:
    """Whether to split ``name`` into left and right shapes automatically.

    ARKit's paired expressions (``mouthSmile``, ``eyeBlink``...) given without a
    side are always split; ARKit's central ones (``jawOpen``, ``mouthPucker``...)
    never; any other name is split when its motion is mirror-symmetric
    (:func:`symmetry` >= ``min_symmetry``) and mostly away from the midline
    (``central`` <= ``max_central``), as a smile is and a jaw opening is not.
    """
    if split_names(name) is None:
        return False
    if name in ARKIT_BILATERAL:
        return True
    if name in ARKIT_CENTRAL:
        return False
    st = symmetry(neutral, shape, midline)
    return st["symmetry"] >= min_symmetry and st["central"] <= max_central


def auto_split(names: list[str], neutral: np.ndarray, shapes: np.ndarray, midline: Midline, *,
               textures: np.ndarray | None = None, neutral_texture: np.ndarray | None = None,
               faces: np.ndarray | None = None, uv: np.ndarray | None = None,
               only: list[str] | None = None, never: list[str] | None = None):
    """Split the symmetric expressions of a rig into left and right halves.

    Parameters
    ----------
    names, neutral, shapes :
        The rig's expressions.
    midline : Midline
    textures, neutral_texture, faces, uv : optional
        When given, the textures are split too (through :func:`side_weight_image`).
    only : list of str, optional
        Split exactly these (no automatic choice).
    never : list of str, optional
        Never split these.

    Returns
    -------
    names : list of str
        Each split expression replaced, in place, by ``<name>_L``, ``<name>_R``.
    shapes : (K', V, 3) float32
    textures : (K', S, S, 3) float32 or None
    origin : dict
        New name -> the scanned expression it came from.
    """
    never = set(never or [])
    out_names, out_shapes, out_tex, origin = [], [], [], {}
    side_img = None
    existing = set(names)
    for k, name in enumerate(names):
        halves = split_names(name)
        if only is not None:
            do = name in only and halves is not None
        else:
            do = name not in never and should_split(name, neutral, shapes[k], midline)
        if do and halves is not None and (halves[0] in existing or halves[1] in existing):
            do = False  # the user captured the sides already
        if not do:
            out_names.append(name)
            out_shapes.append(np.asarray(shapes[k], np.float32))
            if textures is not None:
                out_tex.append(np.asarray(textures[k], np.float32))
            origin[name] = name
            continue
        sl, sr = split_left_right(neutral, shapes[k], midline)
        out_names += list(halves)
        out_shapes += [sl, sr]
        origin[halves[0]] = origin[halves[1]] = name
        if textures is not None:
            if side_img is None:
                if faces is None or uv is None or neutral_texture is None:
                    raise ValueError("auto_split: splitting textures needs neutral_texture, faces and uv")
                side_img = side_weight_image(midline, neutral, faces, uv, int(np.asarray(textures[k]).shape[0]))
            tl, tr = split_texture(neutral_texture, textures[k], side_img)
            out_tex += [tl, tr]
    tex = np.stack(out_tex).astype(np.float32) if textures is not None and out_tex else None
    return out_names, np.stack(out_shapes).astype(np.float32), tex, origin
