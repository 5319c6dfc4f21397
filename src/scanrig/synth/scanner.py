"""Fused textured scans of a virtual subject, with exact ground truth.

A real low-cost capture (the paper's section 3, after Hernandez et al.) fuses
many depth frames into a cylindrical depth map around the head, bilateral
filters it, triangulates neighbouring map pixels and projects a colour image
onto the result.  :func:`scan_expression` imitates the output of that pipeline
directly, without simulating the frames:

1. pose the expression with a random head pose (a few degrees, +-2 cm): each
   scan lives in its own frame;
2. rasterise the posed subject into a cylindrical map around the scan frame's
   vertical axis (outermost surface per map pixel), with a per-scan random
   resolution jitter and sub-pixel grid offset, over an ear-to-ear window with
   ragged borders;
3. degrade the radii the way fusion leaves them (see :class:`SensorModel`):
   residual bilateral smoothing, correlated low-frequency error, white noise
   growing with the squared sensor distance and at grazing angles,
   quantisation, missing data at grazing angles and in random blobs;
4. triangulate neighbouring map pixels (no triangles across depth jumps), and
   bake a texture in the map's own layout from the albedo (optional baked
   Lambert lighting, in the scan frame so it changes with the head pose), at
   the sensor's colour resolution with exposure / white-balance jitter and
   colour noise.

Every scan vertex keeps the subject triangle and barycentric coordinates it
was sampled from, so its exact position on the neutral (``skin_points``) and
on the posed expression is known.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

from ..core import rasterize, sample_texture, vertex_normals
from ..scans import Scan, uv_to_pixels
from . import albedo as alb
from .subject import Subject

#: Millimetres per scan unit.
MM_PER_UNIT = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


@dataclass(frozen=True)
class SensorModel:
    """Residual error of a capture pipeline's fused output (not of raw frames).

    Attributes (millimetres unless said)
    ----------
    grid_mm : cylindrical map cell size on the face (vertex spacing).
    tex_mm : effective colour resolution (the texture is blurred to it).
    tex_sample_mm : texel spacing of the written texture.
    depth_sigma_mm : white radial noise at ``distance_mm`` (grows with distance squared).
    lowfreq_sigma_mm, lowfreq_scale_mm : correlated residual (registration / fusion drift) and its scale.
    quant_mm : quantisation step of the fused radii.
    smooth_mm : spatial sigma of the residual bilateral smoothing.
    distance_mm : capture distance (sensor in front of the face).
    grazing_cos : map cells whose surface makes |cos| below this with the map ray are missing.
    hole_fraction : fraction of cells lost in random blobs.
    color_sigma : per-texel colour noise (0..1 units).
    exposure_jitter : relative exposure / white-balance variation between scans.
    noise : False turns every degradation off (exact resampling of the surface).
    """

    name: str
    grid_mm: float
    tex_mm: float
    tex_sample_mm: float
    depth_sigma_mm: float
    lowfreq_sigma_mm: float
    lowfreq_scale_mm: float
    quant_mm: float
    smooth_mm: float
    distance_mm: float
    grazing_cos: float
    hole_fraction: float
    color_sigma: float
    exposure_jitter: float
    noise: bool = True


#: Known sensors, residual noise ordered kinect1 > realsense > structure > photogrammetry > ideal.
SENSORS: dict[str, SensorModel] = {
    "ideal": SensorModel("ideal", 1.0, 0.45, 0.45, 0, 0, 20, 0, 0, 500, 0.0, 0, 0, 0, noise=False),
    "photogrammetry": SensorModel("photogrammetry", 0.6, 0.3, 0.3, 0.03, 0.05, 25, 0.0, 0.0, 800, 0.05, 0.002,
                                  0.006, 0.01),
    "structure": SensorModel("structure", 1.0, 0.7, 0.5, 0.2, 0.25, 18, 0.1, 0.6, 450, 0.12, 0.006, 0.012, 0.03),
    "realsense": SensorModel("realsense", 1.3, 0.9, 0.55, 0.35, 0.45, 15, 0.2, 0.9, 500, 0.15, 0.01, 0.018, 0.04),
    "kinect1": SensorModel("kinect1", 2.0, 1.6, 0.8, 0.6, 0.9, 12, 0.5, 1.4, 750, 0.22, 0.02, 0.025, 0.06),
}


def get_sensor(sensor: str | SensorModel, *, noise: bool = True) -> SensorModel:
    """A :class:`SensorModel` by name (``noise=False``: same resolution, no degradation)."""
    if isinstance(sensor, SensorModel):
        model = sensor
    else:
        if sensor not in SENSORS:
            raise ValueError(f"unknown sensor {sensor!r}; choose one of {', '.join(SENSORS)}")
        model = SENSORS[sensor]
    return model if noise else replace(model, noise=False)


def unit_to_mm(unit: str) -> float:
    """Millimetres per unit of a unit name (``"mm"``, ``"cm"``, ``"m"``)."""
    if unit not in MM_PER_UNIT:
        raise ValueError(f"unknown unit {unit!r}; choose one of {', '.join(MM_PER_UNIT)}")
    return MM_PER_UNIT[unit]


# ---------------------------------------------------------------------------- hooks for a frame sensor

def rotation_matrix(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """R = Rz(roll) @ Ry(yaw) @ Rx(pitch) (yaw about y, pitch about x, roll about z)."""
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return rz @ ry @ rx


#: Default head-pose range of a scan, (yaw, pitch, roll) degrees: a subject asked to
#: face the scanner turns a few degrees, and nods and tilts less.
MAX_POSE_DEG = (8.0, 6.0, 4.0)


def random_pose(rng: np.random.Generator, *, max_deg=MAX_POSE_DEG, max_translation_mm: float = 20.0) -> np.ndarray:
    """A random rigid head pose (4x4, millimetres): yaw/pitch/roll uniform in
    +-max_deg, translation uniform in +-max_translation_mm per axis."""
    ang = rng.uniform(-1, 1, 3) * np.asarray(max_deg, float)
    pose = np.eye(4)
    pose[:3, :3] = rotation_matrix(*ang)
    pose[:3, 3] = rng.uniform(-1, 1, 3) * max_translation_mm
    return pose


def pose_subject(subject: Subject, expression: str = "neutral", pose: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Vertices of ``expression`` mapped by the 4x4 ``pose`` (canonical mm in;
    whatever frame/scale the pose maps to out), and the subject's faces."""
    v = np.asarray(subject.expression(expression), dtype=np.float64)
    if pose is not None:
        pose = np.asarray(pose, dtype=np.float64)
        v = v @ pose[:3, :3].T + pose[:3, 3]
    return v, subject.faces


