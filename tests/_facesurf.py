"""Procedural face-like test surfaces for the align and unwrap tests.

A head is a radius field ``R(theta, h)`` around a vertical axis (canonical
frame: x towards the subject's left ear, y up, z out of the face, millimetres,
origin on the head axis at eye level), with a nose, eye sockets, brow ridge,
lips and chin added as smooth bumps.  It is triangulated as a regular grid in
``(theta, h)``, so every ray from the axis meets it once.  The 68 landmarks
(iBUG order) are points of the same surface at fixed ``(theta, h)``.

An "expression" deforms the lower face (the jaw rotates about a hinge near the
ears, the mouth corners stretch) and optionally raises the brows.
"""

from __future__ import annotations

import numpy as np


def _bump(t, h, t0, h0, st, sh):
    return np.exp(-0.5 * (((t - t0) / st) ** 2 + ((h - h0) / sh) ** 2))


def radius(theta, h, *, nose=1.0):
    """Radius (mm) of the test head at angle ``theta`` (rad) and height ``h`` (mm)."""
    theta = np.asarray(theta, dtype=np.float64)
    h = np.asarray(h, dtype=np.float64)
    a, b = 74.0, 92.0  # half width, front depth of the skull ellipse
    base = a * b / np.sqrt((b * np.sin(theta)) ** 2 + (a * np.cos(theta)) ** 2)
    # taper towards the crown and the chin/neck
    top = np.clip(h / 150.0, -1, 1)
    base = base * np.sqrt(np.clip(1.0 - 0.55 * np.clip(top, 0, None) ** 2, 0.2, None))
    low = np.clip(-h / 140.0, 0, 1)
    base = base * (1.0 - 0.18 * low ** 2 * (1.0 - np.cos(theta)))
    r = base
    r = r + 4.0 * _bump(theta, h, 0.0, 22.0, 0.55, 10.0)             # brow ridge
    r = r - 9.0 * _bump(theta, h, -0.37, 0.0, 0.16, 9.0)             # right eye socket
    r = r - 9.0 * _bump(theta, h, 0.37, 0.0, 0.16, 9.0)              # left eye socket
    ridge = np.clip((-h + 2.0) / 42.0, 0.0, 1.0)                     # nose grows down to the tip
    r = r + nose * (6.0 + 20.0 * ridge) * _bump(theta, h, 0.0, -22.0, 0.085 + 0.06 * ridge, 24.0)
    r = r + 5.0 * _bump(theta, h, -0.5, -38.0, 0.25, 16.0)           # cheeks
    r = r + 5.0 * _bump(theta, h, 0.5, -38.0, 0.25, 16.0)
    r = r + 5.0 * _bump(theta, h, 0.0, -66.0, 0.26, 7.0)             # upper lip
    r = r + 4.5 * _bump(theta, h, 0.0, -78.0, 0.24, 6.0)             # lower lip
    r = r + 6.0 * _bump(theta, h, 0.0, -104.0, 0.22, 10.0)           # chin
    return r


def landmark_angles() -> np.ndarray:
    """(68, 2) (theta rad, h mm) of the iBUG landmarks on the test head."""
    th = np.zeros(68)
    hh = np.zeros(68)
    u = np.linspace(-1.0, 1.0, 17)
    th[0:17] = 1.15 * u
    hh[0:17] = -8.0 - 108.0 * np.cos(u * np.pi / 2) ** 1.3
    th[17:22] = np.linspace(-0.58, -0.12, 5)
    hh[17:22] = [14.0, 19.0, 21.0, 20.0, 18.0]
    th[22:27] = -th[21:16:-1]
    hh[22:27] = hh[21:16:-1]
    th[27:31] = 0.0
    hh[27:31] = [0.0, -12.0, -24.0, -38.0]
    th[31:36] = np.linspace(-0.14, 0.14, 5)
    hh[31:36] = [-45.0, -47.0, -48.0, -47.0, -45.0]
    # right eye 36..41: outer, top-outer, top-inner, inner, bottom-inner, bottom-outer
    rc = -0.37
    eye_t = np.array([-0.16, -0.06, 0.06, 0.16, 0.06, -0.06])
    eye_h = np.array([0.0, 4.0, 4.0, 0.0, -4.0, -4.0])
    th[36:42] = rc + eye_t
    hh[36:42] = eye_h
    # left eye 42..47: inner, top-inner, top-outer, outer, bottom-outer, bottom-inner (mirror)
    th[42:48] = -th[[39, 38, 37, 36, 41, 40]]
    hh[42:48] = hh[[39, 38, 37, 36, 41, 40]]
    # outer mouth 48..59 starting at the right corner, going over the top
    th[48:60] = -0.27 * np.cos(np.linspace(0, 2 * np.pi, 13)[:12])
    hh[48:60] = -72.0 + 8.0 * np.sin(np.linspace(0, 2 * np.pi, 13)[:12])
    th[60:68] = -0.2 * np.cos(np.linspace(0, 2 * np.pi, 9)[:8])
    hh[60:68] = -72.0 + 2.5 * np.sin(np.linspace(0, 2 * np.pi, 9)[:8])
    return np.stack([th, hh], axis=1)


