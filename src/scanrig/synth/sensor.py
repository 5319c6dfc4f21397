"""Virtual consumer RGB-D sensor: raw colour + depth frames of a virtual subject.

The subject sits in front of one RGB-D camera, holds an expression and turns
the head a little (a slow yaw sweep of about +-28 degrees with some pitch and
roll, pivoting at the neck), as the user of ``scanrig capture`` does.  Each
frame is rendered with :mod:`scanrig.raster` through a pinhole camera and
degraded by the sensor's noise model, then written in the frames-folder
layout that ``scanrig capture`` reads::

    FRAMES/intrinsics.json   width, height, fx, fy, cx, cy, depth_scale
    FRAMES/color/000000.png  8-bit RGB
    FRAMES/depth/000000.png  16-bit depth registered to the colour image (metres = value * depth_scale)
    FRAMES/groundtruth.json  sensor model, per-frame pose camera <- subject (mm), injected wrong poses
    FRAMES/groundtruth.npz   the expression's true surface (canonical mm), face-skin mask, uv, poses
    FRAMES/groundtruth_albedo.png

Frames
------
Camera: OpenCV (x right, y down, z forward), millimetres in the poses.
Subject: the canonical frame of :mod:`scanrig.synth.subject` (x to the
subject's left, y up, z out of the face, mm).  ``pose[i]`` maps subject
coordinates to camera ``i`` coordinates: ``X_cam = R @ X_subject + t``.

Sensor models (typical published figures; depth noise grows with z^2)
---------------------------------------------------------------------
``kinect1``   Kinect v1 (structured light): sigma 1.43 mm at 0.6 m, disparity
              quantised to 1/8 px (f 580 px, baseline 75 mm: 1.2 mm steps at
              0.65 m), lateral smoothing of the correlation window, user at 0.65 m.
``realsense`` Intel RealSense SR300/F200 (coded light): sigma 1.0 mm at 0.5 m,
              depth unit 1/8 mm (``depth_scale`` 0.000125), more dropouts, user at 0.5 m.
``structure`` Occipital Structure Sensor (structured light): sigma 0.75 mm at
              0.5 m, 0.5 mm disparity steps at 0.5 m, user at 0.5 m.

Each also has a fixed-pattern depth distortion (smooth over the image, the
same in every frame: 0.5 / 0.35 / 0.3 mm RMS at the reference distance,
growing with z^2), which fusion cannot average away.  Every model also drops
depth at grazing angles, punches random holes, mixes foreground and
background depth on some silhouette pixels ("flying pixels"), and adds colour
noise, a slight colour blur and a per-frame exposure gain.
The background is a textured wall 1.1 m behind the face.
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from ..core import (
    MOUTH_CORNERS,
    OUTER_EYE_CORNERS,
    rasterize,
    read_image,
    sample_texture,
    vertex_normals,
    write_bytes,
    write_png,
    write_text,
)
from ..scans import uv_to_pixels
from .subject import Subject
from .writer import get_subject

#: Frames per second of the virtual recording.
FPS = 30.0


@dataclass(frozen=True)
class SensorModel:
    """A consumer RGB-D sensor (see the module docstring for the figures)."""

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float  # metres per depth-PNG unit
    distance_m: float  # distance of the face from the camera
    sigma_mm: float  # depth noise (1 sigma) at sigma_at_m, grows with z^2
    sigma_at_m: float
    disparity_step: float  # structured light: depth step (mm) per m^2 of z^2; 0 = none
    lateral_blur_px: float  # smoothing of the depth image (correlation window)
    grazing_cos: tuple[float, float]  # dropout starts / is certain below these |cos| to the ray
    holes_per_frame: float  # mean number of random blob holes per frame
    pixel_dropout: float  # fraction of isolated missing depth pixels
    flying_pixels: float  # fraction of silhouette pixels with mixed depth
    color_noise: float  # colour noise sigma (8-bit levels)
    min_range_m: float
    max_range_m: float
    systematic_mm: float = 0.0  # fixed-pattern depth distortion (smooth over the image) at sigma_at_m

    def sigma_at(self, z_m: np.ndarray) -> np.ndarray:
        """Depth noise sigma (mm) at depth ``z_m`` (m)."""
        return self.sigma_mm * (np.asarray(z_m) / self.sigma_at_m) ** 2

    def intrinsics(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy, "cx": self.cx,
                "cy": self.cy, "depth_scale": self.depth_scale}


SENSORS: dict[str, SensorModel] = {
    "kinect1": SensorModel("kinect1", 640, 480, 525.0, 525.0, 319.5, 239.5, 0.001, 0.65,
                           1.43, 0.6, 2.874, 0.8, (0.12, 0.30), 2.0, 0.004, 0.5, 2.0, 0.45, 4.0, 0.5),
    "realsense": SensorModel("realsense", 640, 480, 600.0, 600.0, 319.5, 239.5, 0.000125, 0.5,
                             1.0, 0.5, 0.0, 0.6, (0.18, 0.38), 3.0, 0.008, 0.6, 2.5, 0.2, 1.5, 0.35),
    "structure": SensorModel("structure", 640, 480, 570.0, 570.0, 319.5, 239.5, 0.001, 0.5,
                             0.75, 0.5, 2.0, 0.6, (0.12, 0.30), 1.5, 0.003, 0.4, 1.5, 0.4, 3.5, 0.3),
}


@dataclass
class FramesTruth:
    """Ground truth of one rendered frames folder.

    Attributes
    ----------
    sensor : SensorModel
    poses : (n, 4, 4) float64
        Camera ``i`` <- subject, millimetres (the pose actually rendered,
        including injected wrong poses).
    wrong : (n,) bool
        Frames whose pose was replaced by a wrong one.
    vertices : (M, 3) float64
        The expression's true surface, subject frame, mm.
    faces : (T, 3) int64
    face_skin : (M,) bool
        Scoring region (face and skin).
    uv : (M, 2) float32
    albedo : (S, S, 3) float32
    frame_names : list of str
        Colour/depth file names (``000000.png`` ...).
    """

    sensor: SensorModel
    poses: np.ndarray
    wrong: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    face_skin: np.ndarray
    uv: np.ndarray
    albedo: np.ndarray
    frame_names: list[str]

    def camera_points(self, i: int, points: np.ndarray | None = None) -> np.ndarray:
        """Subject-frame points (default the true surface) in camera ``i`` (mm)."""
        p = self.vertices if points is None else np.asarray(points, dtype=np.float64)
        return p @ self.poses[i, :3, :3].T + self.poses[i, :3, 3]


def _rotate(r: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``p @ r.T`` written out (a BLAS matmul with an (N, 3) operand is slow on busy cores)."""
    return np.stack([r[i, 0] * p[:, 0] + r[i, 1] * p[:, 1] + r[i, 2] * p[:, 2] for i in range(3)], 1)


