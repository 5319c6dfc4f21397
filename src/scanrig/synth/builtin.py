"""The built-in virtual subject: a procedural head made entirely by code.

Geometry
--------
The skin is one height field over a cylinder around the vertical axis: a grid
of columns (angle ``theta``, 0 = straight ahead, growing towards the subject's
left) and rows (height ``y``), with radius ``r(theta, y)`` = an egg-shaped
head/neck profile plus smooth features (nose, alae, brow ridge, eye sockets,
cheekbones, lips, chin, ears) placed at the astronaut photo's landmarks, so the
head's frontal orthographic projection lines up with the photo's face.  Grid
columns are twice as dense on the face as on the back; rows are denser from
neck to forehead.

Rows are warped per column so that grid rows run exactly along the lip line
and along the upper and lower eyelid rims.  The lips are then cut apart along
the lip line (duplicated vertices, upper and lower lip separate), and the eye
openings are holes between the rims.  Behind the lips a closed mouth-interior
sack hangs from the lip edges (dark; collapsed flat in the neutral, so the
neutral never shows it); behind each eye opening sits an eyeball (sphere)
inside a conical socket hanging from the rims.  The eyelids lie on an
ellipsoid around the eyeball centre, so a blink is a rotation of the upper lid
about that centre and never cuts the eyeball.

Albedo
------
The relaxed astronaut photo (:func:`albedo.neutral_photo`) projected frontally
onto the neutral skin, extrapolated to the sides, back and neck (skin and a
procedural short-hair field), plus small patches for the eyeballs (the photo's
eyes), the mouth interior and the eye sockets.

Expressions
-----------
Smooth displacement fields and rotations of the skin (Gaussian falloffs around
landmarks, the jaw rotating about a pivot in front of the ears); the mouth
sack and eye sockets are rebuilt from the displaced lip edges and rims.
"""

from __future__ import annotations

import functools
import time

import numpy as np
from scipy.interpolate import PchipInterpolator

from ..core import vertex_normals
from ..scans import sample_texture
from . import albedo as alb
from .subject import Subject, freeze

EYE = alb.EYE_LEVEL_MM

#: Eyeball radius and the eyelid ellipsoid around the same centre (semi-axes
#: along x and in the y/z plane): the lids sit LID_R - EYEBALL_R in front of the eyeball.
EYEBALL_R = 12.0
EYEBALL_RX = 14.8
LID_R = 13.2
LID_RX = 16.0
#: Jaw rotation pivot (in front of the ears, below the eye line) and opening angle.
JAW_PIVOT = np.array([0.0, EYE - 32.0, 8.0])
JAW_OPEN_DEG = 17.0


