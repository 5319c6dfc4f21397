"""Stage 1: loading and validating scans, and the textured-OBJ writer."""

import numpy as np
import pytest
import trimesh

from scanrig.core import InputError
from scanrig.scans import find_scans, load_scan, write_textured_obj


def _quad(tmp_path, name="neutral", **kw):
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    uv = v[:, :2]
    tex = np.zeros((8, 8, 3), np.float32)
    tex[:, 4:] = 1.0
    write_textured_obj(tmp_path / f"{name}.obj", kw.get("vertices", v), f, uv, tex)
    return tmp_path / f"{name}.obj"


def test_textured_obj_round_trips(tmp_path):
    path = _quad(tmp_path)
    scan = load_scan(path)
    assert scan.name == "neutral" and scan.has_texture
    assert scan.vertices.shape == (4, 3) and scan.faces.shape == (2, 3)
    assert scan.texture.shape == (8, 8, 3) and scan.texture[:, 4:].min() == 1.0
    assert not list(tmp_path.glob(".*tmp*")), "temporary files left behind"


def test_vertex_coloured_ply_loads(tmp_path):
    mesh = trimesh.Trimesh(np.random.default_rng(0).random((10, 3)), [[0, 1, 2], [3, 4, 5]], process=False)
    mesh.visual.vertex_colors = np.full((10, 4), 200, np.uint8)
    mesh.export(tmp_path / "smile.ply")
    scan = load_scan(tmp_path / "smile.ply")
    assert scan.vertex_colors is not None and np.allclose(scan.vertex_colors, 200 / 255)


@pytest.mark.parametrize("problem", ["missing_texture", "corrupt_texture", "missing_mtl", "no_colour",
                                     "nan", "no_faces", "not_a_mesh"])
def test_bad_scans_give_errors_naming_the_file(tmp_path, problem):
    path = _quad(tmp_path)
    text = path.read_text()
    if problem == "missing_texture":
        (tmp_path / "neutral.png").unlink()
        match = "texture image 'neutral.png'.*not found"
    elif problem == "corrupt_texture":
        (tmp_path / "neutral.png").write_bytes(b"not a png")
        match = "neutral.png: not a readable image"
    elif problem == "missing_mtl":
        (tmp_path / "neutral.mtl").unlink()
        match = "material library 'neutral.mtl' not found"
    elif problem == "no_colour":
        path.write_text("\n".join(line for line in text.splitlines() if not line.startswith(("mtllib", "usemtl"))))
        match = "no texture and no vertex colours"
    elif problem == "nan":
        path.write_text(text.replace("v 1.000000 0.000000", "v nan 0.000000", 1))
        match = "NaN or infinite"
    elif problem == "no_faces":
        path.write_text("\n".join(line for line in text.splitlines() if not line.startswith("f ")))
        match = "no triangle geometry"
    else:
        path.write_text("this is not an OBJ at all\n\x00\x01")
        match = "neutral.obj"
    with pytest.raises(InputError, match=match) as info:
        load_scan(path)
    assert str(info.value).startswith(str(tmp_path / "neutral."))  # names the scan (or its texture)


def test_find_scans_rejects_duplicate_names_and_empty_folders(tmp_path):
    with pytest.raises(InputError, match="not found"):
        find_scans(tmp_path / "missing")
    with pytest.raises(InputError, match="no scans found"):
        find_scans(tmp_path)
    _quad(tmp_path, "smile")
    (tmp_path / "smile.ply").write_bytes(b"ply\n")
    with pytest.raises(InputError, match="two scans are named 'smile'"):
        find_scans(tmp_path)
