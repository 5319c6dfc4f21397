"""Fixtures of the viewer tests."""

from __future__ import annotations

import pytest

from _synthrig import make_grid_rig


@pytest.fixture(scope="module")
def grid_rig_dir(tmp_path_factory):
    """A small rig folder with masks (:func:`make_grid_rig`), one per test module."""
    out = tmp_path_factory.mktemp("gridrig")
    make_grid_rig(out)
    return out