def _smoothstep(e0, e1, x):
    t = np.clip((np.asarray(x, dtype=np.float64) - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _gauss(d2, sigma):
    return np.exp(-0.5 * d2 / (sigma * sigma))


# head profile control points: height y -> half width a, front depth f, back depth b, front exponent p
_PROFILE_Y = np.array([-200, -160, -130, -115, -105, -95, -85, -70, -50, -30, -10, 5, 20, 35, 55, 75, 95, 110,
                       122, 130, 136], dtype=float)
_PROFILE_A = np.array([50, 50, 50, 51, 53, 53, 53, 54, 57, 62, 67, 70, 72.5, 73.5, 73.5, 72, 66, 57, 44, 30, 0.0])
_PROFILE_F = np.array([42, 40, 42, 50, 62, 74, 80, 84, 86, 88, 88, 89, 92, 95, 95, 90, 80, 66, 48, 32, 0.0])
_PROFILE_B = np.array([55, 55, 55, 57, 60, 64, 70, 76, 82, 88, 92, 95, 97, 98, 97, 93, 84, 70, 50, 33, 0.0])
_PROFILE_P = np.array([2.0, 2.0, 2.0, 2.0, 1.8, 1.75, 1.8, 2.0, 2.3, 2.5, 2.5, 2.5, 2.5, 2.4, 2.3, 2.2, 2.1, 2.0,
                       2.0, 2.0, 2.0])
Y_TOP = float(_PROFILE_Y[-1])
Y_BOTTOM = -185.0


class _Head:
    """Shape parameters derived from the photo landmarks; evaluates r(theta, y)."""

    def __init__(self, lm: np.ndarray):
        self.lm = lm
        self.pa = PchipInterpolator(_PROFILE_Y, _PROFILE_A)
        self.pf = PchipInterpolator(_PROFILE_Y, _PROFILE_F)
        self.pb = PchipInterpolator(_PROFILE_Y, _PROFILE_B)
        self.pp = PchipInterpolator(_PROFILE_Y, _PROFILE_P)
        # eyes: (upper rim idx, lower rim idx), sorted by x
        self.eye_idx = [([36, 37, 38, 39], [36, 41, 40, 39]), ([42, 43, 44, 45], [42, 47, 46, 45])]
        self.eye_c2 = [lm[36:42].mean(0), lm[42:48].mean(0)]
        # nose
        self.nose_x = float(lm[27:31, 0].mean())
        y27, y30, y33 = lm[27, 1], lm[30, 1], lm[33, 1]
        ys = np.array([y27 + 8, y27, y27 + (y30 - y27) * 0.4, y27 + (y30 - y27) * 0.75, y30,
                       y30 + (y33 - y30) * 0.45, y33, y33 - 3])
        self.nose_h = PchipInterpolator(ys[::-1], np.array([0, 2.5, 8.5, 15.5, 21, 17, 4, 0.0])[::-1])
        self.nose_w = PchipInterpolator(ys[::-1], np.array([10, 8.5, 8, 9.5, 11, 13, 13, 13.0])[::-1])
        self.nose_y = (ys[-1], ys[0])
        # lips
        lip = np.array([lm[48], lm[60], 0.5 * (lm[61] + lm[67]), 0.5 * (lm[62] + lm[66]), 0.5 * (lm[63] + lm[65]),
                        lm[64], lm[54]])
        self.lip_pts = lip
        self.lip_line = PchipInterpolator(lip[:, 0], lip[:, 1], extrapolate=False)
        up = lm[[48, 49, 50, 51, 52, 53, 54]]
        lo = lm[[48, 59, 58, 57, 56, 55, 54]]
        self.lip_up = PchipInterpolator(up[:, 0], up[:, 1], extrapolate=False)
        self.lip_lo = PchipInterpolator(lo[:, 0], lo[:, 1], extrapolate=False)
        self.mouth_x = (float(lm[48, 0]), float(lm[54, 0]))
        # brows
        br = np.concatenate([lm[17:22], lm[22:27]])
        br = br[np.argsort(br[:, 0])]
        self.brow_pts = br
        # eyeball centres need the surround surface: computed lazily
        self.eye_c3: list[np.ndarray] = []
        for c2 in self.eye_c2:
            th = np.arcsin(np.clip(c2[0] / 88.0, -1, 1))
            for _ in range(4):
                r = self.r_surround(np.array([th]), np.array([c2[1]]))[0]
                th = np.arcsin(np.clip(c2[0] / r, -1, 1))
            z = r * np.cos(th)
            self.eye_c3.append(np.array([c2[0], c2[1], z - LID_R - 3.5]))

    # ------------------------------------------------------------- base + features
    def r_base(self, theta, y):
        yc = np.clip(y, _PROFILE_Y[0], _PROFILE_Y[-1])
        a = np.maximum(self.pa(yc), 1e-6)
        f = np.maximum(self.pf(yc), 1e-6)
        b = np.maximum(self.pb(yc), 1e-6)
        p = self.pp(yc)
        s, c = np.abs(np.sin(theta)), np.cos(theta)
        depth = np.where(c > 0, f, b)
        pe = np.where(c > 0, p, 2.0)
        r = 1.0 / ((s / a) ** pe + (np.abs(c) / depth) ** pe) ** (1.0 / pe)
        return np.where(self.pa(yc) <= 1e-6, 0.0, r)

    def features(self, x, y):
        lm = self.lm
        d = np.zeros_like(x, dtype=np.float64)
        # nose ridge
        yn = np.clip(y, *self.nose_y)
        inside = (y >= self.nose_y[0]) & (y <= self.nose_y[1])
        h = np.where(inside, self.nose_h(yn), 0.0)
        w = self.nose_w(yn)
        d += h * np.exp(-(np.abs(x - self.nose_x) / w) ** 2.4)
        # alae
        for i, sx in ((31, 1.0), (35, -1.0)):
            cx, cy = lm[i, 0] + 1.5 * sx, lm[i, 1] + 2.0
            d += 6.5 * np.exp(-0.5 * (((x - cx) / 4.8) ** 2 + ((y - cy) / 4.2) ** 2))
        # brow ridge
        for sl in (slice(17, 22), slice(22, 27)):
            b = lm[sl].mean(0)
            d += 4.0 * np.exp(-0.5 * (((x - b[0]) / 16.0) ** 2 + ((y - b[1] - 2.0) / 7.0) ** 2))
        # glabella
        d += 2.0 * np.exp(-0.5 * (((x - self.nose_x) / 9.0) ** 2 + ((y - lm[27, 1] - 10.0) / 7.0) ** 2))
        # cheekbones
        for c2 in self.eye_c2:
            cx = c2[0] + np.sign(c2[0]) * 12.0
            d += 5.0 * np.exp(-0.5 * (((x - cx) / 13.0) ** 2 + ((y - c2[1] + 22.0) / 12.0) ** 2))
        # dental arch / mouth region
        ym = float(self.lip_pts[3, 1])
        d += 5.5 * np.exp(-0.5 * ((x / 26.0) ** 2 + ((y - ym) / 20.0) ** 2))
        # lips: 0 at the lip line and the vermilion border, bulging between
        x0, x1 = self.mouth_x
        xc = np.clip(x, x0, x1)
        inx = (x > x0) & (x < x1)
        yl = np.nan_to_num(self.lip_line(xc), nan=ym)
        yu = np.nan_to_num(self.lip_up(xc), nan=ym)
        ylo = np.nan_to_num(self.lip_lo(xc), nan=ym)
        half = 0.5 * (x1 - x0)
        lat = np.clip(1.0 - ((x - 0.5 * (x0 + x1)) / half) ** 2, 0.0, 1.0) ** 0.8
        tu = (y - yl) / np.maximum(yu - yl, 1.5)
        tl = (yl - y) / np.maximum(yl - ylo, 1.5)
        bu = np.where((tu >= 0) & (tu <= 1), 1.0 - (2 * tu - 1) ** 2, 0.0)
        bl = np.where((tl > 0) & (tl <= 1), 1.0 - (2 * tl - 1) ** 2, 0.0)
        d += np.where(inx, lat * (3.2 * bu + 3.8 * bl), 0.0)
        # mentolabial sulcus and chin
        y57 = lm[57, 1]
        d -= 2.5 * np.exp(-0.5 * ((x / 14.0) ** 2 + ((y - y57 + 7.0) / 4.0) ** 2))
        d += 6.0 * np.exp(-0.5 * ((x / 15.0) ** 2 + ((y - lm[8, 1] - 14.0) / 11.0) ** 2))
        return d

    def ears(self, theta, y, r):
        d = np.zeros_like(theta, dtype=np.float64)
        for te in (1.62, -1.62):
            s = (theta - te) * r
            q = (s / 13.0) ** 2 + ((y - (EYE - 15.0)) / 29.0) ** 2
            d += 13.0 * np.exp(-q ** 2)
        return d

    def r_surround(self, theta, y):
        """Skin radius without the eyelid blend (two fixed-point passes so the
        features sit at their frontal x)."""
        rb = self.r_base(theta, y)
        s = np.sin(theta)
        front = _smoothstep(-0.1, 0.45, np.cos(theta))
        r = rb
        for _ in range(2):
            x = r * s
            r = rb + front * self.features(x, y)
        return r + self.ears(theta, y, rb)

    # ------------------------------------------------------------- eyes
    def eye_weight(self, x, y, k):
        c = self.eye_c2[k]
        dx, dy = x - c[0], y - c[1]
        ay = np.where(dy > 0, 7.0, 6.0)
        rho = np.sqrt((dx / 13.0) ** 2 + (dy / ay) ** 2)
        return 1.0 - _smoothstep(1.0, 1.7, rho)

    def r_lid(self, theta, y, k):
        """Radius where the ray (theta, y) meets eye k's lid ellipsoid
        (continued smoothly past its silhouette)."""
        c = self.eye_c3[k]
        s, co = np.sin(theta), np.cos(theta)
        A = s * s / LID_RX ** 2 + co * co / LID_R ** 2
        B = -2.0 * (s * c[0] / LID_RX ** 2 + co * c[2] / LID_R ** 2)
        C = c[0] ** 2 / LID_RX ** 2 + ((y - c[1]) ** 2 + c[2] ** 2) / LID_R ** 2 - 1.0
        disc = B * B - 4 * A * C
        root = np.sqrt(np.abs(disc))
        return (-B + np.where(disc >= 0, root, -root)) / (2 * A)

    def r(self, theta, y):
        r = self.r_surround(theta, y)
        x = r * np.sin(theta)
        for k in range(2):
            w = self.eye_weight(x, y, k) * (np.cos(theta) > 0)
            if np.any(w > 0):
                r = np.where(w > 0, (1 - w) * r + w * self.r_lid(theta, y, k), r)
        return r

    def rim_curves(self, k):
        lm = self.lm
        up_i, lo_i = self.eye_idx[k]
        return lm[up_i], lm[lo_i]


def _density_samples(lo, hi, dense_lo, dense_hi, fine, coarse, ramp):
    """Samples over [lo, hi] with spacing ``fine`` inside [dense_lo, dense_hi]
    and ``coarse`` outside (smooth ramp of width ``ramp``)."""
    t = np.linspace(lo, hi, 20001)
    inside = _smoothstep(dense_lo - ramp, dense_lo, t) * (1 - _smoothstep(dense_hi, dense_hi + ramp, t))
    dens = 1.0 / (coarse + (fine - coarse) * inside)
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (dens[1:] + dens[:-1]) * np.diff(t))])
    n = max(int(round(cum[-1])), 2)
    return np.interp(np.linspace(0, cum[-1], n + 1), cum, t)


