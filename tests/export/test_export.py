"""Stage 8 (export.py): rig.glb (checked by the Khronos validator), OBJ shapes, USD.

The validator test needs Node.js and the npm package gltf-validator (``make
setup``); it fails, never skips, when they are missing.
"""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np
import pytest

from scanrig.core import read_image, to_uint8
from scanrig.export import export_normals, glb_bytes, validate_glb, write_glb, write_shapes, write_usd
from scanrig.rig import Rig

NAMES = ["jawOpen", "eyeBlink_L", "mouthSmileLeft"]


def grid_rig(n=12, *, unit="cm", mm_per_unit=10.0, names=NAMES, tex=16) -> Rig:
    ys, xs = np.mgrid[0:n, 0:n].astype(np.float64)
    verts = np.stack([xs * 0.5, ys * 0.5, 0.2 * np.sin(xs / 3)], -1).reshape(-1, 3)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.int32)
    uv = np.stack([xs.ravel() / (n - 1), 1 - ys.ravel() / (n - 1)], 1).astype(np.float32)
    rng = np.random.default_rng(0)
    k = len(names)
    deltas = np.stack([
        np.stack([np.zeros_like(xs), -0.03 * ys, np.zeros_like(xs)], -1).reshape(-1, 3),  # jaw drops
        rng.normal(0, 0.05, (n * n, 3)),                                                   # noise
        np.tile([0.0, 0.0, 0.1], (n * n, 1)),                                              # push out
    ])[:k]
    textures = rng.random((k, tex, tex, 3)).astype(np.float32)
    neutral_tex = np.full((tex, tex, 3), 0.5, np.float32)
    neutral_tex[..., 0] = np.linspace(0, 1, tex)[None, :]
    return Rig(names=list(names), neutral=verts.astype(np.float32),
               shapes=(verts[None] + deltas).astype(np.float32), faces=faces, uv=uv,
               neutral_texture=neutral_tex, textures=textures, unit=unit, mm_per_unit=mm_per_unit)


@pytest.fixture
def rig():
    return grid_rig()


# ---------------------------------------------------------------------------
# glTF helpers
# ---------------------------------------------------------------------------

_DTYPES = {5126: np.float32, 5125: np.uint32, 5123: np.uint16}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def read_accessor(gltf, blob, index):
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    n = _NCOMP[acc.type]
    dtype = np.dtype(_DTYPES[acc.componentType])
    assert view.byteStride in (None, 0, n * dtype.itemsize)
    return np.frombuffer(blob, dtype=dtype, count=acc.count * n, offset=start).reshape(acc.count, n)


def image_of(gltf, blob, image_index):
    import cv2

    img = gltf.images[image_index]
    view = gltf.bufferViews[img.bufferView]
    data = np.frombuffer(blob, np.uint8, count=view.byteLength, offset=view.byteOffset or 0)
    bgr = cv2.imdecode(data, cv2.IMREAD_COLOR)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def load_glb(path):
    from pygltflib import GLTF2

    gltf = GLTF2.load_binary(str(path))
    return gltf, gltf.binary_blob()


def no_temp_files(folder: Path) -> bool:
    return not [p for p in folder.rglob("*") if ".tmp" in p.name]


# ---------------------------------------------------------------------------
# Normals
# ---------------------------------------------------------------------------

def test_export_normals_are_unit_and_area_weighted():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [5, 5, 5]], float)
    # vertex 0 shared by a big triangle facing +z and a small one facing +y
    f = np.array([[0, 1, 2], [0, 3, 1]])
    v[2] *= 10  # big triangle: area 5 vs 0.5
    n = export_normals(v, f)
    assert n.dtype == np.float32 and n.shape == (5, 3)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-6)
    expected = np.array([0, 1.0, 10.0]) / np.hypot(1, 10)
    np.testing.assert_allclose(n[0], expected, atol=1e-6)
    np.testing.assert_array_equal(n[4], [0, 0, 1])  # unreferenced vertex: still unit


# ---------------------------------------------------------------------------
# rig.glb
# ---------------------------------------------------------------------------

def test_glb_passes_the_khronos_validator(tmp_path, rig):
    path = tmp_path / "rig.glb"
    write_glb(path, rig)
    report = validate_glb(path)  # raises (test fails) if node / gltf-validator are missing
    issues = report["issues"]
    errors = [m for m in issues["messages"] if m["severity"] == 0]
    assert issues["numErrors"] == 0, errors
    assert issues["numWarnings"] == 0, issues["messages"]
    # only the expression textures are reported, as unused (information)
    assert {m["code"] for m in issues["messages"]} <= {"UNUSED_OBJECT"}
    info = report["info"]
    assert info["hasMorphTargets"] and info["hasTextures"] and info["drawCallCount"] == 1
    assert info["totalVertexCount"] == len(rig.neutral) and info["totalTriangleCount"] == len(rig.faces)
    assert len([r for r in info["resources"] if r["mimeType"] == "image/png"]) == len(rig.names) + 1
    assert no_temp_files(tmp_path)


