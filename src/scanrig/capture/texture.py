"""Texture of a captured scan: the fused surface projected onto a few colour keyframes, blended without seams.

The texture layout is the head map itself (``u`` along the angle, ``v`` up
the head), sampled ``scale`` texels per map cell.  Each texel's surface
point is projected into every keyframe; a keyframe contributes where it sees
the point (z-buffer of the fused mesh in that camera), weighted by how
frontally it sees it, feathered towards its silhouettes and image borders,
the reference view counting double so that it textures the face and the
turned views texture the sides.  The weights vary smoothly over the surface,
so there is no visible seam; they are sharpened (squared) so that in most
places one view dominates and small registration errors do not ghost.
Exposure differences between keyframes are compensated by per-channel gains
measured where a keyframe and the reference overlap.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..core import rasterize, rotate_points, sample_texture, transform_points
from .fusion import HeadCylinder
from .source import Intrinsics

#: Minimum |cos| of the viewing angle for a keyframe to texture a point.
MIN_COS = 0.25
#: Extra weight of the reference view.
REFERENCE_BOOST = 2.0
#: Depth tolerance (mm) of the visibility test.
VISIBILITY_MM = 4.0
#: Feathering (pixels) towards silhouettes and image borders.
FEATHER_PX = 6.0


@dataclass
class Keyframe:
    """One colour view used for texturing."""

    name: str
    color: np.ndarray  # (H, W, 3) uint8 RGB
    cyl_from_cam: np.ndarray  # (4, 4)
    reference: bool = False


def texel_surface(cyl: HeadCylinder, r_map: np.ndarray, region: np.ndarray, scale: int):
    """Cylinder-frame position (Ht, Wt, 3), unit normal and validity of every texel."""

    h, w = r_map.shape
    # extend the radius beyond the region so bilinear lookups at its border stay on the surface
    r = r_map.astype(np.float32).copy()
    known = region.copy()
    for _ in range(3):
        m = known.astype(np.float32)
        num = cv2.blur(r * m, (3, 3))
        den = cv2.blur(m, (3, 3))
        grow = ~known & (den > 0)
        r[grow] = num[grow] / den[grow]
        known |= grow
    ht, wt = h * scale, w * scale
    rt = cv2.resize(r, (wt, ht), interpolation=cv2.INTER_LINEAR)
    valid = cv2.resize(region.astype(np.uint8), (wt, ht), interpolation=cv2.INTER_NEAREST).astype(bool)
    col = (np.arange(wt) + 0.5) / scale - 0.5
    row = (np.arange(ht) + 0.5) / scale - 0.5
    cc, rr = np.meshgrid(col, row)
    q = cyl.positions(rt.astype(np.float64), cc, rr)
    dc = np.zeros_like(q)
    dr = np.zeros_like(q)
    dc[:, 1:-1] = q[:, 2:] - q[:, :-2]
    dr[1:-1] = q[2:] - q[:-2]
    dc[:, 0], dc[:, -1] = dc[:, 1], dc[:, -2]
    dr[0], dr[-1] = dr[1], dr[-2]
    n = np.cross(dr, dc)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return q, n, valid


def bake_keyframe_texture(cyl: HeadCylinder, intr: Intrinsics, r_map: np.ndarray, region: np.ndarray,
                 mesh_q: np.ndarray, mesh_faces: np.ndarray, keyframes: list[Keyframe], *,
                 scale: int = 2) -> tuple[np.ndarray, dict]:
    """Blend the keyframes into a texture in the map layout.

    Parameters
    ----------
    r_map, region : (H, W)
        Final radius map and its valid cells.
    mesh_q, mesh_faces
        The fused mesh in the cylinder frame (for visibility).
    keyframes : list of Keyframe
        The reference first.

    Returns
    -------
    texture (H * scale, W * scale, 3) float32 in [0, 1], stats (per-keyframe share, gains)
    """

    q, nrm, valid = texel_surface(cyl, r_map, region, scale)
    ht, wt = valid.shape
    qv, nv = q[valid], nrm[valid]
    cols, wts = [], []
    for kf in keyframes:
        cam_from_cyl = np.linalg.inv(kf.cyl_from_cam)
        x = transform_points(cam_from_cyl, qv)
        n_cam = rotate_points(cam_from_cyl[:3, :3], nv)
        z = x[:, 2]
        xy = intr.project(x)
        ray = x / np.linalg.norm(x, axis=1, keepdims=True)
        cos = -(n_cam * ray).sum(1)
        # z-buffer of the fused mesh in this camera
        mv = transform_points(cam_from_cyl, mesh_q)
        mxy = intr.project(mv)
        gb = rasterize(mxy, mv[:, 2], mesh_faces, width=intr.width, height=intr.height)
        zbuf = gb.depth
        mask = np.isfinite(zbuf)
        px = np.clip(np.rint(xy).astype(np.int64), [0, 0], [intr.width - 1, intr.height - 1])
        zb = zbuf[px[:, 1], px[:, 0]]
        seen = np.isfinite(zb) & (z <= zb + VISIBILITY_MM)
        inside = (xy[:, 0] >= 0) & (xy[:, 1] >= 0) & (xy[:, 0] <= intr.width - 1) & (xy[:, 1] <= intr.height - 1)
        dist = cv2.distanceTransform(np.pad(mask.astype(np.uint8), 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
        feather = np.clip(dist[px[:, 1], px[:, 0]] / FEATHER_PX, 0.0, 1.0)
        w = np.clip((cos - MIN_COS) / (1.0 - MIN_COS), 0.0, 1.0) ** 2 * feather * seen * inside
        if kf.reference:
            w = w * REFERENCE_BOOST
        cols.append(sample_texture(kf.color.astype(np.float32) / 255.0, xy))
        wts.append(w)
    # exposure: per-channel gain of each keyframe to the reference where both see well
    gains = []
    for k in range(len(keyframes)):
        g = np.ones(3)
        if k > 0:
            both = (wts[0] > 0.3) & (wts[k] > 0.3)
            if both.sum() > 200:
                g = np.median(cols[0][both], 0) / np.maximum(np.median(cols[k][both], 0), 1e-3)
                g = np.clip(g, 0.7, 1.4)
        gains.append(g)
        cols[k] = cols[k] * g
    wsum = np.zeros(len(qv))
    acc = np.zeros((len(qv), 3))
    for c, w in zip(cols, wts):
        ww = w ** 2
        acc += c * ww[:, None]
        wsum += ww
    seen_any = wsum > 1e-9
    texture = np.zeros((ht, wt, 3), np.float32)
    tv = np.zeros((ht, wt), bool)
    vals = np.zeros((len(qv), 3), np.float32)
    vals[seen_any] = (acc[seen_any] / wsum[seen_any, None]).astype(np.float32)
    texture[valid] = vals
    tv[valid] = seen_any
    texture = fill_texture(texture, tv)
    share = [float((w ** 2 / np.maximum(wsum, 1e-12))[seen_any].mean()) if seen_any.any() else 0.0 for w in wts]
    stats = {"keyframes": [kf.name for kf in keyframes], "share": [round(s, 3) for s in share],
             "gains": [np.round(g, 3).tolist() for g in gains],
             "textured_fraction": round(float(seen_any.mean()) if len(seen_any) else 0.0, 4)}
    return np.clip(texture, 0.0, 1.0), stats


def fill_texture(texture: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Fill unknown texels from the known ones (push-pull), so lookups near borders do not bleed."""

    out = texture.copy()
    m = known.astype(np.float32)
    if not known.any():
        return out
    levels = []
    img, wgt = texture * m[..., None], m
    while min(img.shape[:2]) > 4:
        levels.append((img, wgt))
        img = cv2.pyrDown(img)
        wgt = cv2.pyrDown(wgt)
    est = img / np.maximum(wgt, 1e-6)[..., None]
    for img, wgt in reversed(levels):
        up = cv2.resize(est, (img.shape[1], img.shape[0]), interpolation=cv2.INTER_LINEAR)
        a = np.clip(wgt * 4.0, 0.0, 1.0)[..., None]
        est = a * (img / np.maximum(wgt, 1e-6)[..., None]) + (1 - a) * up
    out[~known] = est[~known]
    return out