@functools.lru_cache(maxsize=4)
def builtin_subject(spacing_mm: float = 1.0, albedo_size: int = 1024) -> Subject:
    """The built-in subject, cached per process (arrays are read-only)."""
    return freeze(build_builtin(spacing_mm=spacing_mm, albedo_size=albedo_size))


def build_builtin(*, spacing_mm: float = 1.0, albedo_size: int = 1024) -> Subject:
    """Build the procedural head (see module docstring).  ~100k vertices at 1 mm."""
    t0 = time.perf_counter()
    photo = alb.neutral_photo()
    t_photo = time.perf_counter() - t0
    lm = photo.landmarks_mm
    head = _Head(lm)

    # ---------------------------------------------------------------- grid
    r_ref = 85.0
    thetas = _density_samples(-np.pi, np.pi, -2.0, 2.0, spacing_mm / r_ref, 2.5 * spacing_mm / r_ref, 0.3)
    nc = len(thetas)  # includes the seam duplicate (theta = +pi == -pi)
    ynat = _density_samples(Y_BOTTOM, Y_TOP, -130.0, 100.0, spacing_mm, 2.5 * spacing_mm, 10.0)
    nr = len(ynat)
    th_grid = np.broadcast_to(thetas[None, :], (nr, nc))

    def col_x(y_rows):
        """frontal x of every column at heights y_rows (nc,)"""
        return head.r(thetas, y_rows) * np.sin(thetas)

    def nearest_row(y):
        return int(np.argmin(np.abs(ynat - y)))

    # feature rows: lip line, lower and upper eye rims
    k_m = nearest_row(float(head.lip_pts[:, 1].mean()))
    up_mean = np.mean([lm[[37, 38, 43, 44], 1].mean()])
    lo_mean = np.mean([lm[[40, 41, 46, 47], 1].mean()])
    k_up, k_lo = nearest_row(up_mean), nearest_row(lo_mean)
    if k_up - k_lo < 3:
        k_up = k_lo + 3

    knots: dict[int, np.ndarray] = {k: np.full(nc, ynat[k]) for k in (k_m, k_lo, k_up)}
    weights: dict[int, np.ndarray] = {k: np.zeros(nc) for k in (k_m, k_lo, k_up)}  # 1 = follow feature

    eyes = []
    for k in range(2):
        up_pts, lo_pts = head.rim_curves(k)
        cy = float(head.eye_c2[k][1])
        xs = col_x(np.full(nc, cy))
        front = np.abs(thetas) < 1.2
        xa, xb = up_pts[0, 0], up_pts[-1, 0]
        ja = int(np.flatnonzero(front)[np.argmin(np.abs(xs[front] - xa))])
        jb = int(np.flatnonzero(front)[np.argmin(np.abs(xs[front] - xb))])
        for _ in range(2):
            # map the landmark x range onto the snapped corner columns
            xa_c, xb_c = xs[ja], xs[jb]
            scale = (xb_c - xa_c) / (xb - xa)
            fu = PchipInterpolator(xa_c + (up_pts[:, 0] - xa) * scale, up_pts[:, 1])
            fl = PchipInterpolator(xa_c + (lo_pts[:, 0] - xa) * scale, lo_pts[:, 1])
            cols = np.arange(ja, jb + 1)
            yu = fu(np.clip(xs[cols], xa_c, xb_c))
            yl = fl(np.clip(xs[cols], xa_c, xb_c))
            yu[[0, -1]] = yl[[0, -1]] = 0.5 * (yu[[0, -1]] + yl[[0, -1]])
            # refine column x at the rim heights
            xu = head.r(thetas[cols], yu) * np.sin(thetas[cols])
            xs = xs.copy()
            xs[cols] = xu
        y_corner = (float(yu[0]), float(yu[-1]))
        knots[k_up][cols] = yu
        knots[k_lo][cols] = yl
        weights[k_up][cols] = 1.0
        weights[k_lo][cols] = 1.0
        # outside the eye: relax from the corner height to the natural rows
        for side, jc, yc in ((-1, ja, y_corner[0]), (1, jb, y_corner[1])):
            other = np.arange(nc)
            beyond = (other - jc) * side > 0
            dist = np.abs(xs - xs[jc])
            b = 1.0 - _smoothstep(0.0, 7.0, dist)
            sel = beyond & front & (b > weights[k_up])
            for kk in (k_up, k_lo):
                knots[kk][sel] = yc
                weights[kk][sel] = b[sel]
        eyes.append(dict(ja=ja, jb=jb, cols=cols, xs_cols=xs[cols].copy(), fu=fu, fl=fl,
                         xa=xs[ja], xb=xs[jb]))

    # lip line
    xs = col_x(np.full(nc, float(head.lip_pts[:, 1].mean())))
    front = np.abs(thetas) < 1.2
    fr_idx = np.flatnonzero(front)
    ja_m = int(fr_idx[np.argmin(np.abs(xs[front] - head.mouth_x[0]))])
    jb_m = int(fr_idx[np.argmin(np.abs(xs[front] - head.mouth_x[1]))])
    lp = head.lip_pts
    for _ in range(2):
        xa_c, xb_c = xs[ja_m], xs[jb_m]
        scale = (xb_c - xa_c) / (lp[-1, 0] - lp[0, 0])
        fline = PchipInterpolator(xa_c + (lp[:, 0] - lp[0, 0]) * scale, lp[:, 1])
        cols_m = np.arange(ja_m, jb_m + 1)
        ylm = fline(np.clip(xs[cols_m], xa_c, xb_c))
        xs = xs.copy()
        xs[cols_m] = head.r(thetas[cols_m], ylm) * np.sin(thetas[cols_m])
    knots[k_m][cols_m] = ylm
    weights[k_m][cols_m] = 1.0
    for side, jc, yc in ((-1, ja_m, ylm[0]), (1, jb_m, ylm[-1])):
        beyond = (np.arange(nc) - jc) * side > 0
        b = 1.0 - _smoothstep(0.0, 8.0, np.abs(xs - xs[jc]))
        sel = beyond & front
        knots[k_m][sel] = yc
        weights[k_m][sel] = b[sel]

    # per-column row warp: offsets at knot rows, linear in row index between knots
    krows = sorted(knots)
    offs = np.zeros((nr, nc))
    anchor_rows = [0] + krows + [nr - 1]
    anchor_off = [np.zeros(nc)] + [weights[k] * (knots[k] - ynat[k]) for k in krows] + [np.zeros(nc)]
    for (ra, oa), (rb, ob) in zip(zip(anchor_rows[:-1], anchor_off[:-1]), zip(anchor_rows[1:], anchor_off[1:])):
        t = (np.arange(ra, rb + 1) - ra) / max(rb - ra, 1)
        offs[ra:rb + 1] = (1 - t)[:, None] * oa[None, :] + t[:, None] * ob[None, :]
    y_grid = ynat[:, None] + offs
    r_grid = head.r(th_grid, y_grid)
    r_grid[-1] = 0.0
    verts = np.stack([r_grid * np.sin(th_grid), y_grid, r_grid * np.cos(th_grid)], axis=-1).reshape(-1, 3)
    # seam column duplicates the first exactly
    verts.reshape(nr, nc, 3)[:, -1] = verts.reshape(nr, nc, 3)[:, 0]

    def vid(i, j):
        return i * nc + j

    # ---------------------------------------------------------------- faces
    ii, jj = np.meshgrid(np.arange(nr - 1), np.arange(nc - 1), indexing="ij")
    keep = np.ones_like(ii, dtype=bool)
    for e in eyes:
        keep[k_lo:k_up, e["ja"]:e["jb"]] = False
    v00, v01 = vid(ii, jj), vid(ii, jj + 1)
    v10, v11 = vid(ii + 1, jj), vid(ii + 1, jj + 1)
    # lip cut: lower-lip copies of the lip-row vertices strictly inside the mouth
    cut_cols = np.arange(ja_m + 1, jb_m)
    n_grid = nr * nc
    lower_copy = n_grid + np.arange(len(cut_cols))
    lower_map = np.full(nc, -1)
    lower_map[cut_cols] = lower_copy
    verts = np.concatenate([verts, verts[vid(k_m, cut_cols)]])
    row_below = ii == k_m - 1  # quads whose top row is the lip row
    for arr, jo in ((v10, 0), (v11, 1)):
        jcol = jj + jo
        sel = row_below & (lower_map[np.minimum(jcol, nc - 1)] >= 0)
        arr[sel] = lower_map[jcol[sel]]
    tris = np.concatenate([np.stack([v00, v01, v11], -1)[keep], np.stack([v00, v11, v10], -1)[keep]])

    # merge collapsed vertices: eye-hole corner columns and the top pole
    remap = np.arange(len(verts))
    for e in eyes:
        for jc in (e["ja"], e["jb"]):
            remap[vid(np.arange(k_lo, k_up + 1), jc)] = vid(k_lo, jc)
    remap[vid(nr - 1, np.arange(nc))] = vid(nr - 1, nc // 2)
    tris = remap[tris]
    tris = tris[(tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])]

    # per-vertex grid attributes (before compaction)
    row_of = np.concatenate([np.repeat(np.arange(nr), nc), np.full(len(cut_cols), k_m)])
    col_of = np.concatenate([np.tile(np.arange(nc), nr), cut_cols])
    is_lower = np.concatenate([np.zeros(n_grid, bool), np.ones(len(cut_cols), bool)])
    uv_grid = np.stack([col_of / (nc - 1), row_of / (nr - 1)], -1)

    used = np.zeros(len(verts), bool)
    used[tris.ravel()] = True
    new_index = np.cumsum(used) - 1
    verts, row_of, col_of, is_lower, uv_grid = (a[used] for a in (verts, row_of, col_of, is_lower, uv_grid))
    tris = new_index[tris]

    def find(i, j, lower=False):
        m = (row_of == i) & (col_of == j) & (is_lower == lower)
        idx = np.flatnonzero(m)
        return int(idx[0]) if len(idx) else -1

    # lip edges (corner, cut columns, corner) as (upper, lower) index arrays
    lip_up = np.array([find(k_m, ja_m)] + [find(k_m, j) for j in cut_cols] + [find(k_m, jb_m)])
    lip_lo = np.array([find(k_m, ja_m)] + [find(k_m, j, True) for j in cut_cols] + [find(k_m, jb_m)])
    for e in eyes:
        cols = e["cols"]
        e["up"] = np.array([find(k_lo, cols[0])] + [find(k_up, j) for j in cols[1:-1]] + [find(k_lo, cols[-1])])
        e["lo"] = np.array([find(k_lo, j) for j in cols])
    n_skin = len(verts)
    skin_faces = tris

    # ---------------------------------------------------------------- eyeballs
    parts_v = [verts]
    parts_f = [skin_faces]
    eyeball_ranges = []
    n_lat, n_lon = 24, 36
    for k in range(2):
        c = head.eye_c3[k]
        phi = np.linspace(0, np.pi, n_lat + 1)[1:-1]
        psi = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
        P, S = np.meshgrid(phi, psi, indexing="ij")
        pts = np.stack([np.sin(P) * np.cos(S), np.sin(P) * np.sin(S), np.cos(P)], -1).reshape(-1, 3)
        pts = np.concatenate([[[0, 0, 1.0]], pts, [[0, 0, -1.0]]]) * np.array([EYEBALL_RX, EYEBALL_R, EYEBALL_R]) + c
        base = sum(len(v) for v in parts_v)
        fr = []
        ring = lambda a: 1 + a * n_lon  # noqa: E731
        for s in range(n_lon):
            s1 = (s + 1) % n_lon
            fr.append([0, ring(0) + s, ring(0) + s1])
            for a in range(n_lat - 2):
                p00, p01 = ring(a) + s, ring(a) + s1
                p10, p11 = ring(a + 1) + s, ring(a + 1) + s1
                fr += [[p00, p10, p11], [p00, p11, p01]]
            last = len(pts) - 1
            fr.append([ring(n_lat - 2) + s, last, ring(n_lat - 2) + s1])
        fr = np.array(fr)
        # orient outward
        fn = np.cross(pts[fr[:, 1]] - pts[fr[:, 0]], pts[fr[:, 2]] - pts[fr[:, 0]])
        if np.mean(np.einsum("ij,ij->i", fn, pts[fr].mean(1) - c)) < 0:
            fr = fr[:, [0, 2, 1]]
        eyeball_ranges.append((base, base + len(pts)))
        parts_v.append(pts)
        parts_f.append(fr + base)

    # ---------------------------------------------------------------- mouth sack and eye sockets
    n_sack_s = 14
    n_sock_t = 6
    base = sum(len(v) for v in parts_v)
    n_lip = len(lip_up)
    sack_ids = base + np.arange(n_lip * (n_sack_s + 1)).reshape(n_lip, n_sack_s + 1)
    base += sack_ids.size
    sack_f = []
    for c in range(n_lip - 1):
        for s in range(n_sack_s):
            a, b_, c_, d_ = sack_ids[c, s], sack_ids[c + 1, s], sack_ids[c, s + 1], sack_ids[c + 1, s + 1]
            sack_f += [[a, c_, d_], [a, d_, b_]]
    sack_f = np.array(sack_f)
    sock = []
    for k, e in enumerate(eyes):
        loop = np.concatenate([e["up"], e["lo"][1:-1][::-1]])
        ids = base + np.arange(len(loop) * n_sock_t).reshape(len(loop), n_sock_t)
        apex = base + ids.size
        base = apex + 1
        fr = []
        L = len(loop)
        for a in range(L):
            a1 = (a + 1) % L
            for t in range(n_sock_t - 1):
                fr += [[ids[a, t], ids[a1, t], ids[a1, t + 1]], [ids[a, t], ids[a1, t + 1], ids[a, t + 1]]]
            fr.append([ids[a, -1], ids[a1, -1], apex])
        sock.append(dict(loop=loop, ids=ids, apex=apex, faces=np.array(fr)))
    n_total = base

    ctx = dict(head=head, lip_up=lip_up, lip_lo=lip_lo, eyes=eyes, sack_ids=sack_ids, n_sack_s=n_sack_s,
               sock=sock, n_sock_t=n_sock_t, n_total=n_total, n_skin=n_skin)

    all_faces = np.concatenate(parts_f + [sack_f] + [s["faces"] for s in sock]).astype(np.int64)
    neutral = _assemble(np.concatenate(parts_v), ctx, jaw_deg=0.0)
    # orient sack/sockets consistently with the lips: their normals point into the cavity (towards the viewer)
    all_faces = _orient_interior(neutral, all_faces, ctx)

    # ---------------------------------------------------------------- UVs and albedo
    S = int(albedo_size)
    uv = np.zeros((n_total, 2), np.float32)
    V_SKIN0 = 0.125
    uv[:n_skin] = np.stack([uv_grid[:, 0], V_SKIN0 + (1 - V_SKIN0) * uv_grid[:, 1]], -1)
    eye_box = (-52.0, 52.0, EYE - 13.0, EYE + 13.0)  # canonical x0, x1, y0, y1 of the eye patch
    for (a, b_) in eyeball_ranges:
        p = neutral[a:b_]
        uv[a:b_, 0] = 0.5 * (p[:, 0] - eye_box[0]) / (eye_box[1] - eye_box[0])
        uv[a:b_, 1] = 0.125 * (p[:, 1] - eye_box[2]) / (eye_box[3] - eye_box[2])
    us = np.linspace(0.51, 0.99, n_lip)
    ss = np.linspace(0.0, 1.0, n_sack_s + 1)
    uv[sack_ids, 0] = us[:, None]
    uv[sack_ids, 1] = (0.004 + 0.054 * ss)[None, :]
    for s_ in sock:
        L = len(s_["loop"])
        tt = np.linspace(0, 1, n_sock_t)
        uv[s_["ids"], 0] = np.linspace(0.51, 0.99, L)[:, None]
        uv[s_["ids"], 1] = (0.07 + 0.05 * tt)[None, :]
        uv[s_["apex"]] = (0.75, 0.12)

    skin_mask = np.zeros(n_total, bool)
    skin_mask[:n_skin] = True
    t_b = time.perf_counter()
    nrm = vertex_normals(neutral, all_faces)
    fmask = skin_mask[all_faces].all(1)
    valid, (tpos, tnrm) = alb.rasterize_uv(uv, all_faces, (S, S), [neutral, nrm], face_mask=fmask)
    tnrm /= np.maximum(np.linalg.norm(tnrm, axis=-1, keepdims=True), 1e-9)
    hairline = float(lm[17:27, 1].max() + 32.0)
    tex = alb.bake_albedo(tpos, tnrm, valid, photo, hairline_y=hairline)
    _paint_patches(tex, photo, eye_box)
    t_bake = time.perf_counter() - t_b

    # ---------------------------------------------------------------- landmarks, masks
    landmarks = _pick_landmarks(neutral, nrm, n_skin, lm, lip_up, lip_lo, eyes)
    theta_v = np.arctan2(neutral[:, 0], neutral[:, 2])
    jaw_y = np.interp(neutral[:, 0], lm[0:17, 0], lm[0:17, 1], left=lm[0, 1], right=lm[16, 1])
    face_mask = skin_mask & (np.abs(theta_v) < np.radians(80)) & (neutral[:, 1] <= lm[17:27, 1].max() + 40.0) & \
        (neutral[:, 1] >= jaw_y - 2.0) & (nrm[:, 2] > -0.2)

    # ---------------------------------------------------------------- expressions
    t_e = time.perf_counter()
    expressions = _expressions(neutral, all_faces, ctx, landmarks, lm)
    t_expr = time.perf_counter() - t_e
    meta = dict(kind="builtin", spacing_mm=spacing_mm, albedo_size=S, n_skin=int(n_skin),
                grid=(int(nr), int(nc)), eyeball_ranges=[list(map(int, r)) for r in eyeball_ranges],
                jaw_pivot=JAW_PIVOT.tolist(), eye_centres=[c.tolist() for c in head.eye_c3],
                seconds=dict(photo=round(t_photo, 3), bake=round(t_bake, 3), expressions=round(t_expr, 3),
                             total=round(time.perf_counter() - t0, 3)))
    subj = Subject(name="builtin", vertices=neutral, faces=all_faces, uv=uv, albedo=tex,
                   landmarks=landmarks.astype(np.int64), skin=skin_mask, face=face_mask,
                   expressions=expressions, meta=meta)
    subj.validate()
    return subj