def test_glb_without_expressions_is_valid(tmp_path):
    rig = grid_rig(names=[])
    path = tmp_path / "rig.glb"
    write_glb(path, rig)
    assert validate_glb(path)["issues"]["numErrors"] == 0
    gltf, _ = load_glb(path)
    assert gltf.meshes[0].extras["targetNames"] == []
    assert not gltf.meshes[0].primitives[0].targets


def test_glb_contents_round_trip(tmp_path, rig):
    path = tmp_path / "rig.glb"
    write_glb(path, rig)
    gltf, blob = load_glb(path)
    scale = rig.mm_per_unit / 1000.0
    assert gltf.asset.version == "2.0"
    assert gltf.asset.extras["unit"] == "m" and gltf.asset.extras["metresPerSourceUnit"] == pytest.approx(scale)
    assert gltf.asset.extras["sourceUnit"] == "cm"
    assert len(gltf.meshes) == 1 and len(gltf.meshes[0].primitives) == 1
    mesh = gltf.meshes[0]
    prim = mesh.primitives[0]
    k = len(rig.names)
    # names and weights
    assert mesh.extras["targetNames"] == rig.names
    assert len(prim.targets) == len(mesh.extras["targetNames"]) == k
    assert mesh.weights == [0.0] * k
    # base attributes
    pos = read_accessor(gltf, blob, prim.attributes.POSITION)
    np.testing.assert_allclose(pos, rig.neutral.astype(np.float64) * scale, rtol=1e-6, atol=1e-9)
    nrm = read_accessor(gltf, blob, prim.attributes.NORMAL)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-6)
    tc = read_accessor(gltf, blob, prim.attributes.TEXCOORD_0)
    np.testing.assert_allclose(tc[:, 0], rig.uv[:, 0], atol=1e-7)
    np.testing.assert_allclose(tc[:, 1], 1.0 - rig.uv[:, 1], atol=1e-7)  # glTF UV origin: top-left
    idx = read_accessor(gltf, blob, prim.indices)
    np.testing.assert_array_equal(idx.reshape(-1, 3), rig.faces)
    # morph deltas decode back to rig.deltas, scaled to metres
    for i, target in enumerate(prim.targets):
        d = read_accessor(gltf, blob, target["POSITION"])
        np.testing.assert_allclose(d, rig.deltas[i].astype(np.float64) * scale, rtol=1e-5, atol=1e-9)
        dn = read_accessor(gltf, blob, target["NORMAL"])
        n_shape = export_normals(rig.shapes[i], rig.faces)
        np.testing.assert_allclose(nrm + dn, n_shape, atol=1e-6)
    # every POSITION accessor has exact bounds; views are typed and 4-byte aligned
    position_accessors = [prim.attributes.POSITION] + [t["POSITION"] for t in prim.targets]
    for a in position_accessors:
        acc = gltf.accessors[a]
        data = read_accessor(gltf, blob, a)
        assert acc.min == data.min(axis=0).tolist() and acc.max == data.max(axis=0).tolist()
    vertex_views = {gltf.accessors[a].bufferView for a in position_accessors + [prim.attributes.NORMAL,
                                                                               prim.attributes.TEXCOORD_0]}
    vertex_views |= {gltf.accessors[t["NORMAL"]].bufferView for t in prim.targets}
    for v in vertex_views:
        assert gltf.bufferViews[v].target == 34962
    assert gltf.bufferViews[gltf.accessors[prim.indices].bufferView].target == 34963
    for view in gltf.bufferViews:
        assert (view.byteOffset or 0) % 4 == 0
    # the GLB chunks are 4-byte aligned too
    raw = path.read_bytes()
    json_len = struct.unpack_from("<I", raw, 12)[0]
    assert json_len % 4 == 0 and len(raw) % 4 == 0


def test_glb_textures_are_embedded_and_resolvable(tmp_path, rig):
    path = tmp_path / "rig.glb"
    write_glb(path, rig)
    gltf, blob = load_glb(path)
    mesh = gltf.meshes[0]
    # the neutral texture is the material's base colour
    mat = gltf.materials[mesh.primitives[0].material]
    base = mat.pbrMetallicRoughness.baseColorTexture.index
    assert base == mesh.extras["neutralTexture"] == 0
    np.testing.assert_array_equal(image_of(gltf, blob, gltf.textures[base].source), to_uint8(rig.neutral_texture))
    # one texture per morph target, in target order
    tt = mesh.extras["targetTextures"]
    assert len(tt) == len(mesh.extras["targetNames"])
    for name, t, texture in zip(rig.names, tt, rig.textures):
        tex = gltf.textures[t]
        assert tex.name == name and gltf.images[tex.source].name == name
        assert gltf.images[tex.source].mimeType == "image/png" and gltf.images[tex.source].uri is None
        np.testing.assert_array_equal(image_of(gltf, blob, tex.source), to_uint8(texture))


