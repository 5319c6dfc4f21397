"""The rig: neutral artist mesh, one blendshape per expression, per-expression textures.

Convention
----------
Positions are in the **neutral scan's coordinate frame and unit** (what the
user gave us), not in the internal millimetre head frame: ``mm_per_unit``
converts.  UVs follow the OBJ convention (``v`` up, see :mod:`scanrig.scans`).

Run time (method paper, section 5.1)
------------------------------------
:meth:`Rig.evaluate` is the delta blendshape formulation with masks,
``f = b0 + sum_k w_k m_k (b_k - b0)`` (equation 3; equation 1 with
``masks=False`` or for a rig without masks), and :meth:`Rig.texture` blends the
per-expression textures the same way, with each expression's mask as an image
in UV space.  Weights are given by name (a mapping; ARKit's two spellings
``eyeBlinkLeft`` / ``eyeBlink_L`` and any letter case are accepted, see
:func:`canonical_name`) or as an array in :attr:`Rig.names` order; they are
clamped to [0, 1] (NaN counts as 0).  :meth:`Rig.load` reads a RIG_DIR written
by the build (``rig.json``, ``shapes/*.obj``, ``textures/*.png``, ``masks/``).
"""

from __future__ import annotations

import difflib
import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .core import InputError, as_unit_float, canonical_name, read_image_uint8, read_obj
from .masks import load_masks