# ---------------------------------------------------------------------------- interior surfaces

def _rot_x(v, ang, pivot):
    """Rotate points v (N,3) about the x axis through pivot by per-point angles ang (N,) (radians)."""
    d = v - pivot
    c, s = np.cos(ang), np.sin(ang)
    out = d.copy()
    out[:, 1] = d[:, 1] * c - d[:, 2] * s
    out[:, 2] = d[:, 1] * s + d[:, 2] * c
    return out + pivot


def _assemble(verts: np.ndarray, ctx: dict, *, jaw_deg: float) -> np.ndarray:
    """Fill in the mouth sack and eye sockets from the (displaced) skin in ``verts``."""
    v = np.array(verts[:ctx["n_skin"]], dtype=np.float64)
    out = np.zeros((ctx["n_total"], 3))
    m = min(len(verts), ctx["n_total"])
    out[:m] = verts[:m]
    # mouth sack: cubic Bezier loop per lip column from the upper edge back and down to the lower edge
    eu, el = v[ctx["lip_up"]], v[ctx["lip_lo"]]
    n = len(eu)
    g = np.sin(np.linspace(0, np.pi, n)) ** 0.7
    depth = 40.0 * (0.55 + 0.45 * g)
    cu = eu + np.stack([np.zeros(n), 16.0 * g, -depth], -1)
    off_l = np.stack([np.zeros(n), -16.0 * g, -depth], -1)
    ang = np.radians(jaw_deg)
    c, s = np.cos(ang), np.sin(ang)
    off_l = np.stack([off_l[:, 0], off_l[:, 1] * c - off_l[:, 2] * s, off_l[:, 1] * s + off_l[:, 2] * c], -1)
    cl = el + off_l
    ss = np.linspace(0, 1, ctx["n_sack_s"] + 1)[None, :, None]
    P = ((1 - ss) ** 3 * eu[:, None] + 3 * (1 - ss) ** 2 * ss * cu[:, None] + 3 * (1 - ss) * ss ** 2 * cl[:, None]
         + ss ** 3 * el[:, None])
    out[ctx["sack_ids"]] = P
    # eye sockets: cones from the rims to a point behind the eyeball centre
    head = ctx["head"]
    for k, sk in enumerate(ctx["sock"]):
        rim = v[sk["loop"]]
        apex = head.eye_c3[k] + np.array([0.0, 0.0, -6.0])
        tt = np.linspace(0, 1, ctx["n_sock_t"] + 1)[:-1][None, :, None]
        out[sk["ids"]] = rim[:, None] * (1 - tt) + apex * tt
        out[sk["apex"]] = apex
    return out