def sensor_model(sensor: str | SensorModel) -> SensorModel:
    if isinstance(sensor, SensorModel):
        return sensor
    if sensor not in SENSORS:
        raise ValueError(f"unknown sensor {sensor!r}; choose one of {', '.join(SENSORS)}")
    return SENSORS[sensor]


# --------------------------------------------------------------------------- head motion

def _rot(axis: Sequence[float], deg: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.deg2rad(deg)
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k


#: Camera <- subject rotation of a subject facing the camera upright:
#: subject x (its left) -> image right, y (up) -> -y, z (out of the face) -> -z.
FACING = np.diag([1.0, -1.0, -1.0])


def head_trajectory(n_frames: int, *, face_center: np.ndarray, pivot: np.ndarray, distance_mm: float,
                    yaw_deg: float = 28.0, pitch_deg: float = 8.0, seed: int = 0,
                    wrong_pose_frames: Sequence[int] = ()) -> tuple[np.ndarray, np.ndarray]:
    """Poses (n, 4, 4) camera <- subject of a user turning the head, and the wrong-pose flags.

    Frame 0 is frontal; the yaw goes to +yaw, back through 0 to -yaw and back
    (one full sine period over the sequence), the pitch nods twice as fast,
    with a little roll and sway.  The head rotates about ``pivot`` (subject
    frame, at the neck).  Frames in ``wrong_pose_frames`` get the head
    rotated by 60-110 degrees about a random axis through the face centre and
    shifted 20-40 mm: a pose no tracker should accept.
    """
    rng = np.random.default_rng(seed)
    n = int(n_frames)
    s = np.arange(n) / max(n - 1, 1)
    ph = rng.uniform(-0.15, 0.15, 3)
    yaw = yaw_deg * np.sin(2 * np.pi * s)
    pitch = pitch_deg * np.sin(4 * np.pi * s + ph[0]) * np.sin(np.pi * s)
    roll = 2.5 * np.sin(3 * np.pi * s + ph[1]) * np.sin(np.pi * s)
    sway = np.stack([4.0 * np.sin(2.6 * np.pi * s + ph[2]), 2.0 * np.sin(1.4 * np.pi * s),
                     5.0 * np.sin(1.8 * np.pi * s)], 1) * np.sin(np.pi * s)[:, None]
    t0 = np.array([0.0, 0.0, distance_mm]) - FACING @ face_center
    poses = np.zeros((n, 4, 4))
    wrong = np.zeros(n, dtype=bool)
    wrong_set = {int(i) for i in wrong_pose_frames}
    for i in range(n):
        r_head = _rot([0, 1, 0], yaw[i]) @ _rot([1, 0, 0], pitch[i]) @ _rot([0, 0, 1], roll[i])
        rot = r_head
        tr = pivot - r_head @ pivot + sway[i]
        if i in wrong_set:
            axis = rng.normal(size=3)
            rw = _rot(axis, rng.uniform(60.0, 110.0))
            d = rng.normal(size=3)
            shift = d / np.linalg.norm(d) * rng.uniform(20.0, 40.0)
            rot = rw @ rot
            tr = rw @ (tr - face_center) + face_center + shift
            wrong[i] = True
        poses[i, :3, :3] = FACING @ rot
        poses[i, :3, 3] = FACING @ tr + t0
        poses[i, 3, 3] = 1.0
    return poses, wrong


# --------------------------------------------------------------------------- rendering

def _wall_texture(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """A pale, mottled wall with a few darker shapes (posters, a door frame)."""

    tint = rng.uniform(0.55, 0.8, 3).astype(np.float32)
    base = cv2.resize(rng.uniform(-1, 1, (size // 32, size // 32)).astype(np.float32), (size, size),
                      interpolation=cv2.INTER_CUBIC)
    fine = cv2.GaussianBlur(rng.uniform(-1, 1, (size, size)).astype(np.float32), (0, 0), 1.2)
    img = np.ones((size, size, 3), np.float32) * tint * (1 + 0.06 * base + 0.04 * fine)[..., None]
    for _ in range(4):
        x0, y0 = rng.integers(0, size, 2)
        w, h = rng.integers(size // 12, size // 4, 2)
        cv2.rectangle(img, (int(x0), int(y0)), (int(x0 + w), int(y0 + h)),
                      tuple(float(c) for c in rng.uniform(0.15, 0.7, 3)), -1)
    return np.clip(img, 0, 1).astype(np.float32)


def wall_view(sensor: SensorModel, wall_z_mm: float, wall_tex: np.ndarray):
    """Colour (H, W, 3), depth (H, W) mm and |cos| of the textured wall plane z = wall_z_mm."""
    h, w = sensor.height, sensor.width
    yy, xx = np.mgrid[0:h, 0:w]
    wx = (xx - sensor.cx) / sensor.fx * wall_z_mm
    wy = (yy - sensor.cy) / sensor.fy * wall_z_mm
    ext = 2.0 * wall_z_mm * max(sensor.cx / sensor.fx, sensor.cy / sensor.fy) + 10.0
    wt = np.stack([(wx / ext + 0.5) * wall_tex.shape[1], (wy / ext + 0.5) * wall_tex.shape[0]], -1)
    color = sample_texture(wall_tex, wt)
    rw = np.stack([(xx - sensor.cx) / sensor.fx, (yy - sensor.cy) / sensor.fy, np.ones_like(wx)], -1)
    return color, np.full((h, w), wall_z_mm, np.float32), (1.0 / np.linalg.norm(rw, axis=-1)).astype(np.float32)


def _pinhole_surface(vertices_cam: np.ndarray, faces: np.ndarray, *, fx: float, fy: float, cx: float, cy: float,
                     width: int, height: int):
    """Rasterise a mesh (camera frame, mm, +z forward) through a pinhole camera.

    Returns the (H, W) mask of covered pixels, the (P, 3) vertex indices of the triangle under
    each covered pixel (row-major order), its (P, 3) perspective-correct barycentrics, and the
    (P,) depth (mm) there.
    """
    v = np.asarray(vertices_cam, dtype=np.float64)
    z = v[:, 2]
    xy = np.stack([fx * v[:, 0] / z + cx, fy * v[:, 1] / z + cy], 1)
    xy[z <= 1.0] = np.nan
    gb = rasterize(xy, z, faces, width=width, height=height)
    m = gb.mask
    tri = faces[gb.face[m]]
    bz = gb.bary[m].astype(np.float64) / z[tri]  # perspective-correct barycentrics
    inv_z = bz.sum(1)
    return m, tri, bz / inv_z[:, None], 1.0 / inv_z


def render_view(vertices_cam: np.ndarray, faces: np.ndarray, uv_px: np.ndarray, albedo: np.ndarray,
                normals_cam: np.ndarray, sensor: SensorModel, wall: tuple[np.ndarray, np.ndarray, np.ndarray]):
    """Noise-free colour (H, W, 3) float32, depth (H, W) mm, |cos| to the ray (H, W) and the head
    mask of one view of a mesh (``uv_px``: texture pixel coordinates per vertex) in front of ``wall``
    (:func:`wall_view`)."""
    m, tri, bp, z_px = _pinhole_surface(vertices_cam, faces, fx=sensor.fx, fy=sensor.fy, cx=sensor.cx, cy=sensor.cy,
                                        width=sensor.width, height=sensor.height)
    color, depth, cos = wall[0].copy(), wall[1].copy(), wall[2].copy()
    depth[m] = z_px
    tex_xy = np.einsum("pk,pkc->pc", bp, uv_px[tri])
    color[m] = sample_texture(albedo, tex_xy)
    nrm = np.einsum("pk,pkc->pc", bp, normals_cam[tri])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    ys, xs = np.nonzero(m)
    ray = np.stack([(xs - sensor.cx) / sensor.fx, (ys - sensor.cy) / sensor.fy, np.ones(len(xs))], 1)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    cos[m] = np.abs((nrm * ray).sum(1))
    return color, depth, cos, m


def distortion_field(sensor: SensorModel, rng: np.random.Generator) -> np.ndarray:
    """(H, W) float32 fixed-pattern depth error (mm at ``sigma_at_m``): smooth over the image (a few
    bumps across it), RMS ``systematic_mm``, the same in every frame of a recording."""

    base = rng.standard_normal((4, 5)).astype(np.float32)
    f = cv2.resize(base, (sensor.width, sensor.height), interpolation=cv2.INTER_CUBIC)
    f -= f.mean()
    return (f * (sensor.systematic_mm / max(float(f.std()), 1e-9))).astype(np.float32)


def degrade(color: np.ndarray, depth_mm: np.ndarray, cos: np.ndarray, head: np.ndarray, sensor: SensorModel,
            rng: np.random.Generator, distortion: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Apply the sensor's noise model: uint8 RGB colour and uint16 depth (``depth_scale`` units).

    ``distortion`` (:func:`distortion_field`) is added scaled by (z / sigma_at_m)^2.
    """

    h, w = depth_mm.shape
    d = depth_mm.astype(np.float32)
    if sensor.lateral_blur_px > 0:
        # edge-aware smoothing within the head (the correlation window does not cross the silhouette)
        k = sensor.lateral_blur_px
        hm = head.astype(np.float32)
        num = cv2.GaussianBlur(d * hm, (0, 0), k)
        den = cv2.GaussianBlur(hm, (0, 0), k)
        sm = np.where(den > 1e-6, num / np.maximum(den, 1e-6), d)
        d = np.where(head & (np.abs(sm - d) < 8.0), sm, d)
    z_m = d / 1000.0
    zz = (z_m / sensor.sigma_at_m) ** 2
    d = d + rng.standard_normal(d.shape, dtype=np.float32) * (sensor.sigma_mm * zz).astype(np.float32)
    if distortion is not None:
        d = d + distortion * zz.astype(np.float32)
    if sensor.disparity_step > 0:
        # depth from quantised disparity: z = fb / d, d in 1/8 px -> steps of disparity_step * z^2 (mm, z in m)
        fb = 1000.0 / sensor.disparity_step  # so that a disparity step is dz = z^2 / fb (z in m, dz in m)
        disp = fb / np.maximum(d / 1000.0, 1e-3)
        d = (fb / np.maximum(np.rint(disp), 1.0) * 1000.0).astype(np.float32)
    valid = (z_m >= sensor.min_range_m) & (z_m <= sensor.max_range_m)
    lo, hi = sensor.grazing_cos
    p_drop = np.clip((hi - cos.astype(np.float32)) / (hi - lo), 0.0, 1.0)
    q = sensor.pixel_dropout
    valid &= rng.random(d.shape, dtype=np.float32) >= p_drop + q - p_drop * q
    holes = np.zeros((h, w), np.uint8)
    ys, xs = np.nonzero(head)
    for _ in range(rng.poisson(sensor.holes_per_frame)):
        if len(xs) == 0:
            break
        j = rng.integers(len(xs))
        cv2.circle(holes, (int(xs[j]), int(ys[j])), int(rng.integers(2, 7)), 1, -1)
    valid &= holes == 0
    # flying pixels: silhouette pixels mixing the head and the wall behind
    edge = head & ~cv2.erode(head.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    ey, ex = np.nonzero(edge)
    fly = rng.random(len(ey)) < sensor.flying_pixels
    ey, ex = ey[fly], ex[fly]
    far = cv2.dilate(np.where(head, 0, depth_mm).astype(np.float32), np.ones((5, 5), np.uint8))
    a = rng.uniform(0.2, 0.9, len(ey)).astype(np.float32)
    d[ey, ex] = a * d[ey, ex] + (1 - a) * np.maximum(far[ey, ex], d[ey, ex])
    raw = np.where(valid, np.rint(d / np.float32(1000.0 * sensor.depth_scale)), 0)
    depth16 = np.clip(raw, 0, 65535).astype(np.uint16)

    gain = np.float32(255.0 * (1.0 + rng.normal(0.0, 0.02)))
    c = cv2.GaussianBlur(color.astype(np.float32), (0, 0), 0.6) * gain
    c += rng.standard_normal(c.shape, dtype=np.float32) * np.float32(sensor.color_noise)
    color8 = np.clip(np.rint(c), 0, 255).astype(np.uint8)
    return color8, depth16


def _png(image: np.ndarray) -> bytes:

    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise OSError("PNG encoding failed")
    return buf.tobytes()


def render_mesh_frames(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, albedo: np.ndarray,
                       out_frames_dir: str | Path, *, landmarks: np.ndarray, face_skin: np.ndarray,
                       sensor: str | SensorModel = "kinect1", n_frames: int = 90, seed: int = 0,
                       wrong_pose_frames: Sequence[int] = (), yaw_deg: float = 28.0, pitch_deg: float = 8.0,
                       info: dict | None = None, progress: Callable[[str, int, int], None] | None = None
                       ) -> FramesTruth:
    """Render a textured mesh (subject frame, mm) as a recorded RGB-D sequence.

    ``landmarks`` (68, 3) subject-frame points place the camera (face centre
    on the optical axis at the sensor's distance) and the neck pivot.
    """
    sensor = sensor_model(sensor)
    out = Path(out_frames_dir)
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    albedo = np.asarray(albedo, dtype=np.float32)
    lm = np.asarray(landmarks, dtype=np.float64)
    face_center = lm[list(OUTER_EYE_CORNERS + MOUTH_CORNERS)].mean(0)
    eyes = lm[list(OUTER_EYE_CORNERS)].mean(0)
    pivot = eyes + np.array([0.0, -105.0, -85.0])
    poses, wrong = head_trajectory(n_frames, face_center=face_center, pivot=pivot,
                                   distance_mm=sensor.distance_m * 1000.0, yaw_deg=yaw_deg, pitch_deg=pitch_deg,
                                   seed=seed, wrong_pose_frames=wrong_pose_frames)
    rng = np.random.default_rng(seed + 7919)
    wall = wall_view(sensor, sensor.distance_m * 1000.0 + 1100.0, _wall_texture(rng))
    distortion = distortion_field(sensor, rng) if sensor.systematic_mm > 0 else None
    normals = vertex_normals(vertices, faces)

    uv_px = uv_to_pixels(uv, albedo.shape[1], albedo.shape[0])
    names = [f"{i:06d}.png" for i in range(n_frames)]
    (out / "color").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    for i in range(n_frames):
        r, t = poses[i, :3, :3], poses[i, :3, 3]
        vc = _rotate(r, vertices) + t
        color, depth, cos, head = render_view(vc, faces, uv_px, albedo, _rotate(r, normals), sensor, wall)
        c8, d16 = degrade(color, depth, cos, head, sensor, rng, distortion)
        write_bytes(out / "color" / names[i], _png(c8))
        write_bytes(out / "depth" / names[i], _png(d16))
        if progress is not None:
            progress(f"frame {names[i]}", i + 1, n_frames)
    write_text(out / "intrinsics.json", json.dumps(sensor.intrinsics(), indent=2) + "\n")
    truth = FramesTruth(sensor=sensor, poses=poses, wrong=wrong, vertices=vertices, faces=faces,
                        face_skin=np.asarray(face_skin, dtype=bool), uv=np.asarray(uv, np.float32), albedo=albedo,
                        frame_names=names)
    _write_truth(out, truth, info or {})
    return truth


def render_frames(subject: Subject, expression: str, out_frames_dir: str | Path, *,
                  sensor: str | SensorModel = "kinect1", n_frames: int = 90, seed: int = 0,
                  wrong_pose_frames: Sequence[int] = (), yaw_deg: float = 28.0, pitch_deg: float = 8.0,
                  progress: Callable[[str, int, int], None] | None = None) -> FramesTruth:
    """Record one expression of a virtual subject with a virtual RGB-D sensor.

    Parameters
    ----------
    subject : Subject
    expression : str
        One of ``subject.expressions`` (ARKit / ICT spellings accepted).
    out_frames_dir : path
        Frames folder to write (layout in the module docstring).
    sensor : "kinect1", "realsense", "structure" or a SensorModel
    n_frames : int
        Frames at 30 fps (the paper's ~15 s per pose is 450; 300 is 10 s).
    seed : int
        Noise and motion seed.
    wrong_pose_frames : sequence of int
        Frames rendered with a wrong head pose (see :func:`head_trajectory`).

    Returns
    -------
    FramesTruth
    """
    verts = subject.expression(expression)
    info = {"subject": subject.name, "expression": expression}
    return render_mesh_frames(verts, subject.faces, subject.uv, subject.albedo, out_frames_dir,
                              landmarks=verts[subject.landmarks], face_skin=subject.face & subject.skin,
                              sensor=sensor, n_frames=n_frames, seed=seed, wrong_pose_frames=wrong_pose_frames,
                              yaw_deg=yaw_deg, pitch_deg=pitch_deg, info=info, progress=progress)


def _write_truth(out: Path, truth: FramesTruth, info: dict) -> None:

    doc = {
        "what": "ground truth of a virtual RGB-D recording (scanrig.synth.sensor)",
        **info,
        "sensor": asdict(truth.sensor),
        "frames": [{"file": name, "pose_camera_from_subject_mm": truth.poses[i].round(6).tolist(),
                    "wrong_pose": bool(truth.wrong[i])} for i, name in enumerate(truth.frame_names)],
        "wrong_pose_frames": [truth.frame_names[i] for i in np.flatnonzero(truth.wrong)],
        "subject_frame": "canonical mm: x subject's left, y up, z out of the face",
        "camera_frame": "OpenCV: x right, y down, z forward, mm",
    }
    write_text(out / "groundtruth.json", json.dumps(doc, indent=1) + "\n")
    buf = io.BytesIO()
    np.savez_compressed(buf, vertices=truth.vertices, faces=truth.faces, face_skin=truth.face_skin, uv=truth.uv,
                        poses=truth.poses, wrong=truth.wrong)
    write_bytes(out / "groundtruth.npz", buf.getvalue())
    write_png(out / "groundtruth_albedo.png", truth.albedo)


def load_truth(frames_dir: str | Path) -> FramesTruth:
    """Read the ground truth written beside a virtual recording."""

    frames_dir = Path(frames_dir)
    doc = json.loads((frames_dir / "groundtruth.json").read_text())
    s = doc["sensor"]
    s["grazing_cos"] = tuple(s["grazing_cos"])
    z = np.load(frames_dir / "groundtruth.npz")
    return FramesTruth(sensor=SensorModel(**s), poses=z["poses"], wrong=z["wrong"], vertices=z["vertices"],
                       faces=z["faces"], face_skin=z["face_skin"], uv=z["uv"],
                       albedo=read_image(frames_dir / "groundtruth_albedo.png"),
                       frame_names=[f["file"] for f in doc["frames"]])


def write_session(out_dir: str | Path, subject: Subject | str = "builtin", expressions: Sequence[str] | None = None,
                  sensor: str | SensorModel = "kinect1", seed: int = 0, *, n_frames: int = 300,
                  wrong_pose_frames: Sequence[int] = (), ict_dir: str | Path | None = None,
                  progress: Callable[[str, int, int], None] | None = None) -> dict[str, FramesTruth]:
    """Record a whole capture session: one frames folder per expression in ``out_dir``.

    Parameters
    ----------
    out_dir : path
        Session folder; ``out_dir/<expression>/`` gets the frames-folder layout.
    subject : Subject or "builtin" / "ict"
    expressions : names, optional
        Default: all of the subject's expressions (neutral first).
    sensor, seed, n_frames, wrong_pose_frames
        As :func:`render_frames` (the seed is offset per expression).

    Returns
    -------
    dict expression name -> FramesTruth
    """
    if isinstance(subject, str):
        subject = _load_subject(subject, seed=seed, ict_dir=ict_dir)
    names = subject.select(expressions)
    out = Path(out_dir)
    truths = {}
    for k, name in enumerate(names):
        if progress is not None:
            progress(f"recording {name}", k, len(names))
        truths[name] = render_frames(subject, name, out / name, sensor=sensor, n_frames=n_frames,
                                     seed=seed * 1000 + k, wrong_pose_frames=wrong_pose_frames)
    if progress is not None:
        progress("done", len(names), len(names))
    return truths


def _load_subject(name: str, *, seed: int, ict_dir) -> Subject:

    return get_subject(name, ict_dir=ict_dir)
