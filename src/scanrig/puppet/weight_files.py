"""Expression weights from files: per-frame CSV or JSON tracks (:func:`read_weights`).

One of the weights sources of ``scanrig puppet`` (:mod:`scanrig.weights_io`
has the overview and re-exports these names): an export of a phone
face-tracking app such as Live Link Face's CSV, or scanrig's own recording.
The file's weights keep their source names; :class:`scanrig.weights_io.NameMap`
maps them to a rig.  ``_META_COLUMNS`` (the names of a frame that are not
weights) is shared with the live messages of :mod:`scanrig.livelink`.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core import InputError

__all__ = ["WeightTrack", "read_weights"]

_TIME_COLUMNS = ("time", "timestamp", "seconds", "t", "time_s")
_META_COLUMNS = ("frame", "blendshapecount", "timecode", *_TIME_COLUMNS)


@dataclass
class WeightTrack:
    """Per-frame weights read from a file.

    Attributes
    ----------
    names : list of str
        Source names (columns).
    times : (N,) float64
        Seconds from the first frame.
    values : (N, M) float32
        One row per input frame.
    """

    names: list[str]
    times: np.ndarray
    values: np.ndarray


def _timecode_seconds(text: str, fps: float) -> float:
    """``HH:MM:SS:FF[.fff]`` (Live Link Face) or ``HH:MM:SS.sss`` to seconds."""
    parts = text.strip().split(":")
    if len(parts) == 4:
        h, m, s, f = parts
        return int(h) * 3600 + int(m) * 60 + int(s) + float(f) / fps
    if len(parts) == 3:
        h, m, s = parts
        return int(h) * 3600 + int(m) * 60 + float(s)
    return float(text)


def read_weights(path: str | Path, *, fps: float | None = None) -> WeightTrack:
    """Read per-frame weights from a CSV or JSON file.

    CSV: a header row naming the columns, one row per frame.  A ``time`` column
    (seconds) or a ``Timecode`` column (``HH:MM:SS:FF.fff``, Live Link Face)
    gives the times, else ``frame / fps``; ``frame`` and ``BlendShapeCount`` are
    ignored, every other column is a weight.

    JSON: ``{"names": [...], "frames": [[...], ...], "times": [...], "fps": 30}``,
    ``{"fps": 30, "frames": [{"time": t, "weights": {...}}, ...]}``, or a list of
    ``{name: value}`` objects (optionally with ``time``).

    Parameters
    ----------
    fps : float, optional
        Frame rate for files without times and for timecodes' frame numbers
        (default 30, or 60 for timecodes).

    Raises
    ------
    InputError
        Naming the file, on anything unreadable.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "weights file not found")
    text = path.read_text(encoding="utf-8-sig", errors="replace")
    if path.suffix.lower() == ".json" or text.lstrip()[:1] in "[{":
        track = _read_json(path, text, fps)
    else:
        track = _read_csv(path, text, fps)
    if len(track.times) == 0:
        raise InputError(path, "has no frames")
    if not np.all(np.isfinite(track.times)):
        raise InputError(path, "has frames without a valid time")
    track.times = track.times - track.times[0]
    if np.any(np.diff(track.times) < 0):
        raise InputError(path, "frame times go backwards")
    return track


def _read_csv(path: Path, text: str, fps: float | None) -> WeightTrack:
    rows = list(csv.reader(io.StringIO(text)))
    rows = [r for r in rows if any(c.strip() for c in r)]
    if len(rows) < 2:
        raise InputError(path, "a weights CSV needs a header row and at least one frame")
    header = [h.strip() for h in rows[0]]
    low = [h.lower() for h in header]
    time_col = next((i for i, h in enumerate(low) if h in _TIME_COLUMNS), None)
    tc_col = low.index("timecode") if "timecode" in low else None
    frame_col = low.index("frame") if "frame" in low else None
    weight_cols = [i for i, h in enumerate(low) if h not in _META_COLUMNS and h]
    if not weight_cols:
        raise InputError(path, "no weight columns in the header")
    times, values = [], []
    for lineno, row in enumerate(rows[1:], 2):
        row = row + [""] * (len(header) - len(row))
        try:
            if time_col is not None:
                t = float(row[time_col])
            elif tc_col is not None:
                t = _timecode_seconds(row[tc_col], fps or 60.0)
            elif frame_col is not None and row[frame_col].strip():
                t = float(row[frame_col]) / (fps or 30.0)
            else:
                t = (lineno - 2) / (fps or 30.0)
            values.append([float(row[i]) if row[i].strip() else 0.0 for i in weight_cols])
        except ValueError as exc:
            raise InputError(path, f"line {lineno}: not a number ({exc})") from None
        times.append(t)
    return WeightTrack(names=[header[i] for i in weight_cols], times=np.asarray(times, np.float64),
                       values=np.asarray(values, np.float32))


def _read_json(path: Path, text: str, fps: float | None) -> WeightTrack:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(path, f"not valid JSON ({exc})") from None
    default_fps = fps or (data.get("fps") if isinstance(data, dict) else None) or 30.0
    try:
        if isinstance(data, dict) and "names" in data:
            names = [str(n) for n in data["names"]]
            values = np.asarray(data["frames"], np.float32).reshape(-1, len(names))
            times = np.asarray(data.get("times", np.arange(len(values)) / default_fps), np.float64)
            if len(times) != len(values):
                raise ValueError("'times' and 'frames' differ in length")
            return WeightTrack(names=names, times=times, values=values)
        frames = data["frames"] if isinstance(data, dict) else data
        if not isinstance(frames, list):
            raise ValueError("expected a list of frames")
        names: list[str] = []
        seen: dict[str, int] = {}
        rows, times = [], []
        for i, fr in enumerate(frames):
            if not isinstance(fr, dict):
                raise ValueError(f"frame {i} is not an object")
            w = fr.get("weights", None)
            if w is None:
                w = {k: v for k, v in fr.items() if k.lower() not in _META_COLUMNS}
            t = fr.get("time", fr.get("t"))
            times.append(float(t) if t is not None else float(fr.get("frame", i)) / default_fps)
            row = {}
            for k, v in w.items():
                if k not in seen:
                    seen[k] = len(names)
                    names.append(str(k))
                row[seen[k]] = float(v)
            rows.append(row)
        values = np.zeros((len(rows), len(names)), np.float32)
        for r, row in enumerate(rows):
            for j, v in row.items():
                values[r, j] = v
        return WeightTrack(names=names, times=np.asarray(times, np.float64), values=values)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(path, f"unrecognised weights JSON ({exc}); see `scanrig puppet --help`") from None
