"""Live expression weights: Live Link Face packets and JSON messages over UDP and WebSocket.

:class:`LiveListener` receives a live stream on a local port, UDP and WebSocket
on the same port number, and queues one :class:`LiveFrame` per message: Live
Link Face packets (binary, :func:`parse_live_link`; :func:`live_link_packet`
encodes one) or JSON messages (:func:`parse_json_message`).  The ``--listen``
source of ``scanrig puppet``; :mod:`scanrig.puppet.weights` maps the names to a rig.
"""

from __future__ import annotations

import json
import math
import queue
import re
import socket
import struct
import threading
import time
from collections import Counter
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from ..viewer import websocket
from .weight_files import _META_COLUMNS

__all__ = [
    "LIVE_LINK_NAMES",
    "LiveFrame",
    "LIVE_LINK_VERSION",
    "LiveListener",
    "check_live_link",
    "live_link_packet",
    "parse_json_message",
    "parse_live_link",
]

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


#: The packet version Live Link Face sends (``BLEND_SHAPE_PACKET_VER``).
LIVE_LINK_VERSION = 6
#: Longest device id / subject name a packet may carry (bytes; the receiver's 256-character bound).
_MAX_NAME = 256


def check_live_link(packet: bytes) -> tuple[str, float, dict[str, float]] | str:
    """Decode a Live Link Face UDP packet, or say why it is not one.

    The layout, as Unreal Engine's Apple ARKit face support writes and reads it
    (``Engine/Plugins/Runtime/AR/AppleAR/AppleARKitFaceSupport/Source/AppleARKitFaceSupport/
    Private/AppleARKitLiveLinkSource.cpp``: the remote publisher serialises with
    ``FNboSerializeToBuffer``, i.e. network byte order; the receiver checks the version and
    the size bounds ``MIN/MAX_BLEND_SHAPE_PACKET_SIZE``; the value order is
    ``EARFaceBlendShape``, Apple's ``ARFaceAnchor.BlendShapeLocation`` order followed by the
    head and eye angles), all big-endian:

    ===========  ===================================================================
    u8           packet version, :data:`LIVE_LINK_VERSION` (6)
    i32 + bytes  device id (length, then UTF-8), at most 256 bytes
    i32 + bytes  subject name (length, then UTF-8), at most 256 bytes
    i32          frame number (>= 0)
    f32          sub-frame, in [0, 1)
    i32, i32     frame rate numerator and denominator (> 0)
    u8           value count: 61 (``EARFaceBlendShape::MAX``)
    61 x f32     the :data:`LIVE_LINK_NAMES` values: 52 shapes in [0, 1], then head yaw,
                 pitch, roll and each eye's yaw, pitch, roll (radians)
    ===========  ===================================================================

    and nothing after the values.  The same layout is documented from captured packets by
    think-biq/LLV (``readme.md``, "Frame layout").

    Returns
    -------
    (subject, seconds, {name: value}) or str
        ``seconds`` is ``(frame + sub-frame) * denominator / numerator``; a str says why
        ``packet`` is not a valid packet (wrong version, bad length, non-finite value...).
    """
    if len(packet) < 1 + 4 + 4 + 16 + 1:
        return f"too short ({len(packet)} bytes) for a Live Link Face packet"
    if packet[0] != LIVE_LINK_VERSION:
        return f"packet version {packet[0]}, not {LIVE_LINK_VERSION}"
    off = 1
    strings = []
    for what in ("device id", "subject name"):
        if off + 4 > len(packet):
            return f"cut off in the {what}"
        (n,) = struct.unpack_from(">i", packet, off)
        if not 0 <= n <= _MAX_NAME or off + 4 + n > len(packet):
            return f"{what} length {n} out of range"
        strings.append(packet[off + 4:off + 4 + n].decode("utf-8", "replace"))
        off += 4 + n
    if off + 17 > len(packet):
        return "cut off in the frame time"
    frame, sub, num, den = struct.unpack_from(">ifii", packet, off)
    off += 16
    if frame < 0 or not 0.0 <= sub < 1.0 or num <= 0 or den <= 0:
        return f"bad frame time (frame {frame}, sub-frame {sub}, rate {num}/{den})"
    count = packet[off]
    off += 1
    if count != len(LIVE_LINK_NAMES):
        return f"{count} values, not {len(LIVE_LINK_NAMES)}"
    if len(packet) != off + 4 * count:
        return f"{len(packet)} bytes, not the {off + 4 * count} of its header"
    vals = struct.unpack_from(f">{count}f", packet, off)
    if not all(math.isfinite(v) for v in vals):
        return "a value is not a finite number"
    return strings[1], (frame + sub) * den / num, dict(zip(LIVE_LINK_NAMES, vals))


