"""The correspondence editor's local web server: the page, the session's images and its edit calls.

``EditorServer(session).start()`` serves, on ``127.0.0.1`` by default, under the viewer's rules
(:mod:`scanrig.viewer`): a fixed allow-list of paths matched by pattern, never joined onto a
folder, and the ``Host`` header checked against this server's names
(:func:`scanrig.viewer.allowed_hosts`: no DNS-rebinding access from other web pages):

======================================  ==================================================
``GET /`` (``/index.html``)             the page (``static/index.html``)
``GET /static/<file>``                  the page's own files (exactly those in ``static/``)
``GET /api/session.json``               expression names, map size, neutral landmarks, errors
``GET /api/neutral.png``                the neutral's colour map (its UV: the rig's)
``GET /api/expr/<name>/state.json``     one expression's edits, landmarks, history, last solve
``GET /api/expr/<name>/<image>.png``    ``source`` (the expression in its own UV), ``warped``
                                        (in the neutral's UV; alpha = trusted), ``confidence``
                                        (flow confidence over the neutral), ``filled`` (the
                                        artist vertices filled from their neighbours)
``GET /api/expr/<name>/shape.bin``     the 3D preview: the last solve's artist-mesh vertices,
                                        (V, 3) float32 little-endian, mm, in the cylinder's
                                        frame (x to the subject's left, y up, z out of the face)
``GET /api/mesh.json``                  the preview's mesh: ``vertices`` (V) and ``faces``
                                        (flat vertex indices, three per triangle)
``GET /api/neutral/shape.bin``          the neutral's vertices, as ``shape.bin``
``GET /vendor/three/<path>``            three.js, as the viewer serves it
                                        (:func:`scanrig.viewer.three_file`)
``POST /api/expr/<name>/<action>``      ``edits`` (body ``{"edits": {...}, "landmarks": [...]}``,
                                        then a re-solve), ``undo``, ``redo``, ``solve``,
                                        ``save``, ``reload``
``POST /api/rebuild``                   ``scanrig build`` of SCANS_DIR into the rig folder
                                        (only with one)
======================================  ==================================================

A refused call answers ``{"error": message, "state": <the expression's unchanged state>}``.
POST bodies must be JSON (``Content-Type: application/json``, which a cross-origin page cannot
send without a CORS preflight this server never answers) and an ``Origin`` header, when
present, must name this server.  Errors are JSON ``{"error": message}`` with the message of the
:class:`scanrig.core.InputError` (the file first, then the entry): status 400 for bad edits,
404 for unknown paths.  Images are PNG at the session's map resolution, row 0 = top of the head.
"""

from __future__ import annotations

import json
import re
import threading
from collections.abc import Callable
from http.server import ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np

from ..core import ScanrigError, png_bytes, to_uint8
from ..viewer import LocalRequestHandler, allowed_hosts, find_three, three_file, url_host
from .session import EditorSession, ExpressionState

__all__ = ["EditorServer", "STATIC_DIR"]

STATIC_DIR = Path(__file__).resolve().parent / "static"
_NAME = r"([A-Za-z0-9_][A-Za-z0-9_.\-]*)"
_IMAGE_PATH = re.compile(rf"/api/expr/{_NAME}/(source|warped|confidence|filled)\.png")
_SHAPE_PATH = re.compile(rf"/api/expr/{_NAME}/shape\.bin")
_STATE_PATH = re.compile(rf"/api/expr/{_NAME}/state\.json")
_ACTION_PATH = re.compile(rf"/api/expr/{_NAME}/(edits|undo|redo|solve|save|reload)")
_MAX_BODY = 4 << 20  # bytes of a POST body: thousands of polygon points


