"""Stage 1: loading and validating scans, and the textured-OBJ writer."""

import warnings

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


@pytest.mark.parametrize("cut", ["vertex", "uv", "face"])
def test_truncated_obj_is_reported_as_truncated(tmp_path, cut):
    """Issue 13.5: an OBJ cut short mid-record said "has no texture and no vertex colours", with
    numpy's "All-NaN slice" warning leaking out; it must say it is truncated, and where."""
    path = _quad(tmp_path)
    text = path.read_text()
    tag = {"vertex": "v 1.000000 1.000000", "uv": "vt 1.0000000", "face": "f 1/1 3/"}[cut]
    path.write_text(text[:text.index(tag) + len(tag)])  # as an interrupted copy leaves it: no final newline
    lineno = text[:text.index(tag)].count("\n") + 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no third-party warning may reach the user
        with pytest.raises(InputError, match=rf"truncated: the file ends in the middle of line {lineno} ") as info:
            load_scan(path)
    assert str(info.value).startswith(str(path)) and "no texture" not in str(info.value)


def test_damaged_obj_record_names_the_line(tmp_path):
    path = _quad(tmp_path)
    lines = path.read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith("v "))
    lines[k] = "v 1.0 oops 0.0"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=rf"damaged: line {k + 1} \('v 1.0 oops 0.0'\).*a vertex needs 3 numbers"):
        load_scan(path)


def test_faces_beyond_the_vertices_are_an_error(tmp_path):
    """A PLY whose faces name vertices that do not exist (trimesh loads it as is)."""
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    mesh = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)
    mesh.visual.vertex_colors = np.full((4, 4), 200, np.uint8)
    mesh.faces = np.array([[0, 1, 2], [0, 2, 9]])
    mesh.export(tmp_path / "smile.ply")
    with pytest.raises(InputError, match=r"smile.ply: damaged: has faces referring to vertices that do not exist \(it has 4 vertices\)"):
        load_scan(tmp_path / "smile.ply")


def test_material_libraries_are_found_by_line(tmp_path):
    """``mtllib`` records, the whole rest of the line one name; comments and look-alikes are not."""
    from scanrig.scans import mtl_texture_names, obj_material_libraries

    text = ("# mtllib commented.mtl\nmtllib a.mtl\nv 1 2 3\n  mtllib  my scan.mtl  \r\nmtllibx.mtl\n"
            "mtllib   \nxmtllib b.mtl\n\tmtllib\tlast.mtl")
    assert obj_material_libraries(text) == ["a.mtl", "my scan.mtl", "last.mtl"]
    assert obj_material_libraries("v 1 2 3\n") == []
    assert mtl_texture_names("newmtl m\nmap_Kd -bm 0.5 skin.png\n map_Kd b.png\n") == ["skin.png", "b.png"]


def _grid_obj(tmp_path, n=120):
    """A textured grid of n x n vertices as write_textured_obj writes it (one index per corner)."""
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    verts = np.stack([u.ravel() * 100, v.ravel() * 80, np.sin(u.ravel() * 3) * 10], 1)
    ids = np.arange(n * n).reshape(n, n)
    a, b, c, d = ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel(), ids[1:, :-1].ravel(), ids[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])
    tex = np.random.default_rng(1).random((64, 48, 3)).astype(np.float32)
    path = tmp_path / "grid.obj"
    write_textured_obj(path, verts, faces, np.stack([u.ravel(), v.ravel()], 1), tex)
    return path


@pytest.mark.parametrize("layout", ["as_written", "crlf", "unused_last", "split_uv", "quads", "normals", "comment_inside",
                                    "two_objects", "unused_inside"])
