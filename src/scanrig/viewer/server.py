"""The viewer's local web server: the page, three.js, the rig's files, and a weights WebSocket.

``ViewerServer(source).start()`` serves, on ``127.0.0.1`` by default (over HTTPS with
``https=True``):

=================================  =====================================================
``/`` (``/index.html``)            the viewer page (``static/index.html``)
``/static/<file>``                 the page's own files (exactly the files in ``static/``)
``/vendor/three/<path>``           three.js from the project's ``node_modules``:
                                   ``build/three.module(.min).js``,
                                   ``build/three.core(.min).js`` and
                                   ``examples/jsm/**.js`` only
``/rig/rig.glb``                   the rig with its raw (unmasked) deltas, which the page
                                   masks itself: ``RIG_DIR/rig.glb`` when it holds raw deltas,
                                   else made from the rig's shapes; or the ``.glb`` given
``/api/manifest.json``             names, unit, mask assignment, available scans
``/api/vertex_masks.bin``          per-vertex masks, (K, V) float32 little-endian
``/api/masks.bin``                 region masks as S x S RGBA8 (upper, eye_L, eye_R,
                                   lower), row 0 = top of the texture
``/api/scan/<name>.bin|.png``      an input scan for the side-by-side (``--scans``)
``/ws``                            WebSocket: ``{"type": "weights", ...}`` messages
=================================  =====================================================

Nothing else is reachable: paths are matched against these patterns, never
joined onto folders, so ``..`` or encoded variants cannot escape.  Requests
whose ``Host`` header does not name this server are refused (no DNS-rebinding
access from web pages), and so are WebSocket upgrades from another origin.
Bound to loopback that means ``localhost`` / ``127.0.0.1`` / ``[::1]`` only;
bound to a LAN address or to every interface (``0.0.0.0``, e.g. for a VR
headset), the names of this machine's interfaces (:mod:`.network`).

WebXR needs a secure context, which off ``localhost`` means HTTPS: with
``https=True`` the listening socket speaks TLS with the per-user self-signed
certificate of :mod:`.tls` (made on first use), the page uses ``wss://`` for
the weights, and every TLS handshake runs in the connection's own thread with
:data:`HANDSHAKE_TIMEOUT` (a silent client never blocks the others).

Weights messages (both directions) are JSON::

    {"type": "weights", "weights": {"jawOpen": 0.4, ...}}      by name
    {"type": "weights", "values": [0.0, 0.4, ...]}             in rig order

A message a client sends is forwarded to every other client, so a puppeteer
in another process can drive an open viewer (``scanrig puppet --viewer URL``).
"""

from __future__ import annotations

import json
import os
import re
import socket
import ssl
import struct
import sys
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import unquote, urlsplit

import numpy as np

from ..core import InputError, png_bytes
from ..rig import Rig, face_view
from ..scans import find_scans, load_scan
from . import network, websocket
from .tls import Certificate, viewer_certificate

STATIC_DIR = Path(__file__).resolve().parent / "static"
_THREE_FILES = re.compile(r"build/three\.(module|core)(\.min)?\.js|examples/jsm/(?:[A-Za-z0-9_\-]+/)*[A-Za-z0-9_\-.]+\.js")
_SCAN_PATH = re.compile(r"/api/scan/([A-Za-z0-9_][A-Za-z0-9_.\-]*)\.(bin|png)")
#: Seconds a client has to complete its TLS handshake.
HANDSHAKE_TIMEOUT = 15.0
_SETUP_HINT = "run `make setup` (it runs `npm ci` in the scanrig checkout) or set SCANRIG_NODE_MODULES"


def find_three() -> Path:
    """The ``node_modules/three`` folder: ``$SCANRIG_NODE_MODULES/three``, else the first
    ``node_modules/three`` walking up from this package, then from the current directory.

    Raises
    ------
    RuntimeError
        If three.js is not installed.
    """
    env = os.environ.get("SCANRIG_NODE_MODULES")
    starts = [Path(env)] if env else []
    found = None
    if env and (Path(env) / "three" / "build" / "three.module.js").is_file():
        found = Path(env) / "three"
    if found is None:
        for start in (Path(__file__).resolve().parent, Path.cwd().resolve()):
            for folder in (start, *start.parents):
                cand = folder / "node_modules" / "three"
                if (cand / "build" / "three.module.js").is_file():
                    found = cand
                    break
            if found:
                break
    if found is None:
        where = f"in {starts[0]}" if starts else "in any node_modules above the scanrig package"
        raise RuntimeError(f"three.js (npm package three) is not installed {where}: {_SETUP_HINT}")
    return found.resolve()


