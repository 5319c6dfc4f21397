"""Shared test fixtures.

Data from ``../shared`` (beside the checkout) is read in place, never copied.
Where it is absent, tests that need it skip with a clear message, except under
``CI=true``, where its absence fails the run loudly.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from _ci import unavailable

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SCANRIG_SHARED_DIR", REPO.parent / "shared"))
ICT_DIR = Path(os.environ.get("SCANRIG_ICT_DIR", SHARED / "data" / "ict-facekit"))


def _require(path: Path, what: str) -> Path:
    if path.exists():
        return path
    message = f"{what} not found at {path} (set SCANRIG_SHARED_DIR or place ../shared beside the checkout)"
    unavailable(message)


@pytest.fixture(scope="session")
def ict_dir() -> Path:
    """Folder of the ICT-FaceKit model (``ict_facekit.npz``)."""
    return _require(ICT_DIR / "ict_facekit.npz", "ICT-FaceKit data").parent


@pytest.fixture(scope="module")
def browser():
    """Headless Chromium (tests/_browser.py), one per test module."""
    from _browser import launch, sync_playwright

    with sync_playwright() as p:
        b = launch(p)
        yield b
        b.close()
