"""``scanrig export``: every format's targets equal ``Rig.evaluate`` in the tools that read them.

A small masked rig (``tests/_synthrig.make_grid_rig``; its ``leaky`` expression's
mask is overridden, so masked and raw deltas differ) is exported once per
format.  Checked in the real readers:

* pygltflib + the Khronos glTF-Validator (every ``.glb`` written: 0 errors);
* OpenUSD: ``UsdSkel.BlendShapeQuery`` evaluates each blend shape of the
  ``.usda`` and the ``.usdz``, and ``pxr.UsdValidation`` finds 0 errors;
* Blender (``bpy`` in ``.venv-blender``, ``make blender``): one subprocess
  imports the ``.glb``, ``.usda``, ``.usdz`` and ``.fbx``; each shape key set
  to 1 alone gives ``Rig.evaluate({name: 1})`` within 1e-6 m.  Without
  ``.venv-blender`` these tests skip with a message naming ``make blender``,
  and fail under ``CI=true`` (``.ci/run`` runs ``make blender``).
"""

from __future__ import annotations

import csv
import json
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest

from _ci import unavailable
from _synthrig import make_grid_rig
from scanrig.core import canonical_name
from scanrig.export import (
    BLENDER_HINT, BlenderMissingError, arkit_names, export_rig, find_blender_python, validate_glb, validate_usd,
)
from scanrig.rig import Rig

TOL_M = 1e-6  # metres
# Blender is Z-up; glTF, and scanrig's USD (upAxis Y), are Y-up: Blender's (x, y, z) = (x, -z, y).
Y_UP_TO_BLENDER = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
DUMP_SCRIPT = Path(__file__).with_name("_blender_dump.py")


def require_blender() -> Path:
    """Blender's Python; skip without it (fail under CI=true), naming ``make blender``."""
    python = find_blender_python()
    if python is not None and python.is_file():
        return python
    message = f"Blender's Python (bpy) is not installed: {BLENDER_HINT}"
    unavailable(message)


@pytest.fixture(scope="module")
def rig_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rig") / "rig"
    make_grid_rig(out, n=21, size=64, mask_size=32)
    return out


@pytest.fixture(scope="module")
def rig(rig_dir) -> Rig:
    return Rig.load(rig_dir)


@pytest.fixture(scope="module")
def exports(rig_dir, tmp_path_factory) -> dict:
    """Every format except FBX (which needs Blender), masked with ARKit names; plus raw glTF."""
    out = tmp_path_factory.mktemp("exports")
    res = {
        "gltf": export_rig(rig_dir, out / "arkit.glb", format="gltf", names="arkit"),
        "usd": export_rig(rig_dir, out / "usd" / "arkit.usda", format="usd", names="arkit"),
        "usdz": export_rig(rig_dir, out / "arkit.usdz", format="usdz", names="arkit"),
        "obj": export_rig(rig_dir, out / "obj", format="obj", names="arkit"),
        "raw": export_rig(rig_dir, out / "raw.glb", format="gltf", masked=False),
    }
    return res


def expected_m(rig: Rig, source_name: str | None, *, masked: bool = True) -> np.ndarray:
    """(V, 3) float64 metres, the rig's axes: ``Rig.evaluate({name: 1})`` (the neutral for None)."""
    verts = rig.neutral if source_name is None else rig.evaluate({source_name: 1.0}, masks=masked)
    return verts.astype(np.float64) * (rig.mm_per_unit / 1000.0)


def glb_targets(path: Path) -> tuple[dict, np.ndarray, dict[str, np.ndarray]]:
    """(mesh.extras, neutral positions, {target name: positions with it at 1}), metres."""
    from pygltflib import GLTF2

    gltf = GLTF2.load_binary(str(path))
    blob = gltf.binary_blob()

    def accessor(i):
        acc = gltf.accessors[i]
        view = gltf.bufferViews[acc.bufferView]
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        return np.frombuffer(blob, np.float32, count=acc.count * 3, offset=start).reshape(-1, 3).astype(np.float64)

    mesh = gltf.meshes[0]
    prim = mesh.primitives[0]
    base = accessor(prim.attributes.POSITION)
    targets = {n: base + accessor(t["POSITION"]) for n, t in zip(mesh.extras["targetNames"], prim.targets)}
    return mesh.extras, base, targets