def surface_color(subject: Subject, triangle: np.ndarray, bary: np.ndarray, *, normals: np.ndarray | None = None,
                  lighting: bool = False, light_dir: np.ndarray = alb.LIGHT_DIR) -> np.ndarray:
    """Colour (..., 3) of the subject's surface at points given by subject
    ``triangle`` (...) and ``bary`` (..., 3): the albedo through the UVs, times
    a Lambert shading of the (posed, world-frame) unit ``normals`` when
    ``lighting``.  The colour function shared by the fused scanner and a
    frame-based sensor."""

    tri = np.asarray(subject.faces)[np.asarray(triangle)]
    b = np.asarray(bary, dtype=np.float64)
    tex = subject.albedo
    h, w = tex.shape[:2]
    uvp = uv_to_pixels(subject.uv, w, h)
    xy = (uvp[tri[..., 0]] * b[..., 0:1] + uvp[tri[..., 1]] * b[..., 1:2] + uvp[tri[..., 2]] * b[..., 2:3])
    col = sample_texture(tex, xy)
    if lighting:
        if normals is None:
            raise ValueError("lighting needs the posed normals")
        col = alb.lambert(col, normals, light_dir=light_dir)
    return col


# ---------------------------------------------------------------------------- scans

@dataclass
class SynthScan:
    """One synthetic fused scan and its ground truth.

    ``vertices`` are in the scan's own frame and ``unit``; ``pose`` (4x4) maps
    canonical-millimetre points of the posed expression to them (scale
    included); ``triangle``/``bary`` locate each vertex's source point on the
    subject mesh (``skin_points``: that point on the neutral, canonical mm).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    texture: np.ndarray
    pose: np.ndarray
    unit: str
    mm_per_unit: float
    triangle: np.ndarray
    bary: np.ndarray
    skin_points: np.ndarray
    is_skin: np.ndarray
    sensor: str
    meta: dict = field(default_factory=dict)

    def to_scan(self, path: str | Path | None = None):
        """As a :class:`scanrig.scans.Scan` (what ``load_scan`` would return for its OBJ)."""

        return Scan(name=self.name, path=Path(path) if path else Path(f"{self.name}.obj"),
                    vertices=np.asarray(self.vertices, np.float64), faces=np.asarray(self.faces, np.int64),
                    uv=np.asarray(self.uv, np.float32), texture=np.asarray(self.texture, np.float32))

    def groundtruth(self) -> dict[str, np.ndarray]:
        """Arrays of ``groundtruth/<name>.npz``."""
        return dict(pose=self.pose, mm_per_unit=np.float64(self.mm_per_unit), skin_points=self.skin_points,
                    triangle=self.triangle, bary=self.bary, is_skin=self.is_skin)


def scan_rng(seed: int, subject_name: str, expression: str) -> np.random.Generator:
    """The random stream of one scan: independent of which other expressions are scanned."""
    return np.random.default_rng([int(seed), zlib.crc32(subject_name.encode()), zlib.crc32(expression.encode())])


def _smooth_noise(rng, shape, sigma_px):

    n = rng.standard_normal(shape).astype(np.float32)
    if sigma_px > 0.3:
        n = cv2.GaussianBlur(n, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    s = float(n.std())
    return n / s if s > 0 else n


def scan_expression(subject: Subject, expression: str, *, sensor: str | SensorModel = "structure", seed: int = 0,
                    unit: str = "mm", lighting: bool = False, noise: bool = True, max_pose_deg=MAX_POSE_DEG,
                    hide_above_mm: float | None = None) -> SynthScan:
    """Fused textured scan of one expression (see the module docstring).

    Parameters
    ----------
    subject : Subject
    expression : str
        Expression name (any spelling :meth:`Subject.select` accepts).
    sensor, seed, unit, lighting, noise
        As for :func:`scanrig.synth.synthesize`.
    max_pose_deg : (3,) float
        Head-pose range (yaw, pitch, roll), degrees: each angle is uniform in
        +-``max_pose_deg`` (:func:`random_pose`; the default :data:`MAX_POSE_DEG`).
    hide_above_mm : float, optional
        Canonical height (mm, the subject's frame, before the pose): map cells
        whose surface point on the expression lies above it get no geometry,
        as under a hair fringe.  Only the scan surface loses them; the ground
        truth of the cells kept is unchanged.  None (default): nothing hidden.

    Returns
    -------
    SynthScan
    """

    timings = {}
    t0 = time.perf_counter()
    model = get_sensor(sensor, noise=noise)
    mpu = unit_to_mm(unit)
    name = subject.select([expression])[0]
    rng = scan_rng(seed, subject.name, name)
    noisy = model.noise

    # ---- pose
    pose_mm = random_pose(rng, max_deg=max_pose_deg)
    R, t = pose_mm[:3, :3], pose_mm[:3, 3]
    P = np.asarray(subject.expressions[name], np.float64) @ R.T + t
    faces = np.asarray(subject.faces)
    nrm = vertex_normals(P, faces)

    # ---- cylinder window (scan frame): axis parallel to y near the posed head centre
    centre = t + np.array([rng.uniform(-4, 4), 0.0, rng.uniform(-4, 4)])
    lmv = P[subject.landmarks]
    y_lo = float(lmv[8, 1]) - 35.0 + rng.uniform(-8, 8)
    y_hi = float(lmv[17:27, 1].max()) + 65.0 + rng.uniform(-8, 8)
    th_lo = -np.radians(105.0 + rng.uniform(-6, 6))
    th_hi = np.radians(105.0 + rng.uniform(-6, 6))
    r_ref = 90.0
    d_th = model.grid_mm * (1.0 + rng.uniform(-0.06, 0.06)) / r_ref
    d_y = model.grid_mm * (1.0 + rng.uniform(-0.06, 0.06))
    ph_th, ph_y = rng.uniform(0, 1, 2)
    W = int(np.ceil((th_hi - th_lo) / d_th))
    H = int(np.ceil((y_hi - y_lo) / d_y))

    rel = P - centre
    theta_v = np.arctan2(rel[:, 0], rel[:, 2])
    rho_v = np.hypot(rel[:, 0], rel[:, 2])
    fmask = (np.abs(theta_v) < np.radians(140))[faces].all(axis=1)

    def grid_xy(th0, dth, y1, dy):
        return np.stack([(theta_v - th0) / dth, (y1 - rel[:, 1]) / dy], axis=1)

    # geometry map: pixel j centre at theta = th_lo + (j + ph_th) * d_th, row i at y = y_hi - (i + ph_y) * d_y
    th0_px = th_lo + (ph_th - 0.0) * d_th
    y1_px = y_hi - ph_y * d_y
    gb = rasterize(grid_xy(th0_px, d_th, y1_px, d_y), -rho_v, faces, width=W, height=H, face_mask=fmask)
    timings["raster"] = time.perf_counter() - t0

    valid = gb.face >= 0
    # ragged window borders
    if noisy:
        jj = np.arange(W)
        ii = np.arange(H)
        top = _smooth_noise(rng, (1, W), 25.0 / model.grid_mm)[0] * 4.0
        bot = _smooth_noise(rng, (1, W), 25.0 / model.grid_mm)[0] * 5.0
        side = _smooth_noise(rng, (2, H), 20.0 / model.grid_mm) * np.radians(3.0)
        y_cell = y1_px - ii * d_y
        th_cell = th0_px + jj * d_th
        keep = (y_cell[:, None] < y_hi - 4.0 + top[None, :]) & (y_cell[:, None] > y_lo + 4.0 + bot[None, :])
        keep &= (th_cell[None, :] > th_lo + np.radians(3.0) + side[0][:, None])
        keep &= (th_cell[None, :] < th_hi - np.radians(3.0) + side[1][:, None])
        valid &= keep

    tri = gb.face[valid].astype(np.int64)
    b = gb.bary[valid].astype(np.float64)
    b /= b.sum(axis=1, keepdims=True)
    vt = faces[tri]
    p = P[vt[:, 0]] * b[:, 0:1] + P[vt[:, 1]] * b[:, 1:2] + P[vt[:, 2]] * b[:, 2:3]
    n = nrm[vt[:, 0]] * b[:, 0:1] + nrm[vt[:, 1]] * b[:, 1:2] + nrm[vt[:, 2]] * b[:, 2:3]
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    relp = p - centre
    th_p = np.arctan2(relp[:, 0], relp[:, 2])
    radial = np.stack([np.sin(th_p), np.zeros_like(th_p), np.cos(th_p)], axis=1)
    cos_r = np.einsum("ij,ij->i", n, radial)
    is_skin_cell = subject.skin[vt].all(axis=1)

    rows, cols = np.nonzero(valid)
    drop = np.zeros(len(tri), bool)
    if hide_above_mm is not None:
        # canonical height of each cell's point on the unposed expression (no random draw: the stream is unchanged)
        E = np.asarray(subject.expressions[name], np.float64)
        y_canon = E[vt[:, 0], 1] * b[:, 0] + E[vt[:, 1], 1] * b[:, 1] + E[vt[:, 2], 1] * b[:, 2]
        drop |= y_canon > float(hide_above_mm)
    disp = np.zeros(len(tri))
    if noisy:
        # missing data at grazing angles and in random blobs
        drop |= cos_r < model.grazing_cos
        if model.hole_fraction > 0:
            blob = _smooth_noise(rng, (H, W), 5.0 / model.grid_mm)
            thr = np.quantile(blob, 1.0 - model.hole_fraction)
            drop |= blob[rows, cols] > thr
        # radial residuals: bilateral smoothing, low-frequency drift, white noise ~ distance^2, quantisation
        rho_map = np.zeros((H, W), np.float32)
        rho_p = np.hypot(relp[:, 0], relp[:, 2])
        rho_map[rows, cols] = rho_p
        filled = alb.nearest_fill(rho_map, valid)
        if model.smooth_mm > 0:
            sm = cv2.bilateralFilter(filled, d=-1, sigmaColor=2.0, sigmaSpace=model.smooth_mm / model.grid_mm)
            disp += sm[rows, cols] - rho_p
        lf = _smooth_noise(rng, (H, W), model.lowfreq_scale_mm / model.grid_mm) * model.lowfreq_sigma_mm
        disp += lf[rows, cols]
        sensor_pos = centre + np.array([0.0, 0.0, model.distance_mm])
        dist = np.linalg.norm(p - sensor_pos, axis=1)
        sig = model.depth_sigma_mm * (dist / model.distance_mm) ** 2 * (1.0 + 1.5 * (1.0 - np.clip(cos_r, 0, 1)))
        sig = np.where(is_skin_cell, sig, 2.0 * sig)
        disp += rng.standard_normal(len(tri)) * sig
        if model.quant_mm > 0:
            rho_new = np.round((rho_p + disp) / model.quant_mm) * model.quant_mm
            disp = rho_new - rho_p
    vmm = p + disp[:, None] * radial

    # ---- keep cells, drop small islands, triangulate neighbours
    cell_ok = np.zeros((H, W), bool)
    cell_ok[rows[~drop], cols[~drop]] = True
    if noisy:

        lab, nlab = ndimage.label(cell_ok)
        if nlab > 1:
            sizes = np.bincount(lab.ravel())
            sizes[0] = 0
            cell_ok &= sizes[lab] >= 0.01 * sizes.max()
    index = -np.ones((H, W), np.int64)
    index[rows, cols] = np.arange(len(tri))
    index[~cell_ok] = -1
    tl, tr = index[:-1, :-1], index[:-1, 1:]
    bl, br = index[1:, :-1], index[1:, 1:]
    cand = np.concatenate([np.stack([bl, br, tr], -1).reshape(-1, 3), np.stack([bl, tr, tl], -1).reshape(-1, 3)])
    cand = cand[(cand >= 0).all(axis=1)]
    e = np.stack([np.linalg.norm(vmm[cand[:, 0]] - vmm[cand[:, 1]], axis=1),
                  np.linalg.norm(vmm[cand[:, 1]] - vmm[cand[:, 2]], axis=1),
                  np.linalg.norm(vmm[cand[:, 2]] - vmm[cand[:, 0]], axis=1)], 1)
    cand = cand[e.max(axis=1) < 4.0 * model.grid_mm * 1.5]
    used = np.zeros(len(tri), bool)
    used[cand.ravel()] = True
    new = np.cumsum(used) - 1
    faces_s = new[cand]
    sel = np.flatnonzero(used)
    vmm, tri, b = vmm[sel], tri[sel], b[sel]
    rows_s, cols_s = rows[sel], cols[sel]
    uv = np.stack([(cols_s + 0.5) / W, 1.0 - (rows_s + 0.5) / H], axis=1).astype(np.float32)
    timings["geometry"] = time.perf_counter() - t0 - timings["raster"]

    # ---- texture in the map layout, at the sensor's texel spacing
    t1 = time.perf_counter()
    Wt = max(8, int(round(W * model.grid_mm / model.tex_sample_mm)))
    Ht = max(8, int(round(H * model.grid_mm / model.tex_sample_mm)))
    dth_t, dy_t = W * d_th / Wt, H * d_y / Ht
    # texel k centre: left edge of the geometry map (th0_px - d_th/2) + (k + 0.5) dth_t
    th0_t = th0_px - 0.5 * d_th + 0.5 * dth_t
    y1_t = y1_px + 0.5 * d_y - 0.5 * dy_t
    gbt = rasterize(grid_xy(th0_t, dth_t, y1_t, dy_t), -rho_v, faces, width=Wt, height=Ht, face_mask=fmask)
    vt_t = gbt.face >= 0
    ft = gbt.face[vt_t].astype(np.int64)
    bt = gbt.bary[vt_t].astype(np.float64)
    nt = None
    if lighting:
        tt = faces[ft]
        nt = nrm[tt[:, 0]] * bt[:, 0:1] + nrm[tt[:, 1]] * bt[:, 1:2] + nrm[tt[:, 2]] * bt[:, 2:3]
        nt /= np.maximum(np.linalg.norm(nt, axis=1, keepdims=True), 1e-12)
    tex = np.zeros((Ht, Wt, 3), np.float32)
    tex[vt_t] = surface_color(subject, ft, bt, normals=nt, lighting=lighting)
    tex = alb.nearest_fill(tex, vt_t)
    if noisy:
        blur = 0.5 * model.tex_mm / model.tex_sample_mm
        if blur > 0.3:
            tex = cv2.GaussianBlur(tex, (0, 0), blur)
        gain = (1.0 + rng.uniform(-1, 1) * model.exposure_jitter) * \
            (1.0 + rng.uniform(-0.5, 0.5, 3) * model.exposure_jitter)
        tex = tex * gain[None, None, :].astype(np.float32)
        tex += rng.standard_normal(tex.shape).astype(np.float32) * model.color_sigma
        tex = np.clip(tex, 0.0, 1.0)
    timings["texture"] = time.perf_counter() - t1

    # ---- ground truth
    V0 = np.asarray(subject.vertices, np.float64)
    vt = faces[tri]
    skin_points = V0[vt[:, 0]] * b[:, 0:1] + V0[vt[:, 1]] * b[:, 1:2] + V0[vt[:, 2]] * b[:, 2:3]
    pose = np.eye(4)
    pose[:3, :3] = R / mpu
    pose[:3, 3] = t / mpu
    timings["total"] = time.perf_counter() - t0
    meta = dict(map_size=[int(H), int(W)], texture_size=[int(Ht), int(Wt)], cell_mm=[float(d_th * r_ref), float(d_y)],
                grid_phase=[float(ph_th), float(ph_y)], window_theta_deg=[float(np.degrees(th_lo)),
                                                                          float(np.degrees(th_hi))],
                window_y_mm=[y_lo, y_hi], cylinder_centre_mm=centre.tolist(), pose_mm=pose_mm.tolist(),
                max_pose_deg=[float(a) for a in max_pose_deg],
                hide_above_mm=None if hide_above_mm is None else float(hide_above_mm),
                noise=bool(noisy), lighting=bool(lighting), seconds={k: round(v, 4) for k, v in timings.items()})
    return SynthScan(name=name, vertices=vmm / mpu, faces=faces_s.astype(np.int64), uv=uv, texture=tex, pose=pose,
                     unit=unit, mm_per_unit=mpu, triangle=tri, bary=b, skin_points=skin_points,
                     is_skin=subject.skin[vt].all(axis=1), sensor=model.name, meta=meta)


def scan_subject(subject: Subject, expressions=None, *, sensor: str | SensorModel = "structure", seed: int = 0,
                 unit: str = "mm", lighting: bool = False, noise: bool = True, max_pose_deg=MAX_POSE_DEG,
                 hide_above_mm: float | None = None, progress=None) -> list[SynthScan]:
    """Scans of several expressions, in memory (None: the core set, ``"all"``: all of the subject's);
    the options are :func:`scan_expression`'s."""
    names = subject.select(expressions)
    out = []
    for i, name in enumerate(names):
        out.append(scan_expression(subject, name, sensor=sensor, seed=seed, unit=unit, lighting=lighting,
                                   noise=noise, max_pose_deg=max_pose_deg, hide_above_mm=hide_above_mm))
        if progress is not None:
            progress(name, i + 1, len(names))
    return out
