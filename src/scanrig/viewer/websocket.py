"""A minimal WebSocket (RFC 6455) endpoint and client on plain sockets.

Enough for scanrig's needs (small JSON text messages between the local viewer
server, its pages and the puppeteer) without a web framework: the opening
handshake, text/binary messages (fragmented or not), ping/pong and close.
Messages larger than :data:`MAX_MESSAGE` are refused (the connection closes
with status 1009).

Over TLS (``wss://``, the viewer's ``--https``) one connection is read by one
thread while others send on it, which OpenSSL does not allow on one ``SSL``
object at the same time: there the socket is non-blocking, every OpenSSL call
holds the connection's I/O lock, and a reader waits for data (``select``)
without holding it.
"""

from __future__ import annotations

import base64
import hashlib
import os
import select
import socket
import ssl
import struct
import threading
import time
from urllib.parse import urlsplit

from .tls import CERT_NAME, config_dir

GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"
MAX_MESSAGE = 1 << 20

OP_CONT, OP_TEXT, OP_BINARY, OP_CLOSE, OP_PING, OP_PONG = 0x0, 0x1, 0x2, 0x8, 0x9, 0xA
#: Seconds a TLS send may wait for a peer that reads nothing before the connection counts as broken.
SEND_TIMEOUT = 30.0


class ConnectionClosed(Exception):
    """The peer closed the connection (or it broke)."""


def accept_key(key: str) -> str:
    """``Sec-WebSocket-Accept`` for a client's ``Sec-WebSocket-Key``."""
    return base64.b64encode(hashlib.sha1((key.strip() + GUID).encode("ascii")).digest()).decode("ascii")


def accept_upgrade(handler, key: str) -> "WebSocket":
    """Answer a checked upgrade request on an ``http.server`` handler: 101, then a server-side socket.

    ``handler`` is a :class:`http.server.BaseHTTPRequestHandler`; the caller has
    validated the request's headers (and its Origin where that matters).
    """
    handler.send_response(101)
    handler.send_header("Upgrade", "websocket")
    handler.send_header("Connection", "Upgrade")
    handler.send_header("Sec-WebSocket-Accept", accept_key(key))
    handler.end_headers()
    handler.wfile.flush()
    handler.close_connection = True
    return WebSocket(handler.connection, client=False, reader=handler.rfile)


def _buffered(reader) -> bytes:
    """The bytes a buffered reader on a (now non-blocking) socket already holds, without waiting."""
    try:
        return reader.read1(1 << 16) or b""
    except (ssl.SSLWantReadError, BlockingIOError):
        return b""


