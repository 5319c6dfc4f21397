"""The viewer in a real headless browser (Chromium + Playwright, WebGL2 on SwiftShader).

The page must load the rig, change the rendered pixels where a moved expression
moves (and, with masks on, nowhere else), follow weights streamed over the
WebSocket, and log no console errors; the server must serve only its own files.
"""

from __future__ import annotations

import http.client
import json
import time

import cv2
import numpy as np
import pytest

from _browser import canvas_pixels, open_viewer
from scanrig.rig import Rig
from scanrig.viewer import ViewerServer
from scanrig.viewer import websocket as ws

THRESH = 12  # grey-level change that counts as "changed" (SwiftShader renders are deterministic)


@pytest.fixture(scope="module")
def rig(grid_rig_dir):
    return Rig.load(grid_rig_dir)


@pytest.fixture(scope="module")
def server(grid_rig_dir):
    srv = ViewerServer(grid_rig_dir).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def viewer(browser, server):
    page, log = open_viewer(browser, server.url)
    yield page, log
    page.close()


def _changed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(a.astype(np.int16) - b.astype(np.int16)).max(axis=2) > THRESH


def _region(page, rig: Rig, vertex_sel: np.ndarray, shape, *, k: int | None = None, radius: int = 7) -> np.ndarray:
    """Pixels within ``radius`` of the selected vertices, at rest and (for expression k) displaced."""
    pts = [rig.neutral[vertex_sel]]
    if k is not None:
        pts.append(rig.shapes[k][vertex_sel])
    img = np.zeros(shape[:2], np.uint8)
    for p in pts:
        xy = np.asarray(page.evaluate("(p) => window.scanrig.project(p)", (p * 0.001).tolist()))
        for x, y in np.rint(xy).astype(int):
            cv2.circle(img, (int(x), int(y)), radius, 1, -1)
    return img > 0


def _texture_change_at_vertices(rig: Rig, k: int, masked: bool) -> np.ndarray:
    from scanrig.masks import sample_image

    d = np.abs(rig.textures[k] / np.float32(255) - rig.neutral_texture / np.float32(255)).max(axis=2)
    if masked:
        d = d * rig.texture_mask(k)
    return sample_image(d, rig.uv)


def _set_slider(page, name: str, value: float) -> None:
    page.evaluate("""([name, value]) => {
        const el = document.querySelector(`input[data-name="${name}"]`);
        el.value = value; el.dispatchEvent(new Event('input', {bubbles: true}));
        window.scanrig.render();
    }""", [name, value])


def _reset(page) -> None:
    page.evaluate("window.scanrig.setOption('masks', true); window.scanrig.setOption('texture', true);"
                  "window.scanrig.setOption('wireframe', false); window.scanrig.setOption('compare', false);"
                  "window.scanrig.setWeights(new Array(window.scanrig.count).fill(0))")


def test_page_loads_the_rig(viewer, rig):
    page, log = viewer
    info = page.evaluate("({names: window.scanrig.names, count: window.scanrig.count, "
                         "masks: window.scanrig.hasMasks, size: window.scanrig.textureSize})")
    assert info["names"] == rig.names
    assert info["masks"] is True
    assert info["size"] == rig.neutral_texture.shape[0]
    # every expression has a slider, labelled with its mask regions
    assert page.locator("#sliders input[type=range]").count() == len(rig.names)
    assert "eye_L" in page.locator(".slider").nth(rig.names.index("leaky")).inner_text()
    assert page.locator("#VRButton").count() == 1  # three.js VRButton ("Enter VR" on a headset)
    img = canvas_pixels(page)
    assert img.std() > 10, "the canvas is blank"