def three_file(three_dir: Path, url_path: str) -> Path | None:
    """The file of three.js that ``/vendor/three/<url_path>`` names, or None when it is not one
    the pages use (``build/three.module|core(.min).js``, ``examples/jsm/**.js``) or not inside
    ``three_dir`` (:func:`find_three`'s folder)."""
    if not _THREE_FILES.fullmatch(url_path):
        return None
    p = (three_dir / url_path).resolve()
    return p if p.is_file() and p.is_relative_to(three_dir) else None


class RigSource:
    """What the server shows: a RIG_DIR, or a standalone ``.glb`` (e.g. a ``--record`` output)."""

    def __init__(self, path: str | Path, *, scans_dir: str | Path | None = None):
        path = Path(path)
        self.path = path
        self.rig = None
        if path.is_dir():
            self.glb_path = path / "rig.glb"
            if not self.glb_path.is_file():
                raise InputError(self.glb_path,
                                 "not found: the rig folder has no rig.glb (rebuild it with `scanrig build`)")

            self.rig = Rig.load(path, textures=False)
            self.title = path.resolve().name
        elif path.is_file() and path.suffix.lower() == ".glb":
            self.glb_path = path
            self.title = path.name
        else:
            raise InputError(path, "not a rig folder nor a .glb file")
        self.scans: dict[str, Path] = {}
        if scans_dir is not None:

            self.scans = find_scans(scans_dir)
        self._scan_cache: dict[str, tuple[bytes, bytes | None]] = {}
        self._lock = threading.Lock()
        self._masks_bin: bytes | None = None
        self._vmask_bin: bytes | None = None
        self._raw_glb: bytes | None = None
        # a build's rig.glb has the masks applied; the page needs the raw deltas (it masks them)
        self._remake_raw = (self.rig is not None and self.rig.masks is not None
                            and _glb_deltas(self.glb_path) == "masked")

    # -- manifest and binary payloads --------------------------------------
    def manifest(self) -> dict:
        rig = self.rig
        out = {"title": self.title, "glb": "/rig/rig.glb", "names": None, "masks": None, "unit": None,
               "scans": sorted(n for n in self.scans if rig is None or n in rig.names)}
        if rig is not None:
            out.update(names=list(rig.names), unit=rig.unit, vertexCount=int(len(rig.neutral)),
                       mmPerUnit=float(rig.mm_per_unit), view=face_view(rig))
            if rig.masks is not None and len(rig.masks.regions):
                if len(rig.masks.regions) > 4:
                    raise InputError(self.path / "rig.json", "the viewer supports at most 4 mask regions")
                a = np.zeros((len(rig.names), 4), np.float32)
                a[:, :len(rig.masks.regions)] = rig.masks.assignment
                out["masks"] = {"regions": list(rig.masks.regions), "assignment": a.round(4).tolist(),
                                "size": int(rig.masks.images.shape[-1])}
        return out

    def glb(self) -> Path | bytes:
        """The GLB the page loads: raw deltas (the page applies the masks, and can turn them off).

        ``scanrig build`` writes ``rig.glb`` with the masks applied (``asset.extras.deltas ==
        "masked"``), like every export; for such a rig the raw GLB is made once, in memory, from
        the rig's unmasked ``shapes/`` and textures (about a second for a 12k-vertex rig).
        A standalone ``.glb`` (a recording) is served as it is.
        """
        if not self._remake_raw:
            return self.glb_path
        with self._lock:
            if self._raw_glb is None:
                from ..export import glb_bytes  # heavy (pygltflib): only for a masked rig.glb

                self._raw_glb = glb_bytes(Rig.load(self.path), masked=False)
            return self._raw_glb

    def vertex_masks_bin(self) -> bytes | None:
        if self.rig is None or self.rig.masks is None:
            return None
        if self._vmask_bin is None:
            self._vmask_bin = np.ascontiguousarray(self.rig.vertex_masks(), dtype="<f4").tobytes()
        return self._vmask_bin

    def masks_bin(self) -> bytes | None:
        if self.rig is None or self.rig.masks is None or not len(self.rig.masks.regions):
            return None
        if self._masks_bin is None:
            imgs = self.rig.masks.images
            rgba = np.zeros((*imgs.shape[1:], 4), np.uint8)
            rgba[..., :len(imgs)] = np.clip(np.rint(np.moveaxis(imgs, 0, -1) * 255), 0, 255).astype(np.uint8)
            self._masks_bin = rgba.tobytes()
        return self._masks_bin

    def scan_payload(self, name: str) -> tuple[bytes, bytes | None] | None:
        """(mesh binary, texture PNG or None) of input scan ``name`` in the glb frame (metres)."""
        if name not in self.scans or (self.rig is not None and name not in self.rig.names):
            return None
        with self._lock:
            if name not in self._scan_cache:
                self._scan_cache[name] = self._make_scan(name)
            return self._scan_cache[name]

    def _make_scan(self, name: str) -> tuple[bytes, bytes | None]:

        scan = load_scan(self.scans[name], name=name)
        verts = np.asarray(scan.vertices, np.float64)
        rig = self.rig
        scale = rig.mm_per_unit / 1000.0
        align = (rig.metadata.get("alignments") or {}).get(name)
        aligned = align is not None
        if aligned:
            m = np.asarray(align, np.float64).reshape(4, 4)  # scan frame -> rig frame and unit
            verts = verts @ m[:3, :3].T + m[:3, 3]
        else:
            # No recorded alignment: put the scan where the rig's expression is, at its size.
            target = rig.shapes[rig.names.index(name)].astype(np.float64)
            span_t = np.linalg.norm(target.max(0) - target.min(0))
            span_s = np.linalg.norm(verts.max(0) - verts.min(0))
            verts = (verts - verts.mean(0)) * (span_t / max(span_s, 1e-12)) + target.mean(0)
        verts = verts * scale
        header = {"vertexCount": int(len(verts)), "faceCount": int(len(scan.faces)), "aligned": aligned,
                  "hasUV": scan.has_texture, "hasColors": (not scan.has_texture) and scan.vertex_colors is not None}
        parts = [verts.astype("<f4").tobytes(), np.asarray(scan.faces, "<u4").tobytes()]
        if header["hasUV"]:
            uv = np.asarray(scan.uv, np.float64)
            parts.append(np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1).astype("<f4").tobytes())
        elif header["hasColors"]:
            parts.append(np.asarray(scan.vertex_colors, "<f4").tobytes())
        head = json.dumps(header).encode("utf-8")
        head += b" " * (-len(head) % 4)
        blob = struct.pack("<I", len(head)) + head + b"".join(parts)
        png = png_bytes(scan.texture) if header["hasUV"] else None
        return blob, png


