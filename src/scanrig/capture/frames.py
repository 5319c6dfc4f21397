"""Reading recorded RGB-D frames for ``scanrig capture``: frames folders, TUM RGB-D folders, RealSense bags.

Everything that can be checked about a recording without decoding it is
checked when it is opened (:func:`open_frames`): the intrinsics, that every
colour frame has its depth frame and the other way round, and each PNG's
header (size, bit depth, channels) and end marker (a truncated file).  Frames
are then decoded lazily, on the frames the capture uses; a file that still
fails to decode raises :class:`~scanrig.errors.InputError` naming it.

Layouts
-------
frames folder (what ``scanrig synth`` writes)::

    FRAMES/intrinsics.json   {"width", "height", "fx", "fy", "cx", "cy", "depth_scale"}
    FRAMES/color/000000.png  8-bit RGB, capture order = file-name order
    FRAMES/depth/000000.png  16-bit, registered to the colour image, metres = value * depth_scale, 0 = no data

TUM RGB-D (``rgb.txt`` and ``depth.txt`` lists of ``timestamp file``):
colour and depth frames are paired by nearest timestamp (within 20 ms, each
depth frame used once); depth units are 1/5000 m.  Intrinsics come from an
``intrinsics.json`` in the folder or, for the TUM sequences
(``rgbd_dataset_freiburg1|2|3_*``), from the dataset's published
calibrations; otherwise they are an error.

RealSense recordings (``.bag``, or ``.db3`` as newer SDKs write them) are
read with pyrealsense2 (optional; installed separately), depth aligned to colour.
"""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import cv2
import numpy as np

from ..core import InputError
from .realsense import read_bag
from .source import FrameSource, Intrinsics

#: TUM RGB-D calibrations (fx, fy, cx, cy) of the freiburg sequences, and the default.
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
TUM_DEPTH_SCALE = 1.0 / 5000.0
#: Colour and depth time stamps further apart than this are not paired (TUM).
TUM_MAX_DT = 0.02

#: RealSense recordings: ROS1 bags (SDK < 2.56) and ROS2 sqlite bags (newer SDKs record .db3).
RECORDING_SUFFIXES = (".bag", ".db3")

_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"


def read_intrinsics(path: str | Path) -> Intrinsics:
    """Read and validate ``intrinsics.json``.

    Raises
    ------
    InputError
        Missing file, not JSON, missing or non-positive values.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "intrinsics file not found: a frames folder needs intrinsics.json with "
                         '{"width", "height", "fx", "fy", "cx", "cy", "depth_scale"} of the colour camera')
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:  # ValueError: bad UTF-8, bad JSON, a number of 4300+ digits
        raise InputError(path, f"not valid JSON ({str(exc)[:200]})") from None
    if not isinstance(doc, dict):
        raise InputError(path, "must hold a JSON object")
    keys = ("width", "height", "fx", "fy", "cx", "cy", "depth_scale")
    missing = [k for k in keys if k not in doc]
    if missing:
        raise InputError(path, f"missing {', '.join(missing)} (needs {', '.join(keys)})")
    try:
        vals = {k: float(doc[k]) for k in keys}
        if any(isinstance(doc[k], bool) for k in keys):
            raise TypeError("true/false is not a number")
    except (TypeError, ValueError, OverflowError):
        raise InputError(path, "every value must be a number") from None
    bad = [k for k, v in vals.items() if not np.isfinite(v) or (v <= 0 and k not in ("cx", "cy"))]
    if bad:
        raise InputError(path, f"{', '.join(bad)} must be positive numbers")
    if not (vals["width"].is_integer() and vals["height"].is_integer()):
        raise InputError(path, "width and height must be whole numbers of pixels")
    if not 1e-6 <= vals["depth_scale"] <= 0.1:
        raise InputError(path, f"depth_scale {vals['depth_scale']:g} m per unit is implausible "
                         "(0.001 for millimetre depth PNGs, 0.0002 for TUM, 0.000125 for some RealSense)")
    return Intrinsics(int(vals["width"]), int(vals["height"]), vals["fx"], vals["fy"], vals["cx"], vals["cy"],
                      vals["depth_scale"])


def png_header(path: Path) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) of a PNG, checking it is complete.

    Raises
    ------
    InputError
        Not a PNG, or truncated (no end marker).
    """
    try:
        with open(path, "rb") as f:
            head = f.read(33)
            f.seek(0, 2)
            size = f.tell()
            f.seek(max(size - 8, 0))
            tail = f.read(8)
    except OSError as exc:
        raise InputError(path, f"cannot be read ({exc.strerror})") from exc
    if len(head) < 33 or head[:8] != _PNG_SIG or head[12:16] != b"IHDR":
        raise InputError(path, "not a PNG image (corrupt or another format)")
    if tail != _PNG_END:
        raise InputError(path, "truncated PNG (the file ends before its end marker)")
    w, h, depth, ctype = struct.unpack(">IIBB", head[16:26])
    return w, h, depth, ctype


