"""A webcam video of a virtual subject acting known blend weights: ground truth for puppeteering.

A rig rendered by itself (``benchmarks/bench_puppet.py``) lets the puppet solver explain its own
model.  Here the *subject* is rendered instead: its own mesh, albedo and expressions, blended
linearly with known weights (:func:`blend_subject`), so every difference between the subject and
the rig built from its scans (the rig's correspondence error, its masks, its texture) is in the
video, as it is with a real person in front of a webcam.

* :func:`expression_schedule`: per-frame weights (N, K) from a fixed program of segments where
  no expression acts, one acts, or two or three act at once (:data:`PROGRAM`);
* :func:`head_motion`: smooth head turns and translation of a person at a desk;
* :func:`write_webcam_video`: the frames rendered through a pinhole camera (the project's
  rasteriser, :func:`scanrig.core.rasterize`), lit by a moving directional light that changes
  mid-video, exposed by a lagging auto-exposure, with sensor noise, JPEG compression (a webcam's
  MJPEG) and written as an MP4 (``cv2.VideoWriter``, ``mp4v``); returns a :class:`WebcamTake`.

Frames and units
----------------
Subject: the canonical frame of :mod:`scanrig.synth.subject` (mm; x the subject's left, y up,
z out of the face).  Camera: OpenCV (x right, y down, z forward, mm); ``poses[i]`` maps subject
points to camera ``i``: ``X_cam = R @ X + t``.  Image: pixels ``(x, y)`` = (column, row), pixel
centres at integers.  Angles in degrees, times in seconds, colours sRGB in [0, 1] unless
"linear" is said.

What is *not* modelled: lens distortion, rolling shutter, motion blur, anti-aliased edges (the
lens blur softens them), specular highlights, cast shadows, hair, a body under the neck.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..core import MOUTH_CORNERS, OUTER_EYE_CORNERS, rotation_from_vector, sample_texture, vertex_normals
from ..scans import uv_to_pixels
from .population import _to_linear, _to_srgb
from .sensor import FACING, _pinhole_surface, _rotate, _wall_texture
from .subject import Subject

#: The default take: segments acted in this order (names missing from the rig are dropped), each
#: with its relative length.  Rests (no expression), every core expression alone, then pairs and
#: a triple that share the face's regions: ``browsUp`` + ``jawOpen`` is what a ``surprise`` shape
#: would explain, ``smile`` + ``blink`` what ``smileBlink`` would.
PROGRAM: tuple[tuple[tuple[str, ...], float], ...] = (
    ((), 0.6),
    (("jawOpen",), 1.0), (("smile",), 1.0), (("blink",), 1.0), (("browsUp",), 1.0),
    ((), 0.5),
    (("puff",), 1.0), (("pucker",), 1.0), (("mouthLeft",), 1.0), (("sneer",), 1.0),
    ((), 0.5),
    (("browsUp", "jawOpen"), 1.2), (("smile", "blink"), 1.2), (("pucker", "browsUp"), 1.2),
    (("browsUp", "jawOpen", "blink"), 1.2), (("smile", "sneer", "browsUp"), 1.2),
    ((), 0.6),
)
#: Peak weight of an expression in a segment: uniform in this range (so a solver's gain shows).
PEAK_RANGE = (0.55, 1.0)
#: Inside a segment each expression rises over this share of it, holds, and falls over the same share
#: (raised cosines); the k-th expression of a combination starts ``STAGGER * k`` of the segment later.
RAMP = 0.25
STAGGER = 0.08

#: Camera: image size (px), horizontal field of view range (degrees; the solver is not told it)
#: of a laptop or desk webcam, and the subject's distance (mm, eyes-mouth centre to the camera).
WIDTH, HEIGHT = 640, 480
HFOV_RANGE_DEG = (55.0, 65.0)
DISTANCE_MM = 500.0
#: Head motion amplitudes: yaw, pitch, roll (degrees) and translation x, y, z (mm, camera axes).
YAW_DEG, PITCH_DEG, ROLL_DEG = 12.0, 6.0, 4.0
SHIFT_MM = (30.0, 15.0, 40.0)
#: The head turns about a point at the top of the neck: this far below and behind the eyes (mm).
NECK_FROM_EYES_MM = (0.0, -105.0, -85.0)

#: Lighting (linear): ambient level and key light strength before / after the change, the key's
#: (azimuth, elevation) degrees before / after (azimuth + = from the camera's right, elevation + =
#: from above), the sweep of the first key's azimuth (degrees), the change's length (frames) and
#: the light's colour before / after (a warm lamp, then cooler daylight).
AMBIENT = (0.30, 0.45)
KEY = (0.85, 0.60)
KEY_DIRECTION_DEG = ((-35.0, 30.0), (45.0, 10.0))
KEY_SWEEP_DEG = 12.0
CHANGE_FRAMES = 3
LIGHT_RGB = ((1.0, 0.95, 0.86), (0.92, 0.97, 1.05))
#: Auto-exposure: the linear mean it aims at (centre-weighted), the share of the error corrected
#: per frame (0.12: about 8 frames to settle), and its slow drift (relative amplitude, Hz).
AE_TARGET = 0.20
AE_RATE = 0.12
AE_DRIFT = (0.06, 0.09)
#: Sensor: lens blur (px, Gaussian sigma), read and shot noise (linear: sigma^2 = read^2 + shot * value),
#: JPEG quality of the webcam's MJPEG stream before the MP4 encoder.
BLUR_PX = 0.6
READ_NOISE = 0.004
SHOT_NOISE = 0.0008
JPEG_QUALITY = 80


@dataclass
class WebcamTake:
    """Ground truth of one video written by :func:`write_webcam_video`.

    Attributes
    ----------
    names : list of str
        The expressions, the columns of :attr:`weights`.
    weights : (N, K) float64
        Each frame's true weights, in [0, 1].
    fps : float
    width, height : int
        Image size, pixels.
    fx, fy, cx, cy : float
        Pinhole intrinsics, pixels (the focal length is drawn from the seed in :data:`HFOV_RANGE_DEG`).
    hfov_deg : float
    poses : (N, 4, 4) float64
        Camera <- subject, mm.
    angles_deg : (N, 3) float64
        Yaw, pitch, roll of the head per frame (degrees, camera axes).
    shift_mm : (N, 3) float64
        The head's translation from its rest position (camera axes, mm).
    landmarks_px : (N, 68, 2) float64
        The subject's 68 landmark vertices of each frame's geometry projected into the image (visible
        or not).
    light_dir : (N, 3) float64
        Unit vector towards the key light, camera frame.
    key, ambient : (N,) float64
        Key light strength and ambient level (linear).
    exposure : (N,) float64
        The auto-exposure's gain on the linear image.
    change_frame : int or None
        First frame of the lighting change (None: no change).
    path : Path or None
        The MP4 written.
    meta : dict
        How it was made: subject name, distance (mm), motion scale, noise, JPEG quality, seed.
    """

    names: list[str]
    weights: np.ndarray
    fps: float
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    hfov_deg: float
    poses: np.ndarray
    angles_deg: np.ndarray
    shift_mm: np.ndarray
    landmarks_px: np.ndarray
    light_dir: np.ndarray
    key: np.ndarray
    ambient: np.ndarray
    exposure: np.ndarray
    change_frame: int | None
    path: Path | None = None
    meta: dict = field(default_factory=dict)


def blend_subject(subject: Subject, names: Sequence[str], weights) -> np.ndarray:
    """The subject's geometry at blend weights: ``neutral + sum_k w_k (expression_k - neutral)``, (M, 3) mm.

    The linear blend of the subject's own expressions (full, unmasked offsets), which a rig built from
    its scans approximates.  ``names`` (K,) are subject expressions (ICT / ARKit spellings accepted),
    ``weights`` (K,) any real numbers (no clamping).
    """
    w = np.asarray(weights, np.float64).reshape(-1)
    if len(w) != len(names):
        raise ValueError(f"{len(w)} weights for {len(names)} expressions")
    neutral = np.asarray(subject.expressions["neutral"], np.float64)
    out = neutral.copy()
    for name, wk in zip(names, w):
        if wk != 0.0:
            out += wk * (np.asarray(subject.expression(name), np.float64) - neutral)
    return out


def expression_schedule(names: Sequence[str], n_frames: int, *, seed: int = 0,
                        program=PROGRAM) -> tuple[np.ndarray, list[dict]]:
    """Per-frame true weights of a take: the ``program``'s segments stretched over ``n_frames``.

    Each segment ``(expressions, length)`` gets ``length`` of the take (relative); in it each named
    expression rises (raised cosine over :data:`RAMP` of the segment), holds at a peak drawn from
    :data:`PEAK_RANGE`, and falls back to 0 before the segment ends; the k-th expression of a
    combination starts :data:`STAGGER` ``* k`` later.  Names of the program not in ``names`` are
    dropped (a segment left empty is a rest); names not in the program never act.

    Returns
    -------
    weights : (n_frames, K) float64 in [0, 1], columns in the order of ``names``
    segments : list of dict
        ``start``, ``stop`` (frames, stop exclusive), ``active`` (names), ``peak`` (name -> weight).
    """
    n = int(n_frames)
    if n < 1:
        raise ValueError("n_frames must be at least 1")
    rng = np.random.default_rng(int(seed))
    index = {name: k for k, name in enumerate(names)}
    lengths = np.array([float(length) for _, length in program])
    edges = np.rint(np.concatenate([[0.0], np.cumsum(lengths)]) / lengths.sum() * n).astype(int)
    weights = np.zeros((n, len(names)))
    segments = []
    frames = np.arange(n) + 0.5
    for (active, _), start, stop in zip(program, edges[:-1], edges[1:]):
        acting = [a for a in active if a in index]
        peaks = {}
        for j, name in enumerate(acting):
            peak = round(float(rng.uniform(*PEAK_RANGE)), 3)
            peaks[name] = peak
            span = stop - start
            s = (frames - start) / max(span, 1) - STAGGER * j  # 0 .. 1 - STAGGER * (len - 1) inside
            length = 1.0 - STAGGER * (len(acting) - 1)
            rise = np.clip(s / (RAMP * length), 0.0, 1.0)
            fall = np.clip((length - s) / (RAMP * length), 0.0, 1.0)
            env = 0.5 - 0.5 * np.cos(np.pi * np.minimum(rise, fall))
            env[(s < 0) | (s > length)] = 0.0
            weights[:, index[name]] = np.maximum(weights[:, index[name]], peak * env)
        segments.append(dict(start=int(start), stop=int(stop), active=acting, peak=peaks))
    return np.clip(weights, 0.0, 1.0), segments


def head_motion(n_frames: int, fps: float, *, seed: int = 0, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) yaw, pitch, roll (degrees) and (N, 3) translation (mm, camera axes) of a head at a desk.

    Each is a slow sine (a person turning and leaning) plus a faster, smaller one (fidgeting), with
    phases drawn from ``seed``; the sum never exceeds :data:`YAW_DEG`, :data:`PITCH_DEG`,
    :data:`ROLL_DEG` and :data:`SHIFT_MM` times ``scale`` (0: a still, frontal head).
    """
    rng = np.random.default_rng([int(seed), 17])
    t = np.arange(int(n_frames)) / float(fps)
    ph = rng.uniform(0.0, 2.0 * np.pi, (6, 2))
    #          slow Hz, fast Hz, fast share of the amplitude
    spec = [(0.19, 0.83, 0.12), (0.27, 1.10, 0.15), (0.13, 0.70, 0.12),
            (0.11, 0.60, 0.10), (0.17, 0.90, 0.10), (0.07, 0.45, 0.10)]
    amps = [YAW_DEG, PITCH_DEG, ROLL_DEG, *SHIFT_MM]
    out = np.stack([a * ((1 - q) * np.sin(2 * np.pi * f0 * t + p[0]) + q * np.sin(2 * np.pi * f1 * t + p[1]))
                    for a, (f0, f1, q), p in zip(amps, spec, ph)], 1) * float(scale)
    return out[:, :3], out[:, 3:]