def _orient_interior(verts: np.ndarray, faces: np.ndarray, ctx: dict) -> np.ndarray:
    """Flip sack/socket triangles so their normals face the cavity opening (outwards
    through the mouth / eye), consistent with the skin they hang from."""
    faces = faces.copy()
    n_skin = ctx["n_skin"]
    interior = (faces >= n_skin).all(1) & ~_is_eyeball(faces, ctx)
    head = ctx["head"]
    v = verts
    # reference interior points: behind the lip line and the eyeball centres
    fc = v[faces].mean(1)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    sack = interior & np.isin(faces[:, 0], ctx["sack_ids"].ravel())
    centre_m = v[ctx["lip_up"]].mean(0) + np.array([0.0, 0.0, -12.0])
    flip = np.zeros(len(faces), bool)
    # one decision per surface (winding is consistent by construction): normals towards the cavity
    if np.mean(np.einsum("ij,ij->i", fn[sack], centre_m - fc[sack]) > 0) < 0.5:
        flip |= sack
    for k, sk in enumerate(ctx["sock"]):
        m = interior & np.isin(faces[:, 0], np.r_[sk["ids"].ravel(), sk["apex"]])
        cen = head.eye_c3[k]
        if np.mean(np.einsum("ij,ij->i", fn[m], cen - fc[m]) > 0) < 0.5:
            flip |= m
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return faces


