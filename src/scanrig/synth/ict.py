"""The ICT-FaceKit virtual subject.

Reads the converted ICT-FaceKit light face model (``ict_facekit.npz``, MIT
licence, USC ICT; see the data folder's README): a generic neutral head plus
20 identity and 53 ARKit-style expression deltas, in centimetres.  This module
makes one subject of it:

* identity: a seeded normal mix of the identity deltas (``identity_seed=None``:
  the generic head), converted to millimetres;
* parts kept: face skin, head and neck, mouth socket, eye sockets, gums and
  tongue, teeth, eyeballs (sclera and iris); dropped: lacrimal fluid, eye
  blend, eye occlusion and eyelash strips (thin transparent shells a scanner
  never sees);
* quads split into triangles and vertices split along UV seams, so ``uv`` is
  per vertex;
* albedo: the relaxed astronaut photo warped onto the face through the 68
  landmark correspondences, projected into the face and head UV tiles
  (extrapolated skin and short hair where the photo does not reach), flat
  plausible colours for the mouth socket, gums, teeth and sclera, a painted iris;
* expressions: all 53 ICT shapes under their ICT names (``browDown_L`` ...,
  ``_L`` = the subject's left), plus the core set shared with the builtin
  subject (``smile`` = both ``mouthSmile`` halves, ``blink``, ``browsUp``,
  ``puff``, ``pucker``, ``sneer``, ``smileBlink``).
"""

from __future__ import annotations

import functools
import os
import time
from pathlib import Path

import numpy as np

from ..core import InputError, vertex_normals
from . import albedo as alb
from .subject import Subject, freeze

NPZ_NAME = "ict_facekit.npz"
_DROP_MATERIALS = {"M_LacrimalFluid", "M_EyeBlend", "M_EyeOcclusion", "M_EyeLashes"}
_FIRST_DROPPED_VERTEX = 24591
# vertex ranges of the model (README)
_FACE_NARROW_END = 6706
_SKIN_END = 11248  # face skin + head and neck
_MOUTH_SOCKET = (11248, 13294)
_EYE_SOCKET = (13294, 14062)

#: Core expressions as weighted sums of ICT shapes.
COMPOSITES: dict[str, dict[str, float]] = {
    "smile": {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0},
    "blink": {"eyeBlink_L": 1.0, "eyeBlink_R": 1.0},
    "browsUp": {"browInnerUp_L": 1.0, "browInnerUp_R": 1.0, "browOuterUp_L": 1.0, "browOuterUp_R": 1.0},
    "puff": {"cheekPuff_L": 1.0, "cheekPuff_R": 1.0},
    "pucker": {"mouthPucker": 1.0},
    "sneer": {"noseSneer_L": 1.0, "noseSneer_R": 1.0},
    "smileBlink": {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0, "eyeBlink_L": 1.0, "eyeBlink_R": 1.0},
    # ARKit single names that ICT splits in halves
    "browInnerUp": {"browInnerUp_L": 1.0, "browInnerUp_R": 1.0},
    "cheekPuff": {"cheekPuff_L": 1.0, "cheekPuff_R": 1.0},
}

# atlas layout (u0, v0, u1, v1) in OBJ UV space
_FACE_RECT = (0.0, 0.25, 0.75, 1.0)
_HEAD_RECT = (0.75, 0.75, 1.0, 1.0)
_SCLERA_RECTS = {"M_ScleraLeft": (0.01, 0.005, 0.245, 0.24), "M_ScleraRight": (0.255, 0.005, 0.49, 0.24)}
_IRIS_RECT = (0.51, 0.01, 0.73, 0.23)
_FLAT_PATCHES = {  # name: (rect, RGB); the inside of the mouth is dark, as in real scans
    "mouth": ((0.76, 0.02, 0.80, 0.06), (0.07, 0.03, 0.03)),
    "gums": ((0.82, 0.02, 0.86, 0.06), (0.24, 0.09, 0.09)),
    "teeth": ((0.88, 0.02, 0.92, 0.06), (0.74, 0.70, 0.60)),
    "socket": ((0.94, 0.02, 0.98, 0.06), (0.26, 0.09, 0.08)),
}