class EditorServer:
    """The editor's HTTP server over one :class:`EditorSession`, running in a background thread.

    Parameters
    ----------
    session : EditorSession
    host : str
        Address to bind (loopback by default: the editor writes into the scans folder, so it
        is never meant for the network).
    port : int
        Port (0 = any free port).
    rebuild : callable, optional
        Called with no argument by ``POST /api/rebuild``; returns a JSON-able summary.  Without
        it the page has no rebuild button.
    """

    def __init__(self, session: EditorSession, *, host: str = "127.0.0.1", port: int = 0,
                 rebuild: Callable[[], dict] | None = None):
        self.session = session
        self.rebuild = rebuild
        self.host = host
        self.static = {p.name: p for p in STATIC_DIR.iterdir() if p.is_file()}
        try:
            self.three: Path | None = find_three()
        except RuntimeError:  # the page works without it, with no 3D preview
            self.three = None
        self._httpd = _Server((host, port), _Handler)
        self._httpd.editor = self
        self.port = self._httpd.server_address[1]
        self._allowed = allowed_hosts(host, self.port)
        self._thread: threading.Thread | None = None
        self._rebuild_lock = threading.Lock()

    @property
    def url(self) -> str:
        return f"http://{url_host(self.host)}:{self.port}/"

    def allowed_hosts(self) -> frozenset[str]:
        """The ``Host`` header values answered (lower case, with the port)."""
        return self._allowed

    def start(self) -> EditorServer:
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="scanrig-editor", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def __enter__(self) -> EditorServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- payloads ---------------------------------------------------------------------------------
    def session_info(self) -> dict:
        s = self.session
        h, w = s.shape
        nxy = s.neutral.landmarks_xy
        return {"names": s.names, "neutral": s.options.neutral, "width": w, "height": h,
                "scans_dir": str(s.scans_dir), "rebuild": self.rebuild is not None, "preview": self.three is not None,
                "neutral_landmarks": [[float(x), float(y)] if ok else None
                                      for (x, y), ok in zip(nxy, s.neutral.landmarks_valid)],
                "errors": {n: st.error for n, st in s.expressions.items() if st.error}}

    def state(self, st: ExpressionState, *, solve_error: str | None = None) -> dict:
        s = self.session
        out = {"name": st.name, "error": st.error, "solve_error": solve_error, "edits": st.current["edits"],
               "landmarks": st.current["landmarks"], "can_undo": st.index > 0,
               "can_redo": st.index < len(st.history) - 1, "dirty": st.dirty, "step": st.index,
               "files": {"edits": str(st.edits_path), "landmarks": str(st.landmarks_path)}, "solve": None}
        if st.failure is None and solve_error is None and st.solve is not None:
            _, lm_xy, usable = s.prepared(st.name)
            if out["landmarks"] is None:
                out["landmarks"] = [[float(x), float(y)] if np.isfinite([x, y]).all() else None for x, y in lm_xy]
            out["usable"] = [bool(u) for u in usable]
            sol = st.solve
            conf = sol.confidence[s.neutral.region]
            out["solve"] = {"seconds": round(sol.seconds, 3), "version": st.solves,
                            "confidence_mean": float(conf.mean()) if conf.size else 0.0,
                            "filled_fraction": float(sol.filled.mean()), "pins": sol.stats["pins"],
                            "landmark_residual_px": sol.stats["landmarks"]["residual_rms_px"]}
        return out

    def mesh(self) -> dict:
        """The 3D preview's triangles (the artist mesh's)."""
        art = self.session.neutral.artist
        return {"vertices": int(len(art.vertices)), "faces": np.asarray(art.faces, np.int64).ravel().tolist()}

    def shape(self, name: str | None) -> bytes:
        """Vertices of the neutral (``name`` None) or of expression ``name``'s last solve, in the
        cylinder's frame, mm, as (V, 3) float32 little-endian bytes."""
        s = self.session
        vertices = s.neutral.artist.vertices if name is None else s.solve(name).shape_mm
        cyl = s.neutral.cylinder
        local = (np.asarray(vertices, np.float64) - cyl.origin) @ cyl.rotation
        return np.ascontiguousarray(local, dtype="<f4").tobytes()

    def image(self, name: str, kind: str) -> bytes:
        s = self.session
        if kind == "source":
            maps, _, _ = s.prepared(name)
            return png_bytes(_rgba(maps.color, maps.valid))
        sol = s.solve(name)
        if kind == "warped":
            return png_bytes(_rgba(sol.warped.color, sol.warped.valid))
        if kind == "confidence":
            c = np.clip(sol.confidence, 0.0, 1.0)
            rgb = np.stack([1.0 - c, c, np.zeros_like(c)], axis=2)  # red: no trust, green: trusted
            return png_bytes(_rgba(rgb, s.neutral.maps.valid))
        h, w = s.shape
        img = np.zeros((h, w, 4), np.uint8)
        radius = max(1, int(round(w / 512)))
        for x, y in s.neutral.artist.map_xy[sol.filled]:
            cv2.circle(img, (int(round(x)), int(round(y))), radius, (255, 0, 255, 255), -1)
        return png_bytes(img)


def _rgba(rgb: np.ndarray, valid: np.ndarray) -> np.ndarray:
    out = np.empty(valid.shape + (4,), np.uint8)
    out[..., :3] = to_uint8(rgb)
    out[..., 3] = np.where(valid, 255, 0)
    return out


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    editor: EditorServer