def usd_targets(path: Path) -> tuple[dict, np.ndarray, dict[str, np.ndarray]]:
    """(/Rig customData, neutral, {blend shape: points with it at 1}) in metres, by OpenUSD's UsdSkel."""
    from pxr import Usd, UsdGeom, UsdSkel, Vt

    stage = Usd.Stage.Open(str(path))
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    mesh = stage.GetPrimAtPath("/Rig/Face")
    binding = UsdSkel.BindingAPI(mesh)
    query = UsdSkel.BlendShapeQuery(binding)
    names = list(binding.GetBlendShapesAttr().Get())
    base = np.array(mesh.GetAttribute("points").Get(), np.float64)
    point_indices = query.ComputeBlendShapePointIndices()
    sub_offsets = query.ComputeSubShapePointOffsets()
    out = {}
    for k, name in enumerate(names):
        w = np.zeros(len(names), np.float32)
        w[k] = 1.0
        sub_w, shape_i, sub_i = query.ComputeSubShapeWeights(Vt.FloatArray.FromNumpy(w))
        pts = Vt.Vec3fArray.FromNumpy(base.astype(np.float32))
        assert query.ComputeDeformedPoints(sub_w, shape_i, sub_i, point_indices, sub_offsets, pts)
        out[name] = np.array(pts, np.float64) * mpu
    return dict(stage.GetPrimAtPath("/Rig").GetCustomData()), base * mpu, out


# ---------------------------------------------------------------------------
# glTF
# ---------------------------------------------------------------------------

def test_masked_glb_targets_equal_evaluate(exports, rig):
    res = exports["gltf"]
    extras, base, targets = glb_targets(res.out)
    assert extras["deltas"] == "masked" and extras["names"] == "arkit"
    assert extras["sourceNames"] == rig.names
    assert extras["targetNames"] == list(res.names.exported)
    np.testing.assert_allclose(base, expected_m(rig, None), atol=TOL_M, rtol=0)
    for source, name in zip(rig.names, extras["targetNames"]):
        np.testing.assert_allclose(targets[name], expected_m(rig, source), atol=TOL_M, rtol=0, err_msg=name)


def test_raw_glb_keeps_the_unmasked_deltas_and_says_so(exports, rig):
    extras, _, targets = glb_targets(exports["raw"].out)
    assert extras["deltas"] == "raw" and extras["targetNames"] == rig.names
    for name in rig.names:
        np.testing.assert_allclose(targets[name], expected_m(rig, name, masked=False), atol=TOL_M, rtol=0)
    # the leaky expression's mask is overridden: raw and masked really differ (mm, not rounding)
    masked = glb_targets(exports["gltf"].out)[2]
    gap = np.abs(targets["leaky"] - masked["leaky"]).max()
    assert gap > 1e-3


def test_every_glb_written_passes_the_khronos_validator(exports):
    for key in ("gltf", "raw"):
        issues = validate_glb(exports[key].out)["issues"]  # fails (never skips) without node / gltf-validator
        assert issues["numErrors"] == 0, [m for m in issues["messages"] if m["severity"] == 0]


# ---------------------------------------------------------------------------
# USD / USDZ
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("key", ["usd", "usdz"])
def test_openusd_evaluates_each_blend_shape_to_evaluate(exports, rig, key):
    res = exports[key]
    custom, base, shapes = usd_targets(res.out)
    assert custom["scanrig"] == {"deltas": "masked", "names": "arkit"}
    np.testing.assert_allclose(base, expected_m(rig, None), atol=TOL_M, rtol=0)
    assert list(shapes) == list(res.names.exported)
    for source, name in zip(rig.names, res.names.exported):
        np.testing.assert_allclose(shapes[name], expected_m(rig, source), atol=TOL_M, rtol=0, err_msg=name)


@pytest.mark.parametrize("key", ["usd", "usdz"])
def test_usd_validates_with_zero_errors(exports, key):
    from pxr import UsdValidation

    assert len(UsdValidation.ValidationRegistry().GetOrLoadAllValidators()) > 10  # the validators really ran
    assert validate_usd(exports[key].out) == []


def test_usdz_packages_every_texture(exports, rig):
    from pxr import Usd

    res = exports["usdz"]
    members = set(zipfile.ZipFile(res.out).namelist())
    assert {f"textures/{n}.png" for n in ("neutral", *res.names.exported)} <= members
    stage = Usd.Stage.Open(str(res.out))
    for name in res.names.exported:
        attr = stage.GetPrimAtPath(f"/Rig/Face/{name}").GetAttribute("scanrig:texture")
        assert attr.Get().resolvedPath, name  # resolves inside the package


