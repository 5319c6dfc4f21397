"""Synthetic rigs written in the RIG_DIR layout, for the runtime, viewer and puppet tests.

* :func:`make_grid_rig`: a curved grid "face" with procedural textures and a
  procedural 68-point landmark layout; expressions with known, localised motion
  (one of them, ``leaky``, moves both the left eye and the mouth, and its mask is
  overridden to the left eye only).
* :func:`make_photo_rig`: a virtual subject that looks like a face to dlib: the
  public-domain astronaut portrait (``skimage.data.astronaut``) on a height-field
  mesh, landmark vertices placed exactly at dlib's landmarks on the photo, and
  expressions made by moving the mesh around those landmarks (so a render of the
  rig with known weights is a video of a face whose landmarks move).

Both write ``rig.glb`` (scanrig.export), ``shapes/``, ``textures/``, ``masks/``
and ``rig.json`` with ``landmark_vertices`` and ``masks``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from scanrig import export, masks
from scanrig.rig import Rig
from scanrig.scans import write_textured_obj


def _grid(n: int, lo: float, hi: float):
    xs = np.linspace(lo, hi, n)
    gx, gy = np.meshgrid(xs, xs[::-1])  # row 0 at the top (+y)
    ids = np.arange(n * n).reshape(n, n)
    a, b, c, d = ids[:-1, :-1], ids[:-1, 1:], ids[1:, :-1], ids[1:, 1:]
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    return gx.ravel(), gy.ravel(), faces.astype(np.int32)


def template_landmarks() -> np.ndarray:
    """A procedural iBUG 68-point layout in mm, +x = subject's left, +y up, centred on the face."""
    pts = np.zeros((68, 2))
    t = np.linspace(0, 1, 17)
    ang = np.pi * (1.1 + 0.8 * t)  # jaw: from the subject's right (-x), under the chin, to the left
    pts[0:17] = np.stack([47 * np.cos(ang), -5 + 50 * np.sin(ang)], 1)
    pts[17:22] = np.stack([np.linspace(-38, -9, 5), 25 + 3 * np.sin(np.linspace(0, np.pi, 5))], 1)
    pts[22:27] = np.stack([np.linspace(9, 38, 5), 25 + 3 * np.sin(np.linspace(0, np.pi, 5))], 1)
    pts[27:31] = np.stack([np.zeros(4), np.linspace(13, -6, 4)], 1)
    pts[31:36] = np.stack([np.linspace(-8, 8, 5), -11 + np.array([1, 0, -1, 0, 1])], 1)

    def eye(cx, _):
        w, h = 7.0, 3.0  # iBUG order runs clockwise in the image for both eyes
        xs = np.array([-w, -3, 3, w, 3, -3])
        ys = np.array([0, h, h, 0, -h, -h])
        return np.stack([cx + xs, 13 + ys], 1)

    pts[36:42] = eye(-20, True)   # right eye: 36 outer (-x side), 39 inner
    pts[42:48] = eye(20, True)    # left eye: 42 inner, 45 outer
    mouth_x = np.array([-18, -11, -4, 0, 4, 11, 18, 11, 4, 0, -4, -11])
    mouth_y = np.array([0, 4, 6, 5, 6, 4, 0, -5, -7, -7, -7, -5])
    pts[48:60] = np.stack([mouth_x, -28 + mouth_y], 1)
    inner_x = np.array([-14, -5, 0, 5, 14, 5, 0, -5])
    inner_y = np.array([0, 2, 2, 2, 0, -2, -2, -2])
    pts[60:68] = np.stack([inner_x, -28 + inner_y], 1)
    return pts


def _gauss(x, y, cx, cy, r):
    return np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * r * r))


def _write_rig(out: Path, rig: Rig, region_masks: dict, *, overrides=None, extra_meta=None) -> Rig:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ms = masks.assign_masks(rig.neutral, rig.shapes, rig.uv, region_masks, names=rig.names, overrides=overrides)
    rig.masks = ms
    export.write_glb(out / "rig.glb", rig)
    export.write_shapes(out, rig)
    meta = {"neutral": "neutral", "expressions": list(rig.names), "unit": rig.unit,
            "mm_per_unit": rig.mm_per_unit, "landmark_vertices": [int(i) for i in rig.landmark_vertices],
            "masks": masks.write_masks(out, rig.names, ms)}
    meta.update(extra_meta or {})
    rig.metadata = meta
    (out / "rig.json").write_text(json.dumps(meta, indent=1))
    return rig