def test_glb_rejects_inconsistent_rigs(tmp_path, rig):
    bad = grid_rig()
    bad.textures = bad.textures[:2]
    with pytest.raises(ValueError):
        write_glb(tmp_path / "rig.glb", bad)
    bad = grid_rig()
    bad.names = ["a", "a", "b"]
    with pytest.raises(ValueError):
        write_glb(tmp_path / "rig.glb", bad)
    assert not (tmp_path / "rig.glb").exists()


# ---------------------------------------------------------------------------
# Validator harness
# ---------------------------------------------------------------------------

def test_validator_reports_errors_on_a_broken_file(tmp_path, rig):
    import json

    data = bytearray(glb_bytes(rig))
    json_len = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(bytes(data[20:20 + json_len]))
    del doc["accessors"][1]["min"]  # the neutral POSITION loses its bounds
    doc["meshes"][0]["weights"] = [0.0]  # wrong weight count
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    rest = bytes(data[20 + json_len:])
    out = b"glTF" + struct.pack("<II", 2, 20 + len(text) + len(rest)) + struct.pack("<I", len(text)) + b"JSON"
    broken = tmp_path / "broken.glb"
    broken.write_bytes(out + text + rest)
    issues = validate_glb(broken)["issues"]
    assert issues["numErrors"] >= 2
    codes = {m["code"] for m in issues["messages"] if m["severity"] == 0}
    assert codes == {"MESH_INVALID_WEIGHTS_COUNT", "MESH_PRIMITIVE_POSITION_ACCESSOR_WITHOUT_BOUNDS"}


def test_validator_missing_tools_say_make_setup(tmp_path, rig, monkeypatch):
    path = tmp_path / "rig.glb"
    write_glb(path, rig)
    import scanrig.export as export

    monkeypatch.setenv("SCANRIG_NODE_MODULES", str(tmp_path / "empty"))
    with pytest.raises(RuntimeError, match="make setup"):
        validate_glb(path)
    monkeypatch.delenv("SCANRIG_NODE_MODULES")
    monkeypatch.setattr(export.gltf.shutil, "which", lambda name: None)
    with pytest.raises(RuntimeError, match="make setup"):
        validate_glb(path)


# ---------------------------------------------------------------------------
# shapes/*.obj + textures/*.png
# ---------------------------------------------------------------------------

def parse_obj(path):
    v, vt, f = [], [], []
    mtllib = None
    for line in path.read_text().splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            v.append([float(x) for x in parts[1:4]])
        elif parts[0] == "vt":
            vt.append([float(x) for x in parts[1:3]])
        elif parts[0] == "f":
            f.append([[int(i) - 1 for i in c.split("/")] for c in parts[1:]])
        elif parts[0] == "mtllib":
            mtllib = parts[1]
    return np.array(v), np.array(vt), np.array(f), mtllib


def test_write_shapes(tmp_path, rig):
    write_shapes(tmp_path, rig)
    items = [("neutral", rig.neutral, rig.neutral_texture)] + list(zip(rig.names, rig.shapes, rig.textures))
    for name, verts, texture in items:
        obj = tmp_path / "shapes" / f"{name}.obj"
        v, vt, f, mtllib = parse_obj(obj)
        assert v.shape == rig.neutral.shape  # identical vertex count ...
        np.testing.assert_allclose(v, verts, atol=1e-6)  # ... and order, in rig units
        np.testing.assert_allclose(vt, rig.uv, atol=1e-6)
        np.testing.assert_array_equal(f[:, :, 0], rig.faces)
        np.testing.assert_array_equal(f[:, :, 1], rig.faces)
        mtl = obj.parent / mtllib
        tex_ref = re.search(r"^map_Kd\s+(\S+)", mtl.read_text(), re.M).group(1)
        assert tex_ref == f"../textures/{name}.png"
        png = (mtl.parent / tex_ref).resolve()
        assert png == (tmp_path / "textures" / f"{name}.png").resolve()
        np.testing.assert_array_equal(to_uint8(read_image(png)), to_uint8(texture))
    assert no_temp_files(tmp_path)


