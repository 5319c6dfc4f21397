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
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PchipInterpolator

from ..core import sample_texture, vertex_normals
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


#: Grid columns per radian on the face are set for a head of this radius (mm).
_REFERENCE_RADIUS_MM = 85.0
#: Steps of the mouth sack from the upper to the lower lip edge; rings of each eye-socket cone.
_SACK_STEPS = 14
_SOCKET_RINGS = 6
#: Latitude bands and longitude segments of each eyeball sphere.
_EYEBALL_BANDS = 24
_EYEBALL_SEGMENTS = 36
#: Albedo atlas: the skin grid fills v in [_SKIN_V0, 1]; the strip below holds the
#: eye patch (left half), the mouth interior and the eye sockets (right half).
_SKIN_V0 = 0.125
#: Canonical box (x0, x1, y0, y1), mm, of the photo region shown by the eye patch.
_EYE_PATCH_BOX = (-52.0, 52.0, EYE - 13.0, EYE + 13.0)


@dataclass
class _EyeRim:
    """Skin-vertex indices around one eye opening, corner to corner in +x order.

    Attributes
    ----------
    upper, lower : (K,) int64
        Along the upper and the lower eyelid rim; both start and end at the
        same two corner vertices.
    """

    upper: np.ndarray
    lower: np.ndarray


@dataclass
class _SkinMesh:
    """The skin: the warped cylindrical grid, cut along the lip line, open at the eyes.

    Attributes
    ----------
    vertices : (N, 3) float64
        Canonical frame, millimetres.
    faces : (F, 3) int64
        Triangles into ``vertices``.
    grid_uv : (N, 2) float64
        Column and row of each vertex as fractions of the grid, in [0, 1]
        (u around the head from theta = -pi, v up from the neck).
    grid_shape : (int, int)
        Rows and columns of the grid (the columns include the seam duplicate).
    upper_lip_edge, lower_lip_edge : (K,) int64
        The lip cut, corner to corner in +x order: the upper-lip and the
        lower-lip copies of the lip-row vertices (the corners are shared).
    eye_rims : list of two _EyeRim
        The subject's right eye (x < 0) first.
    """

    vertices: np.ndarray
    faces: np.ndarray
    grid_uv: np.ndarray
    grid_shape: tuple[int, int]
    upper_lip_edge: np.ndarray
    lower_lip_edge: np.ndarray
    eye_rims: list[_EyeRim]


@dataclass
class _Socket:
    """One eye socket: rings from a copy of the rim loop down to an apex behind the eyeball.

    Attributes
    ----------
    rim_loop : (L,) int64
        Skin vertices of the closed rim: the upper rim, then the lower rim back.
    ring_ids : (L, _SOCKET_RINGS) int64
        Vertex ids of the cone; ring 0 lies on the rim.
    apex : int
        Vertex id of the cone's tip.
    faces : (F, 3) int64
    """

    rim_loop: np.ndarray
    ring_ids: np.ndarray
    apex: int
    faces: np.ndarray


@dataclass
class _Layout:
    """What each vertex range of the built-in mesh is, and what hangs from what.

    Vertex order: the skin ``[0, n_skin)``, the two eyeballs, the mouth sack,
    the two eye sockets (``n_total`` vertices in all).  :func:`_assemble`
    rebuilds the sack and the sockets from the skin of any expression.

    Attributes
    ----------
    head : _Head
    n_skin, n_total : int
    upper_lip_edge, lower_lip_edge : (K,) int64
        As in :class:`_SkinMesh`.
    eye_rims : list of two _EyeRim
    sack_ids : (K, _SACK_STEPS + 1) int64
        Vertex ids of the mouth sack; row c runs from ``upper_lip_edge[c]``
        (column 0) back and down to ``lower_lip_edge[c]`` (last column).
    sack_faces : (F, 3) int64
    sockets : list of two _Socket
    """

    head: _Head
    n_skin: int
    n_total: int
    upper_lip_edge: np.ndarray
    lower_lip_edge: np.ndarray
    eye_rims: list[_EyeRim]
    sack_ids: np.ndarray
    sack_faces: np.ndarray
    sockets: list[_Socket]


@functools.lru_cache(maxsize=4)
def builtin_subject(spacing_mm: float = 1.0, albedo_size: int = 1024) -> Subject:
    """The built-in subject, cached per process (arrays are read-only)."""
    return freeze(build_builtin(spacing_mm=spacing_mm, albedo_size=albedo_size))