def test_slider_changes_pixels_where_the_expression_moves_and_not_elsewhere(viewer, rig):
    page, log = viewer
    _reset(page)
    k = rig.names.index("leaky")  # moves the left eye and the mouth; its mask: the left eye only
    base = canvas_pixels(page)
    _set_slider(page, "leaky", 1.0)
    assert page.evaluate("window.scanrig.getWeights()")[k] == pytest.approx(1.0)
    moved = canvas_pixels(page)
    changed = _changed(base, moved)

    m = rig.vertex_masks()[k]
    delta = np.linalg.norm(rig.shapes[k] - rig.neutral, axis=1)
    active = (m * delta > 0.05) | (_texture_change_at_vertices(rig, k, True) > 3 / 255)
    expected = _region(page, rig, active, changed.shape, k=k)
    elsewhere = (delta > 1.0) & (m < 0.01)  # the mouth: moves in the scan, masked out
    assert elsewhere.sum() > 50
    masked_out = _region(page, rig, elsewhere, changed.shape, k=k) & ~expected

    assert changed.sum() > 300, "moving the slider changed (almost) nothing"
    assert (changed & expected).sum() > 0.98 * changed.sum(), "pixels changed outside the expression's mask"
    assert (changed & masked_out).sum() == 0, "the masked-out mouth moved with masks on"

    # masks off: the full expression (equation 1) moves the mouth too
    page.evaluate("window.scanrig.setOption('masks', false)")
    unmasked = canvas_pixels(page)
    changed_off = _changed(base, unmasked)
    assert (changed_off & masked_out).sum() > 200
    page.evaluate("window.scanrig.setOption('masks', true)")
    assert np.array_equal(canvas_pixels(page), moved)


def test_texture_alone_is_blended_on_the_gpu(viewer, rig):
    """With textures on, a weight changes colours (not just positions) inside the mask."""
    page, log = viewer
    _reset(page)
    base = canvas_pixels(page)
    page.evaluate("window.scanrig.setOption('texture', false)")
    flat = canvas_pixels(page)
    assert _changed(base, flat).sum() > 1000
    _set_slider(page, "mouthSmile", 1.0)
    flat_smile = canvas_pixels(page)
    page.evaluate("window.scanrig.setOption('texture', true)")
    tex_smile = canvas_pixels(page)
    geo_only = _changed(flat, flat_smile).sum()
    with_tex = _changed(base, tex_smile).sum()
    assert with_tex > geo_only, "the expression texture did not change the colours"


