"""Photoreal albedo for the virtual subjects: the astronaut portrait, its 68
dlib landmarks, piecewise-affine warps through them, and texture baking.

The albedo of a virtual subject is a real face photograph
(``skimage.data.astronaut()``, public domain) projected frontally onto the
subject's neutral surface: every texel of the subject's UV layout is
rasterised, its 3D neutral position projected orthographically into a
"frontal photo" aligned with the subject, and the photo sampled there.  Where
the photo cannot be used (outside the face hull, surfaces facing away from the
camera: sides, back of the head, neck) the colour is extrapolated smoothly
from the photo (push-pull fill on a cylindrical chart around the head) and
blended into a procedural skin/hair colour field, so texture seams do not show.

Frames: photo pixels follow OpenCV (x = column, y = row, centres at
integers).  :class:`FrontalPhoto` maps canonical millimetres (x to the
subject's left = image right, y up) to its pixels with a scale and offset.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import Delaunay

from ..core import interpolate, rasterize, sample_texture
from ..landmarks import predictor_model_path
from ..scans import uv_to_pixels

#: Canonical height (mm) of the eye line, and interpupillary distance (mm) used
#: to scale the photo (adult female mean is ~62 mm).
EYE_LEVEL_MM = 20.0
IPD_MM = 62.0


# --------------------------------------------------------------------------- photo + dlib

@functools.lru_cache(maxsize=1)
def astronaut() -> np.ndarray:
    """The astronaut portrait (Eileen Collins, NASA, public domain) as RGB
    float32 in [0, 1], shape (512, 512, 3)."""
    import skimage.data  # heavy: scikit-image, only for the built-in albedo

    img = skimage.data.astronaut().astype(np.float32) / 255.0
    img.flags.writeable = False
    return img


@functools.lru_cache(maxsize=1)
def _dlib_models():
    import dlib  # heavy: dlib loads its models on first use

    return dlib.get_frontal_face_detector(), dlib.shape_predictor(str(predictor_model_path()))


def detect_photo_landmarks(image: np.ndarray, *, upsample: int = 1) -> np.ndarray | None:
    """68 dlib landmarks (68, 2) float64 pixel (x, y) of the best face in an image.

    For photos and frontal renders (landmarks on a scan are
    :func:`scanrig.landmarks.detect_landmarks`).  ``image`` is RGB (H, W, 3)
    float in [0, 1] or uint8.  The face with the highest detector score wins
    (dlib's HOG detector returns false positives: on the astronaut photo a
    second, weaker box on the suit).  None when no face is found.
    """
    detector, predictor = _dlib_models()
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)
    img = np.ascontiguousarray(img)
    rects, scores, _ = detector.run(img, upsample, 0.0)
    if len(rects) == 0:
        return None
    best = rects[int(np.argmax(scores))]
    shape = predictor(img, best)
    return np.array([[p.x, p.y] for p in shape.parts()], dtype=np.float64)


@functools.lru_cache(maxsize=1)
def astronaut_landmarks() -> np.ndarray:
    """dlib's 68 landmarks on the astronaut photo (68, 2) pixel (x, y); cached."""
    lm = detect_photo_landmarks(astronaut(), upsample=1)
    if lm is None:  # pragma: no cover - dlib always finds this face
        raise RuntimeError("dlib found no face on skimage.data.astronaut()")
    lm.flags.writeable = False
    return lm


# --------------------------------------------------------------------------- warps