class ViewerServer:
    """The viewer's HTTP + WebSocket server, running in a background thread.

    Parameters
    ----------
    source : path-like or RigSource
        A RIG_DIR or a ``.glb``.
    host : str
        Address to bind: loopback only by default; a LAN address, or ``0.0.0.0``
        (``::`` for IPv6 too) for every interface, makes the rig visible on the network.
    port : int
        Port (0 = any free port).
    scans_dir : path-like, optional
        The scans folder, for the side-by-side with the input scans.
    on_message : callable, optional
        Called with every JSON message a client sends (a dict).
    https : bool
        Serve HTTPS (and ``wss://``) with the self-signed certificate of
        :func:`scanrig.viewer.tls.viewer_certificate`, valid for every name in
        :attr:`allowed_hosts` (what a headset needs for WebXR over the LAN).
    cert_dir : path-like, optional
        Where that certificate is kept (default: the per-user config folder).

    Attributes
    ----------
    certificate : Certificate or None
        The certificate served (with its fingerprint), when ``https``.
    """

    def __init__(self, source, *, host: str = "127.0.0.1", port: int = 0, scans_dir=None,
                 on_message: Callable[[dict], None] | None = None, https: bool = False, cert_dir=None):
        self.source = source if isinstance(source, RigSource) else RigSource(source, scans_dir=scans_dir)
        self.three = find_three()
        self.static = {p.name: p for p in STATIC_DIR.iterdir() if p.is_file()}
        self.host = host
        self.https = https
        self.on_message = on_message
        self._clients: set[websocket.WebSocket] = set()
        self._clients_lock = threading.Lock()
        self._last_weights: str | None = None
        server_class = _Server6 if ":" in host else _Server
        self._httpd = server_class((host.strip("[]"), port), _Handler)
        self._httpd.viewer = self
        self.port = self._httpd.server_address[1]
        self._allowed = network.allowed_hosts(host, self.port, default_port=443 if https else 80)
        self.certificate: Certificate | None = None
        if https:
            try:
                self.certificate = viewer_certificate(network.server_names(host), directory=cert_dir)
                ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
                ctx.minimum_version = ssl.TLSVersion.TLSv1_2
                ctx.load_cert_chain(self.certificate.cert_path, self.certificate.key_path)
            except BaseException:
                self._httpd.server_close()
                raise
            self._httpd.socket = ctx.wrap_socket(self._httpd.socket, server_side=True,
                                                 do_handshake_on_connect=False)
        self._thread: threading.Thread | None = None

    @property
    def scheme(self) -> str:
        return "https" if self.https else "http"

    @property
    def url(self) -> str:
        """The URL to open on this machine (loopback when every interface is bound)."""
        host = self.host
        if network.is_wildcard(host):
            host = "::1" if ":" in host else "127.0.0.1"
        return f"{self.scheme}://{network.url_host(host)}:{self.port}/"

    @property
    def lan_urls(self) -> list[str]:
        """URLs another device on the network can open: one per address of this machine the
        server listens on (none when bound to loopback)."""
        if network.is_loopback(self.host):
            return []
        if network.is_wildcard(self.host):
            addrs = [a for a in network.interface_addresses() if ":" in self.host or ":" not in a]
        else:
            addrs = [self.host.strip("[]")]
        return [f"{self.scheme}://{network.url_host(a)}:{self.port}/" for a in addrs]

    @property
    def ws_url(self) -> str:
        return self.url.replace("http", "ws", 1) + "ws"

    def start(self) -> ViewerServer:
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="scanrig-viewer", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._httpd.shutdown()
        with self._clients_lock:
            clients = list(self._clients)
            self._clients.clear()
        for c in clients:
            c.close(1001)
        self._httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def __enter__(self) -> ViewerServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def client_count(self) -> int:
        with self._clients_lock:
            return len(self._clients)

    def broadcast(self, message: dict | str, *, exclude: websocket.WebSocket | None = None) -> int:
        """Send a JSON message to every connected page; returns how many got it."""
        text = message if isinstance(message, str) else json.dumps(message, separators=(",", ":"))
        with self._clients_lock:
            clients = [c for c in self._clients if c is not exclude]
        sent = 0
        for c in clients:
            try:
                c.send_text(text)
                sent += 1
            except websocket.ConnectionClosed:
                with self._clients_lock:
                    self._clients.discard(c)
        return sent

    def publish_weights(self, weights, *, time: float | None = None, frame: int | None = None) -> int:
        """Send weights to the pages: a ``{name: value}`` mapping or values in rig order."""
        msg: dict = {"type": "weights"}
        if isinstance(weights, dict):
            msg["weights"] = {str(k): round(float(v), 5) for k, v in weights.items()}
        else:
            msg["values"] = [round(float(v), 5) for v in np.asarray(weights, np.float64).reshape(-1)]
        if time is not None:
            msg["time"] = float(time)
        if frame is not None:
            msg["frame"] = int(frame)
        text = json.dumps(msg, separators=(",", ":"))
        self._last_weights = text
        return self.broadcast(text)

    # -- called by the handler ------------------------------------------------
    def _add_client(self, ws: websocket.WebSocket) -> None:
        with self._clients_lock:
            self._clients.add(ws)
        if self._last_weights is not None:
            try:
                ws.send_text(self._last_weights)
            except websocket.ConnectionClosed:
                pass

    def _remove_client(self, ws: websocket.WebSocket) -> None:
        with self._clients_lock:
            self._clients.discard(ws)

    def _client_message(self, ws: websocket.WebSocket, text: str) -> None:
        try:
            msg = json.loads(text)
        except ValueError:
            return
        if not isinstance(msg, dict):
            return
        if msg.get("type") == "weights":
            self._last_weights = text
            self.broadcast(text, exclude=ws)
        if self.on_message is not None:
            self.on_message(msg)

    def allowed_hosts(self) -> frozenset[str]:
        """The ``Host`` header values answered (lower case, with the port): the names of the
        bound address (see :func:`scanrig.viewer.network.allowed_hosts`), found at start-up."""
        return self._allowed


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    viewer: ViewerServer

    def finish_request(self, request, client_address) -> None:
        # In the connection's own thread: the TLS handshake (the listening socket defers it).
        if isinstance(request, ssl.SSLSocket):
            request.settimeout(HANDSHAKE_TIMEOUT)
            request.do_handshake()
            request.settimeout(None)
        super().finish_request(request, client_address)

    def handle_error(self, request, client_address) -> None:
        # Browsers drop connections on an unknown certificate, a plain-HTTP request hits the
        # HTTPS port...: nothing a user must see unless they asked for the log.
        exc = sys.exc_info()[1]
        if isinstance(exc, (ssl.SSLError, ConnectionError, TimeoutError)) and not os.environ.get("SCANRIG_VIEWER_LOG"):
            return
        super().handle_error(request, client_address)