def _camera_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Head rotation in camera axes: yaw about the camera's vertical axis, then pitch about its
    horizontal one, then roll about the viewing axis (degrees)."""
    return (rotation_from_vector(np.radians([0.0, 0.0, roll])) @ rotation_from_vector(np.radians([pitch, 0.0, 0.0]))
            @ rotation_from_vector(np.radians([0.0, yaw, 0.0])))


def _direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector towards a light in camera axes (x right, y down, z forward: the camera is at -z of the face)."""
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    return np.array([np.sin(a) * np.cos(e), -np.sin(e), -np.cos(a) * np.cos(e)])


def render_subject(vertices_cam: np.ndarray, faces: np.ndarray, uv_px: np.ndarray, albedo_linear: np.ndarray,
                   background_linear: np.ndarray, *, fx: float, fy: float, cx: float, cy: float,
                   light_dir: np.ndarray, key: float, ambient: float,
                   light_rgb=(1.0, 1.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """One Lambert-shaded pinhole view of a textured mesh, linear RGB (H, W, 3) float32, and its mask (H, W).

    ``vertices_cam`` (M, 3) mm in the camera frame; ``uv_px`` (M, 2) texture pixels of
    ``albedo_linear``; ``background_linear`` (H, W, 3) is lit by the ambient and half the key.
    Texture and normals use perspective-correct barycentrics; shading is
    ``albedo * light_rgb * (ambient + key * max(n . light_dir, 0))`` with ``light_dir`` the unit
    vector towards the light (camera frame) and ``n`` the interpolated outward vertex normal.
    """
    h, w = background_linear.shape[:2]
    v = np.asarray(vertices_cam, np.float64)
    m, tri, bp, _ = _pinhole_surface(v, faces, fx=fx, fy=fy, cx=cx, cy=cy, width=w, height=h)
    rgb = np.asarray(light_rgb, np.float32)
    img = background_linear * np.float32(ambient + 0.5 * key) * rgb
    colour = sample_texture(albedo_linear, np.einsum("pk,pkc->pc", bp, uv_px[tri]))
    nrm = np.einsum("pk,pkc->pc", bp, vertex_normals(v, faces)[tri])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    shade = ambient + key * np.clip(nrm @ np.asarray(light_dir, np.float64), 0.0, None)
    img[m] = colour * shade[:, None].astype(np.float32) * rgb
    return img, m


def write_webcam_video(subject: Subject, names: Sequence[str], weights, out_path: str | Path, *,
                       fps: float = 30.0, seed: int = 0, width: int = WIDTH, height: int = HEIGHT,
                       hfov_deg: float | None = None, distance_mm: float = DISTANCE_MM, motion: float = 1.0,
                       lighting_change: bool = True, noise: bool = True, jpeg_quality: int | None = JPEG_QUALITY,
                       progress: Callable[[int, int], None] | None = None) -> WebcamTake:
    """Render the subject acting ``weights`` as a webcam would film it, and write it as an MP4.

    Parameters
    ----------
    subject : Subject
        Its mesh, UVs and albedo are rendered; geometry per frame is :func:`blend_subject`.
    names : sequence of str
        K subject expressions (the rig's, typically).
    weights : (N, K) array
        True weights per frame (e.g. :func:`expression_schedule`).
    out_path : path
        The MP4 to write (``mp4v``, ``fps``; its folder must exist).
    seed : int
        Draws the focal length (unless ``hfov_deg``), the head motion's phases, the background and the noise.
    width, height : int
        Image size, pixels.
    hfov_deg : float, optional
        Horizontal field of view; default drawn uniformly in :data:`HFOV_RANGE_DEG`.
    distance_mm : float
        Camera to the face centre (eye and mouth corners' mean) at rest.
    motion : float
        Scale of :func:`head_motion` (0: a still, frontal head).
    lighting_change : bool
        Switch the key light's direction, strength and colour and the ambient level at the middle frame
        (over :data:`CHANGE_FRAMES` frames); before, the key sweeps slowly by :data:`KEY_SWEEP_DEG`.
    noise : bool
        Lens blur, read and shot noise and the auto-exposure's drift (False: a clean image, still
        auto-exposed, compressed and written).
    jpeg_quality : int or None
        Each frame goes through JPEG at this quality before the MP4 encoder (None: not).
    progress : callable, optional
        ``progress(done, total)`` after each frame.

    Returns
    -------
    WebcamTake
    """
    w_true = np.asarray(weights, np.float64)
    n = len(w_true)
    if w_true.ndim != 2 or w_true.shape[1] != len(names):
        raise ValueError(f"weights must be (N, {len(names)}), got {w_true.shape}")
    rng = np.random.default_rng([int(seed), 23])
    hfov = float(rng.uniform(*HFOV_RANGE_DEG)) if hfov_deg is None else float(hfov_deg)
    fx = fy = 0.5 * width / np.tan(np.radians(hfov) / 2)
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0

    neutral = np.asarray(subject.expressions["neutral"], np.float64)
    lm_neutral = neutral[subject.landmarks]
    face_center = lm_neutral[list(OUTER_EYE_CORNERS + MOUTH_CORNERS)].mean(0)
    pivot = lm_neutral[list(OUTER_EYE_CORNERS)].mean(0) + np.asarray(NECK_FROM_EYES_MM)
    rest = np.array([0.0, 0.0, distance_mm]) + FACING @ (pivot - face_center)
    angles, shift = head_motion(n, fps, seed=seed, scale=motion)
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        r = _camera_rotation(*angles[i]) @ FACING
        poses[i, :3, :3] = r
        poses[i, :3, 3] = rest + shift[i] - r @ pivot

    t = np.arange(n) / fps
    change = n // 2 if lighting_change and n > 1 else None
    mix = np.zeros(n) if change is None else np.clip((np.arange(n) - change + 1) / CHANGE_FRAMES, 0.0, 1.0)
    sweep = KEY_SWEEP_DEG * np.sin(2 * np.pi * 0.1 * t + rng.uniform(0, 2 * np.pi))
    d0 = np.stack([_direction(KEY_DIRECTION_DEG[0][0] + s, KEY_DIRECTION_DEG[0][1]) for s in sweep])
    d1 = _direction(*KEY_DIRECTION_DEG[1])
    light_dir = (1 - mix)[:, None] * d0 + mix[:, None] * d1
    light_dir /= np.linalg.norm(light_dir, axis=1, keepdims=True)
    key = KEY[0] + mix * (KEY[1] - KEY[0])
    ambient = AMBIENT[0] + mix * (AMBIENT[1] - AMBIENT[0])
    light_rgb = (1 - mix)[:, None] * np.asarray(LIGHT_RGB[0]) + mix[:, None] * np.asarray(LIGHT_RGB[1])
    drift = 1.0 + AE_DRIFT[0] * np.sin(2 * np.pi * AE_DRIFT[1] * t + rng.uniform(0, 2 * np.pi))
    if not noise:
        drift[:] = 1.0

    albedo_lin = _to_linear(np.asarray(subject.albedo, np.float32))
    uv_px = uv_to_pixels(subject.uv, albedo_lin.shape[1], albedo_lin.shape[0])
    background = _to_linear(cv2.resize(_wall_texture(rng, 512), (width, height), interpolation=cv2.INTER_LINEAR))
    faces = np.asarray(subject.faces, np.int64)
    names = list(names)
    deltas = [(k, np.asarray(subject.expression(name), np.float64) - neutral) for k, name in enumerate(names)]
    yy, xx = np.mgrid[0:height, 0:width]
    centre_weight = np.exp(-(((xx - cx) / (0.35 * width)) ** 2 + ((yy - cy) / (0.35 * height)) ** 2)).astype(np.float32)
    centre_weight /= centre_weight.sum()

    out = Path(out_path)
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (width, height))
    if not writer.isOpened():
        raise OSError(f"{out}: cannot open an mp4v video writer")
    landmarks_px = np.zeros((n, 68, 2))
    exposure = np.zeros(n)
    gain = None
    try:
        for i in range(n):
            verts = neutral.copy()
            for k, d in deltas:
                if w_true[i, k] != 0.0:
                    verts += w_true[i, k] * d
            r, tr = poses[i, :3, :3], poses[i, :3, 3]
            vc = _rotate(r, verts) + tr
            lm = vc[subject.landmarks]
            landmarks_px[i] = np.stack([fx * lm[:, 0] / lm[:, 2] + cx, fy * lm[:, 1] / lm[:, 2] + cy], 1)
            img, _ = render_subject(vc, faces, uv_px, albedo_lin, background, fx=fx, fy=fy, cx=cx, cy=cy,
                                    light_dir=light_dir[i], key=float(key[i]), ambient=float(ambient[i]),
                                    light_rgb=light_rgb[i])
            # auto-exposure: aims at AE_TARGET on the centre-weighted mean, correcting AE_RATE of the error per frame
            mean = float((img.mean(2) * centre_weight).sum())
            wanted = AE_TARGET / max(mean, 1e-4)
            gain = wanted if gain is None else gain + AE_RATE * (wanted - gain)
            exposure[i] = gain * drift[i]
            img = img * np.float32(exposure[i])
            if noise:
                img = cv2.GaussianBlur(img, (0, 0), BLUR_PX)
                sigma = np.sqrt(READ_NOISE ** 2 + SHOT_NOISE * np.clip(img, 0.0, None))
                img = img + rng.standard_normal(img.shape, dtype=np.float32) * sigma.astype(np.float32)
            bgr = cv2.cvtColor(np.clip(np.rint(_to_srgb(img) * 255.0), 0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
            if jpeg_quality is not None:
                ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
                if not ok:
                    raise OSError("JPEG encoding failed")
                bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
            writer.write(bgr)
            if progress is not None:
                progress(i + 1, n)
    finally:
        writer.release()
    return WebcamTake(names=names, weights=w_true, fps=float(fps), width=int(width), height=int(height),
                      fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy), hfov_deg=hfov, poses=poses,
                      angles_deg=angles, shift_mm=shift, landmarks_px=landmarks_px, light_dir=light_dir,
                      key=key, ambient=ambient, exposure=exposure, change_frame=change, path=out,
                      meta=dict(subject=subject.name, distance_mm=float(distance_mm), motion=float(motion),
                                noise=bool(noise), jpeg_quality=jpeg_quality, seed=int(seed)))
