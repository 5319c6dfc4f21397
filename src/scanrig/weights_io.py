"""Expression weights in and out: files, live streams, name mapping, recordings.

Sources
-------
* :func:`read_weights`: a CSV or JSON of per-frame weights (an export of a phone
  face-tracking app such as Live Link Face's CSV, or scanrig's own recording).
* :class:`LiveListener`: a live stream on a local port, UDP and WebSocket on the
  same port number: Live Link Face packets (binary, see
  :func:`parse_live_link`) or JSON messages (:func:`parse_json_message`).

Mapping
-------
:class:`NameMap` maps source names to the rig's expressions: by name, with
ARKit's spellings unified (:func:`scanrig.rig.canonical_name`), an unsplit
source name driving both halves of a split rig expression (``mouthSmile`` ->
``mouthSmile_L`` and ``mouthSmile_R``) and the two sides of a source driving an
unsplit rig expression (their mean).  A mapping file overrides that (JSON
``{"source": "target"}``, ``{"source": ["t1", "t2"]}``,
``{"source": {"target": scale}}`` or ``{"source": null}`` to ignore it; or a CSV
``source,target[,scale]``).  A rig expression fed by several sources gets the
mean of ``scale * value``; results are clamped to [0, 1].

Recordings
----------
:class:`Recorder` collects (time, weights) per input frame and writes
``OUT.csv`` (``frame,time,<one column per rig expression>``) and ``OUT.glb``
(the rig with a ``weights`` animation, see :func:`add_weights_animation`).
"""

from __future__ import annotations

import csv
import io
import json
import queue
import re
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .rig import canonical_name

#: The 61 values of a Live Link Face packet, in its order (52 ARKit shapes, then head and eyes).
LIVE_LINK_NAMES = (
    "EyeBlinkLeft", "EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft", "EyeLookUpLeft", "EyeSquintLeft",
    "EyeWideLeft", "EyeBlinkRight", "EyeLookDownRight", "EyeLookInRight", "EyeLookOutRight", "EyeLookUpRight",
    "EyeSquintRight", "EyeWideRight", "JawForward", "JawLeft", "JawRight", "JawOpen", "MouthClose",
    "MouthFunnel", "MouthPucker", "MouthLeft", "MouthRight", "MouthSmileLeft", "MouthSmileRight",
    "MouthFrownLeft", "MouthFrownRight", "MouthDimpleLeft", "MouthDimpleRight", "MouthStretchLeft",
    "MouthStretchRight", "MouthRollLower", "MouthRollUpper", "MouthShrugLower", "MouthShrugUpper",
    "MouthPressLeft", "MouthPressRight", "MouthLowerDownLeft", "MouthLowerDownRight", "MouthUpperUpLeft",
    "MouthUpperUpRight", "BrowDownLeft", "BrowDownRight", "BrowInnerUp", "BrowOuterUpLeft", "BrowOuterUpRight",
    "CheekPuff", "CheekSquintLeft", "CheekSquintRight", "NoseSneerLeft", "NoseSneerRight", "TongueOut",
    "HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll", "RightEyeYaw",
    "RightEyePitch", "RightEyeRoll",
)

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


# --------------------------------------------------------------------------------------
# Name mapping
# --------------------------------------------------------------------------------------