# ---------------------------------------------------------------------------
# USD
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("suffix", [".usda", ".usdc"])
def test_write_usd_validates_and_round_trips(tmp_path, rig, suffix):
    from pxr import Usd, UsdGeom, UsdSkel, UsdValidation

    path = tmp_path / f"rig{suffix}"
    write_usd(path, rig)
    assert (tmp_path / "textures" / "neutral.png").is_file()
    stage = Usd.Stage.Open(str(path))
    ctx = UsdValidation.ValidationContext(UsdValidation.ValidationRegistry().GetOrLoadAllValidators())
    errors = ctx.Validate(stage)
    serious = [e for e in errors if e.GetType() == UsdValidation.ValidationErrorType.Error]
    assert not serious, [(e.GetName(), e.GetMessage()) for e in serious]
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(rig.mm_per_unit / 1000.0)
    assert stage.GetDefaultPrim().IsA(UsdSkel.Root)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Rig/Face"))
    np.testing.assert_allclose(np.array(mesh.GetPointsAttr().Get()), rig.neutral, atol=1e-6)
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    assert st.GetInterpolation() == UsdGeom.Tokens.vertex
    np.testing.assert_allclose(np.array(st.Get()), rig.uv, atol=1e-7)  # OBJ convention (bottom-up)
    np.testing.assert_allclose(np.linalg.norm(np.array(mesh.GetNormalsAttr().Get()), axis=1), 1, atol=1e-6)
    np.testing.assert_array_equal(np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3), rig.faces)
    # blend shapes bound through SkelBindingAPI, in rig order, offsets round-trip
    binding = UsdSkel.BindingAPI(mesh.GetPrim())
    tokens = list(binding.GetBlendShapesAttr().Get())
    targets = binding.GetBlendShapeTargetsRel().GetTargets()
    assert len(tokens) == len(targets) == len(rig.names)
    for i, target in enumerate(targets):
        bs = UsdSkel.BlendShape(stage.GetPrimAtPath(target))
        assert bs.GetPrim().GetCustomDataByKey("scanrig:name") == rig.names[i]
        np.testing.assert_allclose(np.array(bs.GetOffsetsAttr().Get()), rig.deltas[i], atol=1e-6)
    # skeleton + animation drive them
    skel_cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetDefaultPrim())
    skel_cache.Populate(root, Usd.PrimDefaultPredicate)
    bindings = skel_cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)
    assert len(bindings) == 1
    skel_query = skel_cache.GetSkelQuery(bindings[0].GetSkeleton())
    anim = skel_query.GetAnimQuery()
    assert anim and list(anim.GetBlendShapeOrder()) == tokens
    assert list(anim.GetPrim().GetAttribute("blendShapeWeights").Get()) == [0.0] * len(tokens)
    assert no_temp_files(tmp_path)


def test_usd_prim_names_are_sanitised(tmp_path):
    rig = grid_rig(names=["mouth-open", "3d smile", "ok"])
    write_usd(tmp_path / "rig.usda", rig)
    from pxr import Usd, UsdSkel

    stage = Usd.Stage.Open(str(tmp_path / "rig.usda"))
    binding = UsdSkel.BindingAPI(stage.GetPrimAtPath("/Rig/Face"))
    names = [stage.GetPrimAtPath(t).GetCustomDataByKey("scanrig:name")
             for t in binding.GetBlendShapeTargetsRel().GetTargets()]
    assert names == rig.names


# ---------------------------------------------------------------------------
# Atomic writing
# ---------------------------------------------------------------------------

def test_failed_writes_leave_no_partial_files(tmp_path, rig, monkeypatch):
    import scanrig.export as export

    # a previous good rig.glb stays untouched when a new export fails mid-way
    glb = tmp_path / "rig.glb"
    write_glb(glb, rig)
    before = glb.read_bytes()
    calls = {"n": 0}
    real_png = export.gltf.png_bytes

    def failing_png(image):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError("disk full")
        return real_png(image)

    monkeypatch.setattr(export.gltf, "png_bytes", failing_png)
    with pytest.raises(OSError):
        write_glb(glb, grid_rig(mm_per_unit=1.0))
    assert glb.read_bytes() == before
    with pytest.raises(OSError):
        calls["n"] = 0
        write_glb(tmp_path / "new.glb", rig)
    assert not (tmp_path / "new.glb").exists()
    monkeypatch.setattr(export.gltf, "png_bytes", real_png)

    def boom(*args, **kwargs):
        raise RuntimeError("interrupted")

    monkeypatch.setattr(export.usd, "_bind_preview_material", boom)
    with pytest.raises(RuntimeError):
        write_usd(tmp_path / "rig.usda", rig)
    assert not (tmp_path / "rig.usda").exists()
    assert no_temp_files(tmp_path)