def build_builtin(*, spacing_mm: float = 1.0, albedo_size: int = 1024) -> Subject:
    """Build the procedural head (see the module docstring).

    Parameters
    ----------
    spacing_mm : float
        Skin grid spacing on the face, millimetres (2.5 times coarser on the
        back of the head and the neck); ~100k vertices at 1 mm.
    albedo_size : int
        Side of the square albedo, texels.

    Returns
    -------
    Subject
        Canonical frame, millimetres; ``meta`` records the grid size, the
        eyeball vertex ranges, the jaw pivot, the eyeball centres and timings.
    """
    t0 = time.perf_counter()
    photo = alb.neutral_photo()
    t_photo = time.perf_counter() - t0
    lm = photo.landmarks_mm
    head = _Head(lm)

    skin_mesh = _skin_mesh(head, spacing_mm=spacing_mm)
    eyeballs = [_eyeball_mesh(centre) for centre in head.eye_c3]
    eyeball_ranges = []
    next_vertex = len(skin_mesh.vertices)
    for points, _ in eyeballs:
        eyeball_ranges.append((next_vertex, next_vertex + len(points)))
        next_vertex += len(points)
    layout = _interior_layout(head, skin_mesh, first_vertex=next_vertex)

    faces = np.concatenate([skin_mesh.faces]
                           + [eye_faces + first for (_, eye_faces), (first, _) in zip(eyeballs, eyeball_ranges)]
                           + [layout.sack_faces] + [socket.faces for socket in layout.sockets]).astype(np.int64)
    neutral = _assemble(np.concatenate([skin_mesh.vertices] + [points for points, _ in eyeballs]), layout,
                        jaw_deg=0.0)
    faces = _orient_interior(neutral, faces, layout)

    uv = _uv_layout(layout, skin_mesh.grid_uv, neutral, eyeball_ranges)
    skin_mask = np.zeros(layout.n_total, bool)
    skin_mask[:layout.n_skin] = True
    t_b = time.perf_counter()
    normals = vertex_normals(neutral, faces)
    albedo = _bake_albedo(neutral, normals, faces, uv, skin_mask, photo, size=int(albedo_size))
    t_bake = time.perf_counter() - t_b

    landmarks = _pick_landmarks(neutral, normals, layout, lm)
    face_mask = _face_region(neutral, normals, skin_mask, lm)

    t_e = time.perf_counter()
    expressions = _expressions(neutral, faces, layout, landmarks)
    t_expr = time.perf_counter() - t_e
    n_rows, n_cols = skin_mesh.grid_shape
    meta = dict(kind="builtin", spacing_mm=spacing_mm, albedo_size=int(albedo_size), n_skin=int(layout.n_skin),
                grid=(int(n_rows), int(n_cols)), eyeball_ranges=[list(map(int, r)) for r in eyeball_ranges],
                jaw_pivot=JAW_PIVOT.tolist(), eye_centres=[c.tolist() for c in head.eye_c3],
                seconds=dict(photo=round(t_photo, 3), bake=round(t_bake, 3), expressions=round(t_expr, 3),
                             total=round(time.perf_counter() - t0, 3)))
    subj = Subject(name="builtin", vertices=neutral, faces=faces, uv=uv, albedo=albedo,
                   landmarks=landmarks.astype(np.int64), skin=skin_mask, face=face_mask,
                   expressions=expressions, meta=meta)
    subj.validate()
    return subj


# ---------------------------------------------------------------------------- skin grid