def test_obj_reader_fast_path_equals_trimesh_and_declines_other_layouts(tmp_path, monkeypatch, layout):
    """The common one-index OBJ is read with numpy; every other layout falls to trimesh.  Either
    way the scan is the one trimesh reads, array for array."""
    import scanrig.scans as scans

    path = _grid_obj(tmp_path)
    text = path.read_text()
    lines = text.splitlines()
    if layout == "crlf":
        text = "\r\n".join(lines) + "\r\n"
    elif layout == "split_uv":  # one corner's texture index differs from its vertex index (a UV seam)
        first_f = next(i for i, line in enumerate(lines) if line.startswith("f "))
        a, b, c = (corner.split("/")[0] for corner in lines[first_f][2:].split())
        lines[first_f] = f"f {a}/{b} {b}/{b} {c}/{c}"
        text = "\n".join(lines) + "\n"
    elif layout == "unused_last":  # a vertex after the last one any face uses (trimesh drops it)
        last_v = max(i for i, line in enumerate(lines) if line.startswith("v "))
        lines.insert(last_v + 1, "v 1 2 3")
        last_vt = max(i for i, line in enumerate(lines) if line.startswith("vt "))
        lines.insert(last_vt + 1, "vt 0.1 0.2")
        text = "\n".join(lines) + "\n"
    elif layout == "unused_inside":  # vertex 1 used by no face, vertices after it are
        lines = [line if not line.startswith("f ") else "f " + " ".join(
            "2/2" if c == "1/1" else c for c in line[2:].split()) for line in lines]
        text = "\n".join(lines) + "\n"
    elif layout == "quads":
        lines.append("f 1/1 2/2 122/122 121/121")
        text = "\n".join(lines) + "\n"
    elif layout == "normals":
        lines = [line if not line.startswith("f ") else "f " + " ".join(
            f"{c}/1" for c in line[2:].split()) for line in lines]  # v/vt/vn
        lines.insert(3, "vn 0 0 1")
        text = "\n".join(lines) + "\n"
    elif layout == "comment_inside":
        lines.insert(10, "# a comment between the vertices")
        text = "\n".join(lines) + "\n"
    elif layout == "two_objects":
        first_f = next(i for i, line in enumerate(lines) if line.startswith("f "))
        lines.insert(first_f + 100, "o second")
        text = "\n".join(lines) + "\n"
    path.write_text(text)
    fast = scans._read_simple_obj(path, path.read_text())
    assert (fast is not None) == (layout in ("as_written", "crlf", "unused_last"))
    monkeypatch.setattr(scans, "_read_simple_obj", lambda *_: None)
    try:
        want = load_scan(path)
    except InputError as error:  # trimesh cannot read it either: the fast path must not have
        assert fast is None and layout == "unused_inside", error
        return
    monkeypatch.undo()
    got = load_scan(path)
    for key in ("vertices", "faces", "uv", "texture"):
        a, b = getattr(got, key), getattr(want, key)
        assert a.dtype == b.dtype and np.array_equal(a, b), key
    assert got.vertices.shape[0] >= 120 * 120


def test_obj_number_parser_reads_what_python_reads_or_declines():
    """The OBJ reader's GIL-free parser: every number it reads equals Python's ``float`` (and
    so numpy's) bit for bit; what it cannot read exactly it declines (-1) for numpy to read."""
    from scanrig import scans

    parse = scans._obj_kernels().parse_numbers
    rng = np.random.default_rng(7)
    x = rng.standard_normal(3000) * 10.0 ** rng.integers(-9, 9, 3000)
    for fmt in ("%.6f", "%.9g", "%.3e", "%.8E", "%+.4f"):  # what scanners write: read in one pass
        tokens = [fmt % v for v in x]
        text = ("v " + " ".join(tokens) + "\r\n").encode()
        out = np.empty(len(tokens))
        assert parse(np.frombuffer(text, np.uint8), 0, len(text), out, False) == len(tokens), fmt
        assert np.array_equal(out.view(np.int64), np.array([float(t) for t in tokens]).view(np.int64)), fmt
    read = 0
    for token in ("%.15g" % v for v in x):  # 15 digits: read where 10 ** exponent is exact
        out = np.empty(1)
        if parse(np.frombuffer(token.encode(), np.uint8), 0, len(token), out, False) == 1:
            read += 1
            assert out.view(np.int64)[0] == np.float64(float(token)).view(np.int64), token
    assert read > 0.8 * len(x)
    for token in ("1.2345678901234567", "1e300", "nan", "1.5e", "-", "1,5", "3x"):
        text = f"v {token} 0 0".encode()
        assert parse(np.frombuffer(text, np.uint8), 0, len(text), np.empty(3), False) == -1, token
    faces = b"f 1/1 2/2 3/3\nf 3/3 2/2 4/4\n"
    out = np.empty(12)
    assert parse(np.frombuffer(faces, np.uint8), 0, len(faces), out, True) == 12
    assert out.tolist() == [1, 1, 2, 2, 3, 3, 3, 3, 2, 2, 4, 4]
    for bad in (b"f 1//1 2//2 3//3", b"f 1.5/1 2/2 3/3"):
        assert parse(np.frombuffer(bad, np.uint8), 0, len(bad), np.empty(6), True) == -1
    too_many = b"v 1 2 3 4"
    assert parse(np.frombuffer(too_many, np.uint8), 0, len(too_many), np.empty(3), False) == -1