def default_ict_dir() -> Path:
    """``$SCANRIG_ICT_DIR``, else ``<repo>/../shared/data/ict-facekit``."""
    env = os.environ.get("SCANRIG_ICT_DIR")
    if env:
        return Path(env)
    repo = Path(__file__).resolve().parents[3]
    return repo.parent / "shared" / "data" / "ict-facekit"


def ict_npz_path(ict_dir: str | Path | None = None) -> Path:
    """Path of ``ict_facekit.npz``; raises InputError naming it when missing."""
    d = Path(ict_dir) if ict_dir is not None else default_ict_dir()
    path = d / NPZ_NAME if d.suffix != ".npz" else d
    if not path.is_file():
        raise InputError(path, "ICT-FaceKit model not found (pass ict_dir=..., set SCANRIG_ICT_DIR, or place "
                               "../shared/data/ict-facekit beside the checkout)")
    return path


@functools.lru_cache(maxsize=4)
def ict_subject(ict_dir: str | None = None, identity_seed: int | None = 0, identity_scale: float = 1.0,
                albedo_size: int = 1024) -> Subject:
    """Cached :func:`load_ict` (arrays read-only)."""
    return freeze(load_ict(ict_dir, identity_seed=identity_seed, identity_scale=identity_scale,
                           albedo_size=albedo_size))