def piecewise_affine_map(src_pts: np.ndarray, dst_pts: np.ndarray, triangles: np.ndarray,
                         width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Dense piecewise-affine map from destination pixels to source pixels.

    The triangles (same connectivity in both point sets) are rasterised at their
    destination positions; each covered pixel gets the barycentric blend of the
    source positions.  Unlike a Delaunay triangulation of the destination
    points, this stays valid when destination triangles collapse (a mouth
    closing: inner-lip landmarks meeting).

    Returns ``(map_xy (H, W, 2) float32, covered (H, W) bool)``.
    """
    gb = rasterize(np.asarray(dst_pts, float), np.zeros(len(dst_pts)), triangles, width=width, height=height)
    return interpolate(gb, triangles, np.asarray(src_pts, np.float32)), gb.mask


def nearest_fill(image: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Copy into every invalid pixel the value of the nearest valid one (fast
    texture padding against bilinear bleeding across chart borders)."""

    if valid.all() or not valid.any():
        return image
    _, labels = cv2.distanceTransformWithLabels((~valid).astype(np.uint8), cv2.DIST_L2, 3,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    ys, xs = np.nonzero(valid)
    lut_y = np.zeros(labels.max() + 1, np.int64)
    lut_x = np.zeros(labels.max() + 1, np.int64)
    lut_y[labels[ys, xs]] = ys
    lut_x[labels[ys, xs]] = xs
    out = image.copy()
    inv = ~valid
    out[inv] = image[lut_y[labels[inv]], lut_x[labels[inv]]]
    return out


def warp_image(image: np.ndarray, map_xy: np.ndarray) -> np.ndarray:
    """``image`` resampled at ``map_xy`` (H, W, 2) source pixel coordinates (bilinear, border clamped)."""
    return sample_texture(image, map_xy)


def _anchors(center: np.ndarray, radius: float, width: int, height: int) -> np.ndarray:
    """Fixed points around a face (a ring plus the image border) so a landmark
    warp stays local and defined over the whole image."""
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = center + radius * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    w, h = width - 0.5, height - 0.5
    xs = np.linspace(-0.5, w, 5)
    ys = np.linspace(-0.5, h, 5)
    border = np.concatenate([np.stack([xs, np.full(5, -0.5)], 1), np.stack([xs, np.full(5, h)], 1),
                             np.stack([np.full(3, -0.5), ys[1:-1]], 1), np.stack([np.full(3, w), ys[1:-1]], 1)])
    return np.concatenate([ring, border])


def push_pull_fill(image: np.ndarray, weight: np.ndarray, *, gain: float = 4.0) -> np.ndarray:
    """Fill the low-weight parts of ``image`` (H, W, C) smoothly from the rest.

    Pyramid push-pull: weighted averages are pushed down a Gaussian pyramid and
    pulled back up, each level keeping its own colour where it has weight and
    taking the coarser level's elsewhere.  ``weight`` (H, W) in [0, 1].
    """

    img = np.asarray(image, dtype=np.float32)
    squeeze = img.ndim == 2
    if squeeze:
        img = img[..., None]
    w = np.clip(np.asarray(weight, dtype=np.float32), 0.0, 1.0)
    levels = []
    c, ww = img * w[..., None], w
    while True:
        levels.append((c, ww))
        if min(ww.shape) <= 2:
            break
        c = cv2.pyrDown(c)
        if c.ndim == 2:
            c = c[..., None]
        ww = cv2.pyrDown(ww)
    c, ww = levels[-1]
    total = ww.sum()
    out = np.broadcast_to(c.sum(axis=(0, 1)) / max(total, 1e-12), c.shape).astype(np.float32)
    for c, ww in reversed(levels):
        h, wd = ww.shape
        up = cv2.resize(out, (wd, h), interpolation=cv2.INTER_LINEAR)
        if up.ndim == 2:
            up = up[..., None]
        a = np.clip(ww * gain, 0.0, 1.0)[..., None]
        avg = c / np.maximum(ww, 1e-12)[..., None]
        out = a * avg + (1.0 - a) * up
    return out[..., 0] if squeeze else out


# --------------------------------------------------------------------------- frontal photo

@dataclass(frozen=True)
class FrontalPhoto:
    """A face photo aligned with a subject's canonical frame.

    ``pixel = ((x - 0) / mm_per_px + cx, (y0 - y) / mm_per_px + cy)`` maps
    canonical millimetres (x to the subject's left, y up) to image pixels;
    ``landmarks`` are the photo's 68 points in those pixels.
    """

    image: np.ndarray  # (H, W, 3) float32
    landmarks: np.ndarray  # (68, 2) px
    mm_per_px: float
    center_px: tuple[float, float]  # pixel of canonical (0, EYE_LEVEL_MM)

    def to_pixels(self, xy_mm: np.ndarray) -> np.ndarray:
        xy_mm = np.asarray(xy_mm, dtype=np.float64)
        cx, cy = self.center_px
        return np.stack([xy_mm[..., 0] / self.mm_per_px + cx, (EYE_LEVEL_MM - xy_mm[..., 1]) / self.mm_per_px + cy],
                        axis=-1)

    def to_mm(self, px: np.ndarray) -> np.ndarray:
        px = np.asarray(px, dtype=np.float64)
        cx, cy = self.center_px
        return np.stack([(px[..., 0] - cx) * self.mm_per_px, EYE_LEVEL_MM - (px[..., 1] - cy) * self.mm_per_px],
                        axis=-1)

    @property
    def landmarks_mm(self) -> np.ndarray:
        return self.to_mm(self.landmarks)

    def face_mask(self, *, forehead_mm: float = 34.0, feather_mm: float = 4.0) -> np.ndarray:
        """(H, W) float32 in [0, 1]: where the photo shows the face (jaw
        contour, up over the forehead to the fringe), feathered."""

        lm = self.landmarks
        up = forehead_mm / self.mm_per_px
        brows = lm[17:27][::-1] - np.array([0.0, up])
        poly = np.concatenate([lm[0:17], brows])
        h, w = self.image.shape[:2]
        mask = np.zeros((h, w), np.float32)
        cv2.fillPoly(mask, [np.rint(poly * 8).astype(np.int32)], 1.0, lineType=cv2.LINE_8, shift=3)
        s = feather_mm / self.mm_per_px
        mask = cv2.erode(mask, np.ones((3, 3), np.uint8), iterations=max(1, int(round(s))))
        return np.clip(cv2.GaussianBlur(mask, (0, 0), s), 0.0, 1.0)

    def colors(self) -> tuple[np.ndarray, np.ndarray]:
        """Median skin colour (cheeks) and hair colour (fringe above the brows), RGB."""
        lm = self.landmarks
        img = self.image
        y0, y1 = int(lm[[40, 47], 1].max() + 3), int(lm[[48, 54], 1].min() - 2)
        x_l0, x_l1 = int(lm[1, 0] + 4), int(lm[31, 0] - 4)
        x_r0, x_r1 = int(lm[35, 0] + 4), int(lm[15, 0] - 4)
        cheeks = np.concatenate([img[y0:y1, x_l0:x_l1].reshape(-1, 3), img[y0:y1, x_r0:x_r1].reshape(-1, 3)])
        skin = np.median(cheeks, axis=0) if len(cheeks) else np.array([0.8, 0.6, 0.5])
        by = lm[17:27, 1].min()
        hair_px = img[int(by - 26.0 / self.mm_per_px):int(by - 12.0 / self.mm_per_px),
                      int(lm[19, 0]):int(lm[24, 0])].reshape(-1, 3)
        hair = np.median(hair_px, axis=0) if len(hair_px) else np.array([0.35, 0.25, 0.15])
        return skin.astype(np.float32), hair.astype(np.float32)


def _photo_scale(lm: np.ndarray) -> tuple[float, np.ndarray]:
    left, right = lm[36:42].mean(axis=0), lm[42:48].mean(axis=0)
    return IPD_MM / float(np.linalg.norm(right - left)), 0.5 * (left + right)


@functools.lru_cache(maxsize=1)
def neutral_photo() -> FrontalPhoto:
    """The astronaut with her smile relaxed: eyes levelled, lips closed.

    The photo shows teeth between parted lips; a neutral face has its lips
    closed along one lip line.  A piecewise-affine warp through the 68
    landmarks moves the lower lip and chin up and the inner upper lip down
    until the inner-lip landmarks meet (the teeth collapse into the lip line),
    and lowers the mouth corners a little.  Cached.
    """
    img = np.asarray(astronaut())
    lm = np.asarray(astronaut_landmarks(), dtype=np.float64)
    h, w = img.shape[:2]
    scale, mid = _photo_scale(lm)
    # level the eye line (rotation about the mid-eye point)
    d = lm[42:48].mean(0) - lm[36:42].mean(0)
    ang = -np.arctan2(d[1], d[0])
    rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    dst = (lm - mid) @ rot.T + mid
    # close the mouth
    pairs = [(61, 67), (62, 66), (63, 65)]
    for up_i, lo_i in pairs:
        gap = dst[lo_i, 1] - dst[up_i, 1]
        meet = dst[up_i, 1] + 0.3 * gap
        dst[up_i, 1] = meet
        dst[lo_i, 1] = meet
    gap_c = float(np.mean([lm[lo, 1] - lm[up, 1] for up, lo in pairs]))
    dst[55:60, 1] -= 0.7 * gap_c
    dst[6:11, 1] -= 0.45 * gap_c
    dst[[5, 11], 1] -= 0.25 * gap_c
    lip_y = dst[62, 1]
    for i in (48, 60):
        dst[i, 1] = 0.5 * (dst[i, 1] + lip_y) + 0.6
    for i in (54, 64):
        dst[i, 1] = 0.5 * (dst[i, 1] + lip_y) + 0.6
    face_r = 1.6 * float(np.linalg.norm(lm[8] - lm[27]))
    anchors = _anchors(mid, face_r, w, h)
    src_all = np.concatenate([lm, anchors])
    dst_all = np.concatenate([dst, (anchors - mid) @ rot.T + mid])

    tris = Delaunay(src_all).simplices  # well conditioned on the open-mouth photo
    map_xy, covered = piecewise_affine_map(src_all, dst_all, tris, w, h)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    map_xy[~covered] = np.stack([xx, yy], -1)[~covered]
    out = _close_lips(warp_image(img, map_xy), dst)
    out.flags.writeable = False
    dst.flags.writeable = False
    return FrontalPhoto(image=out, landmarks=dst, mm_per_px=scale, center_px=(float(mid[0]), float(mid[1])))


def _close_lips(img: np.ndarray, lm: np.ndarray) -> np.ndarray:
    """Recolour what is left of the teeth inside the (closed) lips with lip
    colour and draw a soft lip line, so the neutral shows closed lips."""

    h, w = img.shape[:2]
    poly = np.rint(lm[48:60] * 8).astype(np.int32)
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [poly], 255, lineType=cv2.LINE_8, shift=3)
    mask = cv2.dilate(mask, np.ones((3, 3), np.uint8)) > 0
    hsv = cv2.cvtColor(np.ascontiguousarray(img, np.float32), cv2.COLOR_RGB2HSV)
    sat, val = hsv[..., 1], hsv[..., 2]
    lips = mask & (sat > 0.28)
    lip_col = np.median(img[lips], axis=0) if lips.sum() > 10 else np.array([0.75, 0.45, 0.45], np.float32)
    teeth = np.clip((val - 0.5) / 0.2, 0, 1) * np.clip((0.3 - sat) / 0.12, 0, 1) * mask
    teeth = cv2.GaussianBlur(teeth.astype(np.float32), (0, 0), 0.7)
    out = img * (1 - teeth[..., None]) + (0.85 * lip_col)[None, None] * teeth[..., None]
    line = np.zeros((h, w), np.float32)
    pts = np.array([lm[48], lm[60], lm[61], lm[62], lm[63], lm[64], lm[54]])
    cv2.polylines(line, [np.rint(pts * 8).astype(np.int32)], False, 1.0, thickness=6, lineType=cv2.LINE_AA, shift=3)
    line = cv2.GaussianBlur(line, (0, 0), 0.6) * 0.45
    out = out * (1 - line[..., None]) + (0.45 * lip_col)[None, None] * line[..., None]
    return np.clip(out, 0, 1).astype(np.float32)


def align_photo(photo: FrontalPhoto, landmarks_mm: np.ndarray) -> FrontalPhoto:
    """Warp ``photo`` so its landmarks land on a subject's frontal landmark
    positions ``landmarks_mm`` (68, 2) (canonical mm, x/y of the 3D points).

    The subject's landmarks are first brought into the photo's pixel frame by
    a least-squares similarity (so the photo keeps its own scale), then the
    photo is warped piecewise-affinely onto them.  The returned photo's
    ``to_pixels`` maps the subject's canonical millimetres to its pixels.
    """
    src = np.asarray(photo.landmarks, np.float64)
    tgt = np.asarray(landmarks_mm, np.float64)
    # similarity tgt(mm) -> photo px, fitted on the stable inner-face points
    sel = np.r_[17:48, 48, 54]
    a = np.c_[tgt[sel, 0], -tgt[sel, 1]]
    b = src[sel]
    am, bm = a.mean(0), b.mean(0)
    a0, b0 = a - am, b - bm
    u, s, vt = np.linalg.svd(a0.T @ b0)
    r = (u @ vt).T
    if np.linalg.det(r) < 0:
        vt[-1] *= -1
        r = (u @ vt).T
    k = s.sum() / (a0 ** 2).sum()
    # keep the map axis-aligned (FrontalPhoto has no rotation): drop the small rotation
    k_px = k * np.hypot(r[0, 0], r[1, 0])
    mm_per_px = 1.0 / k_px
    center = bm - k_px * (am - np.array([0.0, -EYE_LEVEL_MM]))
    out = FrontalPhoto(image=photo.image, landmarks=photo.landmarks, mm_per_px=mm_per_px,
                       center_px=(float(center[0]), float(center[1])))
    dst = out.to_pixels(tgt)
    h, w = photo.image.shape[:2]
    mid = dst[36:48].mean(0)
    anchors = _anchors(mid, 1.6 * float(np.linalg.norm(dst[8] - dst[27])), w, h)

    orig = np.asarray(astronaut_landmarks(), np.float64)
    src_all = np.concatenate([src, anchors])
    dst_all = np.concatenate([dst, anchors])
    tris = Delaunay(np.concatenate([orig, anchors])).simplices
    map_xy, covered = piecewise_affine_map(src_all, dst_all, tris, w, h)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    map_xy[~covered] = np.stack([xx, yy], -1)[~covered]
    img = warp_image(photo.image, map_xy)
    return FrontalPhoto(image=img, landmarks=dst, mm_per_px=mm_per_px, center_px=out.center_px)


# --------------------------------------------------------------------------- baking

def _value_noise(shape: tuple[int, int], rng: np.random.Generator, scales: tuple[float, ...],
                 amps: tuple[float, ...], aniso: float = 1.0) -> np.ndarray:
    """Sum of Gaussian-filtered white noise fields (unit variance each, times amp)."""

    out = np.zeros(shape, np.float32)
    for s, a in zip(scales, amps):
        n = rng.standard_normal(shape).astype(np.float32)
        n = cv2.GaussianBlur(n, (0, 0), sigmaX=s, sigmaY=s * aniso, borderType=cv2.BORDER_REFLECT)
        n /= max(float(n.std()), 1e-6)
        out += a * n
    return out


@dataclass
class CylChart:
    """A cylindrical chart around the canonical y axis for colour extrapolation."""

    width: int = 512
    height: int = 320
    y_min: float = -200.0
    y_max: float = 140.0

    def coords(self, p: np.ndarray) -> np.ndarray:
        theta = np.arctan2(p[..., 0], p[..., 2])
        x = (theta + np.pi) / (2 * np.pi) * self.width - 0.5
        y = (self.y_max - p[..., 1]) / (self.y_max - self.y_min) * self.height - 0.5
        return np.stack([x, y], -1)

    def mm_per_px(self) -> float:
        return (self.y_max - self.y_min) / self.height


def bake_albedo(texel_pos: np.ndarray, texel_nrm: np.ndarray, texel_valid: np.ndarray, photo: FrontalPhoto, *,
                hairline_y: float, seed: int = 7) -> np.ndarray:
    """Albedo of texels from their neutral 3D position and normal.

    Parameters
    ----------
    texel_pos, texel_nrm : (H, W, 3)
        Canonical-mm position and unit normal of the surface at each texel.
    texel_valid : (H, W) bool
        Texels covered by the baked charts.
    photo : FrontalPhoto
        Photo aligned with the subject (``photo.to_pixels`` of canonical mm).
    hairline_y : float
        Canonical height of the frontal hairline (procedural hair above it,
        lower on the sides and at the back).

    Returns
    -------
    (H, W, 3) float32 in [0, 1]; invalid texels are filled by push-pull so
    bilinear lookups near chart borders do not bleed.
    """

    h, w = texel_valid.shape
    pos = texel_pos[texel_valid].astype(np.float64)
    nrm = texel_nrm[texel_valid].astype(np.float64)
    px = photo.to_pixels(pos[:, :2])
    mask_img = photo.face_mask()
    m = sample_texture(mask_img[..., None], px)[:, 0]
    facing = np.clip((nrm[:, 2] - 0.02) / 0.25, 0.0, 1.0)
    inside = (px[:, 0] > 0) & (px[:, 1] > 0) & (px[:, 0] < photo.image.shape[1] - 1) & \
        (px[:, 1] < photo.image.shape[0] - 1)
    wgt = (m * facing * inside).astype(np.float32)
    col = sample_texture(photo.image, px)

    # extrapolation chart: splat confident photo texels, push-pull fill
    chart = CylChart()
    cxy = chart.coords(pos)
    ci = np.clip(np.rint(cxy).astype(int), 0, [chart.width - 1, chart.height - 1])
    conf = wgt > 0.9
    lin = ci[conf, 1] * chart.width + ci[conf, 0]
    acc = np.zeros((chart.height * chart.width, 3), np.float64)
    cnt = np.bincount(lin, minlength=chart.height * chart.width).astype(np.float64)
    for c in range(3):
        acc[:, c] = np.bincount(lin, weights=col[conf, c], minlength=chart.height * chart.width)
    cw = (cnt > 0).astype(np.float32).reshape(chart.height, chart.width)
    cimg = (acc / np.maximum(cnt, 1)[:, None]).astype(np.float32).reshape(chart.height, chart.width, 3)
    filled = push_pull_fill(cimg, cw)
    dist = cv2.distanceTransform((cw == 0).astype(np.uint8), cv2.DIST_L2, 5) * chart.mm_per_px()

    # procedural skin / hair field on the chart
    skin, hair = photo.colors()
    rng = np.random.default_rng(seed)
    tt = (np.arange(chart.width) + 0.5) / chart.width * 2 * np.pi - np.pi
    yy = chart.y_max - (np.arange(chart.height) + 0.5) / chart.height * (chart.y_max - chart.y_min)
    at = np.abs(tt)
    # hairline: at the fringe in front, above the ears at the sides, at the nape behind
    hl = np.interp(at, [0.0, 0.9, 1.35, 1.75, 2.2, np.pi],
                   [hairline_y, hairline_y - 8, EYE_LEVEL_MM + 12, EYE_LEVEL_MM + 5, -40.0, -60.0])
    hair_w = np.clip((yy[:, None] - hl[None, :]) / 8.0 + 0.5, 0.0, 1.0)
    strands = _value_noise((chart.height, chart.width), rng, (0.8, 3.0), (0.05, 0.04), aniso=5.0)
    mottle = _value_noise((chart.height, chart.width), rng, (2.0, 8.0), (0.015, 0.02))
    proc = (1 - hair_w)[..., None] * skin * (1 + mottle[..., None]) + \
        hair_w[..., None] * hair * (1 + strands[..., None])
    beta = np.clip((dist - 3.0) / 18.0, 0.0, 1.0)[..., None]
    field = (1 - beta) * filled + beta * proc
    ext = sample_texture(field.astype(np.float32), cxy)

    # fine skin grain everywhere (the photo is soft when upsampled)
    grain = _value_noise((h, w), rng, (0.7,), (0.012,))[texel_valid]
    out_vals = wgt[:, None] * col + (1 - wgt[:, None]) * ext
    out_vals = out_vals * (1 + grain[:, None])
    out = np.zeros((h, w, 3), np.float32)
    out[texel_valid] = out_vals
    out = nearest_fill(out, texel_valid)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def rasterize_uv(uv: np.ndarray, faces: np.ndarray, size: tuple[int, int], attributes: list[np.ndarray],
                 face_mask: np.ndarray | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
    """Rasterise a mesh in its UV layout (OBJ convention) at ``size`` = (W, H);
    returns the covered mask and each per-vertex attribute interpolated per texel."""

    w, h = size
    xy = uv_to_pixels(uv, w, h)
    gb = rasterize(xy, np.zeros(len(uv)), faces, width=w, height=h, face_mask=face_mask)
    return gb.mask, [interpolate(gb, faces, a) for a in attributes]


# --------------------------------------------------------------------------- lighting

#: Fixed light of the optional baked lighting, in the scan (world) frame: from
#: the upper front-right of the camera, like a window or a softbox.
LIGHT_DIR = np.array([0.45, 0.55, 0.70]) / np.linalg.norm([0.45, 0.55, 0.70])


def lambert(albedo: np.ndarray, normals: np.ndarray, *, light_dir: np.ndarray = LIGHT_DIR,
            ambient: float = 0.45, diffuse: float = 0.65) -> np.ndarray:
    """Albedo (..., 3) times a Lambert shading of unit ``normals`` (..., 3) in
    the frame of ``light_dir`` (compute the normals after posing, so shading
    changes with the head pose)."""
    nd = np.clip(np.einsum("...k,k->...", normals, np.asarray(light_dir, np.float64)), 0.0, None)
    shade = ambient + diffuse * nd
    return np.clip(albedo * shade[..., None], 0.0, 1.0).astype(np.float32)