class _Server6(_Server):
    address_family = socket.AF_INET6


class LocalRequestHandler(BaseHTTPRequestHandler):
    """The request handler base of scanrig's local pages (the viewer, the editor).

    HTTP/1.1, quiet unless ``$SCANRIG_VIEWER_LOG`` is set, and every response sent with
    ``Cache-Control: no-store`` and ``X-Content-Type-Options: nosniff``.
    """

    protocol_version = "HTTP/1.1"

    def log_message(self, format, *args):  # noqa: A002 - quiet by default
        if os.environ.get("SCANRIG_VIEWER_LOG"):
            super().log_message(format, *args)

    def send_body(self, status: int, body: bytes, ctype: str, *, head_only: bool = False) -> None:
        """Send ``body`` (all of it, its length in the header) as ``ctype`` with ``status``."""
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        if not head_only:
            self.wfile.write(body)

    def refuse(self, status: int, message: str, *, head_only: bool = False) -> None:
        """An error response: ``message`` as text (a subclass may answer in its own format)."""
        self.send_body(status, f"{message}\n".encode(), "text/plain; charset=utf-8", head_only=head_only)

    def checked_path(self, allowed_hosts: frozenset[str], *, head_only: bool = False) -> str | None:
        """The request's decoded URL path, or None once it is refused: 403 when the ``Host``
        header is not one of ``allowed_hosts`` (no DNS rebinding), 404 when the path has a
        ``.`` or ``..`` segment, a backslash or a NUL (nothing is ever joined onto a folder,
        but such a path names no file of these servers either)."""
        host = (self.headers.get("Host") or "").strip().lower()
        if host not in allowed_hosts:
            self.refuse(403, "forbidden host", head_only=head_only)
            return None
        path = unquote(urlsplit(self.path).path)
        if "\\" in path or "\0" in path or any(seg in ("..", ".") for seg in path.split("/")):
            self.refuse(404, "not found", head_only=head_only)
            return None
        return path

    def origin_refused(self, allowed_hosts: frozenset[str]) -> bool:
        """True (and 403 sent) when the request has an ``Origin`` header naming another site:
        a page elsewhere may not drive these servers from the user's browser."""
        origin = self.headers.get("Origin")
        if origin is not None and urlsplit(origin).netloc.lower() not in allowed_hosts:
            self.refuse(403, "forbidden origin")
            return True
        return False