def test_toggles_wireframe_and_side_by_side(viewer):
    page, log = viewer
    _reset(page)
    base = canvas_pixels(page)
    page.evaluate("window.scanrig.setOption('wireframe', true)")
    wire = canvas_pixels(page)
    assert _changed(base, wire).sum() > 1000
    page.evaluate("window.scanrig.setOption('wireframe', false); window.scanrig.setOption('compare', true)")
    page.evaluate("window.scanrig.select(window.scanrig.names.indexOf('jawOpen'))")
    time.sleep(0.2)
    page.evaluate("window.scanrig.render()")
    both = canvas_pixels(page)
    h, w = both.shape[:2]
    left, right = both[:, : w // 2], both[:, w // 2:]
    assert _changed(left, right[:, : left.shape[1]]).sum() > 200  # right: jawOpen at full weight
    assert "jawOpen" in page.locator("#compare-label").inner_text()
    page.evaluate("window.scanrig.setOption('compare', false)")


def test_streamed_weights_change_the_render(viewer, server, rig):
    page, log = viewer
    _reset(page)
    base = canvas_pixels(page)
    page.wait_for_function("window.scanrig.connected === true", timeout=10_000)
    n0 = page.evaluate("window.scanrig.messages")
    # from the server process (what `scanrig puppet` does in-process)...
    assert server.publish_weights({"jawOpen": 0.9}, frame=1) >= 1
    page.wait_for_function(f"window.scanrig.messages > {n0}", timeout=10_000)
    page.evaluate("window.scanrig.render()")
    w = page.evaluate("window.scanrig.getWeights()")
    assert w[rig.names.index("jawOpen")] == pytest.approx(0.9, abs=1e-4)
    assert _changed(base, canvas_pixels(page)).sum() > 300
    assert "frame 1" in page.locator("#live").inner_text()
    # ...and from another client (a puppeteer in another process), by ARKit's other spelling
    client = ws.connect(server.ws_url)
    try:
        n1 = page.evaluate("window.scanrig.messages")
        client.send_text(json.dumps({"type": "weights", "weights": {"eyeBlinkLeft": 0.7, "jawOpen": 0.0}}))
        page.wait_for_function(f"window.scanrig.messages > {n1}", timeout=10_000)
    finally:
        client.close()
    w = page.evaluate("window.scanrig.getWeights()")
    assert w[rig.names.index("eyeBlink_L")] == pytest.approx(0.7, abs=1e-4)
    assert w[rig.names.index("jawOpen")] == 0


def test_no_console_errors(viewer):
    page, log = viewer
    page.evaluate("window.scanrig.render()")
    assert log.errors == []


# -- the server ---------------------------------------------------------------------------

def _get(server, path: str, host: str | None = None):
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    conn.putrequest("GET", path, skip_host=True, skip_accept_encoding=True)
    conn.putheader("Host", host or f"127.0.0.1:{server.port}")
    conn.endheaders()
    r = conn.getresponse()
    body = r.read()
    conn.close()
    return r.status, body


def test_server_serves_its_files(server, grid_rig_dir):
    assert server.host == "127.0.0.1"
    status, body = _get(server, "/")
    assert status == 200 and b"viewer.js" in body
    assert _get(server, "/static/viewer.js")[0] == 200
    assert _get(server, "/vendor/three/build/three.module.min.js")[0] == 200
    assert _get(server, "/vendor/three/examples/jsm/loaders/GLTFLoader.js")[0] == 200
    status, body = _get(server, "/rig/rig.glb")
    assert status == 200 and body == (grid_rig_dir / "rig.glb").read_bytes()
    status, body = _get(server, "/api/manifest.json")
    assert status == 200 and json.loads(body)["names"][0] == "eyeBlink_L"


def test_a_masked_rig_glb_is_served_raw_for_the_page_to_mask(grid_rig_dir, tmp_path):
    """``scanrig build`` writes rig.glb with the masks applied; the page masks the deltas itself
    (and turns the masks off), so the server gives it the raw deltas, made from shapes/."""
    import shutil

    from scanrig import export
    from scanrig.viewer.server import _glb_deltas

    rig_dir = tmp_path / "rig"
    shutil.copytree(grid_rig_dir, rig_dir)
    rig = Rig.load(rig_dir)
    export.write_glb(rig_dir / "rig.glb", rig, masked=True)
    assert _glb_deltas(rig_dir / "rig.glb") == "masked"
    with ViewerServer(rig_dir) as srv:
        status, body = _get(srv, "/rig/rig.glb")
    assert status == 200 and body == export.glb_bytes(rig, masked=False)
    assert body != (rig_dir / "rig.glb").read_bytes()


@pytest.mark.parametrize("path", [
    "/static/../server.py", "/static/%2e%2e/server.py", "/static/..%2fserver.py", "/static/",
    "/vendor/three/package.json", "/vendor/three/../gltf-validator/package.json",
    "/vendor/three/build/../package.json", "/vendor/three/examples/jsm/../../../../../../etc/passwd",
    "/vendor/three/examples/jsm/%2e%2e/%2e%2e/package.json", "/vendor/three/src/Three.js",
    "/rig/rig.json", "/rig/../rig.json", "/rig/shapes/neutral.obj", "/rig/%2e%2e/rig.json",
    "/api/scan/../../rig.json.bin", "/api/scan/neutral.bin", "//etc/passwd", "/static/viewer.js%00.png",
    "/static\\..\\server.py", "/etc/passwd",
])
def test_server_refuses_other_paths(server, path):
    status, body = _get(server, path)
    assert status == 404, (path, status)
    assert b"root:" not in body


def test_server_refuses_foreign_hosts_and_origins(server):
    assert _get(server, "/", host="evil.example:80")[0] == 403  # DNS rebinding
    assert _get(server, "/", host=f"localhost:{server.port}")[0] == 200
    with pytest.raises(ConnectionError):
        ws.connect(server.ws_url, origin="http://evil.example")
    ws.connect(server.ws_url, origin=server.url.rstrip("/")).close()