@dataclass
class Rig:
    """A blendshape rig.

    Attributes
    ----------
    names : list of str
        Expression names, in morph-target order (the neutral is not included).
    neutral : (V, 3) float32
        Neutral artist-mesh vertices.
    shapes : (K, V, 3) float32
        Vertices of each expression (absolute positions, not deltas).
    faces : (F, 3) int32
        Triangles, shared by every shape.
    uv : (V, 2) float32
        Artist UVs, shared by every shape.
    neutral_texture : (S, S, 3) uint8, or float32 in [0, 1]
        Neutral texture (sRGB values); 8-bit as the build and :meth:`load`
        keep it (what its PNG holds: a quarter of the memory of floats, 0.2 GB
        instead of 0.8 for 62 expressions at 1024x1024), float32 as a caller may
        give it.  Every method reads either (:func:`scanrig.core.as_unit_float`).
    textures : (K, S, S, 3), same dtype as ``neutral_texture``
        Each expression's texture in the same UV layout.
    unit : str
        Unit of the positions ("mm", "cm", "m", "in", or "unit" when unknown).
    mm_per_unit : float
        Millimetres per position unit.
    metadata : dict
        Everything ``rig.json`` records (quality figures, timings...).
    masks : scanrig.masks.MaskSet or None
        Per-expression masks ``m_k`` (per vertex, and region images in UV
        space); None for an unmasked rig.
    landmark_vertices : (68,) int64 or None
        Vertex index of each iBUG landmark on the artist mesh, -1 where it is
        unknown (``rig.json["landmark_vertices"]``); puppeteering needs it.
    """

    names: list[str]
    neutral: np.ndarray
    shapes: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    neutral_texture: np.ndarray
    textures: np.ndarray
    unit: str = "mm"
    mm_per_unit: float = 1.0
    metadata: dict = field(default_factory=dict)
    masks: object | None = None
    landmark_vertices: np.ndarray | None = None

    @property
    def deltas(self) -> np.ndarray:
        """(K, V, 3) float32: ``shapes - neutral``, the morph-target offsets."""
        return (self.shapes - self.neutral[None]).astype(np.float32)

    # ------------------------------------------------------------------ run time

    @classmethod
    def load(cls, rig_dir: str | Path, *, textures: bool = True) -> Rig:
        """Read a rig folder written by ``scanrig build``.

        Parameters
        ----------
        rig_dir : path-like
            RIG_DIR with ``rig.json``, ``shapes/<name>.obj`` for the neutral and
            every expression, ``textures/<name>.png`` and (optionally)
            ``masks/``.
        textures : bool
            Read the textures (False: ``neutral_texture`` and ``textures`` are
            empty, :meth:`texture` raises; faster, for puppeteering).

        Raises
        ------
        scanrig.errors.InputError
            Naming the missing or malformed file.
        """

        rig_dir = Path(rig_dir)
        manifest_path = rig_dir / "rig.json"
        if not rig_dir.is_dir():
            raise InputError(rig_dir, "rig folder not found")
        if not manifest_path.is_file():
            raise InputError(manifest_path, "not found: not a scanrig rig folder (build one with `scanrig build`)")
        try:
            meta = json.loads(manifest_path.read_text(encoding="utf-8"))
            names = meta["expressions"]
            if not (isinstance(names, list) and all(isinstance(n, str) for n in names)):
                raise TypeError("'expressions' must be a list of names")
            mm_per_unit = meta.get("mm_per_unit", 1.0)
            if isinstance(mm_per_unit, bool) or not (isinstance(mm_per_unit, (int, float))
                                                     and 0 < mm_per_unit < 1e300):
                raise ValueError("'mm_per_unit' must be a positive number")
        except (OSError, ValueError, KeyError, TypeError) as exc:  # ValueError: bad UTF-8 or JSON too
            raise InputError(manifest_path, f"unreadable rig manifest ({str(exc)[:200]})") from None
        if len(set(names)) != len(names):
            raise InputError(manifest_path, "expression names are not unique")
        for n in names:
            if not _SAFE_NAME.fullmatch(n):
                raise InputError(manifest_path, f"expression name {n!r} is not a plain file name")
        neutral_name = str(meta.get("neutral", "neutral"))
        candidates = [rig_dir / "shapes" / "neutral.obj", rig_dir / "shapes" / f"{neutral_name}.obj"]
        neutral_obj = next((c for c in candidates if c.is_file()), candidates[0])
        if not neutral_obj.is_file():
            raise InputError(neutral_obj, "the rig's neutral shape is missing")
        verts, faces, texcoords, face_tex = read_obj(neutral_obj)
        if texcoords is None:
            raise InputError(neutral_obj, "has no texture coordinates")
        uv = np.zeros((len(verts), 2), np.float64)
        uv[faces.ravel()] = texcoords[face_tex.ravel()]
        if not np.allclose(uv[faces.ravel()], texcoords[face_tex.ravel()], atol=1e-6):
            raise InputError(neutral_obj, "has UV seams (a vertex with two UVs): the rig needs one UV per vertex")
        shapes = np.empty((len(names), len(verts), 3), np.float32)
        for k, n in enumerate(names):
            shapes[k] = _read_obj_vertices(rig_dir / "shapes" / f"{n}.obj", len(verts), neutral_obj)
        if textures:
            tex_dir = rig_dir / "textures"
            t0_path = next((p for p in (tex_dir / "neutral.png", tex_dir / f"{neutral_name}.png") if p.is_file()),
                           tex_dir / "neutral.png")
            t0 = read_image_uint8(t0_path)
            texs = np.empty((len(names), *t0.shape), np.uint8)
            for k, n in enumerate(names):
                img = read_image_uint8(tex_dir / f"{n}.png")
                if img.shape != t0.shape:
                    raise InputError(tex_dir / f"{n}.png", f"is {img.shape[1]}x{img.shape[0]}, the neutral "
                                     f"texture {t0.shape[1]}x{t0.shape[0]}: textures must share one size")
                texs[k] = img
        else:
            t0 = np.zeros((0, 0, 3), np.uint8)
            texs = np.zeros((len(names), 0, 0, 3), np.uint8)
        lmv = meta.get("landmark_vertices")
        landmark_vertices = None
        if lmv is not None:
            try:
                if not isinstance(lmv, list) or not all(i is None or type(i) is int for i in lmv):
                    raise TypeError
                landmark_vertices = np.array([-1 if i is None else i for i in lmv], np.int64)
            except (TypeError, ValueError, OverflowError):
                raise InputError(manifest_path, "'landmark_vertices' must be 68 vertex indices (or null)") from None
            if (landmark_vertices.shape != (68,) or landmark_vertices.max() >= len(verts)
                    or landmark_vertices.min() < -1):
                raise InputError(manifest_path, f"'landmark_vertices' must be 68 indices below {len(verts)}")
        rig = cls(names=names, neutral=verts.astype(np.float32), shapes=shapes, faces=faces.astype(np.int32),
                  uv=uv.astype(np.float32), neutral_texture=t0, textures=texs,
                  unit=str(meta.get("unit", "unit")), mm_per_unit=float(mm_per_unit),
                  metadata=meta, landmark_vertices=landmark_vertices)
        rig.masks = load_masks(rig_dir, meta, names, rig.uv)
        return rig

    def index(self, name: str) -> int:
        """Position of expression ``name`` in :attr:`names` (exact, else by :func:`canonical_name`).

        Raises
        ------
        KeyError
            If the rig has no such expression.
        """
        found = self._runtime()["lookup"](name)
        if found is None:
            raise KeyError(f"the rig has no expression {name!r} (it has: {', '.join(self.names)})")
        return found

    def weight_vector(self, weights, *, strict: bool = True) -> np.ndarray:
        """Weights as a (K,) float32 array in :attr:`names` order, clamped to [0, 1].

        Parameters
        ----------
        weights : mapping or array-like
            ``{name: weight}`` (missing expressions are 0; names matched as in
            :meth:`index`) or K numbers.
        strict : bool
            Raise on names the rig does not have (else they are ignored).

        Raises
        ------
        ValueError
            Wrong array length, a weight that is not a finite number (NaN
            would otherwise spread through every vertex), or unknown names
            when ``strict`` (with the closest names the rig has).
        """
        k = len(self.names)
        if isinstance(weights, Mapping):
            w = np.zeros(k, np.float32)
            lookup = self._runtime()["lookup"]
            unknown = []
            for name, value in weights.items():
                i = lookup(str(name))
                if i is None:
                    unknown.append(str(name))
                else:
                    w[i] = _finite_weight(value, name)
            if unknown and strict:
                hints = [f"{u!r} (did you mean {', '.join(map(repr, close))}?)" if close else repr(u)
                         for u in unknown for close in [difflib.get_close_matches(u, self.names, n=2, cutoff=0.6)]]
                raise ValueError(f"unknown expression(s) {', '.join(hints)}; the rig has: {', '.join(self.names)}")
        else:
            w = np.asarray(weights, dtype=np.float32).reshape(-1)
            if w.shape != (k,):
                raise ValueError(f"expected {k} weights (one per expression, in rig.names order), got {w.size}")
            bad = np.flatnonzero(~np.isfinite(w))
            if bad.size:
                raise ValueError(f"weight of {self.names[bad[0]]!r} is {w[bad[0]]}: weights must be finite numbers")
        return np.clip(w, 0.0, 1.0).astype(np.float32)

    def vertex_masks(self) -> np.ndarray:
        """(K, V) float32 per-vertex masks ``m_k`` (all ones for an unmasked rig)."""
        return self._runtime()["vmask"]

    def evaluate(self, weights, *, masks: bool = True, out: np.ndarray | None = None) -> np.ndarray:
        """Vertices of the blended shape, (V, 3) float32.

        ``f = b0 + sum_k w_k m_k (b_k - b0)`` (equation 3 of the paper), or
        equation 1 (no masks) with ``masks=False`` or for an unmasked rig.
        One matrix-vector product over precomputed (masked) offsets (about
        0.4 ms for 50 expressions of 15k vertices on one core).
        """
        w = self.weight_vector(weights)
        rt = self._runtime()
        d = rt["masked"] if (masks and self.masks is not None) else rt["flat"]
        if out is None:
            out = np.empty(rt["base"].shape, np.float32)
        # einsum, not BLAS: one thread, so no latency spikes from BLAS threads waiting for a busy core
        np.einsum("k,kn->n", w, d, out=out.reshape(-1))
        out.reshape(-1)[:] += rt["base"].reshape(-1)
        return out.reshape(-1, 3)

    def texture_mask(self, k: int) -> np.ndarray:
        """Expression ``k``'s mask in the texture layout, (S, S) float32 (ones without masks)."""
        rt = self._runtime()
        size = self.neutral_texture.shape[0]
        cache = rt["tmask"]
        if k not in cache:
            cache[k] = (self.masks.texture_mask(k, size) if self.masks is not None
                        else np.ones((size, size), np.float32))
        return cache[k]

    def texture(self, weights, *, masks: bool = True) -> np.ndarray:
        """The blended texture, (S, S, 3) float32 in [0, 1] (sRGB values, like the inputs).

        ``T = T0 + sum_k w_k M_k (T_k - T0)`` with ``M_k`` expression ``k``'s
        mask image (1 with ``masks=False``); only expressions with a non-zero
        weight cost anything.
        """
        if self.neutral_texture.size == 0:
            raise ValueError("this rig was loaded without textures (Rig.load(..., textures=True))")
        w = self.weight_vector(weights)
        t0 = as_unit_float(self.neutral_texture)
        out = t0.copy()
        for k in np.flatnonzero(w > 0):
            d = as_unit_float(self.textures[k]) - t0
            if masks and self.masks is not None:
                d *= (w[k] * self.texture_mask(int(k)))[..., None]
            else:
                d *= w[k]
            out += d
        return np.clip(out, 0.0, 1.0, out=out)

    def landmarks(self, weights=None, *, masks: bool = True) -> np.ndarray:
        """(68, 3) float32 positions of the landmark vertices (NaN where unknown) for ``weights``
        (the neutral when None)."""
        if self.landmark_vertices is None:
            raise ValueError("the rig has no landmark vertices (rig.json['landmark_vertices'])")
        verts = self.neutral if weights is None else self.evaluate(weights, masks=masks)
        idx = self.landmark_vertices
        out = np.full((68, 3), np.nan, np.float32)
        out[idx >= 0] = verts[idx[idx >= 0]]
        return out

    def baked(self, *, masks: bool = True, textures: bool = True) -> Rig:
        """The equivalent rig without masks: ``b_k' = b0 + m_k (b_k - b0)`` and
        ``T_k' = T0 + M_k (T_k - T0)``, so equation 1 on it equals equation 3 on
        this rig (what a glTF player, which knows no masks, should be given).
        A rig without masks (or ``masks=False``) is returned as a copy.

        ``textures=False`` bakes the shapes only and leaves ``textures`` this
        rig's (unmasked): for a caller that bakes them one at a time with
        :meth:`baked_texture` (K baked copies at 1024x1024 weigh 12.6 MB each).
        """
        meta = dict(self.metadata)
        if not masks or self.masks is None:
            return replace(self, metadata=meta)
        m = self.vertex_masks()
        shapes = (self.neutral[None] + m[..., None] * self.deltas).astype(np.float32)
        texs = self.textures
        if textures and self.neutral_texture.size:
            texs = np.empty_like(self.textures, dtype=np.float32)
            for k in range(len(self.names)):
                texs[k] = self.baked_texture(k)
        meta["masks_baked"] = True
        return replace(self, shapes=shapes, textures=texs, masks=None, metadata=meta)

    def baked_texture(self, k: int) -> np.ndarray:
        """Expression ``k``'s texture with its mask baked in, ``T0 + M_k (T_k - T0)``,
        (S, S, 3) float32 (a float copy of ``textures[k]`` for a rig without masks).

        Unlike :meth:`texture_mask`, keeps no mask image: an exporter bakes every
        expression once, and K kept masks would weigh as much as the textures.
        """
        tex = as_unit_float(self.textures[k])
        if self.masks is None or not self.neutral_texture.size:
            return tex.copy()
        t0 = as_unit_float(self.neutral_texture)
        mask = self._runtime()["tmask"].get(k)
        if mask is None:
            mask = self.masks.texture_mask(k, t0.shape[0])
        return t0 + mask[..., None] * (tex - t0)

    def _runtime(self) -> dict:
        """Precomputed arrays for :meth:`evaluate` (rebuilt when the arrays are replaced)."""
        key = (id(self.neutral), id(self.shapes), id(self.masks), tuple(self.names), self.shapes.shape)
        rt = self.__dict__.get("_rt")
        if rt is not None and rt["key"] == key:
            return rt
        k, v = len(self.names), len(self.neutral)
        flat = np.ascontiguousarray(self.deltas.reshape(k, v * 3), dtype=np.float32)
        if self.masks is not None:
            vmask = np.asarray(self.masks.vertex, np.float32)
            if vmask.shape != (k, v):
                raise ValueError(f"rig.masks.vertex has shape {vmask.shape}, expected {(k, v)}")
            masked = np.ascontiguousarray((self.deltas * vmask[..., None]).reshape(k, v * 3), dtype=np.float32)
        else:
            vmask = np.ones((k, v), np.float32)
            masked = flat
        exact = {n: i for i, n in enumerate(self.names)}
        canon: dict[str, int | None] = {}
        for i, n in enumerate(self.names):
            c = canonical_name(n)
            canon[c] = None if c in canon else i  # ambiguous canonical names need the exact spelling

        def lookup(name: str) -> int | None:
            if name in exact:
                return exact[name]
            return canon.get(canonical_name(name))

        rt = {"key": key, "flat": flat, "masked": masked, "vmask": vmask,
              "base": np.ascontiguousarray(self.neutral, dtype=np.float32).copy(), "lookup": lookup, "tmask": {}}
        self.__dict__["_rt"] = rt
        return rt