def serve_until_interrupted(server, *, url: str, open_browser: bool) -> None:
    """Open the web browser on ``url`` (if asked) and return on Ctrl-C, the server stopped."""
    import webbrowser  # only when a page is opened

    if open_browser:
        webbrowser.open(url)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()


class _Handler(LocalRequestHandler):
    server: _Server
    server_version = "scanrig-viewer"

    def _send_file(self, path: Path, ctype: str, *, head_only: bool) -> None:
        size = path.stat().st_size
        self.send_response(200)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(size))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        if head_only:
            return
        with path.open("rb") as f:
            while chunk := f.read(1 << 20):
                self.wfile.write(chunk)

    def _not_found(self, head_only: bool = False) -> None:
        self.refuse(404, "not found", head_only=head_only)

    # -- routing --------------------------------------------------------------
    def do_HEAD(self):  # noqa: N802
        self._route(head_only=True)

    def do_GET(self):  # noqa: N802
        self._route(head_only=False)

    def do_POST(self):  # noqa: N802
        self.send_body(405, b"method not allowed\n", "text/plain; charset=utf-8")

    do_PUT = do_DELETE = do_PATCH = do_POST  # noqa: N815

    def _route(self, *, head_only: bool) -> None:
        viewer = self.server.viewer
        path = self.checked_path(viewer.allowed_hosts(), head_only=head_only)
        if path is None:
            return
        src = viewer.source
        try:
            if path in ("/", "/index.html"):
                self._send_file(STATIC_DIR / "index.html", "text/html; charset=utf-8", head_only=head_only)
            elif path.startswith("/static/") and path[len("/static/"):] in viewer.static:
                p = viewer.static[path[len("/static/"):]]
                self._send_file(p, _ctype(p), head_only=head_only)
            elif path.startswith("/vendor/three/"):
                p = three_file(viewer.three, path[len("/vendor/three/"):])
                if p is not None:
                    self._send_file(p, "text/javascript; charset=utf-8", head_only=head_only)
                else:
                    self._not_found(head_only)
            elif path == "/rig/rig.glb":
                glb = src.glb()
                if isinstance(glb, Path):
                    self._send_file(glb, "model/gltf-binary", head_only=head_only)
                else:
                    self.send_body(200, glb, "model/gltf-binary", head_only=head_only)
            elif path == "/api/manifest.json":
                self.send_body(200, json.dumps(src.manifest()).encode("utf-8"), "application/json",
                           head_only=head_only)
            elif path == "/api/vertex_masks.bin" and src.vertex_masks_bin() is not None:
                self.send_body(200, src.vertex_masks_bin(), "application/octet-stream", head_only=head_only)
            elif path == "/api/masks.bin" and src.masks_bin() is not None:
                self.send_body(200, src.masks_bin(), "application/octet-stream", head_only=head_only)
            elif (m := _SCAN_PATH.fullmatch(path)) and (payload := src.scan_payload(m.group(1))) is not None:
                blob, png = payload
                if m.group(2) == "bin":
                    self.send_body(200, blob, "application/octet-stream", head_only=head_only)
                elif png is not None:
                    self.send_body(200, png, "image/png", head_only=head_only)
                else:
                    self._not_found(head_only)
            elif path == "/ws" and not head_only:
                self._websocket()
            else:
                self._not_found(head_only)
        except (BrokenPipeError, ConnectionResetError):
            pass
        except InputError as exc:
            self.send_body(500, f"{exc}\n".encode(), "text/plain; charset=utf-8", head_only=head_only)

    def _websocket(self) -> None:
        viewer = self.server.viewer
        key = self.headers.get("Sec-WebSocket-Key")
        if (self.headers.get("Upgrade", "").lower() != "websocket" or not key
                or self.headers.get("Sec-WebSocket-Version") != "13"):
            self.send_body(400, b"expected a WebSocket upgrade\n", "text/plain; charset=utf-8")
            return
        if self.origin_refused(viewer.allowed_hosts()):
            return
        ws = websocket.accept_upgrade(self, key)
        viewer._add_client(ws)
        try:
            while True:
                msg = ws.receive()
                if isinstance(msg, str):
                    viewer._client_message(ws, msg)
        except (websocket.ConnectionClosed, OSError):
            pass
        finally:
            viewer._remove_client(ws)
            ws.close()


def _glb_deltas(path: Path) -> str | None:
    """``asset.extras.deltas`` of a GLB (``"masked"`` / ``"raw"``), read from its JSON chunk; None if absent."""
    try:
        with open(path, "rb") as f:
            head = f.read(20)
            if len(head) < 20 or head[:4] != b"glTF" or head[16:20] != b"JSON":
                return None
            doc = json.loads(f.read(int.from_bytes(head[12:16], "little")))
        deltas = doc.get("asset", {}).get("extras", {}).get("deltas")
        return deltas if isinstance(deltas, str) else None
    except (OSError, ValueError, AttributeError):
        return None


def _ctype(path: Path) -> str:
    return {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
            ".css": "text/css; charset=utf-8", ".json": "application/json", ".png": "image/png",
            ".svg": "image/svg+xml"}.get(path.suffix.lower(), "application/octet-stream")