def parse_live_link(packet: bytes) -> tuple[str, float, dict[str, float]] | None:
    """Decode a Live Link Face UDP packet (layout: :func:`check_live_link`).

    Returns
    -------
    (subject, seconds, {name: value}) or None
        None if ``packet`` is not a valid packet.
    """
    got = check_live_link(packet)
    return None if isinstance(got, str) else got


def live_link_packet(values: dict[str, float], *, subject: str = "scanrig", device: str = "scanrig-test",
                     frame: int = 0, fps: int = 60) -> bytes:
    """Encode a Live Link Face packet (for tests and for forwarding)."""
    vals = [float(values.get(n, 0.0)) for n in LIVE_LINK_NAMES]
    d, s = device.encode(), subject.encode()
    return (bytes([LIVE_LINK_VERSION]) + struct.pack(">i", len(d)) + d + struct.pack(">i", len(s)) + s
            + struct.pack(">ifii", frame, 0.0, fps, 1) + bytes([len(vals)]) + struct.pack(f">{len(vals)}f", *vals))


def parse_json_message(data: bytes | str) -> dict | None:
    """A JSON weights message as ``{"weights": {name: v}}`` or ``{"values": [...], "names": [...]}``.

    Accepted: ``{"type": "weights", "weights": {...}}``, ``{"weights": {...}}``,
    ``{"values": [...]}`` (rig order, or with ``"names"``), or a bare ``{name: v}``.
    Returns None for anything else.
    """
    try:
        msg = json.loads(data)
    except (ValueError, UnicodeDecodeError, RecursionError):
        return None
    if not isinstance(msg, dict):
        return None
    try:
        return _json_weights(msg)
    except (TypeError, ValueError, OverflowError):
        return None


def _finite(v) -> float:
    """A JSON number as a finite float; ValueError for anything else (bools, strings, NaN)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise ValueError(f"{v!r} is not a finite number")
    return float(v)


def _json_weights(msg: dict) -> dict | None:
    """The weights of a decoded JSON message (see :func:`parse_json_message`)."""
    out: dict = {}
    if isinstance(msg.get("weights"), dict):
        out["weights"] = {str(k): _finite(v) for k, v in msg["weights"].items() if isinstance(v, (int, float))}
    elif isinstance(msg.get("values"), list):
        out["values"] = [_finite(v) for v in msg["values"]]
        if isinstance(msg.get("names"), list):
            out["weights"] = dict(zip(map(str, msg["names"]), out.pop("values")))
    elif msg and all(isinstance(v, (int, float)) for v in msg.values()):
        out["weights"] = {str(k): _finite(v) for k, v in msg.items() if str(k).lower() not in _META_COLUMNS}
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

        self.host = host
        self.frames: queue.Queue[LiveFrame] = queue.Queue(maxsize=10000)
        self.dropped = 0
        #: Messages not understood, by reason (bad Live Link packets, JSON that is not weights;
        #: numbers in a reason are ``N``, so garbage cannot grow it without bound).
        self.rejected: Counter[str] = Counter()
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:  # room for a few seconds of 1,000 packets/s while the process is busy (capped by the kernel)
            self.udp.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        except OSError:
            pass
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
            ll = check_live_link(data)
            if isinstance(ll, str):
                self.rejected["Live Link packet: " + re.sub(r"-?\d+(?:\.\d*)?(?:e-?\d+)?", "N", ll)] += 1
                return False
            self._put(LiveFrame(arrival=now, weights=ll[2], source=source or "live-link"))
            return True
        msg = parse_json_message(data)
        if msg is None:
            self.rejected["not a weights JSON message"] += 1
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
            ws = websocket.accept_upgrade(self, key)
            try:
                while True:
                    msg = ws.receive()
                    listener.feed(msg, source="websocket")
            except (websocket.ConnectionClosed, OSError):
                pass
            finally:
                ws.close()

    return Handler