def surface_points(theta, h, *, nose=1.0) -> np.ndarray:
    r = radius(theta, h, nose=nose)
    return np.stack([r * np.sin(theta), np.asarray(h, dtype=np.float64) * np.ones_like(r), r * np.cos(theta)],
                    axis=-1)


def grid_faces(nh: int, nt: int) -> np.ndarray:
    """Triangles of an (nh, nt) vertex grid, counter-clockwise seen from outside."""
    idx = np.arange(nh * nt).reshape(nh, nt)
    a = idx[:-1, :-1].ravel()  # top-left (rows go downwards in h)
    b = idx[:-1, 1:].ravel()
    c = idx[1:, :-1].ravel()
    d = idx[1:, 1:].ravel()
    # rows: increasing index = decreasing h (downwards); columns: increasing theta (towards the left ear)
    return np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)]).astype(np.int64)


def head(nt: int = 320, nh: int = 300, *, theta_max: float = 1.9, h_range=(-130.0, 110.0), nose=1.0):
    """Vertices (N,3), faces (F,3), landmarks (68,3) and grid (theta, h) of the test head."""
    t = np.linspace(-theta_max, theta_max, nt)
    hh = np.linspace(h_range[1], h_range[0], nh)
    T, Hh = np.meshgrid(t, hh)
    verts = surface_points(T.ravel(), Hh.ravel(), nose=nose)
    faces = grid_faces(nh, nt)
    lm_th = landmark_angles()
    lms = surface_points(lm_th[:, 0], lm_th[:, 1], nose=nose)
    return verts, faces, lms, np.stack([T.ravel(), Hh.ravel()], 1)


def expression(points, *, jaw_deg=10.0, brow_mm=0.0, smile_mm=0.0):
    """Deform the lower face (and optionally the brows) of points on the canonical head."""
    p = np.array(points, dtype=np.float64, copy=True)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    w = np.clip((-y - 48.0) / 22.0, 0.0, 1.0)
    w = w * w * (3 - 2 * w)  # smoothstep: 0 above the nose base, 1 at the mouth and below
    a = np.deg2rad(jaw_deg) * w
    hinge_y, hinge_z = -25.0, -10.0
    yy, zz = y - hinge_y, z - hinge_z
    ny = hinge_y + yy * np.cos(a) - zz * np.sin(a)
    nz = hinge_z + yy * np.sin(a) + zz * np.cos(a)
    # a (closed-form) rotation about x: positive angle moves the chin back and down
    p[:, 1] = ny
    p[:, 2] = nz
    if smile_mm:
        m = np.exp(-0.5 * ((y + 72.0) / 15.0) ** 2) * np.clip(np.abs(x) / 30.0, 0, 1)
        p[:, 0] += np.sign(x) * smile_mm * m
        p[:, 1] += 0.5 * smile_mm * m
    if brow_mm:
        # each brow (soft tissue over the eye) slides up; the glabella and the upper forehead much less
        m = np.exp(-0.5 * ((y - 20.0) / 9.0) ** 2) * (np.exp(-0.5 * ((np.abs(x) - 35.0) / 16.0) ** 2))
        p[:, 1] += brow_mm * m
    return p


def rotation(axis, deg) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    a = np.deg2rad(deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def rigid(rot, trans) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = trans
    return m


def transform(m, p):
    return np.asarray(p) @ m[:3, :3].T + m[:3, 3]


def rotation_angle_deg(r) -> float:
    return float(np.rad2deg(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))