def _is_eyeball(faces, ctx):
    # eyeballs are the vertices between the skin and the sack
    lo = ctx["n_skin"]
    hi = int(ctx["sack_ids"].min())
    return (faces >= lo).all(1) & (faces < hi).all(1)


# ---------------------------------------------------------------------------- albedo patches

def _paint_patches(tex: np.ndarray, photo, eye_box) -> None:
    """Eye patch (photo eyes), mouth interior and socket gradients in the bottom strip."""

    S = tex.shape[0]
    h = S // 8
    y0 = S - h
    half = S // 2
    # eye patch: canonical box -> photo
    xs = eye_box[0] + (np.arange(half) + 0.5) / half * (eye_box[1] - eye_box[0])
    ys = eye_box[3] - (np.arange(h) + 0.5) / h * (eye_box[3] - eye_box[2])
    X, Y = np.meshgrid(xs, ys)
    px = photo.to_pixels(np.stack([X, Y], -1))
    tex[y0:, :half] = sample_texture(photo.image, px)
    # mouth interior: rows by sack parameter s (v = 0.004 + 0.054 s), inner-lip red at the edges, dark inside
    v = 1.0 - (np.arange(y0, S) + 0.5) / S
    s = np.clip((v - 0.004) / 0.054, 0, 1)
    edge = np.minimum(s, 1 - s)
    lipc = np.array([0.62, 0.30, 0.30])
    dark = np.array([0.10, 0.035, 0.035])
    deep = np.array([0.035, 0.012, 0.012])
    col = np.where((edge < 0.12)[:, None], lipc + (dark - lipc) * (edge / 0.12)[:, None],
                   dark + (deep - dark) * np.clip((edge[:, None] - 0.12) / 0.3, 0, 1))
    mouth_rows = v < 0.062
    tex[y0:, half:][mouth_rows] = col[mouth_rows][:, None, :]
    # eye sockets: pink at the rim to dark red
    t = np.clip((v - 0.07) / 0.05, 0, 1)
    t = t ** 0.5
    sc = np.array([0.22, 0.13, 0.11])[None] * (1 - t[:, None]) + np.array([0.25, 0.08, 0.07])[None] * t[:, None]
    sock_rows = v >= 0.062
    tex[y0:, half:][sock_rows] = sc[sock_rows][:, None, :]