def load_ict(ict_dir: str | Path | None = None, *, identity_seed: int | None = 0, identity_scale: float = 1.0,
             albedo_size: int = 1024) -> Subject:
    """Build the ICT-FaceKit subject (see module docstring).

    Raises
    ------
    InputError
        When ``ict_facekit.npz`` is missing or unreadable (names the path).
    """

    t0 = time.perf_counter()
    path = ict_npz_path(ict_dir)
    try:
        data = np.load(path)
        neutral = np.asarray(data["neutral"], np.float64)
        uv_all = np.asarray(data["uv"], np.float64)
        faces_v = np.asarray(data["faces_v"], np.int64)
        faces_uv = np.asarray(data["faces_uv"], np.int64)
        fmat = np.asarray(data["face_material"], np.int64)
        mat_names = [str(m) for m in data["material_names"]]
        expr_names = [str(n) for n in data["expression_names"]]
        expr_deltas = np.asarray(data["expression_deltas"], np.float32)
        id_deltas = np.asarray(data["identity_deltas"], np.float32)
        lm68 = np.asarray(data["landmarks68"], np.int64)
    except Exception as exc:  # zip/npz errors, missing keys
        raise InputError(path, f"not a readable ICT-FaceKit archive ({type(exc).__name__}: {exc})") from exc

    # identity
    if identity_seed is None:
        w_id = np.zeros(len(id_deltas))
    else:
        w_id = np.random.default_rng(identity_seed).standard_normal(len(id_deltas)) * identity_scale
    base_cm = neutral + np.tensordot(w_id, id_deltas, axes=1)

    # faces kept, quads split
    drop = np.array([mat_names[m] in _DROP_MATERIALS for m in fmat])
    keep = ~drop & (faces_v.max(axis=1) < _FIRST_DROPPED_VERTEX)
    fv, fu, fm = faces_v[keep], faces_uv[keep], fmat[keep]
    quad = fv[:, 3] >= 0
    tri_v = np.concatenate([fv[:, [0, 1, 2]], fv[quad][:, [0, 2, 3]]])
    tri_u = np.concatenate([fu[:, [0, 1, 2]], fu[quad][:, [0, 2, 3]]])
    tri_m = np.concatenate([fm, fm[quad]])

    # split vertices along UV seams: one vertex per (position, uv) pair
    pairs = np.stack([tri_v.ravel(), tri_u.ravel()], axis=1)
    uniq, inverse = np.unique(pairs, axis=0, return_inverse=True)
    faces = inverse.reshape(-1, 3).astype(np.int64)
    orig = uniq[:, 0]
    uv_orig = uv_all[uniq[:, 1]]
    vmat = np.zeros(len(uniq), np.int64)
    vmat[faces.ravel()] = np.repeat(tri_m, 3)

    vertices = base_cm[orig] * 10.0
    deltas_mm = expr_deltas[:, orig] * 10.0

    # ---- atlas UVs
    uv = np.zeros((len(uniq), 2), np.float32)
    name_of = np.array(mat_names)[vmat]
    tile = np.floor(uv_orig[:, 0])
    frac = np.stack([uv_orig[:, 0] - tile, uv_orig[:, 1]], axis=1)

    def place(sel, rect, margin=0.0):
        u0, v0, u1, v1 = rect
        uv[sel, 0] = u0 + margin + frac[sel, 0] * (u1 - u0 - 2 * margin)
        uv[sel, 1] = v0 + margin + frac[sel, 1] * (v1 - v0 - 2 * margin)

    mouth = (orig >= _MOUTH_SOCKET[0]) & (orig < _MOUTH_SOCKET[1])
    eyesock = (orig >= _EYE_SOCKET[0]) & (orig < _EYE_SOCKET[1])
    face_tile = name_of == "M_Face"
    head_tile = (name_of == "M_BackHead") & ~mouth & ~eyesock
    place(face_tile, _FACE_RECT)
    place(head_tile, _HEAD_RECT, margin=0.002)
    place(np.isin(name_of, ["M_IrisLeft", "M_IrisRight"]), _IRIS_RECT)
    flat_sel = {"mouth": mouth, "gums": name_of == "M_GumsTongue", "teeth": name_of == "M_Teeth",
                "socket": eyesock}
    for key, sel in flat_sel.items():
        place(sel, _FLAT_PATCHES[key][0], margin=0.008)
    for key, rect in _SCLERA_RECTS.items():
        place(name_of == key, rect, margin=0.002)

    # ---- landmarks: the split copy on a face-tile triangle
    landmarks = np.zeros(68, np.int64)
    for i, ov in enumerate(lm68):
        cand = np.flatnonzero((orig == ov) & face_tile)
        if len(cand) == 0:
            cand = np.flatnonzero(orig == ov)
        landmarks[i] = cand[0]

    skin = orig < _SKIN_END
    face = orig < _FACE_NARROW_END

    # ---- albedo
    S = int(albedo_size)
    nrm = vertex_normals(vertices, faces)
    fmask = (face_tile | head_tile)[faces].all(axis=1)
    valid, (tpos, tnrm) = alb.rasterize_uv(uv, faces, (S, S), [vertices, nrm], face_mask=fmask)
    tnrm /= np.maximum(np.linalg.norm(tnrm, axis=-1, keepdims=True), 1e-9)
    photo = alb.align_photo(alb.neutral_photo(), vertices[landmarks, :2])
    hairline = float(vertices[landmarks[17:27], 1].max() + 32.0)
    tex = alb.bake_albedo(tpos, tnrm, valid, photo, hairline_y=hairline)
    _paint_patches(tex)
    for key, rect in _SCLERA_RECTS.items():
        sel = name_of == key
        _paint_sclera(tex, uv, faces, vertices, sel, rect)

    # ---- expressions
    expressions: dict[str, np.ndarray] = {"neutral": vertices}
    index = {n: i for i, n in enumerate(expr_names)}
    for name in ("jawOpen", *[k for k in COMPOSITES if k not in ("browInnerUp", "cheekPuff")], "mouthLeft"):
        if name in COMPOSITES:
            d = sum(w * deltas_mm[index[k]] for k, w in COMPOSITES[name].items())
        else:
            d = deltas_mm[index[name]]
        expressions[name] = vertices + d
    core = ["neutral", "jawOpen", "smile", "blink", "browsUp", "puff", "pucker", "mouthLeft", "sneer", "smileBlink"]
    expressions = {k: expressions[k] for k in core}
    for n in expr_names:
        if n not in expressions:
            expressions[n] = vertices + deltas_mm[index[n]]
    for n in ("browInnerUp", "cheekPuff"):
        expressions[n] = vertices + sum(w * deltas_mm[index[k]] for k, w in COMPOSITES[n].items())

    meta = dict(kind="ict", source=str(path), identity_seed=identity_seed, identity_scale=identity_scale,
                identity_weights=np.round(w_id, 4).tolist(), albedo_size=S,
                seconds=dict(total=round(time.perf_counter() - t0, 3)))
    subj = Subject(name="ict", vertices=vertices, faces=faces, uv=uv, albedo=tex, landmarks=landmarks, skin=skin,
                   face=face, expressions=expressions, meta=meta)
    subj.validate()
    return subj