class _FileFrames(FrameSource):
    """Frames stored as image files (frames folder, TUM)."""

    def __init__(self, path: Path, layout: str, intrinsics: Intrinsics, color_files: list[Path],
                 depth_files: list[Path], notes: list[str]):
        self.path = path
        self.layout = layout
        self.intrinsics = intrinsics
        self.color_files = color_files
        self.depth_files = depth_files
        self.names = [p.name for p in color_files]
        self.notes = notes

    def depth_path(self, i: int) -> Path:
        return self.depth_files[i]

    def color_path(self, i: int) -> Path:
        return self.color_files[i]

    def depth(self, i: int) -> np.ndarray:

        data = np.fromfile(self.depth_files[i], dtype=np.uint8)
        return self.check_depth(cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None, i)

    def color(self, i: int) -> np.ndarray:

        data = np.fromfile(self.color_files[i], dtype=np.uint8)
        return self.check_color(cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None, i)

    def validate(self) -> None:
        """Check every PNG's header against the intrinsics (cheap: no decoding)."""
        k = self.intrinsics
        for files, kind, want_depth in ((self.color_files, "colour", (8,)), (self.depth_files, "depth", (16,))):
            for p in files:
                if p.suffix.lower() != ".png":
                    continue
                w, h, bits, ctype = png_header(p)
                if (w, h) != (k.width, k.height):
                    raise InputError(p, f"{kind} image is {w}x{h}, the intrinsics say {k.width}x{k.height}")
                if kind == "depth" and (bits != 16 or ctype != 0):
                    raise InputError(p, f"depth must be a 16-bit greyscale PNG (this one has {bits}-bit samples, "
                                     f"colour type {ctype})")
                if kind == "colour" and bits not in want_depth:
                    raise InputError(p, f"colour must be an 8-bit PNG (this one has {bits}-bit samples)")


_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def _frames_folder(root: Path) -> _FileFrames:
    intr = read_intrinsics(root / "intrinsics.json")
    cdir, ddir = root / "color", root / "depth"
    if not ddir.is_dir():
        raise InputError(ddir, "depth folder not found (a frames folder holds color/ and depth/ with one image "
                         "per frame)")
    color = sorted(p for p in cdir.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES and p.is_file())
    depth = sorted(p for p in ddir.iterdir() if p.suffix.lower() == ".png" and p.is_file())
    if not color:
        raise InputError(cdir, "no colour frames (expected 000000.png, 000001.png, ...)")
    by_stem = {p.stem: p for p in depth}
    for p in color:
        if p.stem not in by_stem:
            raise InputError(ddir / f"{p.stem}.png", f"missing: colour frame {p.name} has no depth frame "
                             "(every frame needs both)")
    color_stems = {p.stem for p in color}
    for p in depth:
        if p.stem not in color_stems:
            raise InputError(cdir / f"{p.stem}.png", f"missing: depth frame {p.name} has no colour frame "
                             "(every frame needs both)")
    src = _FileFrames(root, "frames", intr, color, [by_stem[p.stem] for p in color], [])
    src.validate()
    return src


