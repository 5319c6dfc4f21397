"""Triangle rasteriser shared by every stage that turns a mesh into an image.

A z-buffer loop over the triangles, compiled with numba on first use
(:func:`.lazy_kernels`).  One rasteriser serves the frontal render for
landmark detection, the cylindrical unwrap, the virtual RGB-D sensor and
texture baking into an artist UV layout.  It returns a G-buffer (which
triangle covers each pixel and the barycentric coordinates of the pixel
centre in it); callers interpolate whatever attributes they need with
:func:`interpolate`.

Convention
----------
Pixel ``(row, col)`` has its centre at the continuous image coordinate
``(x, y) = (col, row)``: integer coordinates are pixel centres, the image spans
``[-0.5, width - 0.5] x [-0.5, height - 0.5]``.  This is OpenCV's convention
(``cv2.remap``, ``cv2.warpAffine``), so rasterised maps and warps agree to the
sub-pixel.  A pixel is covered by a triangle when its centre lies inside or on
the triangle; among several covering triangles the one with the smallest
``depth`` at the pixel centre wins (a z-buffer).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .jit import lazy_kernels


@dataclass(frozen=True)
class GBuffer:
    """Per-pixel visibility of a rasterised mesh.

    Attributes
    ----------
    face : (H, W) int32
        Index of the triangle seen at each pixel, ``-1`` where nothing is.
    bary : (H, W, 3) float32
        Barycentric coordinates of the pixel centre in that triangle (zeros where
        ``face == -1``).
    depth : (H, W) float32
        Interpolated depth of the visible surface (``inf`` where empty).
    """

    face: np.ndarray
    bary: np.ndarray
    depth: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool: pixels covered by the mesh."""
        return self.face >= 0


def rasterize(
    xy: np.ndarray,
    depth: np.ndarray,
    faces: np.ndarray,
    *,
    width: int,
    height: int,
    face_mask: np.ndarray | None = None,
) -> GBuffer:
    """Rasterise triangles given in image coordinates with a z-buffer.

    Parameters
    ----------
    xy : (N, 2) float
        Vertex positions in image coordinates (x = column, y = row; pixel centres
        at integers, see the module's Convention).
    depth : (N,) float
        Per-vertex depth; smaller is nearer.  Interpolated linearly in image space
        (exact for orthographic and cylindrical projections; for perspective pass
        ``1/z`` negated, or accept the tiny error on small triangles).
    faces : (F, 3) int
        Triangle vertex indices.
    width, height : int
        Output size in pixels.
    face_mask : (F,) bool, optional
        Triangles to consider; the others are skipped.

    Returns
    -------
    GBuffer
    """
    xy = np.ascontiguousarray(xy, dtype=np.float64)
    depth = np.ascontiguousarray(depth, dtype=np.float64)
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    if face_mask is None:
        face_ids = np.arange(len(faces), dtype=np.int64)
    else:
        face_ids = np.flatnonzero(np.asarray(face_mask, dtype=bool)).astype(np.int64)
    face = np.full((height, width), -1, dtype=np.int32)
    bary = np.zeros((height, width, 3), dtype=np.float32)
    zbuf = np.full((height, width), np.inf, dtype=np.float64)
    _rasterize_kernel()(xy, depth, faces, face_ids, face, bary, zbuf)
    return GBuffer(face=face, bary=bary, depth=zbuf.astype(np.float32))


