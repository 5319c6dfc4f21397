"""The editor's page in a real headless browser (Chromium + Playwright): tools, undo, save, views."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from _editor import RESOLUTION

from _browser import open_viewer
from scanrig.correspond import load_edits

NAME = "jawOpen"


@pytest.fixture()
def page(browser, server, session, scans):
    session.reload(NAME)
    page, log = open_viewer(browser, server.url, width=1500, height=800)
    yield page, log
    page.close()
    (scans / f"{NAME}.edits.json").unlink(missing_ok=True)
    session.reload(NAME)


def _idle(page, condition="true"):
    page.wait_for_function(f"window.scanrig.busy === 0 && ({condition})", timeout=60_000)


def _at(page, pane, x, y):
    p = page.evaluate("([pane, x, y]) => window.scanrig.mapToClient(pane, x, y)", [pane, float(x), float(y)])
    return p["x"], p["y"]


def _canvas(page, pane):
    png = page.locator(f"#{pane}").screenshot()
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)


def _place_chin_pin(page, session):
    """Place one pin with the pin tool (just above the chin), wait for its solve; its map pixels
    ``(sx, sy)`` on the expression and ``(tx, ty)`` on the neutral."""
    tx, ty = np.rint(session.neutral.landmarks_xy[8] + [0, -10])  # the chin
    sx, sy = np.rint(session.prepared(NAME)[1][8] + [0, -4])
    page.click("button[data-tool=pin]")
    page.mouse.click(*_at(page, "source", sx, sy))
    page.mouse.click(*_at(page, "target", tx, ty))
    _idle(page, "window.scanrig.state.solve && window.scanrig.state.solve.pins.count === 1")
    return sx, sy, tx, ty


def test_pin_paint_undo_save_in_the_page(page, session, scans):
    page, log = page
    sx, sy, tx, ty = _place_chin_pin(page, session)
    pin = page.evaluate("window.scanrig.state.edits.pins[0]")
    # the page speaks the edits file's convention: u = (x + 0.5) / W (to a screen pixel's precision)
    tol = 1.0 / RESOLUTION
    assert np.allclose(pin["source"], [(sx + 0.5) / RESOLUTION, (sy + 0.5) / RESOLUTION], atol=tol)
    assert np.allclose(pin["target"], [(tx + 0.5) / RESOLUTION, (ty + 0.5) / RESOLUTION], atol=tol)
    assert session.get(NAME).current["edits"]["pins"][0] == pin  # what the server holds

    # paint a stroke on the neutral: an occlusion polygon there, no confidence under it
    mx, my = np.rint(session.neutral.landmarks_xy[48])
    page.click("button[data-tool=paint]")
    page.fill("#brush", "6")
    page.mouse.move(*_at(page, "target", mx, my))
    page.mouse.down()
    page.mouse.move(*_at(page, "target", mx + 8, my), steps=6)
    page.mouse.up()
    _idle(page, "window.scanrig.state.edits.occlusion.target.length > 0 && window.scanrig.state.step === 2")
    conf = session.solve(NAME).confidence
    assert conf[int(my), int(mx):int(mx) + 9].max() == 0.0

    page.click("#undo")
    _idle(page, "window.scanrig.state.step === 1")
    assert page.evaluate("window.scanrig.state.edits.occlusion.target.length") == 0
    assert session.solve(NAME).confidence[int(my), int(mx):int(mx) + 9].max() > 0.0
    page.click("#redo")
    _idle(page, "window.scanrig.state.step === 2")
    page.click("#undo")
    _idle(page, "window.scanrig.state.step === 1")

    assert not (scans / f"{NAME}.edits.json").exists()
    page.click("#save")
    _idle(page, "!window.scanrig.state.dirty")
    saved = load_edits(scans / f"{NAME}.edits.json")
    assert len(saved.pins) == 1 and not saved.occlusion_target
    assert log.errors == []


def test_a_pin_is_moved_by_dragging_either_end(page, session):
    page, log = page
    sx, sy, tx, ty = _place_chin_pin(page, session)
    step = page.evaluate("window.scanrig.state.step")

    page.click("button[data-tool=pin-move]")
    nx, ny = tx + 6, ty - 4  # the target end dragged 6 px right, 4 px up on the neutral
    page.mouse.move(*_at(page, "target", tx, ty))
    page.mouse.down()
    page.mouse.move(*_at(page, "target", nx, ny), steps=5)
    page.mouse.up()
    _idle(page, f"window.scanrig.state.step === {step + 1}")
    pin = session.get(NAME).current["edits"]["pins"][0]
    tol = 1.0 / RESOLUTION
    assert len(session.get(NAME).current["edits"]["pins"]) == 1  # moved, not added
    assert np.allclose(pin["target"], [(nx + 0.5) / RESOLUTION, (ny + 0.5) / RESOLUTION], atol=tol)
    assert np.allclose(pin["source"], [(sx + 0.5) / RESOLUTION, (sy + 0.5) / RESOLUTION], atol=tol)
    # the warp follows the pin: the neutral pixel at the new target reads the pinned source point
    got = session.solve(NAME).source_xy[int(ny), int(nx)]
    assert np.hypot(*(got - [sx, sy])) < 1.5

    page.mouse.move(*_at(page, "source", sx, sy))  # and the source end, on the expression
    page.mouse.down()
    page.mouse.move(*_at(page, "source", sx - 3, sy + 2), steps=3)
    page.mouse.up()
    _idle(page, f"window.scanrig.state.step === {step + 2}")
    pin = session.get(NAME).current["edits"]["pins"][0]
    assert np.allclose(pin["source"], [(sx - 3 + 0.5) / RESOLUTION, (sy + 2 + 0.5) / RESOLUTION], atol=tol)
    page.click("#undo")
    _idle(page, f"window.scanrig.state.step === {step + 1}")
    assert np.allclose(session.get(NAME).current["edits"]["pins"][0]["source"],
                       [(sx + 0.5) / RESOLUTION, (sy + 0.5) / RESOLUTION], atol=tol)
    assert log.errors == []


def test_compare_views_differ_and_zoom(page):
    page, log = page
    page.select_option("#mode", "neutral")
    neutral = _canvas(page, "compare")
    page.select_option("#mode", "warped")
    warped = _canvas(page, "compare")
    page.select_option("#mode", "difference")
    diff = _canvas(page, "compare")
    changed = np.abs(neutral.astype(int) - warped.astype(int)).max(axis=2) > 30
    assert changed.mean() > 0.01  # the jaw moved: the warped expression is not the neutral
    assert np.abs(diff.astype(int) - neutral.astype(int)).max(axis=2).mean() > 10
    before = page.evaluate("window.scanrig.mapToClient('target', 128, 128)")
    box = page.locator("#target").bounding_box()
    page.mouse.move(box["x"] + 10, box["y"] + 10)
    page.mouse.wheel(0, -400)
    after = page.evaluate("window.scanrig.mapToClient('target', 128, 128)")
    assert np.hypot(after["x"] - before["x"], after["y"] - before["y"]) > 20  # zoomed about the cursor
    assert log.errors == []


def test_the_3d_preview_follows_each_solve(page, session):
    page, log = page
    _idle(page, "window.scanrig.preview && window.scanrig.preview.version === window.scanrig.state.solve.version")
    first = page.evaluate("window.scanrig.preview.version")
    assert page.evaluate("window.scanrig.preview.name") == NAME
    cyl = session.neutral.cylinder
    pixels = _canvas(page, "preview")
    assert pixels.reshape(-1, 3).std(axis=0).max() > 20  # a shaded face, not a blank canvas

    _place_chin_pin(page, session)  # a pin re-solves: the preview follows
    _idle(page, f"window.scanrig.state.solve.version > {first} && "
                "window.scanrig.preview.version === window.scanrig.state.solve.version")
    shape = (session.solve(NAME).shape_mm - cyl.origin) @ cyl.rotation
    for v in (0, len(shape) // 2, len(shape) - 1):
        assert np.allclose(page.evaluate(f"window.scanrig.preview.vertex({v})"), shape[v], atol=1e-3)
    top = np.linalg.norm(session.solve(NAME).shape_mm - session.neutral.artist.vertices, axis=1).max()
    assert page.evaluate("window.scanrig.preview.maxDisplacementMm") == pytest.approx(top, rel=1e-4)
    assert "mm" in page.inner_text("#preview-legend")
    assert log.errors == [] and page.evaluate("window.scanrig.previewError || null") is None


def test_a_refused_edit_shows_the_file_and_entry(page, scans):
    page, log = page
    page.evaluate("window.scanrig.run('edits', {edits: {pins: [{source: [0.5, 1.5], target: [0.5, 0.5]}]}})")
    _idle(page, "window.scanrig.lastError")
    text = page.inner_text("#error")
    assert str(scans / f"{NAME}.edits.json") in text and "pins[0].source" in text


def test_landmark_drag_and_a_bad_file_in_the_page(page, session, scans):
    page, log = page
    x, y = page.evaluate("window.scanrig.state.landmarks[57]")
    page.click("button[data-tool=lm-move]")
    page.mouse.move(*_at(page, "source", x, y))
    page.mouse.down()
    page.mouse.move(*_at(page, "source", x, y + 4), steps=4)
    page.mouse.up()
    _idle(page, "window.scanrig.state.step === 1")
    nx, ny = page.evaluate("window.scanrig.state.landmarks[57]")
    assert abs(nx - x) < 1.0 and abs(ny - (y + 4)) < 1.0  # within a screen pixel of where it was dropped
    assert abs(session.prepared(NAME)[1][57][1] - ny) < 1.0  # the server re-aligned with it

    path = scans / f"{NAME}.edits.json"
    path.write_text('{"pins": [{"source": [0.5, 0.5], "target": [0.5, 2]}]}')
    page.click("#reload")
    _idle(page, "window.scanrig.state.error")
    text = page.inner_text("#error")
    assert str(path) in text and "pins[0].target" in text
    assert page.is_disabled("#save")
    assert log.errors == []