class _Handler(LocalRequestHandler):
    server: _Server
    server_version = "scanrig-editor"

    def _json(self, status: int, doc: dict, *, head_only: bool = False) -> None:
        self.send_body(status, json.dumps(doc).encode("utf-8"), "application/json", head_only=head_only)

    def refuse(self, status: int, message: str, *, head_only: bool = False) -> None:
        self._json(status, {"error": message}, head_only=head_only)

    def _not_found(self, head_only: bool = False) -> None:
        self.refuse(404, "not found", head_only=head_only)

    def do_HEAD(self):  # noqa: N802
        self._route("GET", head_only=True)

    def do_GET(self):  # noqa: N802
        self._route("GET", head_only=False)

    def do_POST(self):  # noqa: N802
        self._route("POST", head_only=False)

    def do_PUT(self):  # noqa: N802
        self._json(405, {"error": "method not allowed"})

    do_DELETE = do_PATCH = do_PUT  # noqa: N815

    def _route(self, method: str, *, head_only: bool) -> None:
        path = self.checked_path(self.server.editor.allowed_hosts(), head_only=head_only)
        if path is None:
            return
        try:
            if method == "GET":
                self._get(path, head_only)
            else:
                self._post(path)
        except (BrokenPipeError, ConnectionResetError):
            pass

    def _get(self, path: str, head_only: bool) -> None:
        editor = self.server.editor
        s = editor.session
        if path in ("/", "/index.html"):
            self.send_body(200, (STATIC_DIR / "index.html").read_bytes(), "text/html; charset=utf-8",
                           head_only=head_only)
        elif path.startswith("/static/") and path[len("/static/"):] in editor.static:
            p = editor.static[path[len("/static/"):]]
            self.send_body(200, p.read_bytes(), _ctype(p), head_only=head_only)
        elif path.startswith("/vendor/three/"):
            p = three_file(editor.three, path[len("/vendor/three/"):]) if editor.three is not None else None
            if p is None:
                self._not_found(head_only)
            else:
                self.send_body(200, p.read_bytes(), "text/javascript; charset=utf-8", head_only=head_only)
        elif path == "/api/mesh.json":
            self._json(200, editor.mesh(), head_only=head_only)
        elif path == "/api/neutral/shape.bin":
            self.send_body(200, editor.shape(None), "application/octet-stream", head_only=head_only)
        elif path == "/api/session.json":
            self._json(200, editor.session_info(), head_only=head_only)
        elif path == "/api/neutral.png":
            m = s.neutral.maps
            self.send_body(200, png_bytes(_rgba(m.color, m.valid)), "image/png", head_only=head_only)
        elif (m := _STATE_PATH.fullmatch(path)) and m.group(1) in s.expressions:
            with s.lock:
                self._json(200, editor.state(s.get(m.group(1))), head_only=head_only)
        elif (m := _SHAPE_PATH.fullmatch(path)) and m.group(1) in s.expressions:
            try:
                with s.lock:
                    body = editor.shape(m.group(1))
            except ScanrigError as exc:
                self._json(409, {"error": str(exc)}, head_only=head_only)
                return
            self.send_body(200, body, "application/octet-stream", head_only=head_only)
        elif (m := _IMAGE_PATH.fullmatch(path)) and m.group(1) in s.expressions:
            try:
                with s.lock:
                    body = editor.image(m.group(1), m.group(2))
            except ScanrigError as exc:
                self._json(409, {"error": str(exc)}, head_only=head_only)
                return
            self.send_body(200, body, "image/png", head_only=head_only)
        else:
            self._not_found(head_only)

    def _body(self) -> dict | None:
        if self.origin_refused(self.server.editor.allowed_hosts()):
            return None
        if (self.headers.get("Content-Type") or "").split(";")[0].strip().lower() != "application/json":
            self._json(415, {"error": "expected Content-Type: application/json"})
            return None
        try:
            length = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            length = -1
        if not 0 <= length <= _MAX_BODY:
            self._json(413, {"error": f"body must be 0..{_MAX_BODY} bytes"})
            return None
        raw = self.rfile.read(length) if length else b"{}"
        try:
            doc = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as exc:
            self._json(400, {"error": f"request body is not JSON ({exc})"})
            return None
        if not isinstance(doc, dict):
            self._json(400, {"error": "request body must be a JSON object"})
            return None
        return doc

    def _post(self, path: str) -> None:
        editor = self.server.editor
        s = editor.session
        m = _ACTION_PATH.fullmatch(path)
        if path == "/api/rebuild" and editor.rebuild is not None:
            if self._body() is None:
                return
            if not editor._rebuild_lock.acquire(blocking=False):
                self._json(409, {"error": "a rebuild is already running"})
                return
            try:
                self._json(200, editor.rebuild())
            except ScanrigError as exc:
                self._json(400, {"error": str(exc)})
            finally:
                editor._rebuild_lock.release()
            return
        if not m or m.group(1) not in s.expressions:
            self._not_found()
            return
        doc = self._body()
        if doc is None:
            return
        name, action = m.group(1), m.group(2)
        with s.lock:
            try:
                if action == "edits":
                    s.apply(name, edits=doc.get("edits"), landmarks_xy=doc.get("landmarks"))
                elif action == "undo":
                    s.undo(name)
                elif action == "redo":
                    s.redo(name)
                elif action == "reload":
                    s.reload(name)
                elif action == "save":
                    written = s.save(name)
                    self._json(200, {**editor.state(s.get(name)), "written": [str(p) for p in written]})
                    return
            except ScanrigError as exc:
                self._json(400, {"error": str(exc), "state": editor.state(s.get(name))})
                return
            solve_error = None
            if s.get(name).failure is None:
                try:
                    s.solve(name)
                except ScanrigError as exc:
                    solve_error = str(exc)
            self._json(200, editor.state(s.get(name), solve_error=solve_error))


def _ctype(path: Path) -> str:
    return {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
            ".css": "text/css; charset=utf-8", ".json": "application/json", ".png": "image/png",
            ".svg": "image/svg+xml"}.get(path.suffix.lower(), "application/octet-stream")
