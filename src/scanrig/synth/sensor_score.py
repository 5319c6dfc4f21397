"""Scoring captures of virtual RGB-D recordings (:mod:`scanrig.synth.sensor`) against their ground truth.

``surface_error`` measures a captured scan against the true surface over the
face skin; ``albedo_in_layout`` resamples the true albedo into a captured
texture's layout so the two can be compared texel by texel.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

from ..core import interpolate, rasterize, sample_texture, vertex_normals
from ..scans import uv_to_pixels
from .sensor import FramesTruth


def surface_error(points_cam: np.ndarray, truth: FramesTruth, frame: int, *, max_mm: float = 10.0) -> dict:
    """Distances of captured points to the true surface, over the face skin.

    Parameters
    ----------
    points_cam : (N, 3)
        Scan vertices in camera ``frame``'s coordinates, mm (a capture's
        reference frame).
    truth : FramesTruth
    frame : int
        Index of that camera's frame.
    max_mm : float
        Points further than this from the true surface count as outliers
        (reported, not in the RMS).

    Returns
    -------
    dict with ``rms_mm``, ``mean_abs_mm``, ``p95_mm``, ``n`` (points over the
    face skin), ``outliers``, ``coverage`` (fraction of the true face-skin
    vertices within 2 mm of a scan point), ``signed`` (N,) point-to-plane
    distances (NaN off the face skin), and ``aligned_rms_mm``: the RMS after
    the best rigid motion of the scan (its shape error alone, without the
    error of where it sits in the camera frame).
    """

    pose = truth.poses[frame]
    p = (np.asarray(points_cam, dtype=np.float64) - pose[:3, 3]) @ pose[:3, :3]  # to the subject frame
    v = truth.vertices
    nrm = vertex_normals(v, truth.faces)
    used = np.zeros(len(v), bool)
    used[truth.faces.ravel()] = True
    idx_v = np.flatnonzero(used)
    tree = cKDTree(v[idx_v])
    res = _distances(p, v, nrm, idx_v, tree, truth.face_skin, max_mm)
    # the shape error alone: after the best rigid motion (point-to-plane ICP over the face skin)
    q = p.copy()
    for _ in range(6):
        d, on_face, cand = _signed(q, v, nrm, idx_v, tree, truth.face_skin)
        sel = on_face & (np.abs(d) <= max_mm)
        if sel.sum() < 100:
            break
        n = nrm[cand[sel]]
        a = np.concatenate([np.cross(q[sel], n), n], 1)
        x = np.linalg.lstsq(a, -d[sel], rcond=None)[0]
        w = x[:3]
        k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        u, _, vt = np.linalg.svd(np.eye(3) + k)
        q = q @ (u @ vt).T + x[3:]
    d, on_face, _ = _signed(q, v, nrm, idx_v, tree, truth.face_skin)
    sel = on_face & (np.abs(d) <= max_mm)
    res["aligned_rms_mm"] = float(np.sqrt(np.mean(d[sel] ** 2))) if sel.any() else float("inf")
    return res


def _signed(p, v, nrm, idx_v, tree, face_skin):
    """Point-to-plane distance to the nearest true vertex's tangent plane, on-face flag, that vertex."""
    _, nn = tree.query(p, k=1)
    cand = idx_v[nn]
    return ((p - v[cand]) * nrm[cand]).sum(1), face_skin[cand], cand


def _distances(p, v, nrm, idx_v, tree, face_skin, max_mm) -> dict:

    _, nn = tree.query(p, k=4)
    cand = idx_v[nn]  # (N, 4)
    # point-to-plane distance to the tangent plane of the nearest vertex
    d = ((p[:, None, :] - v[cand]) * nrm[cand]).sum(-1)
    eu = np.linalg.norm(p[:, None, :] - v[cand], axis=-1)
    best = np.argmin(eu, axis=1)
    rows = np.arange(len(p))
    signed = d[rows, best]
    on_face = face_skin[cand[rows, best]]
    dist = np.abs(signed)
    sel = on_face & (dist <= max_mm)
    used = np.zeros(len(v), bool)
    used[idx_v] = True
    face_v = np.flatnonzero(face_skin & used)
    dv = cKDTree(p).query(v[face_v], k=1)[0] if len(p) else np.full(len(face_v), np.inf)
    out = np.full(len(p), np.nan)
    out[on_face] = signed[on_face]
    return {
        "rms_mm": float(np.sqrt(np.mean(dist[sel] ** 2))) if sel.any() else float("inf"),
        "mean_abs_mm": float(dist[sel].mean()) if sel.any() else float("inf"),
        "p95_mm": float(np.percentile(dist[sel], 95)) if sel.any() else float("inf"),
        "n": int(sel.sum()),
        "outliers": int((on_face & (dist > max_mm)).sum()),
        "coverage": float((dv < 2.0).mean()) if len(face_v) else 0.0,
        "signed": out,
    }


def albedo_in_layout(truth: FramesTruth, frame: int, layout: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
                     size: tuple[int, int], *, max_span_px: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The true albedo resampled into another texture layout (to score a captured texture).

    Parameters
    ----------
    layout : callable
        Camera-``frame`` points (N, 3) mm -> (texture pixel coordinates (N, 2),
        depth (N,), smaller wins), e.g. a capture's cylindrical map.
    size : (width, height)
    max_span_px : float, optional
        Triangles spanning more pixels than this are dropped (layout seams).

    Returns
    -------
    albedo (H, W, 3) float32 and the face-skin mask (H, W) bool of the texels covered.
    """

    w, h = size
    xy, depth = layout(truth.camera_points(frame))
    f = truth.faces
    keep = np.ones(len(f), bool)
    if max_span_px is not None:
        span = np.ptp(xy[f], axis=1).max(axis=1)
        keep = span <= max_span_px
    gb = rasterize(xy, depth, f, width=w, height=h, face_mask=keep)
    th, tw = truth.albedo.shape[:2]
    tex_xy = interpolate(gb, f, uv_to_pixels(truth.uv, tw, th))
    out = np.zeros((h, w, 3), np.float32)
    m = gb.mask
    out[m] = sample_texture(truth.albedo, tex_xy[m])
    skin = interpolate(gb, f, truth.face_skin.astype(np.float32)) > 0.999
    return out, skin & m