@lazy_kernels
def _rasterize_kernel():
    """The z-buffer loop, compiled on first use (once per process, cached on disk by numba).

    A per-triangle loop is the natural shape of a rasteriser; numba runs it at C
    speed (about 30 ms for 300k triangles at 1024x1024), some 50x faster than
    the best vectorised numpy formulation, which must materialise every
    candidate pixel.
    """
    import numba  # heavy: numba compiles on first use

    @numba.njit(cache=True, nogil=True)
    def kernel(xy, depth, faces, face_ids, face, bary, zbuf):
        height, width = face.shape
        for fid in face_ids:
            i0, i1, i2 = faces[fid, 0], faces[fid, 1], faces[fid, 2]
            ax, ay = xy[i0, 0], xy[i0, 1]
            bx, by = xy[i1, 0], xy[i1, 1]
            cx, cy = xy[i2, 0], xy[i2, 1]
            za, zb, zc = depth[i0], depth[i1], depth[i2]
            if not (np.isfinite(ax) and np.isfinite(ay) and np.isfinite(bx) and np.isfinite(by)
                    and np.isfinite(cx) and np.isfinite(cy)
                    and np.isfinite(za) and np.isfinite(zb) and np.isfinite(zc)):
                continue
            area2 = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
            if abs(area2) < 1e-12:
                continue
            x0 = max(int(np.ceil(min(ax, bx, cx) - 1e-9)), 0)
            x1 = min(int(np.floor(max(ax, bx, cx) + 1e-9)), width - 1)
            y0 = max(int(np.ceil(min(ay, by, cy) - 1e-9)), 0)
            y1 = min(int(np.floor(max(ay, by, cy) + 1e-9)), height - 1)
            inv = 1.0 / area2
            for py in range(y0, y1 + 1):
                for px in range(x0, x1 + 1):
                    w0 = ((bx - px) * (cy - py) - (by - py) * (cx - px)) * inv
                    w1 = ((cx - px) * (ay - py) - (cy - py) * (ax - px)) * inv
                    w2 = 1.0 - w0 - w1
                    if w0 < -1e-7 or w1 < -1e-7 or w2 < -1e-7:
                        continue
                    z = w0 * za + w1 * zb + w2 * zc
                    if z < zbuf[py, px]:
                        zbuf[py, px] = z
                        face[py, px] = fid
                        bary[py, px, 0] = min(max(w0, 0.0), 1.0)
                        bary[py, px, 1] = min(max(w1, 0.0), 1.0)
                        bary[py, px, 2] = min(max(w2, 0.0), 1.0)

    return kernel


def interpolate(gbuffer: GBuffer, faces: np.ndarray, attributes: np.ndarray, *, fill: float = 0.0) -> np.ndarray:
    """Interpolate per-vertex attributes over a G-buffer.

    Parameters
    ----------
    gbuffer : GBuffer
        Output of :func:`rasterize` for the same ``faces``.
    faces : (F, 3) int
    attributes : (N, C) or (N,) float
        One row per vertex.
    fill : float
        Value of empty pixels.

    Returns
    -------
    (H, W, C) or (H, W) float32
    """
    attributes = np.ascontiguousarray(attributes, dtype=np.float32)
    squeeze = attributes.ndim == 1
    if squeeze:
        attributes = attributes[:, None]
    h, w = gbuffer.face.shape
    out = np.full((h, w, attributes.shape[1]), fill, dtype=np.float32)
    # one pass over the pixels (numba): 5-10x faster than gathering the covered pixels' corners
    # with numpy, with the same float32 sums in the same order
    _interpolate_kernel()(np.ascontiguousarray(gbuffer.face), np.ascontiguousarray(gbuffer.bary),
                          np.ascontiguousarray(faces, dtype=np.int64), attributes, out)
    return out[..., 0] if squeeze else out


@lazy_kernels
def _interpolate_kernel():
    """The per-pixel loop of :func:`interpolate`, compiled on first use."""
    import numba  # heavy: numba compiles on first use

    @numba.njit(cache=True, nogil=True)
    def kernel(face, bary, faces, attributes, out):
        height, width = face.shape
        channels = attributes.shape[1]
        for py in range(height):
            for px in range(width):
                f = face[py, px]
                if f < 0:
                    continue
                i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
                b0, b1, b2 = bary[py, px, 0], bary[py, px, 1], bary[py, px, 2]
                for c in range(channels):
                    out[py, px, c] = attributes[i0, c] * b0 + attributes[i1, c] * b1 + attributes[i2, c] * b2

    return kernel