def _skin_mesh(head: _Head, *, spacing_mm: float) -> _SkinMesh:
    """The skin of the head: a cylindrical grid whose rows are warped onto the
    lip line and the eyelid rims, triangulated with the lips cut apart and the
    eye openings left open (unused vertices dropped)."""
    thetas, row_heights = _grid_samples(spacing_mm)
    n_rows, n_cols = len(row_heights), len(thetas)
    lip_row, lower_rim_row, upper_rim_row = _feature_rows(head, row_heights)
    feature_rows = (lip_row, lower_rim_row, upper_rim_row)
    target_y = {k: np.full(n_cols, row_heights[k]) for k in feature_rows}
    follow = {k: np.zeros(n_cols) for k in feature_rows}  # 1 = the row runs along the feature
    eye_spans = [_fit_eye_rim_rows(head, thetas, eye, upper_y=target_y[upper_rim_row],
                                   upper_follow=follow[upper_rim_row], lower_y=target_y[lower_rim_row],
                                   lower_follow=follow[lower_rim_row])
                 for eye in range(2)]
    lip_span = _fit_lip_row(head, thetas, lip_y=target_y[lip_row], lip_follow=follow[lip_row])
    grid_vertices = _grid_vertices(head, thetas, _warp_rows(row_heights, target_y, follow))
    faces, cut_cols = _grid_faces(n_rows, n_cols, lip_row=lip_row, lip_span=lip_span,
                                  rim_rows=(lower_rim_row, upper_rim_row), eye_spans=eye_spans)

    # per-vertex grid position: the grid (row-major), then the lower-lip copies of the cut columns
    vertices = np.concatenate([grid_vertices, grid_vertices[lip_row * n_cols + cut_cols]])
    row_of = np.concatenate([np.repeat(np.arange(n_rows), n_cols), np.full(len(cut_cols), lip_row)])
    col_of = np.concatenate([np.tile(np.arange(n_cols), n_rows), cut_cols])
    is_lower_copy = np.concatenate([np.zeros(n_rows * n_cols, bool), np.ones(len(cut_cols), bool)])
    grid_uv = np.stack([col_of / (n_cols - 1), row_of / (n_rows - 1)], -1)

    used = np.zeros(len(vertices), bool)
    used[faces.ravel()] = True
    new_index = np.cumsum(used) - 1
    vertices, row_of, col_of, is_lower_copy, grid_uv = (a[used] for a in (vertices, row_of, col_of,
                                                                          is_lower_copy, grid_uv))
    faces = new_index[faces]

    def at(row, col, lower=False):
        """Index of the kept vertex at grid (row, col) (its lower-lip copy if ``lower``); -1 if dropped."""
        hit = np.flatnonzero((row_of == row) & (col_of == col) & (is_lower_copy == lower))
        return int(hit[0]) if len(hit) else -1

    first_lip_col, last_lip_col = lip_span
    upper_lip_edge = np.array([at(lip_row, first_lip_col)] + [at(lip_row, j) for j in cut_cols]
                              + [at(lip_row, last_lip_col)])
    lower_lip_edge = np.array([at(lip_row, first_lip_col)] + [at(lip_row, j, True) for j in cut_cols]
                              + [at(lip_row, last_lip_col)])
    eye_rims = []
    for first_col, last_col in eye_spans:
        cols = np.arange(first_col, last_col + 1)
        # the corner columns collapsed onto their lower-rim vertex
        upper = np.array([at(lower_rim_row, cols[0])] + [at(upper_rim_row, j) for j in cols[1:-1]]
                         + [at(lower_rim_row, cols[-1])])
        eye_rims.append(_EyeRim(upper=upper, lower=np.array([at(lower_rim_row, j) for j in cols])))
    return _SkinMesh(vertices=vertices, faces=faces, grid_uv=grid_uv, grid_shape=(n_rows, n_cols),
                     upper_lip_edge=upper_lip_edge, lower_lip_edge=lower_lip_edge, eye_rims=eye_rims)