def make_grid_rig(out: str | Path, *, n: int = 81, size: int = 256, mask_size: int = 128) -> Rig:
    """The grid rig (see the module docstring); returns the Rig as written (with masks)."""
    x, y, faces = _grid(n, -60.0, 60.0)
    z = 35.0 * np.sqrt(np.clip(1 - (x / 90) ** 2 - (y / 110) ** 2, 0, None))
    neutral = np.stack([x, y, z], 1).astype(np.float32)
    uv = np.stack([(x + 60) / 120, (y + 60) / 120], 1).astype(np.float32)
    lm = template_landmarks()
    lmv = np.array([int(np.argmin((x - px) ** 2 + (y - py) ** 2)) for px, py in lm])

    def disp(dx=0.0, dy=0.0, dz=0.0, *, at, r):
        g = _gauss(x, y, at[0], at[1], r)[:, None]
        return np.array([dx, dy, dz])[None] * g

    eye_l = lm[42:48].mean(0)
    mouth = lm[48:60].mean(0)
    shapes = {
        "eyeBlink_L": disp(0, -4, -1, at=eye_l + [0, 2], r=6),
        "mouthSmile": disp(0, 4, 0, at=lm[48], r=7) + disp(0, 4, 0, at=lm[54], r=7),
        "browInnerUp": disp(0, 5, 0, at=(0, 27), r=10),
        "jawOpen": np.stack([np.zeros_like(x), -10 * np.clip((mouth[1] - y) / 20, 0, 1)
                             * np.exp(-(x / 40) ** 2), np.zeros_like(x)], 1),
        "leaky": disp(0, -4, 0, at=eye_l, r=6) + disp(0, -5, 0, at=mouth, r=8),
    }
    names = list(shapes)
    shape_arr = np.stack([neutral + shapes[k] for k in names]).astype(np.float32)

    # Textures: a skin-coloured face with darker eyes, brows and mouth; each expression tints
    # where it moves (so texture blending shows).
    ys, xs = np.mgrid[0:size, 0:size]
    tx = (xs + 0.5) / size * 120 - 60
    ty = 60 - (ys + 0.5) / size * 120
    base = np.ones((size, size, 3), np.float32) * np.array([0.86, 0.68, 0.58], np.float32)
    base += (0.05 * np.sin(tx / 3.0) * np.cos(ty / 4.0))[..., None]  # texture detail
    for c in (lm[36:42].mean(0), eye_l):
        base[_gauss(tx, ty, c[0], c[1], 3.5) > 0.5] = (0.25, 0.2, 0.2)
    for b in (lm[17:22], lm[22:27]):
        for p in b:
            base[_gauss(tx, ty, p[0], p[1], 2.5) > 0.5] = (0.35, 0.25, 0.2)
    base[_gauss(tx, ty, mouth[0], mouth[1], 5) > 0.5] = (0.7, 0.3, 0.3)
    tints = {"eyeBlink_L": (eye_l, 8, (-0.3, -0.2, -0.1)), "mouthSmile": (mouth, 14, (0.1, -0.15, -0.15)),
             "browInnerUp": ((0, 27), 12, (-0.15, -0.1, 0.2)), "jawOpen": (mouth - [0, 10], 14, (-0.2, -0.2, 0.0)),
             "leaky": (eye_l, 8, (0.0, 0.2, -0.2))}
    textures = []
    for k in names:
        c, r, col = tints[k]
        g = _gauss(tx, ty, c[0], c[1], r)[..., None]
        textures.append(np.clip(base + g * np.array(col, np.float32), 0, 1))
    rig = Rig(names=names, neutral=neutral, shapes=shape_arr, faces=faces, uv=uv,
              neutral_texture=np.clip(base, 0, 1).astype(np.float32),
              textures=np.stack(textures).astype(np.float32), unit="mm", mm_per_unit=1.0,
              landmark_vertices=lmv)
    lm_uv = np.stack([(lm[:, 0] + 60) / 120, (lm[:, 1] + 60) / 120], 1)
    region = masks.make_region_masks(lm_uv, size=mask_size)
    return _write_rig(out, rig, region, overrides={"leaky": ["eye_L"]})


# --------------------------------------------------------------------------------------
# The photo subject
# --------------------------------------------------------------------------------------

_PHOTO_CACHE: dict = {}


def photo_landmarks():
    """(image 512x512x3 uint8, (68, 2) dlib landmarks) of the astronaut portrait."""
    if "photo" not in _PHOTO_CACHE:
        from skimage import data

        from scanrig.landmarks import DlibDetector

        img = data.astronaut()
        pts = DlibDetector().detect(img)
        assert pts is not None, "dlib found no face in skimage's astronaut"
        _PHOTO_CACHE["photo"] = (img, pts)
    return _PHOTO_CACHE["photo"]