def test_usd_textures_beside_the_file_are_the_masked_ones(exports, rig):
    from scanrig.core import read_image, to_uint8

    res = exports["usd"]
    baked = rig.baked()
    for k, name in enumerate(res.names.exported):
        img = read_image(res.out.parent / "textures" / f"{name}.png")
        np.testing.assert_array_equal(to_uint8(img), to_uint8(baked.textures[k]))
    assert all(p.is_file() for p in res.side_files)


# ---------------------------------------------------------------------------
# OBJ, names, the command
# ---------------------------------------------------------------------------

def test_obj_folder_shapes_equal_evaluate(exports, rig):
    from scanrig.core import read_obj

    res = exports["obj"]
    manifest = json.loads((res.out / "export.json").read_text())
    assert manifest["deltas"] == "masked" and manifest["sourceNames"] == rig.names
    for source, name in zip(rig.names, res.names.exported):
        verts = read_obj(res.out / "shapes" / f"{name}.obj")[0]
        np.testing.assert_allclose(verts, rig.evaluate({source: 1.0}), atol=1e-5)  # rig units (mm), 6 decimals


def test_arkit_export_drives_a_live_link_face_csv_without_a_mapping_file(exports, rig, tmp_path):
    """A Live Link Face CSV (Timecode, BlendShapeCount, 52 capitalised ARKit columns) is mapped onto the
    exported targets by name alone: every target with an ARKit name is fed, with the right value."""
    from scanrig.core import ARKIT_NAMES
    from scanrig.puppet import NameMap, read_weights

    columns = [n[0].upper() + n[1:] for n in ARKIT_NAMES]
    values = {"EyeBlinkLeft": 0.7, "EyeBlinkRight": 0.1, "MouthSmileLeft": 0.2, "MouthSmileRight": 0.6,
              "BrowInnerUp": 0.5, "JawOpen": 0.9}
    path = tmp_path / "llf.csv"
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["Timecode", "BlendShapeCount", *columns])
        w.writerow(["10:00:00:00.000", 61, *[values.get(c, 0.0) for c in columns]])
    track = read_weights(path)
    extras = glb_targets(exports["gltf"].out)[0]
    targets = extras["targetNames"]
    nm = NameMap(track.names, targets)  # no mapping file
    got = dict(zip(targets, nm.apply(track.values[0])))
    table = arkit_names(rig.names)
    fed = [e for e, r in zip(table.exported, table.rule) if r in ("arkit", "arkit-base")]
    assert set(fed) == set(targets) - {"leaky"} and not set(fed) & set(nm.unfed)
    assert got["eyeBlinkLeft"] == pytest.approx(0.7)
    assert got["mouthSmile"] == pytest.approx(0.4)  # an unsplit expression: the mean of the two sides
    assert got["browInnerUp"] == pytest.approx(0.5) and got["jawOpen"] == pytest.approx(0.9)
    assert "leaky" in nm.unfed and [u[0] for u in table.unmapped] == ["leaky"]


def test_arkit_name_rules():
    t = arkit_names(["blink", "smile_L", "smile_R", "browsUp", "puff", "jawOpen", "surprise", "kiss",
                     "mouthPucker", "eyeBlink_L"])
    assert dict(zip(t.source, t.exported)) == {
        "blink": "eyeBlink", "smile_L": "mouthSmileLeft", "smile_R": "mouthSmileRight", "browsUp": "browsUp",
        "puff": "cheekPuff", "jawOpen": "jawOpen", "surprise": "surprise", "kiss": "kiss",
        "mouthPucker": "mouthPucker", "eyeBlink_L": "eyeBlinkLeft"}
    assert [u[0] for u in t.unmapped] == ["browsUp", "surprise", "kiss"]
    assert len({canonical_name(n) for n in t.exported}) == len(t.exported)
    # without mouthPucker itself, the first of two pucker expressions takes the name
    t2 = arkit_names(["pucker", "kiss"])
    assert t2.exported == ("mouthPucker", "kiss") and t2.rule == ("arkit", "taken")


def test_export_never_writes_into_the_rig_folder(rig_dir):
    from scanrig.core import InputError

    before = {p: p.stat().st_mtime_ns for p in rig_dir.rglob("*") if p.is_file()}
    for fmt, out in (("gltf", rig_dir / "rig.glb"), ("obj", rig_dir), ("usd", rig_dir / "sub" / "x.usda")):
        with pytest.raises(InputError, match="inside the rig folder"):
            export_rig(rig_dir, out, format=fmt)
    with pytest.raises(InputError, match="must end in .glb"):
        export_rig(rig_dir, rig_dir.parent / "x.gltf", format="gltf")
    assert {p: p.stat().st_mtime_ns for p in rig_dir.rglob("*") if p.is_file()} == before