# ---------------------------------------------------------------------------- landmarks

def _pick_landmarks(v, nrm, n_skin, lm, lip_up, lip_lo, eyes):
    """Vertex indices nearest (frontal x, y) to the photo landmarks, from the
    right sets (upper/lower lip copies, eyelid rims)."""
    out = np.zeros(68, np.int64)
    front = np.flatnonzero((np.arange(len(v)) < n_skin) & (nrm[:, 2] > 0.15) & (v[:, 2] > 0))
    sets = {}
    for i in (61, 62, 63, 60):
        sets[i] = lip_up[1:-1]
    for i in (65, 66, 67, 64):
        sets[i] = lip_lo[1:-1]
    e0, e1 = eyes
    for i in (37, 38):
        sets[i] = e0["up"]
    for i in (40, 41):
        sets[i] = e0["lo"]
    for i in (36, 39):
        sets[i] = np.r_[e0["up"][[0, -1]]]
    for i in (43, 44):
        sets[i] = e1["up"]
    for i in (46, 47):
        sets[i] = e1["lo"]
    for i in (42, 45):
        sets[i] = np.r_[e1["up"][[0, -1]]]
    for i in range(68):
        cand = sets.get(i, front)
        d = np.sum((v[cand, :2] - lm[i]) ** 2, axis=1)
        out[i] = cand[int(np.argmin(d))]
    # the inner lips meet in the neutral photo: the lower ones are the cut twins of the upper ones
    twin = dict(zip(lip_up.tolist(), lip_lo.tolist()))
    for up_i, lo_i in ((61, 67), (62, 66), (63, 65)):
        out[lo_i] = twin[int(out[up_i])]
    return out


# ---------------------------------------------------------------------------- expressions