PHOTO_EXPRESSIONS = ("jawOpen", "mouthSmile_L", "mouthSmile_R", "eyeBlink_L", "eyeBlink_R", "browInnerUp",
                     "mouthPucker", "cheekPuff")


def to_u8(img):
    return np.clip(np.rint(img * 255), 0, 255).astype(np.uint8)


def make_photo_rig(out: str | Path, *, n: int = 110, size: int = 512, mask_size: int = 256,
                   expressions=PHOTO_EXPRESSIONS) -> Rig:
    """The photo rig (see the module docstring), in mm, +x = subject's left, +y up, +z forward.

    ``cheekPuff`` moves the cheeks mostly in depth, which frontal 2D landmarks hardly see
    (an expression that does not move landmarks).
    """
    import cv2

    img, pts = photo_landmarks()
    c = pts.mean(0)
    side = 2.1 * float((pts.max(0) - pts.min(0)).max())
    x0, y0 = c - side / 2
    scale_px = size / side
    # crop + resize the photo into the texture (affine, so landmark pixels map exactly)
    m = np.array([[scale_px, 0, -x0 * scale_px + 0.5 * scale_px - 0.5],
                  [0, scale_px, -y0 * scale_px + 0.5 * scale_px - 0.5]])
    tex = cv2.warpAffine(img, m, (size, size), flags=cv2.INTER_AREA if scale_px < 1 else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT).astype(np.float32) / 255.0
    lm_tex = pts @ m[:, :2].T + m[:, 2]  # landmark texture pixels
    iod_px = float(np.linalg.norm(lm_tex[42:48].mean(0) - lm_tex[36:42].mean(0)))
    mm_per_px = 63.0 / iod_px
    centre = lm_tex[[27, 28, 29, 30, 33, 51, 57, 8]].mean(0)

    # grid over the texture, with the nearest vertex of every landmark moved onto it
    g = np.linspace(0, size - 1, n)
    gx, gy = np.meshgrid(g, g)
    px, py = gx.ravel().copy(), gy.ravel().copy()
    ids = np.arange(n * n).reshape(n, n)
    a, b, cc, d = ids[:-1, :-1], ids[:-1, 1:], ids[1:, :-1], ids[1:, 1:]
    faces = np.concatenate([np.stack([a, cc, b], -1).reshape(-1, 3), np.stack([b, cc, d], -1).reshape(-1, 3)])
    lmv = np.empty(68, np.int64)
    used = set()
    for i, (lx, ly) in enumerate(lm_tex):
        order = np.argsort((px - lx) ** 2 + (py - ly) ** 2)
        j = next(int(o) for o in order if int(o) not in used)
        used.add(j)
        px[j], py[j] = lx, ly
        lmv[i] = j
    X = (px - centre[0]) * mm_per_px
    Y = -(py - centre[1]) * mm_per_px
    lm_mm = np.stack([(lm_tex[:, 0] - centre[0]) * mm_per_px, -(lm_tex[:, 1] - centre[1]) * mm_per_px], 1)
    nose = lm_mm[30]
    Z = 45.0 * np.sqrt(np.clip(1 - (X / 85) ** 2 - ((Y + 5) / 115) ** 2, 0, None))
    Z += 16.0 * np.exp(-(X - nose[0]) ** 2 / (2 * 8 ** 2) - (Y - nose[1] - 10) ** 2 / (2 * 16 ** 2))
    neutral = np.stack([X, Y, Z], 1)
    uv = np.stack([(px + 0.5) / size, 1 - (py + 0.5) / size], 1)

    def g2(cx, cy, r):
        return np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * r * r))

    mouth = lm_mm[48:68].mean(0)
    upper_lip, lower_lip = lm_mm[[62]].mean(0), lm_mm[[66]].mean(0)
    chin = lm_mm[8]
    jaw_w = 0.5 * abs(lm_mm[12, 0] - lm_mm[4, 0])
    # jawOpen: everything below the lips' contact line moves down (fading out below the chin and
    # towards the jaw's sides)
    split = 0.5 * (upper_lip[1] + lower_lip[1])
    ramp = np.clip((split - Y) / 2.5, 0, 1)
    fade = np.exp(-np.clip(chin[1] - Y, 0, None) ** 2 / (2 * 12 ** 2)) * np.exp(-(np.abs(X - mouth[0]) / (jaw_w * 1.15)) ** 4)
    disp = {}
    disp["jawOpen"] = np.stack([0 * X, -13 * ramp * fade, -4 * ramp * fade], 1)
    for nm, corner in (("mouthSmile_L", lm_mm[54]), ("mouthSmile_R", lm_mm[48])):
        s = np.sign(corner[0] - mouth[0])
        w = g2(*corner, 11)
        disp[nm] = np.stack([4.5 * s * w, 5.5 * w, 1.0 * w], 1)
    for nm, eye in (("eyeBlink_L", lm_mm[42:48]), ("eyeBlink_R", lm_mm[36:42])):
        ec = eye.mean(0)  # the lids close onto the eye's lower third
        w = np.exp(-((X - ec[0]) / 13) ** 4 - ((Y - ec[1]) / 9) ** 4)
        disp[nm] = np.stack([0 * X, -0.8 * (Y - ec[1] + 1.0) * w, 0 * X], 1)
    brow = lm_mm[17:27]
    bc = brow.mean(0)
    wb = np.exp(-((X - bc[0]) / 40) ** 4 - ((Y - bc[1]) / 9) ** 2)
    disp["browInnerUp"] = np.stack([0 * X, 7 * wb, 1.0 * wb], 1)
    wm = g2(*mouth, 14)
    disp["mouthPucker"] = np.stack([-0.5 * (X - mouth[0]) * wm, 0 * X, 8 * wm], 1)
    wc = g2(mouth[0] - 35, mouth[1] + 8, 12) + g2(mouth[0] + 35, mouth[1] + 8, 12)
    disp["cheekPuff"] = np.stack([0 * X, 0 * X, 9 * wc], 1)  # out of the face plane only

    names = list(expressions)
    shapes = np.stack([neutral + disp[k] for k in names]).astype(np.float32)
    # expression textures: the photo, slightly flushed where the expression moves
    ys, xs = np.mgrid[0:size, 0:size]
    tX = (xs - centre[0]) * mm_per_px
    tY = -(ys - centre[1]) * mm_per_px
    textures = []
    for k in names:
        mag = np.linalg.norm(disp[k], axis=1)
        cx, cy = (np.average(X, weights=mag + 1e-9), np.average(Y, weights=mag + 1e-9))
        w = np.exp(-((tX - cx) ** 2 + (tY - cy) ** 2) / (2 * 15 ** 2))[..., None]
        t_k = np.clip(tex * (1 - 0.12 * w) + w * np.array([0.12, 0.0, 0.0]), 0, 1)
        if k.startswith("eyeBlink"):  # closed lids: skin over the eye
            eye = lm_tex[42:48] if k.endswith("_L") else lm_tex[36:42]
            hole = np.zeros((size, size), np.uint8)
            cv2.fillPoly(hole, [np.rint(eye * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)
            hole = cv2.dilate(hole, np.ones((5, 5), np.uint8))
            skin = cv2.inpaint(to_u8(t_k), hole, 7, cv2.INPAINT_TELEA).astype(np.float32) / 255.0
            a = cv2.GaussianBlur(hole.astype(np.float32) / 255.0, (0, 0), 1.5)[..., None]
            t_k = t_k * (1 - a) + a * skin * 0.92
        if k == "jawOpen":  # the band between the lips, stretched open, shows the mouth's dark inside
            inner = np.zeros((size, size), np.uint8)
            cv2.fillPoly(inner, [np.rint(lm_tex[60:68] * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)
            inner = cv2.GaussianBlur(inner.astype(np.float32) / 255.0, (0, 0), 1.0)[..., None]
            t_k = t_k * (1 - inner) + inner * np.array([0.12, 0.04, 0.05])
        textures.append(t_k.astype(np.float32))
    rig = Rig(names=names, neutral=neutral.astype(np.float32), shapes=shapes, faces=faces.astype(np.int32),
              uv=uv.astype(np.float32), neutral_texture=tex, textures=np.stack(textures).astype(np.float32),
              unit="mm", mm_per_unit=1.0, landmark_vertices=lmv)
    lm_uv = np.stack([(lm_tex[:, 0] + 0.5) / size, 1 - (lm_tex[:, 1] + 0.5) / size], 1)
    region = masks.make_region_masks(lm_uv, size=mask_size)
    return _write_rig(out, rig, region)


def write_faceless_scan(path: str | Path) -> None:
    """A textured OBJ with no face in it (a checkered 90 mm sphere): its landmark stage must fail."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=90.0)
    v = np.asarray(sphere.vertices)
    checker = np.indices((64, 64)).sum(axis=0) % 2
    write_textured_obj(path, v, np.asarray(sphere.faces), 0.5 + 0.5 * v[:, :2] / 90.0,
                       np.repeat(checker[..., None], 3, axis=2).astype(np.float32))
