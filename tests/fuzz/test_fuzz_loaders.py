"""Fuzzing every loader of user files with malformed inputs (hypothesis).

Each loader gets inputs made from a VALID seed file written by scanrig's own
code (a textured OBJ, PLY, GLB, glTF, an EXR map file, the JSON side files, a
frames folder, a rig folder), then damaged: truncated at a random byte, bytes
overwritten, spans deleted, duplicated or inserted, lines deleted, duplicated or
swapped, numbers replaced by garbage, NaN or huge values, JSON values replaced
by the wrong types, keys removed or added; plus pure random bytes.

The contract checked for every case: the loader either returns a valid object
or raises a :class:`~scanrig.core.ScanrigError` whose message names the file
(by name).  Any other exception, a warning reaching the caller (warnings are
errors inside :func:`run_case`) or a case taking longer than the hypothesis
deadline fails.

Examples per loader: ``SCANRIG_FUZZ_EXAMPLES`` (default 120, the module then
runs in well under a minute); hypothesis is derandomised and keeps no example
database, so a run is reproducible.  The number of cases run is printed in the
closing note of the pytest run (see ``conftest.py``).
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import warnings
from datetime import timedelta
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from _synthrig import make_grid_rig
from scanrig.capture import open_frames
from scanrig.capture.frames import read_intrinsics
from scanrig.core import ScanrigError, read_obj
from scanrig.correspond import load_edits
from scanrig.landmarks import load_manual_landmarks
from scanrig.masks import load_overrides
from scanrig.mesh import load_artist_mesh
from scanrig.rig import Rig
from scanrig.scans import Scan, load_scan, write_textured_obj
from scanrig.unwrap import Cylinder, FaceMaps, read_maps, write_maps

from .conftest import CASES

EXAMPLES = int(os.environ.get("SCANRIG_FUZZ_EXAMPLES", "120"))
FUZZ = settings(max_examples=EXAMPLES, deadline=timedelta(seconds=5), derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large], print_blob=True)


# --------------------------------------------------------------------------- the contract

def run_case(loader: str, path: Path, call, *, names: tuple[str, ...] | None = None):
    """Run ``call()``; return its result, or None after a ScanrigError naming ``path``.

    ``names``: file names any one of which the error may name instead (a
    folder's loader may blame the frame that does not match the damaged
    intrinsics, say).  Warnings are errors here: none may reach the user.
    """
    CASES[loader] += 1
    allowed = (path.name,) + tuple(names or ())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            return call()
        except ScanrigError as exc:
            message = str(exc)
            assert any(n in message for n in allowed), f"error does not name {allowed}: {message}"
            assert "Traceback" not in message
            return None


# --------------------------------------------------------------------------- mutations

_GARBAGE = ["nan", "NaN", "inf", "-inf", "1e999", "-1e999", "", "x", "0x1f", "1,5", "--1", "1e", ".",
            "99999999999999999999999999", "9" * 5000, "-0", "\u0661", "\x00", "1/2/3", "//", "-2147483649", "4294967296"]
_INT_EDGES = [b"\x00\x00\x00\x00", b"\xff\xff\xff\xff", b"\xff\xff\xff\x7f", b"\x00\x00\x00\x80",
              b"\x00\x00\x80\x7f", b"\x00\x00\xc0\x7f", b"\x01\x00\x00\x00"]


@st.composite
def damaged_bytes(draw, seed: bytes, *, max_ops: int = 3) -> bytes:
    """``seed`` after one to ``max_ops`` byte-level edits (or, sometimes, random bytes)."""
    if draw(st.integers(0, 19)) == 0:
        return draw(st.binary(max_size=512))
    b = bytearray(seed)
    for _ in range(draw(st.integers(1, max_ops))):
        n = len(b)
        op = draw(st.sampled_from(["truncate", "overwrite", "delete", "duplicate", "insert", "edge"]))
        pos = draw(st.integers(0, max(n - 1, 0)))
        if op == "truncate":
            b = b[:pos]
        elif op == "overwrite" and n:
            for _ in range(draw(st.integers(1, 8))):
                b[draw(st.integers(0, n - 1))] = draw(st.integers(0, 255))
        elif op == "delete":
            del b[pos:pos + draw(st.integers(1, 64))]
        elif op == "duplicate":
            b[pos:pos] = b[pos:pos + draw(st.integers(1, 64))]
        elif op == "insert":
            b[pos:pos] = draw(st.binary(min_size=1, max_size=16))
        else:
            b[pos:pos + 4] = draw(st.sampled_from(_INT_EDGES))
    return bytes(b)


@st.composite
def damaged_text(draw, seed: str) -> bytes:
    """``seed`` (a line-based text file) after line- and token-level edits, sometimes byte-level ones."""
    lines = seed.splitlines()
    for _ in range(draw(st.integers(1, 4))):
        if not lines:
            break
        i = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(["delete", "duplicate", "swap", "cut", "token", "token_delete", "token_add"]))
        if op == "delete":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, lines[i])
        elif op == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        elif op == "cut":  # truncated mid-line: the typical interrupted download or copy
            lines = lines[:i] + [lines[i][:draw(st.integers(0, len(lines[i])))]]
        else:
            tokens = lines[i].split(" ")
            k = draw(st.integers(0, len(tokens) - 1))
            if op == "token":
                tokens[k] = draw(st.sampled_from(_GARBAGE) | st.text(max_size=6))
            elif op == "token_delete":
                del tokens[k]
            else:
                tokens.insert(k, draw(st.sampled_from(_GARBAGE)))
            lines[i] = " ".join(tokens)
    data = ("\n".join(lines) + "\n").encode("utf-8", errors="surrogatepass")
    if draw(st.integers(0, 4)) == 0:
        data = draw(damaged_bytes(data, max_ops=1))
    return data


_JSON_LEAF = (st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.sampled_from([10**400, -10**30])
              | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8))
_JSON = st.recursive(_JSON_LEAF, lambda inner: st.lists(inner, max_size=4)
                     | st.dictionaries(st.text(max_size=6), inner, max_size=4), max_leaves=8)


def _paths(doc, prefix=()):
    yield prefix
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _paths(v, prefix + (i,))


@st.composite
def damaged_json(draw, seed) -> bytes:
    """``seed`` (a JSON document) with values replaced by wrong types, keys removed or added,
    lists shortened or lengthened; serialised, then sometimes damaged as text."""
    doc = json.loads(json.dumps(seed))
    for _ in range(draw(st.integers(1, 3))):
        where = draw(st.sampled_from(list(_paths(doc))))
        if not where:
            doc = draw(_JSON) if draw(st.integers(0, 5)) == 0 else doc
            continue
        parent = doc
        for key in where[:-1]:
            parent = parent[key]
        key = where[-1]
        op = draw(st.sampled_from(["replace", "replace", "delete", "add", "duplicate", "wrap"]))
        if op == "replace":
            parent[key] = draw(_JSON)
        elif op == "delete":
            del parent[key]
        elif op == "add":
            if isinstance(parent, dict):
                parent[draw(st.text(max_size=6))] = draw(_JSON)
            else:
                parent.insert(key, draw(_JSON))
        elif op == "duplicate" and isinstance(parent, list):
            parent.insert(key, parent[key])
        else:
            parent[key] = [parent[key]]
    text = json.dumps(doc)  # NaN, Infinity and 10**400 go through as JSON text
    if draw(st.integers(0, 3)) == 0:
        return draw(damaged_text(text)) if draw(st.booleans()) else draw(damaged_bytes(text.encode()))
    return text.encode()


# --------------------------------------------------------------------------- seeds

def _grid_mesh(n=5):
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    v = np.stack([x.ravel(), y.ravel(), 0.1 * np.sin(3 * x.ravel())], 1)
    ids = np.arange(n * n).reshape(n, n)
    a, b, c, d = ids[:-1, :-1], ids[:-1, 1:], ids[1:, :-1], ids[1:, 1:]
    f = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    return v, f


class _Seeds(dict):
    def __repr__(self):  # hypothesis prints the arguments of a failing case: keep the seeds out of it
        return "<seed files>"


@pytest.fixture(scope="module")
def seeds(tmp_path_factory) -> dict:
    """Valid seed files, each checked to load before it is damaged."""
    import trimesh  # heavy: trimesh, for the PLY / glTF seeds

    root = tmp_path_factory.mktemp("seeds")
    out = _Seeds()
    v, f = _grid_mesh()
    tex = np.random.default_rng(0).random((8, 8, 3)).astype(np.float32)
    write_textured_obj(root / "face.obj", v, f, v[:, :2], tex)
    out.update(obj=(root / "face.obj").read_text(), mtl=(root / "face.mtl").read_text(),
               png=(root / "face.png").read_bytes())
    mesh = trimesh.Trimesh(v, f, process=False)
    mesh.visual.vertex_colors = np.full((len(v), 4), 200, np.uint8)
    out["ply_ascii"] = mesh.export(file_type="ply", encoding="ascii")
    out["ply_binary"] = mesh.export(file_type="ply")
    textured = trimesh.Trimesh(v, f, process=False, visual=trimesh.visual.TextureVisuals(
        uv=v[:, :2], image=__import__("PIL.Image").Image.fromarray((tex * 255).astype(np.uint8))))
    out["glb"] = textured.export(file_type="glb")
    gltf = json.loads(textured.export(file_type="gltf", embed_buffers=True)["model.gltf"])
    out["gltf"] = gltf

    h, w = 8, 10
    rng = np.random.default_rng(1)
    valid = np.zeros((h, w), bool)
    valid[2:6, 3:8] = True
    maps = FaceMaps(position=np.where(valid[..., None], rng.random((h, w, 3)), 0).astype(np.float32),
                    color=np.where(valid[..., None], rng.random((h, w, 3)), 0).astype(np.float32),
                    normal=np.where(valid[..., None], [0, 0, 1.0], 0).astype(np.float32), valid=valid)
    write_maps(root / "neutral.exr", maps)
    out["exr"] = (root / "neutral.exr").read_bytes()

    out["edits"] = {"occlusion": {"source": [[[0.1, 0.1], [0.5, 0.1], [0.3, 0.4]]], "target": []},
                    "pins": [{"source": [0.2, 0.3], "target": [0.25, 0.31]}]}
    out["landmarks"] = {"points": [[float(i), 0.5 * i, 1.0] if i % 7 else None for i in range(68)]}
    out["overrides"] = {"eyeBlink_L": ["eye_L"], "jawOpen": "all", "smile": ["mouth", "cheeks"]}
    out["intrinsics"] = {"width": 6, "height": 4, "fx": 500.0, "fy": 500.0, "cx": 3.0, "cy": 2.0,
                         "depth_scale": 0.001}
    color = (rng.random((4, 6, 3)) * 255).astype(np.uint8)
    out["color_png"] = cv2.imencode(".png", color)[1].tobytes()
    out["depth_png"] = cv2.imencode(".png", np.full((4, 6), 600, np.uint16))[1].tobytes()
    out["tum_list"] = "# timestamp filename\n1305031102.175304 rgb/1.png\n1305031102.211214 rgb/2.png\n"

    rig_dir = root / "rig"
    make_grid_rig(rig_dir, n=9, size=16, mask_size=16)
    out["rig_dir"] = rig_dir
    out["rig_json"] = json.loads((rig_dir / "rig.json").read_text())

    # The artist mesh lies on a flat neutral map: z = 10 mm over the map's cylinder.
    cyl = Cylinder(origin=np.zeros(3), rotation=np.eye(3), theta_range=(-0.6, 0.6), height_range=(-40, 40),
                   resolution=32)
    yy, xx = np.mgrid[0:32, 0:32].astype(np.float64)
    radius = np.full((32, 32), 60.0)
    pos = cyl.from_map(np.stack([xx, yy], -1).reshape(-1, 2), radius.ravel()).reshape(32, 32, 3)
    out["artist_maps"] = FaceMaps(position=pos.astype(np.float32), color=np.zeros((32, 32, 3), np.float32),
                                  normal=np.zeros((32, 32, 3), np.float32), valid=np.ones((32, 32), bool))
    out["cylinder"] = cyl
    xy = np.array([[8, 8], [24, 8], [24, 24], [8, 24], [16, 16]], float)
    av = cyl.from_map(xy, np.full(5, 60.0))
    out["artist_obj"] = "".join(f"v {a:.6f} {b:.6f} {c:.6f}\n" for a, b, c in av) + \
        "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvt 0.5 0.5\n" + \
        "f 1/1 2/2 5/5\nf 2/2 3/3 5/5\nf 3/3 4/4 5/5\nf 4/4 1/1 5/5\n"
    return out


def _check_scan(scan: Scan) -> None:
    assert isinstance(scan, Scan)
    n = len(scan.vertices)
    assert scan.vertices.shape == (n, 3) and n >= 3 and np.isfinite(scan.vertices).all()
    assert scan.faces.ndim == 2 and scan.faces.shape[1] == 3 and len(scan.faces)
    assert scan.faces.min() >= 0 and scan.faces.max() < n
    if scan.has_texture:
        assert scan.uv.shape == (n, 2) and np.isfinite(scan.uv).all() and scan.texture.ndim == 3
    else:
        assert scan.vertex_colors is not None and scan.vertex_colors.shape == (n, 3)


# --------------------------------------------------------------------------- the loaders

@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


@FUZZ
@given(data=st.data())
def test_obj_scans(seeds, work, data):
    """OBJ scans: the OBJ damaged (mostly) or its MTL, the texture intact."""
    d = work / "obj"
    d.mkdir(exist_ok=True)
    (d / "face.png").write_bytes(seeds["png"])
    target = data.draw(st.sampled_from(["obj", "obj", "obj", "mtl"]))
    (d / "face.obj").write_bytes(data.draw(damaged_text(seeds["obj"])) if target == "obj" else
                                 seeds["obj"].encode())
    (d / "face.mtl").write_bytes(data.draw(damaged_text(seeds["mtl"])) if target == "mtl" else
                                 seeds["mtl"].encode())
    scan = run_case("OBJ scan", d / "face.obj", lambda: load_scan(d / "face.obj"), names=("face.mtl",))
    if scan is not None:
        _check_scan(scan)


@FUZZ
@given(data=st.data(), kind=st.sampled_from(["ply_ascii", "ply_binary"]))
def test_ply_scans(seeds, work, data, kind):
    path = work / "face.ply"
    seed = seeds[kind]
    path.write_bytes(data.draw(damaged_text(seed.decode("latin-1"))) if kind == "ply_ascii" and data.draw(
        st.booleans()) else data.draw(damaged_bytes(seed)))
    scan = run_case("PLY scan", path, lambda: load_scan(path))
    if scan is not None:
        _check_scan(scan)


@FUZZ
@given(data=st.data())
def test_glb_scans(seeds, work, data):
    path = work / "face.glb"
    path.write_bytes(data.draw(damaged_bytes(seeds["glb"])))
    scan = run_case("GLB scan", path, lambda: load_scan(path))
    if scan is not None:
        _check_scan(scan)


@FUZZ
@given(data=st.data())
def test_gltf_scans(seeds, work, data):
    """glTF JSON with embedded buffers: the JSON damaged, or the base64 buffer inside it."""
    path = work / "face.gltf"
    doc = json.loads(json.dumps(seeds["gltf"]))
    if data.draw(st.booleans()):
        head, b64 = doc["buffers"][0]["uri"].split(",", 1)
        doc["buffers"][0]["uri"] = head + "," + base64.b64encode(
            data.draw(damaged_bytes(base64.b64decode(b64), max_ops=2))).decode()
        path.write_text(json.dumps(doc))
    else:
        path.write_bytes(data.draw(damaged_json(doc)))
    scan = run_case("glTF scan", path, lambda: load_scan(path))
    if scan is not None:
        _check_scan(scan)


@FUZZ
@given(data=st.data())
def test_exr_maps(seeds, work, data):
    path = work / "neutral.exr"
    path.write_bytes(data.draw(damaged_bytes(seeds["exr"])))
    maps = run_case("EXR maps", path, lambda: read_maps(path))
    if maps is not None:
        h, w = maps.shape
        assert maps.position.shape == maps.color.shape == maps.normal.shape == (h, w, 3)
        assert maps.valid.shape == (h, w) and maps.valid.dtype == bool


def _json_case(loader, seed, path, data, call):
    path.write_bytes(data.draw(damaged_json(seed)))
    return run_case(loader, path, call)


@FUZZ
@given(data=st.data())
def test_edits(seeds, work, data):
    path = work / "smile.edits.json"
    edits = _json_case("edits JSON", seeds["edits"], path, data, lambda: load_edits(path))
    if edits is not None:
        assert edits.pins.ndim == 3 and edits.pins.shape[1:] == (2, 2)
        assert np.isfinite(edits.pins).all() and (0 <= edits.pins).all() and (edits.pins <= 1).all()
        for poly in edits.occlusion_source + edits.occlusion_target:
            assert poly.ndim == 2 and poly.shape[1] == 2 and len(poly) >= 3 and np.isfinite(poly).all()


@FUZZ
@given(data=st.data())
def test_manual_landmarks(seeds, work, data):
    path = work / "smile.landmarks.json"
    lm = _json_case("landmarks JSON", seeds["landmarks"], path, data, lambda: load_manual_landmarks(path))
    if lm is not None:
        assert lm.points.shape == (68, 3) and lm.valid.any()
        assert np.isfinite(lm.points[lm.valid]).all()


@FUZZ
@given(data=st.data())
def test_mask_overrides(seeds, work, data):
    path = work / "masks.json"
    over = _json_case("mask overrides JSON", seeds["overrides"], path, data, lambda: load_overrides(path))
    if over is not None:
        assert isinstance(over, dict)
        assert all(isinstance(k, str) and (v == "all" or isinstance(v, list) and all(isinstance(r, str) for r in v))
                   for k, v in over.items())


@FUZZ
@given(data=st.data())
def test_intrinsics(seeds, work, data):
    path = work / "intrinsics.json"
    k = _json_case("intrinsics JSON", seeds["intrinsics"], path, data, lambda: read_intrinsics(path))
    if k is not None:
        assert k.width > 0 and k.height > 0 and k.fx > 0 and k.fy > 0 and 0 < k.depth_scale
        assert all(np.isfinite([k.fx, k.fy, k.cx, k.cy, k.depth_scale]))


@FUZZ
@given(data=st.data(), target=st.sampled_from(["intrinsics", "color", "depth"]))
def test_rgbd_frames_folder(seeds, work, data, target):
    """A frames folder (intrinsics.json, color/, depth/): one file damaged, then frame 0 decoded."""
    root = work / "frames"
    shutil.rmtree(root, ignore_errors=True)
    (root / "color").mkdir(parents=True)
    (root / "depth").mkdir()
    files = {"intrinsics": root / "intrinsics.json", "color": root / "color" / "000000.png",
             "depth": root / "depth" / "000000.png"}
    files["intrinsics"].write_text(json.dumps(seeds["intrinsics"]))
    files["color"].write_bytes(seeds["color_png"])
    files["depth"].write_bytes(seeds["depth_png"])
    if target == "intrinsics":
        files["intrinsics"].write_bytes(data.draw(damaged_json(seeds["intrinsics"])))
    else:
        files[target].write_bytes(data.draw(damaged_bytes(seeds[f"{target}_png"])))

    def load():
        src = open_frames(root)
        return src, src.color(0), src.depth(0)

    # a damaged intrinsics.json may be blamed on the (intact) frames that no longer match it
    got = run_case("RGB-D frames folder", files[target], load, names=("000000.png",))
    if got is not None:
        src, color, depth = got
        k = src.intrinsics
        assert color.shape == (k.height, k.width, 3) and color.dtype == np.uint8
        assert depth.shape == (k.height, k.width) and depth.dtype == np.uint16


@FUZZ
@given(data=st.data())
def test_tum_lists(seeds, work, data):
    root = work / "tum"
    shutil.rmtree(root, ignore_errors=True)
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    (root / "intrinsics.json").write_text(json.dumps(seeds["intrinsics"]))
    for i in (1, 2):
        (root / "rgb" / f"{i}.png").write_bytes(seeds["color_png"])
        (root / "depth" / f"{i}.png").write_bytes(seeds["depth_png"])
    (root / "rgb.txt").write_bytes(data.draw(damaged_text(seeds["tum_list"])))
    (root / "depth.txt").write_text(seeds["tum_list"].replace("rgb/", "depth/"))
    src = run_case("TUM frame lists", root / "rgb.txt", lambda: open_frames(root),
                   names=("depth.txt", "1.png", "2.png"))
    if src is not None:
        assert len(src) >= 1 and src.depth(0).dtype == np.uint16


@FUZZ
@given(data=st.data())
def test_artist_mesh(seeds, work, data):
    path = work / "artist.obj"
    path.write_bytes(data.draw(damaged_text(seeds["artist_obj"])))
    mesh = run_case("artist mesh OBJ", path, lambda: load_artist_mesh(
        path, cylinder=seeds["cylinder"], neutral_maps=seeds["artist_maps"], mm_per_unit=1.0))
    if mesh is not None:
        n = mesh.n_vertices
        assert mesh.vertices.shape == (n, 3) and np.isfinite(mesh.vertices).all()
        assert mesh.faces.min() >= 0 and mesh.faces.max() < n and mesh.uv.shape == (n, 2)


@FUZZ
@given(data=st.data())
def test_core_read_obj(seeds, work, data):
    """The OBJ reader behind the artist mesh and the rig's neutral, on the scan OBJ."""
    path = work / "mesh.obj"
    path.write_bytes(data.draw(damaged_text(seeds["obj"])))
    got = run_case("core OBJ reader", path, lambda: read_obj(path))
    if got is not None:
        v, f, t, ft = got
        assert np.isfinite(v).all() and f.min() >= 0 and f.max() < len(v)
        assert (t is None) == (ft is None)
        if t is not None:
            assert ft.shape == f.shape and ft.min() >= 0 and ft.max() < len(t) and np.isfinite(t).all()


