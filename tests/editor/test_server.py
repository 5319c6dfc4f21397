"""The editor's server: only its own files and calls, the Host and Origin checked, errors as JSON naming the file."""

from __future__ import annotations

import http.client
import json

import cv2
import numpy as np
import pytest
from _editor import RESOLUTION

from scanrig.editor import EditorServer, rebuilder

NAME = "jawOpen"


@pytest.fixture(autouse=True)
def clean(session, scans):
    session.reload(NAME)
    yield
    (scans / f"{NAME}.edits.json").unlink(missing_ok=True)
    session.reload(NAME)


def _request(server, method, path, *, body=None, headers=None):
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=60)
    hdrs = {"Host": f"127.0.0.1:{server.port}"}
    if body is not None:
        hdrs["Content-Type"] = "application/json"
    hdrs.update(headers or {})
    conn.request(method, path, body=None if body is None else json.dumps(body).encode(), headers=hdrs)
    r = conn.getresponse()
    data = r.read()
    conn.close()
    return r.status, r.getheader("Content-Type"), data


@pytest.mark.parametrize("path", [
    "/../scans/neutral.obj", "/static/../session.py", "/static/%2e%2e/session.py", "/static/..%2fsession.py",
    "/session.py", "/static/", "/api/expr/neutral/state.json", "/api/expr/nosuch/warped.png",
    "/api/expr/jawOpen/../../neutral.png", "/api/expr/jawOpen/position.png", "/vendor/three/package.json",
    "/vendor/three/build/../../../scanrig/pyproject.toml", "/api/expr/nosuch/shape.bin", "/api/neutral/shape.npy",
    "//etc/passwd", "/api/expr/jawOpen%2f..%2f..%2fneutral.obj/state.json", "/jawOpen.edits.json",
])
def test_refuses_paths_outside_its_files(server, path):
    status, _, _ = _request(server, "GET", path)
    assert status == 404


def test_serves_its_page_and_images(server, session):
    status, ctype, body = _request(server, "GET", "/")
    assert status == 200 and ctype.startswith("text/html") and b"editor.js" in body
    assert _request(server, "GET", "/static/editor.js")[0] == 200
    info = json.loads(_request(server, "GET", "/api/session.json")[2])
    assert info["names"] == [NAME] and info["width"] == RESOLUTION
    for kind in ("source", "warped", "confidence", "filled"):
        status, ctype, body = _request(server, "GET", f"/api/expr/{NAME}/{kind}.png")
        assert status == 200 and ctype == "image/png"
        img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_UNCHANGED)
        assert img.shape == (RESOLUTION, RESOLUTION, 4)
        assert img[..., 3].any()


def test_serves_the_3d_preview_of_the_last_solve(server, session):
    art, cyl = session.neutral.artist, session.neutral.cylinder
    mesh = json.loads(_request(server, "GET", "/api/mesh.json")[2])
    assert mesh["vertices"] == len(art.vertices)
    assert np.array_equal(np.reshape(mesh["faces"], (-1, 3)), art.faces)
    status, ctype, body = _request(server, "GET", f"/api/expr/{NAME}/shape.bin")
    assert status == 200 and ctype == "application/octet-stream"
    shape = np.frombuffer(body, "<f4").reshape(-1, 3)
    expected = (session.solve(NAME).shape_mm - cyl.origin) @ cyl.rotation  # the cylinder's frame, mm
    assert np.abs(shape - expected).max() < 1e-3
    neutral = np.frombuffer(_request(server, "GET", "/api/neutral/shape.bin")[2], "<f4").reshape(-1, 3)
    assert np.abs(neutral - (art.vertices - cyl.origin) @ cyl.rotation).max() < 1e-3
    chin = session.neutral.landmarks_mm[8]  # the jaw opened: the chin moved down (-y) in that frame
    v = np.argmin(np.linalg.norm(art.vertices - chin, axis=1))
    assert shape[v, 1] - neutral[v, 1] < -3.0
    status, ctype, _ = _request(server, "GET", "/vendor/three/build/three.module.min.js")
    assert status == 200 and ctype.startswith("text/javascript")