_SAFE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*")
#: The expression and scan names a rig accepts (``fullmatch``): ASCII letters, digits and ``_``,
#: then also ``.`` and ``-``; the build checks scan names against it before any work.
SAFE_NAME_PATTERN = _SAFE_NAME


def _read_obj_vertices(path: Path, n_expected: int, neutral: Path) -> np.ndarray:
    """The ``v`` lines of an OBJ as (N, 3) float32 (fast path for the rig's shapes); ``n_expected``
    is the vertex count of the ``neutral`` OBJ (named in the error when they differ: either may be
    the damaged one)."""

    if not path.is_file():
        raise InputError(path, "shape file missing (every expression in rig.json needs shapes/<name>.obj)")
    try:
        text = path.read_text()
        rows = [line[2:] for line in text.splitlines() if line.startswith("v ")]
        vals = np.array(" ".join(rows).split(), dtype=np.float64)
    except (OSError, ValueError) as exc:  # ValueError: not UTF-8, or a field that is not a number
        raise InputError(path, f"cannot read its vertices ({str(exc)[:200]})") from None
    if rows and (vals.size % len(rows) or vals.size // len(rows) < 3):
        raise InputError(path, f"damaged or truncated: its {len(rows)} 'v' lines hold {vals.size} numbers, "
                         "not 3 (x y z) each")
    verts = vals.reshape(len(rows), -1)[:, :3] if rows else np.zeros((0, 3))
    if len(verts) != n_expected:
        raise InputError(path, f"has {len(verts)} vertices, the neutral ({neutral.name}) {n_expected}: every shape "
                         "must share the neutral's vertex count and order")
    if not np.isfinite(verts).all():
        raise InputError(path, "vertices with NaN or infinite coordinates")
    return verts.astype(np.float32)


def _finite_weight(value, name) -> float:
    """``value`` as a float, refusing NaN, infinities and non-numbers (naming expression ``name``)."""
    try:
        w = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"weight of {name!r} is {value!r}: weights must be numbers") from None
    if not np.isfinite(w):
        raise ValueError(f"weight of {name!r} is {w}: weights must be finite numbers")
    return w


