"""User aids of stage 5 (correspond): the optional ``SCANS_DIR/<name>.edits.json``.

Painted occlusion polygons, blanked out of the flow images, and pinned point
pairs, drawn as small black dots in both flow images and honoured exactly by
the pre-warp (paper, section 4.3).  This module reads and strictly validates
the file (:func:`load_edits`, :func:`find_edits`) and rasterises polygons and
dots into map images (``_polygon_mask``, ``_draw_dots``);
:func:`scanrig.correspond.correspond` applies them.

Convention
----------
Edits use normalised image coordinates ``u = (x + 0.5) / W``,
``v = (y + 0.5) / H``: fractions of the map's width and height from its
top-left corner (``v`` down), as an image editor reports them, with ``(x, y)``
map pixels (column, row; pixel centres at integers).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..core import InputError

__all__ = ["EDITS_SUFFIX", "Edits", "find_edits", "load_edits"]

#: Suffix of the optional per-expression edits file beside the scans.
EDITS_SUFFIX = ".edits.json"


@dataclass
class Edits:
    """User aids for one expression (paper, section 4.3).

    Attributes
    ----------
    occlusion_source : list of (P, 2) float64
        Polygons, normalised map coordinates ``(u, v)``, to black out in the
        source (expression) map before the flow.
    occlusion_target : list of (P, 2) float64
        Same for the target (neutral) map.
    pins : (K, 2, 2) float64
        Pinned pairs: ``pins[k, 0]`` the source point, ``pins[k, 1]`` the
        target point, normalised map coordinates.

    Convention
    ----------
    ``u = (x + 0.5) / W``, ``v = (y + 0.5) / H`` with ``(x, y)`` map pixels
    (column, row; pixel centres at integers): fractions of the map's size from
    its top-left corner.
    """

    occlusion_source: list[np.ndarray] = field(default_factory=list)
    occlusion_target: list[np.ndarray] = field(default_factory=list)
    pins: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))

    @property
    def is_empty(self) -> bool:
        return not self.occlusion_source and not self.occlusion_target and len(self.pins) == 0


def find_edits(scans_dir: str | Path, name: str) -> Edits | None:
    """Load ``scans_dir/<name>.edits.json`` if it exists, else return None.

    Raises
    ------
    InputError
        If the file exists but is malformed (see :func:`load_edits`).
    """
    path = Path(scans_dir) / f"{name}{EDITS_SUFFIX}"
    return load_edits(path) if path.is_file() else None


def load_edits(path: str | Path) -> Edits:
    """Read and strictly validate an edits file.

    The file is JSON::

        {"occlusion": {"source": [[[u, v], ...], ...], "target": [...]},
         "pins": [{"source": [u, v], "target": [u, v]}, ...]}

    Both top-level keys, and both ``occlusion`` keys, are optional.  Polygons
    need at least 3 points; every coordinate is a number in ``[0, 1]``.

    Returns
    -------
    Edits

    Raises
    ------
    InputError
        Naming the file and the offending entry (missing file, invalid JSON,
        unknown key, wrong type, coordinate out of range...).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "edits file not found")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise InputError(path, f"not UTF-8 text ({exc})") from exc
    except json.JSONDecodeError as exc:
        raise InputError(path, f"invalid JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}") from exc
    except ValueError as exc:  # e.g. a number of more than 4300 digits
        raise InputError(path, f"invalid JSON ({exc})") from None
    return parse_edits(doc, path)


def parse_edits(doc, path: str | Path) -> Edits:
    """Validate an edits document already parsed from JSON (:func:`load_edits`'s rules).

    ``path`` is the edits file the document is, or will be, in: every error names it (and the
    offending entry), as :func:`load_edits`'s do.  The correspondence editor checks every edit
    with it before anything is written.

    Raises
    ------
    InputError
        Naming ``path`` and the offending entry.
    """
    path = Path(path)

    def fail(where: str, problem: str):
        raise InputError(path, f"{where}: {problem}")

    def check_keys(obj, where: str, allowed: set[str]):
        if not isinstance(obj, dict):
            fail(where, f"expected an object, got {type(obj).__name__}")
        unknown = sorted(set(obj) - allowed)
        if unknown:
            fail(where, f"unknown key(s) {', '.join(map(repr, unknown))} (allowed: {', '.join(sorted(allowed))})")

    def point(obj, where: str) -> tuple[float, float]:
        ok = (isinstance(obj, list) and len(obj) == 2
              and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in obj))
        if not ok:
            fail(where, f"expected a point [u, v] of two numbers, got {json.dumps(obj)[:60]}")
        try:
            u, v = float(obj[0]), float(obj[1])
        except OverflowError:  # an integer too large for a float
            u = v = math.inf
        if not (math.isfinite(u) and math.isfinite(v) and 0.0 <= u <= 1.0 and 0.0 <= v <= 1.0):
            fail(where, f"point {json.dumps(obj)} is outside the map (normalised u, v must be in [0, 1])")
        return u, v

    def polygons(obj, where: str) -> list[np.ndarray]:
        if not isinstance(obj, list):
            fail(where, f"expected a list of polygons, got {type(obj).__name__}")
        out = []
        for i, poly in enumerate(obj):
            if not isinstance(poly, list) or len(poly) < 3:
                fail(f"{where}[{i}]", "a polygon needs a list of at least 3 points [u, v]")
            out.append(np.array([point(p, f"{where}[{i}][{j}]") for j, p in enumerate(poly)], dtype=np.float64))
        return out

    check_keys(doc, "top level", {"occlusion", "pins"})
    occ = doc.get("occlusion", {})
    check_keys(occ, "occlusion", {"source", "target"})
    occ_src = polygons(occ.get("source", []), "occlusion.source")
    occ_tgt = polygons(occ.get("target", []), "occlusion.target")
    pins_doc = doc.get("pins", [])
    if not isinstance(pins_doc, list):
        fail("pins", f"expected a list of {{\"source\": [u, v], \"target\": [u, v]}}, got {type(pins_doc).__name__}")
    pins = np.zeros((len(pins_doc), 2, 2), dtype=np.float64)
    for k, pin in enumerate(pins_doc):
        check_keys(pin, f"pins[{k}]", {"source", "target"})
        for j, side in enumerate(("source", "target")):
            if side not in pin:
                fail(f"pins[{k}]", f"missing {side!r} point")
            pins[k, j] = point(pin[side], f"pins[{k}].{side}")
    return Edits(occlusion_source=occ_src, occlusion_target=occ_tgt, pins=pins)


def _polygon_mask(polygons: list[np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    h, w = shape
    mask = np.zeros((h, w), dtype=np.uint8)
    shift = 4
    for poly in polygons:
        pts = np.asarray(poly, dtype=np.float64) * np.array([w, h]) - 0.5
        cv2.fillPoly(mask, [np.rint(pts * (1 << shift)).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=shift)
    return mask.astype(bool)


def _draw_dots(image: np.ndarray, pts: np.ndarray, radius: float) -> None:
    shift = 4
    for x, y in pts:
        cv2.circle(image, (int(round(x * (1 << shift))), int(round(y * (1 << shift)))),
                   int(round(radius * (1 << shift))), 0, thickness=-1, lineType=cv2.LINE_8, shift=shift)