@FUZZ
@given(data=st.data(), target=st.sampled_from(["rig.json", "rig.json", "shape", "neutral", "mask"]))
def test_rig_folder(seeds, work, data, target):
    """Rig.load on a rig folder with rig.json, one shape OBJ, the neutral OBJ or a mask PNG damaged."""
    root = work / "rig"
    shutil.rmtree(root, ignore_errors=True)
    shutil.copytree(seeds["rig_dir"], root)
    meta = seeds["rig_json"]
    if target == "rig.json":
        path = root / "rig.json"
        path.write_bytes(data.draw(damaged_json(meta)))
    elif target == "mask":
        path = root / meta["masks"]["files"][meta["masks"]["regions"][0]]
        path.write_bytes(data.draw(damaged_bytes(path.read_bytes())))
    else:
        path = root / "shapes" / f"{'neutral' if target == 'neutral' else meta['expressions'][0]}.obj"
        path.write_bytes(data.draw(damaged_text(path.read_text())))
    # a damaged rig.json may be blamed on the (intact) files it now names wrongly
    rig = run_case("rig folder", path, lambda: Rig.load(root),
                   names=(str(root),) if target == "rig.json" else ("rig.json",))
    if rig is not None:
        n = len(rig.neutral)
        assert rig.shapes.shape == (len(rig.names), n, 3) and np.isfinite(rig.shapes).all()
        assert rig.faces.min() >= 0 and rig.faces.max() < n