def face_view(rig) -> dict:
    """How to look at the face, in glb coordinates (metres): ``target`` (centre), ``right``
    (the subject's right-to-left eye direction, i.e. screen right), ``up`` and ``forward``
    (out of the face, towards the viewer), ``radius``.  From the landmark vertices when the
    rig has them, else the file's axes (+y up, +z forward)."""
    scale = rig.mm_per_unit / 1000.0
    verts = np.asarray(rig.neutral, np.float64) * scale
    lo, hi = verts.min(0), verts.max(0)
    centre = 0.5 * (lo + hi)
    radius = float(0.5 * np.linalg.norm(hi - lo))
    right, up, fwd = np.eye(3)
    lmv = rig.landmark_vertices
    if lmv is not None and (lmv[36:48] >= 0).all() and (lmv[48:68] >= 0).sum() >= 4:
        lm = verts[lmv.clip(0)]
        er, el = lm[36:42].mean(0), lm[42:48].mean(0)
        mouth = lm[48:68][lmv[48:68] >= 0].mean(0)
        x = el - er
        x /= np.linalg.norm(x)
        y = 0.5 * (er + el) - mouth
        y -= x * (x @ y)
        if np.linalg.norm(y) > 1e-9:
            y /= np.linalg.norm(y)
            z = np.cross(x, y)
            right, up, fwd = x, y, z
            centre = 0.5 * (0.5 * (er + el) + mouth)
    return {"target": centre.round(6).tolist(), "right": np.round(right, 6).tolist(),
            "up": np.round(up, 6).tolist(), "forward": np.round(fwd, 6).tolist(), "radius": round(radius, 6)}