def _grid_samples(spacing_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Column angles ``thetas`` (C,) radians over [-pi, pi] (the last column is
    the seam duplicate of the first), ``spacing_mm`` apart on the face and 2.5
    times that on the back; natural row heights (R,) mm from the neck to the
    crown, ``spacing_mm`` apart from the lower neck to the forehead."""
    thetas = _density_samples(-np.pi, np.pi, -2.0, 2.0, spacing_mm / _REFERENCE_RADIUS_MM,
                              2.5 * spacing_mm / _REFERENCE_RADIUS_MM, 0.3)
    row_heights = _density_samples(Y_BOTTOM, Y_TOP, -130.0, 100.0, spacing_mm, 2.5 * spacing_mm, 10.0)
    return thetas, row_heights


def _feature_rows(head: _Head, row_heights: np.ndarray) -> tuple[int, int, int]:
    """Grid rows (lip line, lower eyelid rims, upper eyelid rims) nearest the
    mean photo-landmark height of each feature; the rim rows at least 3 apart."""
    lm = head.lm

    def nearest_row(y):
        return int(np.argmin(np.abs(row_heights - y)))

    lip_row = nearest_row(float(head.lip_pts[:, 1].mean()))
    upper_rim_row = nearest_row(lm[[37, 38, 43, 44], 1].mean())
    lower_rim_row = nearest_row(lm[[40, 41, 46, 47], 1].mean())
    if upper_rim_row - lower_rim_row < 3:
        upper_rim_row = lower_rim_row + 3
    return lip_row, lower_rim_row, upper_rim_row


def _column_x(head: _Head, thetas: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Frontal x (mm) of the skin in each column ``thetas`` (C,) at heights ``y`` (C,)."""
    return head.r(thetas, y) * np.sin(thetas)


def _fit_eye_rim_rows(head: _Head, thetas: np.ndarray, eye: int, *, upper_y: np.ndarray, upper_follow: np.ndarray,
                      lower_y: np.ndarray, lower_follow: np.ndarray) -> tuple[int, int]:
    """Make the upper and lower rim rows run along eye ``eye``'s lid rims.

    The columns nearest the eye corners are snapped onto them, the landmark
    rim curves are stretched to span those columns, and the row targets are
    written into ``upper_y``/``lower_y`` (C,) mm with weight 1 in
    ``upper_follow``/``lower_follow`` (C,) (updated in place); beside the
    eye both rows relax from the corner height back to their natural height
    within 7 mm (never lowering the weight an earlier eye gave a column).

    Returns
    -------
    (first_col, last_col) : the columns of the two eye corners.
    """
    n_cols = len(thetas)
    up_pts, lo_pts = head.rim_curves(eye)
    xs = _column_x(head, thetas, np.full(n_cols, float(head.eye_c2[eye][1])))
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
    upper_y[cols] = yu
    lower_y[cols] = yl
    upper_follow[cols] = 1.0
    lower_follow[cols] = 1.0
    for side, jc, yc in ((-1, ja, y_corner[0]), (1, jb, y_corner[1])):
        beyond = (np.arange(n_cols) - jc) * side > 0
        b = 1.0 - _smoothstep(0.0, 7.0, np.abs(xs - xs[jc]))
        sel = beyond & front & (b > upper_follow)
        for row_y, row_follow in ((upper_y, upper_follow), (lower_y, lower_follow)):
            row_y[sel] = yc
            row_follow[sel] = b[sel]
    return ja, jb


def _fit_lip_row(head: _Head, thetas: np.ndarray, *, lip_y: np.ndarray, lip_follow: np.ndarray) -> tuple[int, int]:
    """Make the lip row run along the lip line.

    As :func:`_fit_eye_rim_rows`: the columns nearest the mouth corners are
    snapped onto them, the row target is written into ``lip_y`` (C,) mm with
    weight 1 in ``lip_follow`` (C,) (in place), relaxing within 8 mm beside
    the mouth.

    Returns
    -------
    (first_col, last_col) : the columns of the two mouth corners.
    """
    n_cols = len(thetas)
    xs = _column_x(head, thetas, np.full(n_cols, float(head.lip_pts[:, 1].mean())))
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
    lip_y[cols_m] = ylm
    lip_follow[cols_m] = 1.0
    for side, jc, yc in ((-1, ja_m, ylm[0]), (1, jb_m, ylm[-1])):
        beyond = (np.arange(n_cols) - jc) * side > 0
        b = 1.0 - _smoothstep(0.0, 8.0, np.abs(xs - xs[jc]))
        sel = beyond & front
        lip_y[sel] = yc
        lip_follow[sel] = b[sel]
    return ja_m, jb_m


def _warp_rows(row_heights: np.ndarray, target_y: dict[int, np.ndarray],
               follow: dict[int, np.ndarray]) -> np.ndarray:
    """Heights (R, C) mm of every grid vertex: each feature row ``k`` moves by
    ``follow[k] * (target_y[k] - row_heights[k])`` per column, the first and
    last rows stay, and the offsets are linear in row index in between."""
    n_rows = len(row_heights)
    n_cols = len(next(iter(target_y.values())))
    krows = sorted(target_y)
    offs = np.zeros((n_rows, n_cols))
    anchor_rows = [0] + krows + [n_rows - 1]
    anchor_off = [np.zeros(n_cols)] + [follow[k] * (target_y[k] - row_heights[k]) for k in krows] + [np.zeros(n_cols)]
    for (ra, oa), (rb, ob) in zip(zip(anchor_rows[:-1], anchor_off[:-1]), zip(anchor_rows[1:], anchor_off[1:])):
        t = (np.arange(ra, rb + 1) - ra) / max(rb - ra, 1)
        offs[ra:rb + 1] = (1 - t)[:, None] * oa[None, :] + t[:, None] * ob[None, :]
    return row_heights[:, None] + offs


def _grid_vertices(head: _Head, thetas: np.ndarray, y_grid: np.ndarray) -> np.ndarray:
    """Skin points (R * C, 3) mm, row-major, at the column angles ``thetas`` (C,)
    and heights ``y_grid`` (R, C); the top row is the crown pole and the seam
    column repeats the first exactly."""
    n_rows, n_cols = y_grid.shape
    th_grid = np.broadcast_to(thetas[None, :], (n_rows, n_cols))
    r_grid = head.r(th_grid, y_grid)
    r_grid[-1] = 0.0
    verts = np.stack([r_grid * np.sin(th_grid), y_grid, r_grid * np.cos(th_grid)], axis=-1).reshape(-1, 3)
    verts.reshape(n_rows, n_cols, 3)[:, -1] = verts.reshape(n_rows, n_cols, 3)[:, 0]
    return verts


def _grid_faces(n_rows: int, n_cols: int, *, lip_row: int, lip_span: tuple[int, int], rim_rows: tuple[int, int],
                eye_spans: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of the skin grid: two per quad, none inside the eye openings
    (between the rim rows, between the corner columns), the quads below the lip
    row using the lower-lip copies of its vertices inside the mouth, and the
    collapsed vertices merged (eye corner columns between the rim rows, the crown pole).

    Returns
    -------
    faces : (F, 3) int64
        Indices into the grid vertices (row-major, ``n_rows * n_cols``)
        followed by the lower-lip copies, one per cut column.
    cut_cols : (K,) int64
        Columns strictly between the mouth corners, whose lip-row vertex is cut in two.
    """
    def vid(i, j):
        return i * n_cols + j

    lower_rim_row, upper_rim_row = rim_rows
    ii, jj = np.meshgrid(np.arange(n_rows - 1), np.arange(n_cols - 1), indexing="ij")
    keep = np.ones_like(ii, dtype=bool)
    for first_col, last_col in eye_spans:
        keep[lower_rim_row:upper_rim_row, first_col:last_col] = False
    v00, v01 = vid(ii, jj), vid(ii, jj + 1)
    v10, v11 = vid(ii + 1, jj), vid(ii + 1, jj + 1)
    cut_cols = np.arange(lip_span[0] + 1, lip_span[1])
    n_grid = n_rows * n_cols
    lower_map = np.full(n_cols, -1)
    lower_map[cut_cols] = n_grid + np.arange(len(cut_cols))
    row_below = ii == lip_row - 1  # quads whose top row is the lip row
    for arr, jo in ((v10, 0), (v11, 1)):
        jcol = jj + jo
        sel = row_below & (lower_map[np.minimum(jcol, n_cols - 1)] >= 0)
        arr[sel] = lower_map[jcol[sel]]
    tris = np.concatenate([np.stack([v00, v01, v11], -1)[keep], np.stack([v00, v11, v10], -1)[keep]])

    remap = np.arange(n_grid + len(cut_cols))
    for first_col, last_col in eye_spans:
        for jc in (first_col, last_col):
            remap[vid(np.arange(lower_rim_row, upper_rim_row + 1), jc)] = vid(lower_rim_row, jc)
    remap[vid(n_rows - 1, np.arange(n_cols))] = vid(n_rows - 1, n_cols // 2)
    tris = remap[tris]
    tris = tris[(tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])]
    return tris, cut_cols


# ---------------------------------------------------------------------------- eyeballs, mouth sack, eye sockets

def _eyeball_mesh(centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A closed UV sphere (semi-axes EYEBALL_RX, EYEBALL_R, EYEBALL_R mm) around
    ``centre`` (3,): its points (P, 3) mm and outward faces (F, 3) into them."""
    n_lat, n_lon = _EYEBALL_BANDS, _EYEBALL_SEGMENTS
    phi = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    psi = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    P, S = np.meshgrid(phi, psi, indexing="ij")
    pts = np.stack([np.sin(P) * np.cos(S), np.sin(P) * np.sin(S), np.cos(P)], -1).reshape(-1, 3)
    pts = np.concatenate([[[0, 0, 1.0]], pts, [[0, 0, -1.0]]]) * np.array([EYEBALL_RX, EYEBALL_R, EYEBALL_R]) + centre

    def ring(a):
        return 1 + a * n_lon

    last = len(pts) - 1
    faces = []
    for s in range(n_lon):
        s1 = (s + 1) % n_lon
        faces.append([0, ring(0) + s, ring(0) + s1])
        for a in range(n_lat - 2):
            p00, p01 = ring(a) + s, ring(a) + s1
            p10, p11 = ring(a + 1) + s, ring(a + 1) + s1
            faces += [[p00, p10, p11], [p00, p11, p01]]
        faces.append([ring(n_lat - 2) + s, last, ring(n_lat - 2) + s1])
    faces = np.array(faces)
    fn = np.cross(pts[faces[:, 1]] - pts[faces[:, 0]], pts[faces[:, 2]] - pts[faces[:, 0]])
    if np.mean(np.einsum("ij,ij->i", fn, pts[faces].mean(1) - centre)) < 0:
        faces = faces[:, [0, 2, 1]]
    return pts, faces


def _interior_layout(head: _Head, skin_mesh: _SkinMesh, *, first_vertex: int) -> _Layout:
    """Vertex ids and faces of the mouth sack and the two eye sockets, numbered
    from ``first_vertex`` on (after the skin and the eyeballs)."""
    n_lip = len(skin_mesh.upper_lip_edge)
    sack_ids = first_vertex + np.arange(n_lip * (_SACK_STEPS + 1)).reshape(n_lip, _SACK_STEPS + 1)
    next_vertex = first_vertex + sack_ids.size
    sockets = []
    for rim in skin_mesh.eye_rims:
        sockets.append(_socket(np.concatenate([rim.upper, rim.lower[1:-1][::-1]]), first_vertex=next_vertex))
        next_vertex = sockets[-1].apex + 1
    return _Layout(head=head, n_skin=len(skin_mesh.vertices), n_total=next_vertex,
                   upper_lip_edge=skin_mesh.upper_lip_edge, lower_lip_edge=skin_mesh.lower_lip_edge,
                   eye_rims=skin_mesh.eye_rims, sack_ids=sack_ids, sack_faces=_sack_faces(sack_ids),
                   sockets=sockets)


def _sack_faces(sack_ids: np.ndarray) -> np.ndarray:
    """Two triangles (F, 3) per cell of the sack's (lip column, step) grid of vertex ids (K, S)."""
    faces = []
    for c in range(len(sack_ids) - 1):
        for s in range(sack_ids.shape[1] - 1):
            a, b_, c_, d_ = sack_ids[c, s], sack_ids[c + 1, s], sack_ids[c, s + 1], sack_ids[c + 1, s + 1]
            faces += [[a, c_, d_], [a, d_, b_]]
    return np.array(faces)


def _socket(rim_loop: np.ndarray, *, first_vertex: int) -> _Socket:
    """An eye socket hanging from the closed ``rim_loop`` (L,) of skin vertices:
    _SOCKET_RINGS rings of L vertices, then the apex, numbered from ``first_vertex``."""
    n_loop = len(rim_loop)
    ids = first_vertex + np.arange(n_loop * _SOCKET_RINGS).reshape(n_loop, _SOCKET_RINGS)
    apex = first_vertex + ids.size
    faces = []
    for a in range(n_loop):
        a1 = (a + 1) % n_loop
        for t in range(_SOCKET_RINGS - 1):
            faces += [[ids[a, t], ids[a1, t], ids[a1, t + 1]], [ids[a, t], ids[a1, t + 1], ids[a, t + 1]]]
        faces.append([ids[a, -1], ids[a1, -1], apex])
    return _Socket(rim_loop=rim_loop, ring_ids=ids, apex=apex, faces=np.array(faces))


def _rot_x(v, ang, pivot):
    """Rotate points v (N,3) about the x axis through pivot by per-point angles ang (N,) (radians)."""
    d = v - pivot
    c, s = np.cos(ang), np.sin(ang)
    out = d.copy()
    out[:, 1] = d[:, 1] * c - d[:, 2] * s
    out[:, 2] = d[:, 1] * s + d[:, 2] * c
    return out + pivot


def _assemble(verts: np.ndarray, layout: _Layout, *, jaw_deg: float) -> np.ndarray:
    """All vertices (n_total, 3) mm: ``verts`` (the skin and the eyeballs, or
    more) with the mouth sack and the eye sockets rebuilt from its skin; the
    sack's lower half is turned by the jaw angle ``jaw_deg`` (degrees)."""
    v = np.array(verts[:layout.n_skin], dtype=np.float64)
    out = np.zeros((layout.n_total, 3))
    m = min(len(verts), layout.n_total)
    out[:m] = verts[:m]
    # mouth sack: cubic Bezier loop per lip column from the upper edge back and down to the lower edge
    eu, el = v[layout.upper_lip_edge], v[layout.lower_lip_edge]
    n = len(eu)
    g = np.sin(np.linspace(0, np.pi, n)) ** 0.7
    depth = 40.0 * (0.55 + 0.45 * g)
    cu = eu + np.stack([np.zeros(n), 16.0 * g, -depth], -1)
    off_l = np.stack([np.zeros(n), -16.0 * g, -depth], -1)
    ang = np.radians(jaw_deg)
    c, s = np.cos(ang), np.sin(ang)
    off_l = np.stack([off_l[:, 0], off_l[:, 1] * c - off_l[:, 2] * s, off_l[:, 1] * s + off_l[:, 2] * c], -1)
    cl = el + off_l
    ss = np.linspace(0, 1, _SACK_STEPS + 1)[None, :, None]
    P = ((1 - ss) ** 3 * eu[:, None] + 3 * (1 - ss) ** 2 * ss * cu[:, None] + 3 * (1 - ss) * ss ** 2 * cl[:, None]
         + ss ** 3 * el[:, None])
    out[layout.sack_ids] = P
    # eye sockets: cones from the rims to a point behind the eyeball centre
    for k, socket in enumerate(layout.sockets):
        rim = v[socket.rim_loop]
        apex = layout.head.eye_c3[k] + np.array([0.0, 0.0, -6.0])
        tt = np.linspace(0, 1, _SOCKET_RINGS + 1)[:-1][None, :, None]
        out[socket.ring_ids] = rim[:, None] * (1 - tt) + apex * tt
        out[socket.apex] = apex
    return out


def _orient_interior(verts: np.ndarray, faces: np.ndarray, layout: _Layout) -> np.ndarray:
    """Flip sack/socket triangles so their normals face the cavity opening (outwards
    through the mouth / eye), consistent with the skin they hang from."""
    faces = faces.copy()
    interior = (faces >= layout.n_skin).all(1) & ~_is_eyeball(faces, layout)
    v = verts
    # reference interior points: behind the lip line and the eyeball centres
    fc = v[faces].mean(1)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    sack = interior & np.isin(faces[:, 0], layout.sack_ids.ravel())
    centre_m = v[layout.upper_lip_edge].mean(0) + np.array([0.0, 0.0, -12.0])
    flip = np.zeros(len(faces), bool)
    # one decision per surface (winding is consistent by construction): normals towards the cavity
    if np.mean(np.einsum("ij,ij->i", fn[sack], centre_m - fc[sack]) > 0) < 0.5:
        flip |= sack
    for k, socket in enumerate(layout.sockets):
        m = interior & np.isin(faces[:, 0], np.r_[socket.ring_ids.ravel(), socket.apex])
        cen = layout.head.eye_c3[k]
        if np.mean(np.einsum("ij,ij->i", fn[m], cen - fc[m]) > 0) < 0.5:
            flip |= m
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return faces


def _is_eyeball(faces, layout: _Layout):
    # eyeballs are the vertices between the skin and the sack
    lo = layout.n_skin
    hi = int(layout.sack_ids.min())
    return (faces >= lo).all(1) & (faces < hi).all(1)


# ---------------------------------------------------------------------------- UVs and albedo

def _uv_layout(layout: _Layout, grid_uv: np.ndarray, neutral: np.ndarray,
               eyeball_ranges: list[tuple[int, int]]) -> np.ndarray:
    """Per-vertex texture coordinates (n_total, 2) float32 (OBJ convention, v up).

    The skin grid fills v >= _SKIN_V0; below it the eyeballs take the left
    half (a frontal projection of their ``neutral`` points through
    _EYE_PATCH_BOX), the mouth sack (v < 0.062) and the eye sockets the right
    half, in the rows :func:`_paint_bottom_strip` paints.
    """
    uv = np.zeros((layout.n_total, 2), np.float32)
    uv[:layout.n_skin] = np.stack([grid_uv[:, 0], _SKIN_V0 + (1 - _SKIN_V0) * grid_uv[:, 1]], -1)
    eye_box = _EYE_PATCH_BOX
    for (a, b_) in eyeball_ranges:
        p = neutral[a:b_]
        uv[a:b_, 0] = 0.5 * (p[:, 0] - eye_box[0]) / (eye_box[1] - eye_box[0])
        uv[a:b_, 1] = 0.125 * (p[:, 1] - eye_box[2]) / (eye_box[3] - eye_box[2])
    us = np.linspace(0.51, 0.99, len(layout.upper_lip_edge))
    ss = np.linspace(0.0, 1.0, _SACK_STEPS + 1)
    uv[layout.sack_ids, 0] = us[:, None]
    uv[layout.sack_ids, 1] = (0.004 + 0.054 * ss)[None, :]
    for socket in layout.sockets:
        tt = np.linspace(0, 1, _SOCKET_RINGS)
        uv[socket.ring_ids, 0] = np.linspace(0.51, 0.99, len(socket.rim_loop))[:, None]
        uv[socket.ring_ids, 1] = (0.07 + 0.05 * tt)[None, :]
        uv[socket.apex] = (0.75, 0.12)
    return uv


def _bake_albedo(neutral: np.ndarray, normals: np.ndarray, faces: np.ndarray, uv: np.ndarray, skin_mask: np.ndarray,
                 photo: alb.FrontalPhoto, *, size: int) -> np.ndarray:
    """The albedo (size, size, 3) float32: the photo baked onto the skin charts
    from the ``neutral`` points and unit ``normals`` (M, 3) (:func:`albedo.bake_albedo`),
    then the eye, mouth and socket patches of the bottom strip."""
    fmask = skin_mask[faces].all(1)
    valid, (tpos, tnrm) = alb.rasterize_uv(uv, faces, (size, size), [neutral, normals], face_mask=fmask)
    tnrm /= np.maximum(np.linalg.norm(tnrm, axis=-1, keepdims=True), 1e-9)
    hairline = float(photo.landmarks_mm[17:27, 1].max() + 32.0)
    tex = alb.bake_albedo(tpos, tnrm, valid, photo, hairline_y=hairline)
    _paint_bottom_strip(tex, photo, _EYE_PATCH_BOX)
    return tex


def _face_region(neutral: np.ndarray, normals: np.ndarray, skin_mask: np.ndarray, lm: np.ndarray) -> np.ndarray:
    """The "face skin" scoring region (M,) bool: skin within 80 degrees of
    straight ahead, from 2 mm below the photo's jaw line (landmarks 0-16 of
    ``lm`` (68, 2) mm) to 40 mm above the brows, not facing backwards."""
    theta_v = np.arctan2(neutral[:, 0], neutral[:, 2])
    jaw_y = np.interp(neutral[:, 0], lm[0:17, 0], lm[0:17, 1], left=lm[0, 1], right=lm[16, 1])
    return skin_mask & (np.abs(theta_v) < np.radians(80)) & (neutral[:, 1] <= lm[17:27, 1].max() + 40.0) & \
        (neutral[:, 1] >= jaw_y - 2.0) & (normals[:, 2] > -0.2)


# ---------------------------------------------------------------------------- albedo patches

def _paint_bottom_strip(tex: np.ndarray, photo, eye_box) -> None:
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

def _pick_landmarks(v: np.ndarray, nrm: np.ndarray, layout: _Layout, lm: np.ndarray) -> np.ndarray:
    """Vertex indices (68,) int64 of the landmarks on the neutral ``v`` (M, 3)
    with normals ``nrm`` (M, 3): the skin vertices nearest (frontal x, y) to the
    photo landmarks ``lm`` (68, 2) mm, from the right sets (upper/lower lip
    copies, eyelid rims; other landmarks: the front-facing skin)."""
    lip_up, lip_lo = layout.upper_lip_edge, layout.lower_lip_edge
    out = np.zeros(68, np.int64)
    front = np.flatnonzero((np.arange(len(v)) < layout.n_skin) & (nrm[:, 2] > 0.15) & (v[:, 2] > 0))
    sets = {}
    for i in (61, 62, 63, 60):
        sets[i] = lip_up[1:-1]
    for i in (65, 66, 67, 64):
        sets[i] = lip_lo[1:-1]
    e0, e1 = layout.eye_rims
    for i in (37, 38):
        sets[i] = e0.upper
    for i in (40, 41):
        sets[i] = e0.lower
    for i in (36, 39):
        sets[i] = np.r_[e0.upper[[0, -1]]]
    for i in (43, 44):
        sets[i] = e1.upper
    for i in (46, 47):
        sets[i] = e1.lower
    for i in (42, 45):
        sets[i] = np.r_[e1.upper[[0, -1]]]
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

def _expressions(neutral: np.ndarray, faces: np.ndarray, layout: _Layout,
                 landmarks: np.ndarray) -> dict[str, np.ndarray]:
    """Vertex positions (M, 3) mm of each core expression, from the ``neutral``
    (M, 3), its ``faces`` and ``landmarks`` (68,) vertex indices."""
    n_skin = layout.n_skin
    p = neutral[:n_skin]
    nrm = vertex_normals(neutral, faces)[:n_skin]
    # the two copies of the cut lip row share one normal (so displacements along normals keep the lips closed)
    lu, ll = layout.upper_lip_edge, layout.lower_lip_edge
    avg = nrm[lu] + nrm[ll]
    avg /= np.maximum(np.linalg.norm(avg, axis=1, keepdims=True), 1e-9)
    nrm[lu] = avg
    nrm[ll] = avg
    head = layout.head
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
    for k, rim in enumerate(layout.eye_rims):
        c = head.eye_c3[k]
        U, Lo = neutral[rim.upper], neutral[rim.lower]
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
        up_rim[rim.upper[1:-1]] = True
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
    rims = np.concatenate([neutral[rim.upper] for rim in layout.eye_rims])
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
        out[name] = _assemble(v, layout, jaw_deg=JAW_OPEN_DEG if name == "jawOpen" else 0.0)
    return {n: out[n] for n in ("neutral", "jawOpen", "smile", "blink", "browsUp", "puff", "pucker", "mouthLeft",
                                "sneer", "smileBlink")}
