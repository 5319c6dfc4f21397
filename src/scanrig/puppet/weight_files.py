"""Expression weights from files: per-frame CSV or JSON tracks (:func:`read_weights`).

One of the weights sources of ``scanrig puppet`` (:mod:`scanrig.puppet.weights`
has the overview): an export of a phone face-tracking app such as Live Link
Face's CSV, or scanrig's own recording.  Read strictly: a short or over-long
row, a cell that is not a finite number, a bad or backwards timecode is an
:class:`~scanrig.core.InputError` naming the file and the line, never a row
of zeros.  The file's weights keep their source names;
:class:`scanrig.puppet.NameMap` maps them to a rig.  ``_META_COLUMNS`` (the
names of a frame that are not weights) is shared with the live messages of
:mod:`scanrig.puppet.livelink`.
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
_FLOAT32_MAX = float(np.finfo(np.float32).max)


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


def _timecode_seconds(text: str, fps: float, fields: int | None = None) -> float:
    """``HH:MM:SS:FF[.fff]`` (Live Link Face: frame ``FF`` and its sub-frame ``.fff``) or
    ``HH:MM:SS.sss`` to seconds.

    Raises
    ------
    ValueError
        Saying what is wrong: not such a timecode, minutes or seconds over 59, or a frame
        number not below ``fps`` (the file's frame rate is not ``fps``: give ``--fps``), or
        not ``fields`` fields (the form of the file's first timecode).
    """
    parts = text.strip().split(":")
    if len(parts) not in (3, 4) or not all(p.strip() for p in parts):
        raise ValueError(f"timecode {text.strip()!r} is not HH:MM:SS:FF or HH:MM:SS.sss")
    if fields is not None and len(parts) != fields:
        raise ValueError(f"timecode {text.strip()!r} is not in the form of the first frame's "
                         f"({'HH:MM:SS:FF' if fields == 4 else 'HH:MM:SS.sss'}): not HH:MM:SS:FF")
    try:
        h, m = int(parts[0]), int(parts[1])
        s = int(parts[2]) if len(parts) == 4 else float(parts[2])
        f = float(parts[3]) if len(parts) == 4 else 0.0
    except ValueError:
        raise ValueError(f"timecode {text.strip()!r} is not HH:MM:SS:FF or HH:MM:SS.sss") from None
    if not (0 <= h and 0 <= m < 60 and 0 <= s < 60 and 0 <= f and np.isfinite(f) and np.isfinite(s)):
        raise ValueError(f"timecode {text.strip()!r} has a field out of range")
    if f >= fps:  # FF counts the frames of the second, 0 .. fps-1 (plus a sub-frame fraction)
        raise ValueError(f"timecode {text.strip()!r}: frame {f:g} does not fit {fps:g} frames/s "
                         "(give the file's frame rate with --fps)")
    return h * 3600 + m * 60 + s + f / fps


def _number(text: str, what: str) -> float:
    """``text`` as a finite float, else a ValueError naming ``what``."""
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"{what}: {text.strip()!r} is not a number" if text.strip() else f"{what}: empty") from None
    if not np.isfinite(v) or abs(v) > _FLOAT32_MAX:
        raise ValueError(f"{what}: {text.strip()!r} is not a finite number (as float32)")
    return v


def read_weights(path: str | Path, *, fps: float | None = None) -> WeightTrack:
    """Read per-frame weights from a CSV or JSON file, strictly.

    CSV: a header row naming the columns, one row per frame.  A ``time`` column
    (seconds) or a ``Timecode`` column (``HH:MM:SS:FF.fff``, Live Link Face)
    gives the times, else ``frame / fps``; ``frame`` and ``BlendShapeCount`` are
    ignored, every other column is a weight.  Blank lines are skipped; every
    other row must have exactly the header's number of cells.

    JSON: ``{"names": [...], "frames": [[...], ...], "times": [...], "fps": 30}``,
    ``{"fps": 30, "frames": [{"time": t, "weights": {...}}, ...]}``, or a list of
    ``{name: value}`` objects (optionally with ``time``).  A name missing from
    one frame of the object forms is 0 in that frame.

    Times are seconds from the first frame and must not decrease (a timecode
    that passes midnight, ``23:59:59:59`` then ``00:00:00:00``, goes on counting).

    Parameters
    ----------
    fps : float, optional
        Frame rate for files without times and for timecodes' frame numbers
        (default 30, or 60 for timecodes).

    Raises
    ------
    InputError
        Naming the file, and for a bad frame its line (CSV, 1-based) or its index in
        ``frames`` (JSON, 0-based): a short or over-long row, a cell that is not a
        finite number, a bad timecode, a time before the previous frame's, no frames.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "weights file not found")
    if fps is not None and not (np.isfinite(fps) and fps > 0):
        raise InputError(path, f"frame rate {fps} must be a positive number")
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(path, f"not a UTF-8 text file (byte {exc.start})") from None
    except OSError as exc:
        raise InputError(path, f"cannot be read ({exc.strerror or exc})") from None
    if path.suffix.lower() == ".json" or text.lstrip()[:1] in "[{":
        track, where, timecoded = _read_json(path, text, fps)
    else:
        track, where, timecoded = _read_csv(path, text, fps)
    if len(track.times) == 0:
        raise InputError(path, "has no frames")
    times = track.times.copy()
    for i in range(1, len(times)):
        if times[i] < times[i - 1] - 12 * 3600 and timecoded:  # the timecode passed midnight
            times[i:] += 24 * 3600
        if times[i] < times[i - 1]:
            raise InputError(path, f"{where(i)}: time {track.times[i]:.6g} s is before the previous "
                             f"frame's ({track.times[i - 1]:.6g} s); frame times must not go backwards")
    track.times = times - times[0]
    return track


def _read_csv(path: Path, text: str, fps: float | None):
    """The CSV form of :func:`read_weights`: (track, ``where(i)`` naming frame i's line, timecoded)."""
    reader = csv.reader(io.StringIO(text))
    rows, lines = [], []
    try:
        for row in reader:
            if any(c.strip() for c in row):
                rows.append(row)
                lines.append(reader.line_num)
    except csv.Error as exc:
        raise InputError(path, f"line {reader.line_num}: not a readable CSV row ({exc})") from None
    if len(rows) < 2:
        raise InputError(path, "a weights CSV needs a header row and at least one frame")
    header = [h.strip() for h in rows[0]]
    low = [h.lower() for h in header]
    if "" in header:
        raise InputError(path, f"line {lines[0]}: header column {header.index('') + 1} has no name")
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise InputError(path, f"line {lines[0]}: header names column(s) {', '.join(dup)} twice")
    time_col = next((i for i, h in enumerate(low) if h in _TIME_COLUMNS), None)
    tc_col = low.index("timecode") if "timecode" in low else None
    frame_col = low.index("frame") if "frame" in low else None
    weight_cols = [i for i, h in enumerate(low) if h not in _META_COLUMNS]
    if not weight_cols:
        raise InputError(path, f"line {lines[0]}: no weight columns in the header")
    tc_fields = None
    if tc_col is not None and len(rows[1]) > tc_col:
        tc_fields = len(rows[1][tc_col].strip().split(":"))  # the first frame's form, for every frame
    times = np.empty(len(rows) - 1, np.float64)
    values = np.empty((len(rows) - 1, len(weight_cols)), np.float32)
    for r, (row, lineno) in enumerate(zip(rows[1:], lines[1:])):
        if len(row) != len(header):
            raise InputError(path, f"line {lineno}: {len(row)} cells for the header's {len(header)} columns "
                             f"({'a short row: cut off?' if len(row) < len(header) else 'an over-long row'})")
        try:
            if time_col is not None:
                times[r] = _number(row[time_col], f"column {header[time_col]}")
            elif tc_col is not None:
                times[r] = _timecode_seconds(row[tc_col], fps or 60.0, tc_fields)
            elif frame_col is not None:
                times[r] = _number(row[frame_col], f"column {header[frame_col]}") / (fps or 30.0)
            else:
                times[r] = r / (fps or 30.0)
            values[r] = [_number(row[i], f"column {header[i]}") for i in weight_cols]
        except (ValueError, OverflowError) as exc:
            raise InputError(path, f"line {lineno}: {exc}") from None
    track = WeightTrack(names=[header[i] for i in weight_cols], times=times, values=values)
    return track, (lambda i: f"line {lines[i + 1]}"), tc_col is not None and time_col is None


def _json_number(value, what: str) -> float:
    """A JSON value as a finite float (not a bool, a string or null), else a ValueError naming ``what``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{what}: {json.dumps(value)[:40]} is not a number")
    v = float(value)
    if not np.isfinite(v) or abs(v) > _FLOAT32_MAX:
        raise ValueError(f"{what}: {value!r} is not a finite float32")
    return v


def _read_json(path: Path, text: str, fps: float | None):
    """The JSON form of :func:`read_weights`: (track, ``where(i)`` naming frame i, False)."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(path, f"not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except RecursionError:
        raise InputError(path, "not a weights JSON: nested too deeply") from None
    try:
        default_fps = fps or (_json_number(data["fps"], "fps") if isinstance(data, dict) and "fps" in data
                              else 30.0)
        if default_fps <= 0:
            raise ValueError(f"fps: {default_fps} must be positive")
        if isinstance(data, dict) and "names" in data:
            names = data["names"]
            frames = data.get("frames")
            if not isinstance(names, list) or not all(isinstance(n, str) and n for n in names) or not names:
                raise ValueError("'names' must be a list of non-empty strings")
            if len(set(names)) != len(names):
                raise ValueError("'names' lists a name twice")
            if not isinstance(frames, list):
                raise ValueError("'frames' must be a list of value lists")
            values = np.empty((len(frames), len(names)), np.float32)
            for i, fr in enumerate(frames):
                if not isinstance(fr, list) or len(fr) != len(names):
                    raise ValueError(f"frames[{i}]: expected a list of {len(names)} values (one per name)")
                values[i] = [_json_number(v, f"frames[{i}]") for v in fr]
            if "times" in data:
                if not isinstance(data["times"], list) or len(data["times"]) != len(frames):
                    raise ValueError("'times' must be a list as long as 'frames'")
                times = np.array([_json_number(t, f"times[{i}]") for i, t in enumerate(data["times"])], np.float64)
            else:
                times = np.arange(len(frames), dtype=np.float64) / default_fps
            return WeightTrack(names=list(names), times=times, values=values), (lambda i: f"frames[{i}]"), False
        frames = data["frames"] if isinstance(data, dict) and "frames" in data else data
        if not isinstance(frames, list):
            raise ValueError("expected a list of frames, or an object with 'frames'")
        names: list[str] = []
        seen: dict[str, int] = {}
        rows, times = [], []
        for i, fr in enumerate(frames):
            if not isinstance(fr, dict):
                raise ValueError(f"frames[{i}] is not an object")
            w = fr.get("weights", None)
            if w is None:
                w = {k: v for k, v in fr.items() if k.lower() not in _META_COLUMNS}
            elif not isinstance(w, dict):
                raise ValueError(f"frames[{i}]: 'weights' is not an object")
            t = fr.get("time", fr.get("t"))
            if t is not None:
                times.append(_json_number(t, f"frames[{i}].time"))
            elif "frame" in fr:
                times.append(_json_number(fr["frame"], f"frames[{i}].frame") / default_fps)
            else:
                times.append(i / default_fps)
            row = {}
            for k, v in w.items():
                if not k.strip():
                    raise ValueError(f"frames[{i}]: a weight without a name")
                if k not in seen:
                    seen[k] = len(names)
                    names.append(k)
                row[seen[k]] = _json_number(v, f"frames[{i}].{k}")
            rows.append(row)
        if frames and not names:
            raise ValueError("no weights in any frame")
        values = np.zeros((len(rows), len(names)), np.float32)
        for r, row in enumerate(rows):
            for j, v in row.items():
                values[r, j] = v
        return (WeightTrack(names=names, times=np.asarray(times, np.float64), values=values),
                (lambda i: f"frames[{i}]"), False)
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        raise InputError(path, f"unrecognised weights JSON ({exc}); see `scanrig puppet --help`") from None
