"""core.fileio: PNG encoding round trip and JSON-able values."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from scanrig.core import jsonable, png_bytes, read_image, write_png


def test_jsonable_gives_strict_json():
    value = {1: np.float32(0.5), "a": (np.int64(3), np.bool_(True)), "nan": float("nan"),
             "arr": np.array([[1.0, np.inf]]), "p": Path("x/y")}
    out = jsonable(value)
    assert out == {"1": 0.5, "a": [3, True], "nan": None, "arr": [[1.0, None]], "p": "x/y"}
    json.dumps(out, allow_nan=False)


def test_png_round_trip_in_rgb_order(tmp_path):
    image = np.zeros((4, 5, 3), np.float32)
    image[..., 0] = 1.0  # red
    image[1, 2] = (0.0, 0.0, 1.0)
    write_png(tmp_path / "x.png", image)
    back = read_image(tmp_path / "x.png")
    np.testing.assert_array_equal(back, image)
    assert png_bytes(image) == (tmp_path / "x.png").read_bytes()


def test_atomic_writes_get_the_umask_mode_not_mkstemps_0600(tmp_path):
    import os

    from scanrig.core import write_text

    umask = os.umask(0)
    os.umask(umask)
    out = tmp_path / "rig.json"
    write_text(out, "{}")
    assert out.stat().st_mode & 0o777 == 0o666 & ~umask
    out.chmod(0o640)  # replacing a file keeps the mode its owner gave it
    write_text(out, "{ }")
    assert out.stat().st_mode & 0o777 == 0o640


def test_errors_survive_being_sent_between_processes():
    """scanrig batch sends errors from Dask workers: they must unpickle as what was raised."""
    import pickle

    from scanrig.core import InputError, StageError

    for err in (InputError("scans/jawOpen.obj", "truncated"), StageError(None, "no face found")):
        back = pickle.loads(pickle.dumps(err))
        assert type(back) is type(err) and str(back) == str(err)
        assert back.path == err.path and back.problem == err.problem