def load_mapping(path: str | Path) -> dict[str, dict[str, float] | None]:
    """Read a mapping file (JSON or CSV, see the module docstring) as ``{source: {target: scale} | None}``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "mapping file not found")
    text = path.read_text(encoding="utf-8-sig")
    out: dict[str, dict[str, float] | None] = {}
    if path.suffix.lower() == ".json" or text.lstrip()[:1] == "{":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(path, f"not valid JSON ({exc})") from None
        if not isinstance(data, dict):
            raise InputError(path, 'a mapping must be an object: {"sourceName": "rigExpression", ...}')
        for src, tgt in data.items():
            if tgt is None:
                out[src] = None
            elif isinstance(tgt, str):
                out[src] = {tgt: 1.0}
            elif isinstance(tgt, list) and all(isinstance(t, str) for t in tgt):
                out[src] = {t: 1.0 for t in tgt}
            elif isinstance(tgt, dict) and all(isinstance(v, (int, float)) for v in tgt.values()):
                out[src] = {str(t): float(v) for t, v in tgt.items()}
            else:
                raise InputError(path, f"mapping for {src!r}: expected a name, a list of names, "
                                 "{name: scale} or null")
        return out
    for lineno, row in enumerate(csv.reader(io.StringIO(text)), 1):
        if not row or not row[0].strip() or row[0].strip().lower() == "source":
            continue
        try:
            src, tgt = row[0].strip(), row[1].strip()
            scale = float(row[2]) if len(row) > 2 and row[2].strip() else 1.0
        except (IndexError, ValueError):
            raise InputError(path, f"line {lineno}: expected source,target[,scale]") from None
        if tgt:
            out.setdefault(src, {})[tgt] = scale
        else:
            out[src] = None
    return out


class NameMap:
    """Maps source weight names onto a rig's expressions (see the module docstring).

    Attributes
    ----------
    matrix : (K, S) float32
        ``rig_weights = clip(matrix @ source_values, 0, 1)``.
    unused : list of str
        Source names that drive nothing.
    unfed : list of str
        Rig expressions no source drives.
    """

    def __init__(self, source_names: list[str], rig_names: list[str], mapping: dict | None = None):
        self.source_names = list(source_names)
        self.rig_names = list(rig_names)
        exact = {n: k for k, n in enumerate(rig_names)}
        canon: dict[str, int | None] = {}
        for k, n in enumerate(rig_names):
            c = canonical_name(n)
            canon[c] = None if c in canon else k

        def find(name: str) -> int | None:
            return exact[name] if name in exact else canon.get(canonical_name(name))

        m = np.zeros((len(rig_names), len(source_names)), np.float64)
        mapping = mapping or {}
        bad = []
        for j, src in enumerate(source_names):
            if src in mapping:
                targets = mapping[src] or {}
                for tgt, scale in targets.items():
                    k = find(tgt)
                    if k is None:
                        bad.append(tgt)
                    else:
                        m[k, j] += scale
                continue
            k = find(src)
            if k is not None:
                m[k, j] += 1.0
                continue
            c = canonical_name(src)
            halves = [canon.get(c + "left"), canon.get(c + "right")]
            if all(h is not None for h in halves):  # unsplit source, split rig
                for h in halves:
                    m[h, j] += 1.0
                continue
            base = re.sub(r"(left|right)$", "", c)
            if base != c and canon.get(base) is not None:  # sided source, unsplit rig: mean of the sides
                m[canon[base], j] += 1.0
        if bad:
            raise InputError(None, f"mapping names rig expressions that do not exist: {', '.join(sorted(set(bad)))} "
                             f"(the rig has: {', '.join(rig_names)})")
        counts = (m != 0).sum(axis=1, keepdims=True)
        self.matrix = (m / np.maximum(counts, 1)).astype(np.float32)
        self.unused = [s for j, s in enumerate(source_names) if not (m[:, j] != 0).any()]
        self.unfed = [n for k, n in enumerate(rig_names) if counts[k, 0] == 0]

    def apply(self, values: np.ndarray) -> np.ndarray:
        """(S,) or (N, S) source values to (K,) or (N, K) rig weights in [0, 1]."""
        v = np.nan_to_num(np.asarray(values, np.float32), nan=0.0)
        out = v @ self.matrix.T
        return np.clip(out, 0.0, 1.0).astype(np.float32)

    def apply_dict(self, weights: dict[str, float]) -> np.ndarray:
        index = {n: j for j, n in enumerate(self.source_names)}
        v = np.zeros(len(self.source_names), np.float32)
        for n, x in weights.items():
            if n in index:
                v[index[n]] = float(x)
        return self.apply(v)


def map_dict(weights: dict[str, float], rig_names: list[str], mapping: dict | None = None,
             cache: dict | None = None) -> np.ndarray:
    """Rig weights (K,) for one ``{name: value}`` message (the NameMap is cached per name set)."""
    key = tuple(weights)
    nm = cache.get(key) if cache is not None else None
    if nm is None:
        nm = NameMap(list(weights), rig_names, mapping)
        if cache is not None:
            cache[key] = nm
    return nm.apply(np.array(list(weights.values()), np.float32))


# --------------------------------------------------------------------------------------
# Live streams
# --------------------------------------------------------------------------------------

def parse_live_link(packet: bytes) -> tuple[str, float | None, dict[str, float]] | None:
    """Decode a Live Link Face UDP packet.

    Layout (big-endian): version (u8), device id (i32 length + UTF-8), subject
    name (i32 length + UTF-8), frame time (i32 frame, f32 sub-frame, i32 rate
    numerator, i32 denominator), value count (u8), then that many f32 (the
    :data:`LIVE_LINK_NAMES`).

    Returns
    -------
    (subject, seconds or None, {name: value}) or None
        None if ``packet`` is not such a packet (or carries no face).
    """
    try:
        off = 1
        (n,) = struct.unpack_from(">i", packet, off)
        if not 0 <= n <= 256:
            return None
        off += 4 + n
        (n,) = struct.unpack_from(">i", packet, off)
        if not 0 <= n <= 256:
            return None
        subject = packet[off + 4: off + 4 + n].decode("utf-8", "replace")
        off += 4 + n
        frame, sub, num, den = struct.unpack_from(">ifii", packet, off)
        off += 16
        count = packet[off]
        off += 1
        if count == 0 or len(packet) != off + 4 * count or count > len(LIVE_LINK_NAMES):
            return None
        vals = struct.unpack_from(f">{count}f", packet, off)
    except (struct.error, IndexError):
        return None
    seconds = (frame + sub) * den / num if num > 0 and den > 0 else None
    return subject, seconds, dict(zip(LIVE_LINK_NAMES[:count], vals))


def live_link_packet(values: dict[str, float], *, subject: str = "scanrig", device: str = "scanrig-test",
                     frame: int = 0, fps: int = 60) -> bytes:
    """Encode a Live Link Face packet (for tests and for forwarding)."""
    vals = [float(values.get(n, 0.0)) for n in LIVE_LINK_NAMES]
    d, s = device.encode(), subject.encode()
    return (bytes([6]) + struct.pack(">i", len(d)) + d + struct.pack(">i", len(s)) + s
            + struct.pack(">ifii", frame, 0.0, fps, 1) + bytes([len(vals)]) + struct.pack(f">{len(vals)}f", *vals))


def parse_json_message(data: bytes | str) -> dict | None:
    """A JSON weights message as ``{"weights": {name: v}}`` or ``{"values": [...], "names": [...]}``.

    Accepted: ``{"type": "weights", "weights": {...}}``, ``{"weights": {...}}``,
    ``{"values": [...]}`` (rig order, or with ``"names"``), or a bare ``{name: v}``.
    Returns None for anything else.
    """
    try:
        msg = json.loads(data)
    except (ValueError, UnicodeDecodeError):
        return None
    if not isinstance(msg, dict):
        return None
    out: dict = {}
    if isinstance(msg.get("weights"), dict):
        out["weights"] = {str(k): float(v) for k, v in msg["weights"].items() if isinstance(v, (int, float))}
    elif isinstance(msg.get("values"), list):
        out["values"] = [float(v) for v in msg["values"]]
        if isinstance(msg.get("names"), list):
            out["weights"] = dict(zip(map(str, msg["names"]), out.pop("values")))
    elif msg and all(isinstance(v, (int, float)) for v in msg.values()):
        out["weights"] = {str(k): float(v) for k, v in msg.items() if str(k).lower() not in _META_COLUMNS}
    else:
        return None
    if isinstance(msg.get("time"), (int, float)):
        out["time"] = float(msg["time"])
    return out


@dataclass
class LiveFrame:
    """One received frame: wall-clock arrival time, and weights by name or in rig order."""

    arrival: float
    weights: dict | None = None
    values: list | None = None
    source: str = ""


class LiveListener:
    """Receives weights on a local port: UDP datagrams and WebSocket messages.

    Both listen on ``(host, port)`` (UDP and TCP are separate port spaces).
    Frames are queued in arrival order; :meth:`get` takes the next one.

    Parameters
    ----------
    port : int
        Port (0: any free port; see :attr:`udp_port` and :attr:`ws_port`).
    host : str
        Address to bind (default loopback; use 0.0.0.0 to receive from a phone
        on the local network).
    """

    def __init__(self, port: int, *, host: str = "127.0.0.1"):
        from http.server import ThreadingHTTPServer

        self.host = host
        self.frames: queue.Queue[LiveFrame] = queue.Queue(maxsize=10000)
        self.dropped = 0
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind((host, port))
        self.udp.settimeout(0.2)
        self.udp_port = self.udp.getsockname()[1]
        try:
            self.http = ThreadingHTTPServer((host, port or self.udp_port), _ws_handler(self))
        except OSError:
            self.http = ThreadingHTTPServer((host, 0), _ws_handler(self))
        self.http.daemon_threads = True
        self.ws_port = self.http.server_address[1]
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._udp_loop, daemon=True, name="scanrig-udp"),
                         threading.Thread(target=self.http.serve_forever, daemon=True, name="scanrig-ws-in")]
        for t in self._threads:
            t.start()

    def _put(self, frame: LiveFrame) -> None:
        try:
            self.frames.put_nowait(frame)
        except queue.Full:
            self.dropped += 1

    def _udp_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data, _ = self.udp.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                break
            self.feed(data, source="udp")

    def feed(self, data: bytes | str, *, source: str = "") -> bool:
        """Queue one message (UDP payload or WebSocket message); False if it was not understood."""
        now = time.perf_counter()
        if isinstance(data, bytes) and data[:1] not in (b"{", b"[", b" ", b"\n"):
            ll = parse_live_link(data)
            if ll is None:
                return False
            self._put(LiveFrame(arrival=now, weights=ll[2], source=source or "live-link"))
            return True
        msg = parse_json_message(data)
        if msg is None:
            return False
        self._put(LiveFrame(arrival=now, weights=msg.get("weights"), values=msg.get("values"), source=source))
        return True

    def get(self, timeout: float | None = None) -> LiveFrame | None:
        try:
            return self.frames.get(timeout=timeout)
        except queue.Empty:
            return None

    def close(self) -> None:
        self._stop.set()
        self.http.shutdown()
        self.http.server_close()
        self.udp.close()
        for t in self._threads:
            t.join(timeout=2)


def _ws_handler(listener: LiveListener):
    from http.server import BaseHTTPRequestHandler

    from .viewer import websocket

    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, *args):
            pass

        def do_GET(self):  # noqa: N802
            key = self.headers.get("Sec-WebSocket-Key")
            if self.headers.get("Upgrade", "").lower() != "websocket" or not key:
                body = b"scanrig puppet: send weights as WebSocket JSON messages or UDP datagrams\n"
                self.send_response(426)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)
                return
            self.send_response(101)
            self.send_header("Upgrade", "websocket")
            self.send_header("Connection", "Upgrade")
            self.send_header("Sec-WebSocket-Accept", websocket.accept_key(key))
            self.end_headers()
            self.wfile.flush()
            self.close_connection = True
            ws = websocket.WebSocket(self.connection, client=False, reader=self.rfile)
            try:
                while True:
                    msg = ws.receive()
                    listener.feed(msg, source="websocket")
            except (websocket.ConnectionClosed, OSError):
                pass
            finally:
                ws.close()

    return Handler


# --------------------------------------------------------------------------------------
# Recording
# --------------------------------------------------------------------------------------

@dataclass
class Recorder:
    """Collects one (time, weights) row per input frame."""

    names: list[str]
    times: list[float] = field(default_factory=list)
    rows: list[np.ndarray] = field(default_factory=list)

    def add(self, t: float, weights: np.ndarray) -> None:
        self.times.append(float(t))
        self.rows.append(np.clip(np.asarray(weights, np.float32).reshape(len(self.names)), 0.0, 1.0))

    @property
    def values(self) -> np.ndarray:
        return np.stack(self.rows) if self.rows else np.zeros((0, len(self.names)), np.float32)

    def write_csv(self, path: str | Path) -> None:
        from .fileio import write_text

        lines = [",".join(["frame", "time", *self.names])]
        for i, (t, row) in enumerate(zip(self.times, self.rows)):
            lines.append(",".join([str(i), f"{t:.6f}", *(f"{v:.5f}" for v in row)]))
        write_text(path, "\n".join(lines) + "\n")

    def write(self, out: str | Path, rig_glb: bytes) -> tuple[Path, Path]:
        """Write ``OUT.csv`` and ``OUT.glb`` (``out`` with or without a suffix)."""
        from .fileio import write_bytes

        out = Path(out)
        if out.suffix.lower() in (".glb", ".csv"):
            out = out.with_suffix("")
        csv_path, glb_path = Path(f"{out}.csv"), Path(f"{out}.glb")
        self.write_csv(csv_path)
        write_bytes(glb_path, add_weights_animation(rig_glb, self.times, self.values, names=self.names))
        return glb_path, csv_path


def add_weights_animation(glb: bytes, times, weights, *, names: list[str] | None = None,
                          name: str = "puppet") -> bytes:
    """A copy of a GLB with a morph-weights animation on its morph-target mesh's node.

    Parameters
    ----------
    glb : bytes
        The rig's GLB (one mesh with morph targets; ``mesh.extras.targetNames``).
    times : (N,) seconds
        Made strictly increasing if needed (glTF requires it).
    weights : (N, K)
        Per-frame weights; columns in ``names`` order (default: the GLB's target order).
    names : list of str, optional
        Column names, matched to ``targetNames``.

    Raises
    ------
    ValueError
        If the GLB has no morph-target mesh, or names do not match its targets.
    """
    from pygltflib import (
        GLTF2,
        Accessor,
        Animation,
        AnimationChannel,
        AnimationChannelTarget,
        AnimationSampler,
        BufferView,
    )

    g = GLTF2.load_from_bytes(glb)
    node_idx = mesh_idx = None
    for i, node in enumerate(g.nodes):
        if node.mesh is not None and g.meshes[node.mesh].primitives[0].targets:
            node_idx, mesh_idx = i, node.mesh
            break
    if node_idx is None:
        raise ValueError("the GLB has no mesh with morph targets to animate")
    k = len(g.meshes[mesh_idx].primitives[0].targets)
    w = np.asarray(weights, np.float32).reshape(len(times), -1)
    if names is not None:
        target_names = list((g.meshes[mesh_idx].extras or {}).get("targetNames") or [])
        if len(target_names) != k:
            raise ValueError("the GLB's mesh.extras.targetNames does not name every morph target")
        col = {n: j for j, n in enumerate(names)}
        missing = [n for n in target_names if n not in col]
        if missing:
            raise ValueError(f"no weights for morph target(s) {', '.join(missing)}")
        w = w[:, [col[n] for n in target_names]]
    if w.shape[1] != k:
        raise ValueError(f"{w.shape[1]} weight columns for {k} morph targets")
    t = np.asarray(times, np.float64).reshape(-1)
    if len(t) == 0:
        raise ValueError("no frames to animate")
    t = t - t[0]
    for i in range(1, len(t)):  # strictly increasing
        if t[i] <= t[i - 1]:
            t[i] = t[i - 1] + 1e-4
    t32 = t.astype(np.float32)
    for i in range(1, len(t32)):
        if t32[i] <= t32[i - 1]:
            t32[i] = np.nextafter(t32[i - 1], np.float32(np.inf))
    blob = bytearray(g.binary_blob() or b"")
    blob += b"\0" * (-len(blob) % 4)

    def view(data: bytes) -> int:
        g.bufferViews.append(BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data)))
        blob.extend(data)
        blob.extend(b"\0" * (-len(blob) % 4))
        return len(g.bufferViews) - 1

    a_in = len(g.accessors)
    g.accessors.append(Accessor(bufferView=view(t32.tobytes()), componentType=5126, count=len(t32), type="SCALAR",
                                min=[float(t32[0])], max=[float(t32[-1])], name=f"{name}_time"))
    a_out = len(g.accessors)
    g.accessors.append(Accessor(bufferView=view(np.clip(w, 0, 1).astype("<f4").tobytes()), componentType=5126,
                                count=int(w.size), type="SCALAR", name=f"{name}_weights"))
    g.animations.append(Animation(
        name=name,
        samplers=[AnimationSampler(input=a_in, output=a_out, interpolation="LINEAR")],
        channels=[AnimationChannel(sampler=0, target=AnimationChannelTarget(node=node_idx, path="weights"))]))
    g.buffers[0].byteLength = len(blob)
    g.set_binary_blob(bytes(blob))
    return b"".join(g.save_to_bytes())
