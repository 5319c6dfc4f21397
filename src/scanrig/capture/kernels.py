"""numba kernels of the capture's inner loops: ICP normal equations and map splatting.

Each is one pass over the points with no temporaries; in numpy the same work
is ~15 array operations per ICP iteration, ~20x slower on 4000 points, which
would not fit 300 frames in the time budget (see ``benchmarks/bench_capture.py``).
Compiled on first use and cached on disk by numba (:func:`scanrig.core.lazy_kernels`).
"""

from __future__ import annotations

import math
import types

import numpy as np

from ..core import lazy_kernels


@lazy_kernels
def kernels() -> types.SimpleNamespace:
    """The capture's kernels, ``icp``, ``splat``, ``backproject``, ``fuse`` and ``target``, compiled on first use."""
    import numba  # heavy: numba compiles on first use

    @numba.njit(cache=True, nogil=True)
    def icp(src, rot, t, theta_min, d_theta, h_max, d_h, width, height, t_valid, t_pts, t_nrm, thr, c_rob,
            hm, g):
        """Accumulate the point-to-plane normal equations (hm 6x6, g 6) of inliers closer than ``thr``.

        Returns (inliers, sum of squared residuals of the inliers, associated points).
        """
        for a in range(6):
            g[a] = 0.0
            for b in range(6):
                hm[a, b] = 0.0
        n_in = 0
        n_assoc = 0
        se2 = 0.0
        jv = [0.0] * 6
        for i in range(src.shape[0]):
            sx, sy, sz = src[i, 0], src[i, 1], src[i, 2]
            qx = rot[0, 0] * sx + rot[0, 1] * sy + rot[0, 2] * sz + t[0]
            qy = rot[1, 0] * sx + rot[1, 1] * sy + rot[1, 2] * sz + t[1]
            qz = rot[2, 0] * sx + rot[2, 1] * sy + rot[2, 2] * sz + t[2]
            col = (math.atan2(qx, qz) - theta_min) / d_theta - 0.5
            row = (h_max - qy) / d_h - 0.5
            ci = int(math.floor(col + 0.5))
            ri = int(math.floor(row + 0.5))
            if ci < 0 or ci >= width or ri < 0 or ri >= height:
                continue
            idx = ri * width + ci
            if not t_valid[idx]:
                continue
            n_assoc += 1
            nx, ny, nz = t_nrm[idx, 0], t_nrm[idx, 1], t_nrm[idx, 2]
            e = nx * (qx - t_pts[idx, 0]) + ny * (qy - t_pts[idx, 1]) + nz * (qz - t_pts[idx, 2])
            if abs(e) >= thr:
                continue
            n_in += 1
            se2 += e * e
            w = 1.0 / (1.0 + (e / c_rob) ** 2)
            jv[0] = qy * nz - qz * ny
            jv[1] = qz * nx - qx * nz
            jv[2] = qx * ny - qy * nx
            jv[3] = nx
            jv[4] = ny
            jv[5] = nz
            for a in range(6):
                wa = w * jv[a]
                g[a] += wa * e
                for b in range(a, 6):
                    hm[a, b] += wa * jv[b]
        for a in range(6):
            for b in range(a):
                hm[a, b] = hm[b, a]
        return n_in, se2, n_assoc

    @numba.njit(cache=True, nogil=True)
    def splat(q, w, theta_min, d_theta, h_max, d_h, width, height, r_min, r_max, t_valid, t_r, t_count,
              gate, min_count, wsum, rsum, count):
        """Bilinear splat of radius samples into the map; samples off an established surface are dropped.

        Returns the number of samples kept.
        """
        kept = 0
        for i in range(q.shape[0]):
            qx, qy, qz = q[i, 0], q[i, 1], q[i, 2]
            r = math.sqrt(qx * qx + qz * qz)
            if r <= r_min or r >= r_max:
                continue
            col = (math.atan2(qx, qz) - theta_min) / d_theta - 0.5
            row = (h_max - qy) / d_h - 0.5
            if col <= -0.5 or col >= width - 0.5 or row <= -0.5 or row >= height - 0.5:
                continue
            ci = min(max(int(math.floor(col + 0.5)), 0), width - 1)
            ri = min(max(int(math.floor(row + 0.5)), 0), height - 1)
            idx = ri * width + ci
            if t_valid[idx] and t_count[idx] > min_count and abs(r - t_r[idx]) >= gate:
                continue
            kept += 1
            c0 = int(math.floor(col))
            r0 = int(math.floor(row))
            fc = col - c0
            fr = row - r0
            for dr in range(2):
                rr = r0 + dr
                if rr < 0 or rr >= height:
                    continue
                wr = fr if dr == 1 else 1.0 - fr
                for dc in range(2):
                    cc = c0 + dc
                    if cc < 0 or cc >= width:
                        continue
                    bw = wr * (fc if dc == 1 else 1.0 - fc)
                    k = rr * width + cc
                    ww = w[i] * bw
                    wsum[k] += ww
                    rsum[k] += ww * r
                    count[k] += bw
        return kept

    @numba.njit(cache=True, nogil=True)
    def backproject(depth, zs, x0, y0, fx, fy, cx, cy, scale_mm, znear, zfar, pts, cos, px):
        """Head-candidate points of a depth crop: in the depth band, off depth edges, with a view cosine.

        A pixel is kept when it and its 4 neighbours are in ``[znear, zfar]``
        and no neighbour jumps by more than max(6 mm, 1.5 % of z); its normal
        comes from the smoothed depth ``zs`` 2 px either side.  Returns the count.
        """
        h, w = depth.shape
        n = 0
        for y in range(2, h - 2):
            vy = (y + y0 - cy) / fy
            for x in range(2, w - 2):
                z = depth[y, x] * scale_mm
                if z <= znear or z >= zfar:
                    continue
                tol = max(6.0, 0.015 * z)
                ok = True
                for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
                    zn = depth[y + dy, x + dx] * scale_mm
                    if zn <= znear or zn >= zfar or abs(zn - z) > tol:
                        ok = False
                        break
                if not ok:
                    continue
                ux = (x + x0 - cx) / fx
                za, zb = zs[y, x + 2], zs[y, x - 2]
                zc, zd = zs[y + 2, x], zs[y - 2, x]
                uxa = (x + 2 + x0 - cx) / fx
                uxb = (x - 2 + x0 - cx) / fx
                vyc = (y + 2 + y0 - cy) / fy
                vyd = (y - 2 + y0 - cy) / fy
                # du = X(x+2) - X(x-2), dv = X(y+2) - X(y-2)
                dux, duy, duz = uxa * za - uxb * zb, vy * (za - zb), za - zb
                dvx, dvy, dvz = ux * (zc - zd), vyc * zc - vyd * zd, zc - zd
                nx = duy * dvz - duz * dvy
                ny = duz * dvx - dux * dvz
                nz = dux * dvy - duy * dvx
                nl = math.sqrt(nx * nx + ny * ny + nz * nz)
                if nl < 1e-9:
                    continue
                X, Y = ux * z, vy * z
                pl = math.sqrt(X * X + Y * Y + z * z)
                pts[n, 0] = X
                pts[n, 1] = Y
                pts[n, 2] = z
                cos[n] = abs(nx * X + ny * Y + nz * z) / (nl * pl)
                px[n, 0] = x + x0
                px[n, 1] = y + y0
                n += 1
        return n

    @numba.njit(cache=True, nogil=True)
    def fuse(pts, cos, g, min_cos, h_top, h_bot, r_min, r_max, theta_min, d_theta, h_max, d_h, width, height,
             t_valid, t_r, t_count, gate, min_count, wsum, rsum, count):
        """Transform camera points by ``g`` (cylinder <- camera), keep head points and splat them
        with weight cos^2 * (600 / z)^4.  Returns the number of samples kept."""
        q = np.empty((pts.shape[0], 3))
        w = np.empty(pts.shape[0])
        m = 0
        for i in range(pts.shape[0]):
            if cos[i] <= min_cos:
                continue
            sx, sy, sz = pts[i, 0], pts[i, 1], pts[i, 2]
            qy = g[1, 0] * sx + g[1, 1] * sy + g[1, 2] * sz + g[1, 3]
            if qy >= h_top or qy <= h_bot:
                continue
            q[m, 0] = g[0, 0] * sx + g[0, 1] * sy + g[0, 2] * sz + g[0, 3]
            q[m, 1] = qy
            q[m, 2] = g[2, 0] * sx + g[2, 1] * sy + g[2, 2] * sz + g[2, 3]
            w[m] = cos[i] * cos[i] * (600.0 / sz) ** 4
            m += 1
        return splat(q[:m], w[:m], theta_min, d_theta, h_max, d_h, width, height, r_min, r_max, t_valid, t_r,
                     t_count, gate, min_count, wsum, rsum, count)

    @numba.njit(cache=True, nogil=True)
    def target(wb, rb, valid, theta_min, d_theta, h_max, d_h, t_valid, t_r, t_pts, t_nrm):
        """Registration target from blurred weight / radius sums: radius, points, normals (flattened)."""
        h, w = wb.shape
        for y in range(h):
            hh = h_max - (y + 0.5) * d_h
            for x in range(w):
                k = y * w + x
                th = theta_min + (x + 0.5) * d_theta
                r = rb[y, x] / wb[y, x] if valid[y, x] else 0.0
                t_r[k] = r
                t_pts[k, 0] = r * math.sin(th)
                t_pts[k, 1] = hh
                t_pts[k, 2] = r * math.cos(th)
        for y in range(h):
            for x in range(w):
                k = y * w + x
                t_valid[k] = False
                if y == 0 or x == 0 or y == h - 1 or x == w - 1:
                    continue
                if not (valid[y, x] and valid[y, x - 1] and valid[y, x + 1] and valid[y - 1, x] and valid[y + 1, x]):
                    continue
                a0 = t_pts[k + 1, 0] - t_pts[k - 1, 0]
                a1 = t_pts[k + 1, 1] - t_pts[k - 1, 1]
                a2 = t_pts[k + 1, 2] - t_pts[k - 1, 2]
                b0 = t_pts[k + w, 0] - t_pts[k - w, 0]
                b1 = t_pts[k + w, 1] - t_pts[k - w, 1]
                b2 = t_pts[k + w, 2] - t_pts[k - w, 2]
                # normal = d_row x d_col (outward)
                nx = b1 * a2 - b2 * a1
                ny = b2 * a0 - b0 * a2
                nz = b0 * a1 - b1 * a0
                nl = math.sqrt(nx * nx + ny * ny + nz * nz)
                if nl < 1e-9:
                    continue
                t_nrm[k, 0] = nx / nl
                t_nrm[k, 1] = ny / nl
                t_nrm[k, 2] = nz / nl
                t_valid[k] = True

    return types.SimpleNamespace(icp=icp, splat=splat, backproject=backproject, fuse=fuse, target=target)