def _expressions(neutral, faces, ctx, landmarks, lm) -> dict[str, np.ndarray]:
    n_skin = ctx["n_skin"]
    p = neutral[:n_skin]
    nrm = vertex_normals(neutral, faces)[:n_skin]
    # the two copies of the cut lip row share one normal (so displacements along normals keep the lips closed)
    lu, ll = ctx["lip_up"], ctx["lip_lo"]
    avg = nrm[lu] + nrm[ll]
    avg /= np.maximum(np.linalg.norm(avg, axis=1, keepdims=True), 1e-9)
    nrm[lu] = avg
    nrm[ll] = avg
    head = ctx["head"]
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    L3 = neutral[landmarks]
    lower_lip = np.zeros(n_skin, bool)
    lower_lip[ll[1:-1]] = True

    def gauss3(center, sigma, scale=(1.0, 1.0, 1.0)):
        d = (p - center) / np.asarray(scale)
        return _gauss(np.sum(d * d, axis=1), sigma)

    deltas: dict[str, np.ndarray] = {}

    # ---- jaw open: rotation about the pivot with a weight that is a step across the lip cut
    x0, x1 = head.mouth_x
    xm = 0.5 * (x0 + x1)
    half = 0.5 * (x1 - x0)
    xl = np.clip(x, x0, x1)
    y_line = np.nan_to_num(head.lip_line(xl), nan=float(head.lip_pts[:, 1].mean()))
    y_line = np.where(x <= x0, head.lip_pts[0, 1], np.where(x >= x1, head.lip_pts[-1, 1], y_line))
    s_below = y_line - y
    upper_lip = np.zeros(n_skin, bool)
    upper_lip[lu[1:-1]] = True
    # below the lip line the weight starts at c_lo (1 mid-mouth, 1/2 at the corners) and reaches 1
    # within d_lo; above it starts at c_up (0 mid-mouth, 1/2 at the corners) and fades within d_up.
    # The cut copies take the two sides, so the mouth opens as a lens and stays closed at the corners.
    u = np.minimum(np.abs(x - xm) / half, 1.0) ** 3
    e = np.maximum(np.abs(x - xm) - half, 0.0)
    c_lo, c_up = 1.0 - 0.5 * u, 0.5 * u
    d_lo = 1.0 + 25.0 * u + 1.7 * e
    d_up = 1.0 + 18.0 * u + 1.7 * e
    below = np.where(lower_lip, True, np.where(upper_lip, False, s_below > 0))
    sb = np.where(lower_lip | upper_lip, 0.0, np.abs(s_below))
    w_jaw = np.where(below, c_lo + (1.0 - c_lo) * _smoothstep(0.0, d_lo, sb),
                     c_up * (1.0 - _smoothstep(0.0, d_up, sb)))
    w_jaw *= _smoothstep(-150.0, -100.0, y) * _smoothstep(-15.0, 30.0, z)
    ang = np.radians(JAW_OPEN_DEG) * w_jaw
    jaw = _rot_x(p, ang, JAW_PIVOT) - p
    deltas["jawOpen"] = jaw

    # ---- smile: mouth corners up, back and out; cheeks up; lower lids up a little
    sm = np.zeros_like(p)
    for i, sx in ((48, -1.0), (54, 1.0)):
        sm += gauss3(L3[i], 15.0)[:, None] * np.array([4.0 * sx, 7.0, -4.5])
    for c2 in head.eye_c2:
        cc = np.array([c2[0] + np.sign(c2[0]) * 6.0, c2[1] - 38.0])
        w = _gauss(((x - cc[0]) ** 2 + (y - cc[1]) ** 2), 16.0) * _smoothstep(0.0, 40.0, z)
        sm += w[:, None] * np.array([0.0, 3.0, 2.5])
        w2 = _gauss(((x - c2[0]) ** 2 / 2.0 + (y - (c2[1] - 8.0)) ** 2), 5.0) * _smoothstep(0.0, 40.0, z)
        sm += w2[:, None] * np.array([0.0, 1.3, 0.5])
    deltas["smile"] = sm

    # ---- blink: upper lids rotate down about the eyeball centre onto the lower rims
    bl = np.zeros_like(p)
    for k, e_ in enumerate(ctx["eyes"]):
        c = head.eye_c3[k]
        U, Lo = neutral[e_["up"]], neutral[e_["lo"]]
        phi_u = np.arctan2(U[:, 1] - c[1], U[:, 2] - c[2])
        phi_l = np.arctan2(Lo[:, 1] - c[1], Lo[:, 2] - c[2])
        alpha = np.maximum(phi_u - phi_l, 0.0)
        xs = U[:, 0]
        order = np.argsort(xs)
        a_x = np.interp(x, xs[order], alpha[order], left=0.0, right=0.0)
        # away from the rim use a smoother angle profile (steep near the corners otherwise shears the lid)
        xg = np.linspace(xs.min() - 10, xs.max() + 10, 200)
        ag = np.interp(xg, xs[order], alpha[order], left=0.0, right=0.0)
        kern = _gauss((np.arange(-40, 41) * (xg[1] - xg[0])) ** 2, 3.0)
        ag_s = np.convolve(ag, kern / kern.sum(), mode="same")
        a_s = np.interp(x, xg, ag_s, left=0.0, right=0.0)
        yu_x = np.interp(x, xs[order], U[order, 1])
        yl_x = np.interp(x, Lo[np.argsort(Lo[:, 0]), 0], Lo[np.argsort(Lo[:, 0]), 1])
        near = (np.abs(x - c[0]) < 30) & (np.abs(y - c[1]) < 30) & (z > c[2] - 5)
        d_up = y - yu_x
        w_up = np.where((d_up >= -1e-6) & near, 1.0 - _smoothstep(2.0, 14.0, d_up), 0.0)
        # only the lid moves: skin well in front of the lid ellipsoid (brow, nose side) stays
        w_up *= head.eye_weight(x, y, k) ** 0.5
        d_lo = yl_x - y
        w_lo = np.where((d_lo >= -1e-6) & near & (d_up < -1e-6), 1.0 - _smoothstep(1.0, 7.0, d_lo), 0.0)
        up_rim = np.zeros(n_skin, bool)
        up_rim[e_["up"][1:-1]] = True
        w_lo[up_rim] = 0.0
        h_up = np.maximum(y - np.interp(x, xs[order], U[order, 1]), 0.0)
        a_up = a_x + (a_s - a_x) * _smoothstep(0.0, 4.0, h_up)
        rot = 0.88 * a_up * w_up - 0.12 * a_x * w_lo
        moved = _rot_x(p, rot, c)
        # thicken the closing upper lid slightly so it rests in front of the lower lid
        push = (0.35 * w_up * (a_x > 0))[:, None]
        dirv = moved - c
        dirv /= np.maximum(np.linalg.norm(dirv, axis=1, keepdims=True), 1e-9)
        moved += push * dirv
        bl += np.where(near[:, None], moved - p, 0.0)
    deltas["blink"] = bl

    # ---- brows up
    br = head.brow_pts
    y_brow = np.interp(x, br[:, 0], br[:, 1])
    rims = np.concatenate([neutral[e_["up"]] for e_ in ctx["eyes"]])
    rims = rims[np.argsort(rims[:, 0])]
    y_rim = np.interp(x, rims[:, 0], rims[:, 1])
    wx = np.maximum(_gauss((x - br[:5, 0].mean()) ** 2, 24.0), _gauss((x - br[5:, 0].mean()) ** 2, 24.0))
    above = y >= y_brow - 2.0
    wy = np.where(above, np.exp(-((y - y_brow + 2.0) / 30.0) ** 2), _smoothstep(y_rim + 2.0, y_brow - 2.0, y))
    wb = wx * wy * _smoothstep(0.0, 40.0, z)
    deltas["browsUp"] = wb[:, None] * np.array([0.0, 8.0, 0.6])

    # ---- puff: cheeks out along the normal
    pf = np.zeros_like(p)
    ym = float(head.lip_pts[:, 1].mean())
    for sx in (-1.0, 1.0):
        cc = np.array([sx * 40.0, ym + 6.0])
        sel = (x * sx > 0)
        cz = p[np.argmin((x - cc[0]) ** 2 + (y - cc[1]) ** 2 + 1e6 * (~sel) + 1e6 * (z < 0)), 2]
        w = gauss3(np.array([cc[0], cc[1], cz]), 17.0)
        radial = np.stack([x, np.zeros_like(x), z], -1)
        radial /= np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)
        pf += (9.0 * w)[:, None] * radial
    pf += (1.5 * gauss3(L3[62], 10.0))[:, None] * np.array([0.0, 0.0, 1.0])
    deltas["puff"] = pf

    # ---- pucker: lips forward and together
    c_m = L3[62]
    w = gauss3(c_m, 15.0, scale=(1.0, 1.0, 2.0))
    pk = np.stack([-0.55 * (x - c_m[0]) * w, -0.25 * (y - c_m[1]) * w, 10.0 * w], -1)
    deltas["pucker"] = pk

    # ---- mouth to the subject's left: rotation about the vertical axis
    w = gauss3(c_m, 1.0, scale=(34.0, 18.0, 60.0))
    dl = 0.11 * w
    cth, sth = np.cos(dl), np.sin(dl)
    ml = np.stack([x * cth + z * sth - x, np.zeros_like(x), -x * sth + z * cth - z], -1)
    deltas["mouthLeft"] = ml

    # ---- sneer: alae and upper lip up, bridge wrinkles
    sn = np.zeros_like(p)
    for i, sx in ((31, -1.0), (35, 1.0)):
        sn += gauss3(L3[i], 7.0)[:, None] * np.array([0.8 * sx, 3.5, 0.8])
        q = L3[i] + np.array([sx * 2.0, -7.0, 0.0])
        sn += gauss3(q, 9.0)[:, None] * np.array([0.0, 2.5, 0.5])
    sn += gauss3(L3[27] + np.array([0.0, -10.0, 0.0]), 8.0)[:, None] * np.array([0.0, 1.5, 0.0])
    deltas["sneer"] = sn

    deltas["smileBlink"] = deltas["smile"] + deltas["blink"]

    out = {"neutral": neutral}
    for name, d in deltas.items():
        v = neutral.copy()
        v[:n_skin] = p + d
        out[name] = _assemble(v, ctx, jaw_deg=JAW_OPEN_DEG if name == "jawOpen" else 0.0)
    return {n: out[n] for n in ("neutral", "jawOpen", "smile", "blink", "browsUp", "puff", "pucker", "mouthLeft",
                                "sneer", "smileBlink")}
