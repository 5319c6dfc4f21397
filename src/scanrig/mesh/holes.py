"""Holes of the neutral scan, spanned for the artist mesh (stage 6's input).

Scanners lose the eyeballs (specular), nostrils and thin slivers at grazing
angles.  :func:`fill_neutral_holes` spans the small ones enclosed by the face
with a harmonic membrane (:func:`_laplace_fill`), so that the generated artist
mesh, and every shape of the rig, has no see-through holes; the pipeline keeps
the raw maps for alignment and correspondence.  Re-exported by
:mod:`scanrig.extract`.

Convention: map pixels ``(x, y) = (col, row)``, pixel centres at integers.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from .artist import face_region

__all__ = ["fill_neutral_holes"]


def fill_neutral_holes(maps, landmarks_xy: np.ndarray, *, max_area_fraction: float = 0.02):
    """The neutral maps with the small holes inside the face filled, for the artist mesh only.

    Scanners lose the eyeballs (specular), the nostrils and thin slivers at
    grazing angles; an artist mesh made from the raw maps would carry those
    holes into every shape of the rig (see-through eyes).  Every hole that is
    enclosed by the face outline (:func:`face_region` without the validity)
    and smaller than ``max_area_fraction`` of it is filled by a smooth
    membrane (the harmonic interpolation of position, normal and colour from
    its rim: exact on a plane).  The mouth is never filled, so lips that the
    neutral shows parted stay apart.  Correspondence and alignment keep the
    raw maps: the filled pixels have no measurement, and the expression
    shapes take their displacement from the surroundings
    (:func:`scanrig.extract.extract_shape` fills vertices without data).

    Parameters
    ----------
    maps : FaceMaps
        The neutral's maps.
    landmarks_xy : (68, 2) float
        All 68 landmarks in map pixels (invalid ones estimated).

    Returns
    -------
    FaceMaps, (H, W) bool
        The filled maps (a copy; ``maps`` untouched) and the filled pixels.
    """

    valid = np.asarray(maps.valid, bool)
    outline = face_region(maps, landmarks_xy, valid=np.ones_like(valid), sliver_px=1)
    lm = np.asarray(landmarks_xy, np.float64)
    mouth = np.zeros(valid.shape, np.uint8)
    cv2.fillPoly(mouth, [np.rint(lm[60:68] * 16).astype(np.int32)], 1, cv2.LINE_8, shift=4)
    mouth = cv2.dilate(mouth, np.ones((5, 5), np.uint8)).astype(bool)
    n, labels, stats, _ = cv2.connectedComponentsWithStats((~valid).astype(np.uint8), connectivity=4)
    max_area = max_area_fraction * float(outline.sum())
    inside = np.bincount(labels.ravel(), weights=outline.ravel(), minlength=n)
    touches_mouth = np.bincount(labels.ravel(), weights=mouth.ravel(), minlength=n) > 0
    area = stats[:, cv2.CC_STAT_AREA]
    fill_label = (inside == area) & (area <= max_area) & ~touches_mouth
    fill_label[0] = False  # label 0: the valid pixels themselves
    holes = fill_label[labels] & ~valid
    if not holes.any():
        return maps, holes
    position, color, normal = (_laplace_fill(a, holes) for a in (maps.position, maps.color, maps.normal))
    normal[holes] /= np.maximum(np.linalg.norm(normal[holes], axis=-1, keepdims=True), 1e-9)
    filled = dataclasses.replace(maps, position=position, color=color, normal=normal, valid=valid | holes)
    return filled, holes


def _laplace_fill(image: np.ndarray, holes: np.ndarray) -> np.ndarray:
    """``image`` (H, W, C) with the ``holes`` pixels replaced by the harmonic interpolation of their rim.

    One sparse solve of the 4-neighbour Laplace equation over the hole pixels
    (a few thousand for a face), float32 copy.
    """

    out = np.array(image, dtype=np.float32)
    h, w = holes.shape
    rows, cols = np.nonzero(holes)
    index = np.full((h, w), -1, np.int64)
    index[rows, cols] = np.arange(len(rows))
    diag = np.zeros(len(rows))
    rhs = np.zeros((len(rows), out.shape[2]))
    ii, jj = [], []
    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        r, c = rows + dr, cols + dc
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        diag += inside
        r, c = r[inside], c[inside]
        me = np.flatnonzero(inside)
        other = index[r, c]
        unknown = other >= 0
        ii.append(me[unknown])
        jj.append(other[unknown])
        np.add.at(rhs, me[~unknown], out[r[~unknown], c[~unknown]])
    a = sp.csr_matrix((np.concatenate([diag, -np.ones(sum(len(x) for x in ii))]),
                       (np.concatenate([np.arange(len(rows)), *ii]), np.concatenate([np.arange(len(rows)), *jj]))),
                      shape=(len(rows), len(rows)))
    sol = spsolve(a.tocsc(), rhs)
    out[rows, cols] = np.asarray(sol, np.float64).reshape(len(rows), -1)
    return out
