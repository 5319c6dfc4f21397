"""Headless Chromium (Debian's ``chromium`` package) driven by Playwright, for the viewer tests.

Never ``playwright install``: the system browser is used through ``executable_path``
(``$SCANRIG_CHROMIUM`` or ``/usr/bin/chromium``), with WebGL2 on SwiftShader and
no network access of its own.  Missing browser or Playwright: the test skips on a
user's machine and fails under ``CI=true``.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from _ci import unavailable

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run", "--use-angle=swiftshader",
                 "--enable-unsafe-swiftshader", "--disable-dev-shm-usage"]


def chromium_path() -> str:
    env = os.environ.get("SCANRIG_CHROMIUM")
    for cand in ([env] if env else []) + ["/usr/bin/chromium", shutil.which("chromium") or ""]:
        if cand and Path(cand).is_file():
            return cand
    message = "Chromium not found (apt-get install chromium, or set SCANRIG_CHROMIUM)"
    unavailable(message)


def launch(playwright):
    return playwright.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS, headless=True)


def sync_playwright():
    try:
        from playwright.sync_api import sync_playwright as sp
    except ImportError:
        message = "Playwright for Python is not installed (pip install -e '.[test]')"
        unavailable(message)
    return sp()


class PageLog:
    """Console messages and page errors of a page."""

    def __init__(self, page):
        self.entries: list[tuple[str, str]] = []
        page.on("console", lambda m: self.entries.append((m.type, m.text)))
        page.on("pageerror", lambda e: self.entries.append(("pageerror", str(e))))

    @property
    def errors(self) -> list[str]:
        return [t for kind, t in self.entries if kind in ("error", "pageerror")]


def open_viewer(browser, url: str, *, width: int = 800, height: int = 600, timeout: float = 90_000):
    page = browser.new_page(viewport={"width": width, "height": height})
    log = PageLog(page)
    page.goto(url)
    page.wait_for_function("window.scanrig && (window.scanrig.ready || window.scanrig.error)", timeout=timeout)
    err = page.evaluate("window.scanrig.error")
    assert err is None, f"viewer failed: {err}; console: {log.entries}"
    return page, log


def canvas_pixels(page):
    """The canvas as an (H, W, 3) uint8 array (a screenshot of the element)."""
    import cv2
    import numpy as np

    png = page.locator("#view canvas").screenshot()
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