def test_cli_export_lists_unmapped_names(rig_dir, tmp_path):
    from typer.testing import CliRunner

    from scanrig.cli.main import app

    out = tmp_path / "x.glb"
    result = CliRunner().invoke(app, ["export", str(rig_dir), "--format", "gltf", "--names", "arkit", "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert "leaky" in result.output and "not an ARKit name" in result.output
    assert glb_targets(out)[0]["deltas"] == "masked"
    bad = CliRunner().invoke(app, ["export", str(rig_dir), "--format", "gltf", "-o", str(rig_dir / "x.glb")])
    assert bad.exit_code == 2 and "inside the rig folder" in bad.output


def test_fbx_without_blender_names_the_make_target(rig_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("SCANRIG_BLENDER_PYTHON", str(tmp_path / "no-such-python"))
    with pytest.raises(BlenderMissingError, match="make blender"):
        export_rig(rig_dir, tmp_path / "x.fbx", format="fbx")
    assert not list(tmp_path.iterdir())  # nothing written


# ---------------------------------------------------------------------------
# Blender: one subprocess imports the glb, usda, usdz and fbx
# ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def blender_dump(rig_dir, exports, tmp_path_factory):
    python = require_blender()
    out = tmp_path_factory.mktemp("fbx")
    fbx = export_rig(rig_dir, out / "arkit.fbx", format="fbx", names="arkit")
    files = [exports["gltf"].out, exports["usd"].out, exports["usdz"].out, fbx.out]
    npz = out / "dump.npz"
    proc = subprocess.run([str(python), str(DUMP_SCRIPT), str(npz), *map(str, files)], capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = np.load(npz)
    return {"fbx": fbx, "files": files, "data": {k: data[k] for k in data.files}}


@pytest.mark.parametrize("index,kind", [(0, "glb"), (1, "usda"), (2, "usdz"), (3, "fbx")])
def test_blender_shape_keys_equal_evaluate(blender_dump, rig, index, kind):
    data = blender_dump["data"]
    table = arkit_names(rig.names)
    assert list(data[f"{index}:names"]) == list(table.exported), kind
    np.testing.assert_allclose(data[f"{index}:basis"], expected_m(rig, None) @ Y_UP_TO_BLENDER.T, atol=TOL_M, rtol=0)
    for source, name in zip(table.source, table.exported):
        np.testing.assert_allclose(data[f"{index}:{name}"], expected_m(rig, source) @ Y_UP_TO_BLENDER.T,
                                   atol=TOL_M, rtol=0, err_msg=f"{kind}: {name}")


def test_fbx_has_its_textures_beside_it(blender_dump):
    res = blender_dump["fbx"]
    assert res.side_files and all(p.is_file() for p in res.side_files)
    assert {p.name for p in res.side_files} == {f"{n}.png" for n in ("neutral", *res.names.exported)}
    assert b"textures/neutral.png" in res.out.read_bytes()  # the material's relative texture path


def test_prepared_textures_are_baked_one_at_a_time_as_read(rig):
    from scanrig.export import prepared_rig

    assert rig.masks is not None
    out, _ = prepared_rig(rig, masked=True)
    baked = rig.baked()
    assert not isinstance(out.textures, np.ndarray) and len(out.textures) == len(rig.names)
    for k in range(len(rig.names)):
        np.testing.assert_allclose(out.textures[k], baked.textures[k], atol=1e-6)
    np.testing.assert_allclose(out.textures[-1], baked.textures[-1], atol=1e-6)
    assert len(list(out.textures)) == len(rig.names) and len(out.textures[1:]) == len(rig.names) - 1
    with pytest.raises(IndexError):
        out.textures[len(rig.names)]
    raw, _ = prepared_rig(rig, masked=False)
    assert raw.textures is rig.textures


def test_deltas_label_says_what_evaluate_plays(rig):
    from scanrig.export import glb_bytes, prepared_rig
    from scanrig.core import ScanrigError

    assert prepared_rig(rig, masked=False)[1]["deltas"] == "raw"
    assert prepared_rig(rig, masked=True)[1]["deltas"] == "masked"
    assert prepared_rig(rig.baked(), masked=False)[1]["deltas"] == "masked"  # baked already (puppet recordings)
    assert b'"deltas":"masked"' in glb_bytes(rig.baked())
    with pytest.raises(ScanrigError, match="eyeBlinkLeft"):
        arkit_names(["eyeBlink_L", "eyeBlinkLeft"])