def _read_tum_list(path: Path) -> list[tuple[float, str]]:
    out = []
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            stamp = float(parts[0])
            if not np.isfinite(stamp):
                raise ValueError(f"time stamp {parts[0]!r} is not finite")
            out.append((stamp, parts[1]))
        except (IndexError, ValueError):
            raise InputError(path, f"line {n} is not 'timestamp filename': {line[:60]!r}") from None
    if not out:
        raise InputError(path, "lists no frames")
    return out


def _tum_folder(root: Path) -> _FileFrames:
    rgb = _read_tum_list(root / "rgb.txt")
    dep = _read_tum_list(root / "depth.txt")
    notes = []
    if (root / "intrinsics.json").is_file():
        intr = read_intrinsics(root / "intrinsics.json")
    else:
        m = re.search(r"freiburg([123])", str(root.resolve()))
        if m is None:
            raise InputError(root / "intrinsics.json", "intrinsics file not found: a TUM-style folder that is not "
                             "one of the TUM freiburg1/2/3 sequences needs intrinsics.json "
                             '({"width", "height", "fx", "fy", "cx", "cy", "depth_scale": 0.0002})')
        fx, fy, cx, cy = TUM_INTRINSICS[f"freiburg{m.group(1)}"]
        intr = Intrinsics(640, 480, fx, fy, cx, cy, TUM_DEPTH_SCALE)
        notes.append(f"intrinsics: TUM freiburg{m.group(1)} calibration (no intrinsics.json)")
    dts = np.array([t for t, _ in dep])
    used = np.zeros(len(dep), dtype=bool)
    color, depth = [], []
    for t, name in rgb:
        j = int(np.argmin(np.abs(dts - t)))
        if abs(dts[j] - t) > TUM_MAX_DT or used[j]:
            continue
        used[j] = True
        cp, dp = root / name, root / dep[j][1]
        if not cp.is_file():
            raise InputError(cp, "colour frame listed in rgb.txt not found")
        if not dp.is_file():
            raise InputError(dp, f"depth frame listed in depth.txt (for colour frame {name}) not found")
        color.append(cp)
        depth.append(dp)
    if not color:
        raise InputError(root / "depth.txt", f"no depth frame is within {TUM_MAX_DT * 1000:.0f} ms of any colour "
                         "frame in rgb.txt")
    skipped = len(rgb) - len(color)
    if skipped:
        notes.append(f"{skipped} colour frames without a depth frame within {TUM_MAX_DT * 1000:.0f} ms skipped")
    src = _FileFrames(root, "tum", intr, color, depth, notes)
    src.validate()
    return src


def open_frames(path: str | Path) -> FrameSource:
    """Open a recording: a frames folder, a TUM RGB-D folder or a RealSense ``.bag``.

    Raises
    ------
    InputError
        Naming the file at fault: unknown layout, missing intrinsics, a colour
        frame without depth (or the reverse), a PNG that is not a PNG, is
        truncated, has the wrong size or bit depth.
    """
    path = Path(path)
    if path.is_file() and path.suffix.lower() in RECORDING_SUFFIXES:
        return read_bag(path)
    if not path.exists():
        raise InputError(path, "frames folder not found")
    if not path.is_dir():
        raise InputError(path, "not a frames folder or a RealSense .bag file")
    if (path / "color").is_dir():
        return _frames_folder(path)
    if (path / "rgb.txt").is_file() and (path / "depth.txt").is_file():
        return _tum_folder(path)
    if (path / "rgb.txt").is_file():
        raise InputError(path / "depth.txt", "not found: a TUM-style folder needs rgb.txt and depth.txt")
    raise InputError(path, "not a frames folder: expected intrinsics.json, color/ and depth/ (or a TUM RGB-D "
                     "folder with rgb.txt and depth.txt)")