def _mask(data: bytes, key: bytes) -> bytes:
    if not data:
        return data
    n = len(data)
    repeated = (key * (n // 4 + 1))[:n]
    return (int.from_bytes(data, "little") ^ int.from_bytes(repeated, "little")).to_bytes(n, "little")


class WebSocket:
    """One open WebSocket connection (either side).

    ``send_*`` may be called from any thread; ``receive`` from one thread.

    Parameters
    ----------
    sock : socket.socket
        Connected socket, handshake done.
    client : bool
        True on the client side (client frames are masked).
    reader : file-like, optional
        Buffered reader already holding bytes read past the handshake.
    """

    def __init__(self, sock: socket.socket, *, client: bool, reader=None):
        self.sock = sock
        self.client = client
        self._lock = threading.Lock()  # one frame at a time
        self._io_lock = threading.Lock()  # TLS: one OpenSSL call at a time (see the module docstring)
        self._tls = isinstance(sock, ssl.SSLSocket)
        self.closed = False
        if self._tls:
            sock.setblocking(False)
            self._buffer = bytearray(_buffered(reader) if reader is not None else b"")
            self._reader = None
        else:
            self._reader = reader if reader is not None else sock.makefile("rb")

    def _read(self, n: int) -> bytes:
        if self._tls:
            return self._tls_read(n)
        data = self._reader.read(n) if n else b""
        if data is None or len(data) < n:
            self.closed = True
            raise ConnectionClosed("connection closed by the peer")
        return data

    # -- TLS: non-blocking OpenSSL calls under the I/O lock ------------------------------------
    def _tls_call(self, op, *, deadline: float | None):
        """Run ``op`` (one OpenSSL call on the non-blocking socket) under the I/O lock and return
        its result, waiting outside the lock while OpenSSL wants the socket readable or writable;
        past ``deadline`` (``time.monotonic()``) without success the connection counts as broken."""
        while True:
            with self._io_lock:
                if self.closed:
                    raise ConnectionClosed("connection is closed")
                try:
                    return op()
                except ssl.SSLWantReadError:
                    wait = ([self.sock], [])
                except ssl.SSLWantWriteError:
                    wait = ([], [self.sock])
                except OSError as exc:
                    self.closed = True
                    raise ConnectionClosed(str(exc) or "connection broken") from None
            if deadline is not None and time.monotonic() > deadline:
                self.closed = True
                raise ConnectionClosed("the peer reads nothing")
            try:
                select.select(*wait, [], 1.0)  # wake up now and then to notice close()
            except (OSError, ValueError):  # closed by another thread meanwhile
                self.closed = True
                raise ConnectionClosed("connection is closed") from None

    def _tls_read(self, n: int) -> bytes:
        while len(self._buffer) < n:
            chunk = self._tls_call(lambda: self.sock.recv(1 << 16), deadline=None)
            if not chunk:
                self.closed = True
                raise ConnectionClosed("connection closed by the peer")
            self._buffer += chunk
        data = bytes(self._buffer[:n])
        del self._buffer[:n]
        return data

    def _sendall(self, data: bytes) -> None:
        """Send every byte (the caller holds ``self._lock``, so frames never interleave)."""
        if not self._tls:
            self.sock.sendall(data)
            return
        view = memoryview(data)
        deadline = time.monotonic() + SEND_TIMEOUT
        while view:
            sent = self._tls_call(lambda: self.sock.send(view[: 1 << 16]), deadline=deadline)
            view = view[sent:]

    def _send_frame(self, opcode: int, payload: bytes) -> None:
        head = bytes([0x80 | opcode])
        mask_bit = 0x80 if self.client else 0
        n = len(payload)
        if n < 126:
            head += bytes([mask_bit | n])
        elif n < 65536:
            head += bytes([mask_bit | 126]) + struct.pack(">H", n)
        else:
            head += bytes([mask_bit | 127]) + struct.pack(">Q", n)
        if self.client:
            key = os.urandom(4)
            head += key
            payload = _mask(payload, key)
        with self._lock:
            if self.closed:
                raise ConnectionClosed("connection is closed")
            try:
                self._sendall(head + payload)
            except OSError as exc:
                self.closed = True
                raise ConnectionClosed(str(exc)) from None

    def send_text(self, text: str) -> None:
        self._send_frame(OP_TEXT, text.encode("utf-8"))

    def send_bytes(self, data: bytes) -> None:
        self._send_frame(OP_BINARY, bytes(data))

    def close(self, code: int = 1000) -> None:
        if not self.closed:
            try:
                self._send_frame(OP_CLOSE, struct.pack(">H", code))
            except ConnectionClosed:
                pass
        self.closed = True
        with self._io_lock:  # no OpenSSL call may be running on the socket being closed
            try:
                self.sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            try:
                self.sock.close()
            except OSError:
                pass

    def receive(self) -> str | bytes:
        """The next text (str) or binary (bytes) message; answers pings on the way.

        Raises
        ------
        ConnectionClosed
            When the peer closes or the connection breaks.
        """
        parts: list[bytes] = []
        kind = None
        while True:
            b0, b1 = self._read(2)
            fin, opcode = b0 & 0x80, b0 & 0x0F
            masked, n = b1 & 0x80, b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            if n > MAX_MESSAGE or sum(map(len, parts)) + n > MAX_MESSAGE:
                self.close(1009)
                raise ConnectionClosed("message too large")
            if not self.client and not masked:
                self.close(1002)  # clients must mask (RFC 6455, 5.1)
                raise ConnectionClosed("unmasked client frame")
            key = self._read(4) if masked else b""
            payload = self._read(n)
            if masked:
                payload = _mask(payload, key)
            if opcode == OP_CLOSE:
                self.close()
                raise ConnectionClosed("closed by the peer")
            if opcode == OP_PING:
                self._send_frame(OP_PONG, payload)
                continue
            if opcode == OP_PONG:
                continue
            if opcode in (OP_TEXT, OP_BINARY):
                kind = opcode
                parts = [payload]
            elif opcode == OP_CONT and kind is not None:
                parts.append(payload)
            else:
                self.close(1002)
                raise ConnectionClosed(f"unexpected opcode {opcode}")
            if fin:
                data = b"".join(parts)
                return data.decode("utf-8") if kind == OP_TEXT else data


def connect(url: str, *, timeout: float = 10.0, origin: str | None = None,
            ssl_context: ssl.SSLContext | None = None) -> WebSocket:
    """Open a client WebSocket to ``ws://host:port/path`` or ``wss://host:port/path``.

    Parameters
    ----------
    url : str
        The endpoint (``http://`` and ``https://`` are taken as ``ws://`` and ``wss://``).
    timeout : float
        Seconds for connecting and the opening handshake.
    origin : str, optional
        ``Origin`` header to send.
    ssl_context : ssl.SSLContext, optional
        For ``wss://``: how to verify the server.  By default the system's
        certificate authorities, plus this user's own ``scanrig view --https``
        certificate (:func:`scanrig.viewer.tls.config_dir`), so a viewer on
        this machine is trusted without turning verification off.

    Raises
    ------
    ConnectionError
        If the server refuses the upgrade.
    ssl.SSLCertVerificationError
        If the ``wss://`` server's certificate does not verify.
    """
    parts = urlsplit(url)
    scheme = {"http": "ws", "https": "wss"}.get(parts.scheme, parts.scheme)
    if scheme not in ("ws", "wss"):
        raise ValueError(f"{url}: only ws:// and wss:// URLs are supported")
    host, port = parts.hostname or "127.0.0.1", parts.port or (443 if scheme == "wss" else 80)
    sock = socket.create_connection((host, port), timeout=timeout)
    if scheme == "wss":
        try:
            sock = (ssl_context or _default_client_context()).wrap_socket(sock, server_hostname=host)
        except BaseException:
            sock.close()
            raise
    key = base64.b64encode(os.urandom(16)).decode("ascii")
    path = parts.path or "/"
    if parts.query:
        path += "?" + parts.query
    hostport = f"{host}:{port}" if ":" not in host else f"[{host}]:{port}"
    lines = [f"GET {path} HTTP/1.1", f"Host: {hostport}", "Upgrade: websocket", "Connection: Upgrade",
             f"Sec-WebSocket-Key: {key}", "Sec-WebSocket-Version: 13"]
    if origin:
        lines.append(f"Origin: {origin}")
    sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode("ascii"))
    reader = sock.makefile("rb")
    status = reader.readline().decode("latin-1").strip()
    headers = {}
    while True:
        line = reader.readline().decode("latin-1")
        if line in ("\r\n", "\n", ""):
            break
        name, _, value = line.partition(":")
        headers[name.strip().lower()] = value.strip()
    if not status.startswith("HTTP/1.1 101") or headers.get("sec-websocket-accept") != accept_key(key):
        sock.close()
        raise ConnectionError(f"{url}: WebSocket upgrade refused ({status or 'no answer'})")
    sock.settimeout(None)
    return WebSocket(sock, client=True, reader=reader)


def _default_client_context() -> ssl.SSLContext:
    """The system's trust store plus this user's viewer certificate, when there is one."""
    ctx = ssl.create_default_context()
    own = config_dir() / CERT_NAME
    if own.is_file():
        ctx.load_verify_locations(cafile=str(own))
    return ctx