def _paint_sclera(tex: np.ndarray, uv: np.ndarray, faces: np.ndarray, vertices: np.ndarray, sel: np.ndarray,
                  rect) -> None:
    """Paint an eyeball's sclera tile from 3D: white sclera, iris and pupil
    around the eye's forward axis (the ICT sclera shell includes the cornea
    and hides the iris mesh behind it)."""
    S = tex.shape[0]
    fmask = sel[faces].all(axis=1)
    valid, (tpos,) = alb.rasterize_uv(uv, faces, (S, S), [vertices], face_mask=fmask)
    p = vertices[sel]
    centre = 0.5 * (p.min(0) + p.max(0))
    front = p[np.argmax(p[:, 2])]
    axis = (front - centre) / np.linalg.norm(front - centre)
    q = tpos[valid] - centre
    along = q @ axis
    perp = q - along[:, None] * axis
    rho = np.linalg.norm(perp, axis=1)
    ref = np.cross(axis, [0.0, 1.0, 0.0])
    ref /= np.linalg.norm(ref)
    ang = np.arctan2(perp @ np.cross(axis, ref), perp @ ref)
    fib = 0.5 + 0.5 * np.sin(ang * 41.0) * np.sin(ang * 13.0 + 1.0)
    sclera = np.array([0.88, 0.84, 0.80]) - 0.12 * np.clip((rho - 7.0) / 5.0, 0, 1)[:, None] * np.array([0, 1, 1])
    iris = np.array([0.36, 0.24, 0.13]) * (0.8 + 0.35 * fib[:, None])
    iris *= (1.0 - 0.5 * np.clip((rho - 5.0) / 0.9, 0, 1))[:, None]
    col = np.where((rho < 5.9)[:, None], iris, sclera)
    a = np.clip((rho - 1.8) / 0.3, 0, 1)[:, None]
    col = np.where((rho < 2.2)[:, None], np.array([0.03, 0.02, 0.02]) * (1 - a) + col * a, col)
    col = np.where((along > 0)[:, None], col, sclera)
    u0, v0, u1, v1 = rect
    r0, r1 = int(round((1 - v1) * S)), int(round((1 - v0) * S))
    c0, c1 = int(round(u0 * S)), int(round(u1 * S))
    tex[valid] = col.astype(np.float32)
    # pad the tile from its texels (no bleeding of neighbouring colours at its borders)
    tex[r0:r1, c0:c1] = alb.nearest_fill(tex[r0:r1, c0:c1].copy(), valid[r0:r1, c0:c1])


def _paint_patches(tex: np.ndarray) -> None:
    """Flat colours and the painted iris into the atlas (in place)."""
    S = tex.shape[0]

    def rect_px(rect):
        u0, v0, u1, v1 = rect
        return int(round((1 - v1) * S)), int(round((1 - v0) * S)), int(round(u0 * S)), int(round(u1 * S))

    for rect, col in _FLAT_PATCHES.values():
        r0, r1, c0, c1 = rect_px(rect)
        tex[r0:r1, c0:c1] = np.asarray(col, np.float32)
    # iris: pupil, brown-hazel iris with radial fibres, dark limbus; the ICT iris tile maps the disc to [0,1]^2
    r0, r1, c0, c1 = rect_px(_IRIS_RECT)
    h, w = r1 - r0, c1 - c0
    yy, xx = np.mgrid[0:h, 0:w]
    dx, dy = (xx + 0.5) / w - 0.5, (yy + 0.5) / h - 0.5
    rad = np.hypot(dx, dy) * 2.0
    ang = np.arctan2(dy, dx)
    fib = 0.5 + 0.5 * np.sin(ang * 41.0) * np.sin(ang * 13.0 + 1.0)
    iris = np.array([0.36, 0.24, 0.13]) * (0.8 + 0.35 * fib[..., None])
    iris = iris * (1.0 - 0.45 * np.clip((rad - 0.75) / 0.25, 0, 1))[..., None]
    pupil = np.array([0.03, 0.02, 0.02])
    a = np.clip((rad - 0.26) / 0.05, 0, 1)[..., None]
    tex[r0:r1, c0:c1] = (pupil * (1 - a) + iris * a).astype(np.float32)