def test_refuses_other_hosts_and_origins(server):
    assert _request(server, "GET", "/", headers={"Host": "evil.example:80"})[0] == 403
    assert _request(server, "GET", "/api/session.json", headers={"Host": f"evil.example:{server.port}"})[0] == 403
    status, _, _ = _request(server, "POST", f"/api/expr/{NAME}/solve", body={},
                            headers={"Origin": "http://evil.example"})
    assert status == 403
    status, _, _ = _request(server, "POST", f"/api/expr/{NAME}/save", headers={"Content-Type": "text/plain"})
    assert status == 415
    assert _request(server, "PUT", "/")[0] == 405


def test_edit_calls_and_errors(server, session, scans):
    before = sorted(p.name for p in scans.iterdir())
    pin = {"source": [0.5, 0.62], "target": [0.5, 0.6]}
    status, _, body = _request(server, "POST", f"/api/expr/{NAME}/edits", body={"edits": {"pins": [pin]}})
    doc = json.loads(body)
    assert status == 200 and doc["solve"]["pins"]["count"] == 1 and doc["can_undo"] and doc["dirty"]
    assert sorted(p.name for p in scans.iterdir()) == before  # nothing written before save

    status, _, body = _request(server, "POST", f"/api/expr/{NAME}/edits",
                               body={"edits": {"pins": [{"source": [0.5, 7], "target": [0.5, 0.6]}]}})
    doc = json.loads(body)
    assert status == 400
    assert doc["error"].startswith(str(scans / f"{NAME}.edits.json")) and "pins[0].source" in doc["error"]
    assert doc["state"]["solve"]["pins"]["count"] == 1  # the state is unchanged

    status, _, body = _request(server, "POST", f"/api/expr/{NAME}/undo", body={})
    assert status == 200 and json.loads(body)["solve"]["pins"]["count"] == 0
    status, _, body = _request(server, "POST", f"/api/expr/{NAME}/redo", body={})
    assert json.loads(body)["solve"]["pins"]["count"] == 1
    status, _, body = _request(server, "POST", f"/api/expr/{NAME}/save", body={})
    assert status == 200 and json.loads(body)["written"] == [str(scans / f"{NAME}.edits.json")]
    assert sorted(p.name for p in scans.iterdir()) == sorted(before + [f"{NAME}.edits.json"])
    assert json.loads((scans / f"{NAME}.edits.json").read_text())["pins"] == [pin]


def test_a_bad_edits_file_shows_in_the_state(server, session, scans):
    (scans / f"{NAME}.edits.json").write_text('{"occlusion": {"target": [[[0.1, 0.1], [0.2, 0.2]]]}}')
    status, _, body = _request(server, "POST", f"/api/expr/{NAME}/reload", body={})
    doc = json.loads(body)
    assert status == 200
    assert doc["error"].startswith(str(scans / f"{NAME}.edits.json")) and "occlusion.target[0]" in doc["error"]
    assert doc["solve"] is None
    status, _, body = _request(server, "POST", f"/api/expr/{NAME}/save", body={})
    assert status == 400 and "occlusion.target[0]" in json.loads(body)["error"]


def test_rebuild_writes_the_rig_from_the_saved_edits(session, scans, tmp_path):
    rig_dir = tmp_path / "rig"
    srv = EditorServer(session, rebuild=rebuilder(session, rig_dir, resolution=RESOLUTION)).start()
    try:
        pin = {"source": [0.5, 0.62], "target": [0.5, 0.6]}
        _request(srv, "POST", f"/api/expr/{NAME}/edits", body={"edits": {"pins": [pin]}})
        assert not rig_dir.exists()  # editing never writes the rig
        _request(srv, "POST", f"/api/expr/{NAME}/save", body={})
        status, _, body = _request(srv, "POST", "/api/rebuild", body={})
        doc = json.loads(body)
        assert status == 200, doc
        assert doc["names"] == [NAME] and not doc["failed"]
        manifest = json.loads((rig_dir / "rig.json").read_text())
        assert manifest["resolution"] == RESOLUTION and manifest["expressions"] == [NAME]
    finally:
        srv.stop()
    plain = EditorServer(session).start()  # without a rig folder: no rebuild
    try:
        assert _request(plain, "POST", "/api/rebuild", body={})[0] == 404
    finally:
        plain.stop()
