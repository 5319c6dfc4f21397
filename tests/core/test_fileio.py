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


def test_read_image_uint8_keeps_8_bits_and_rounds_16(tmp_path):
    import cv2

    from scanrig.core import read_image, read_image_uint8

    rgb = np.random.default_rng(1).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    np.testing.assert_array_equal(read_image_uint8(tmp_path / "a.png"), rgb)
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), rgb / np.float32(255))
    deep = np.minimum(rgb.astype(np.uint32) * 257 + 100, 65535).astype(np.uint16)  # a little above each level
    cv2.imwrite(str(tmp_path / "b.png"), cv2.cvtColor(deep, cv2.COLOR_RGB2BGR))
    np.testing.assert_array_equal(read_image_uint8(tmp_path / "b.png"), rgb)
    grey = rgb[..., 0]
    cv2.imwrite(str(tmp_path / "g.png"), grey)
    np.testing.assert_array_equal(read_image_uint8(tmp_path / "g.png"), np.repeat(grey[..., None], 3, 2))
