"""Stage 8, export: write a :class:`~scanrig.rig.Rig` as glTF 2.0, OBJ shapes and USD.

Every file is written atomically (:mod:`scanrig.fileio`): a failed or
interrupted export never leaves a partial file behind.

rig.glb
-------
glTF 2.0 binary, one scene, one node (``"face"``), one mesh, one primitive:

* the **neutral** artist mesh: ``POSITION``, ``NORMAL`` (unit, area-weighted
  vertex normals), ``TEXCOORD_0``, ``indices`` (``UNSIGNED_INT``);
* one **morph target per expression**, in ``rig.names`` order, each with
  ``POSITION`` and ``NORMAL`` deltas (``shape - neutral``); the names are in
  ``mesh.extras.targetNames`` and ``mesh.weights`` is all zeros;
* **units**: glTF positions are metres by specification, so rig positions are
  multiplied by ``rig.mm_per_unit / 1000``; ``asset.extras`` records
  ``{"unit": "m", "sourceUnit": rig.unit, "metresPerSourceUnit": s}`` (divide
  by ``s`` to get back the rig's own units).  Axes are the neutral scan's
  axes, unchanged (glTF viewers assume +Y up);
* **UVs**: glTF's texture origin is the top-left corner, so
  ``TEXCOORD_0 = (u, 1 - v)`` of the rig's OBJ-convention UVs.

Texture scheme (all PNG, embedded in bufferViews of the binary chunk, one
sampler: linear / mipmapped, clamp to edge):

* ``images[0]`` / ``textures[0]`` is the neutral texture, used as the
  ``baseColorTexture`` of ``materials[0]`` (metallic 0, roughness 1) on the
  primitive;
* ``images[k + 1]`` / ``textures[k + 1]`` is the texture of expression ``k``
  (``rig.names[k]``); image and texture are named after the expression;
* ``mesh.extras.neutralTexture = 0`` and ``mesh.extras.targetTextures`` =
  the texture index of each morph target, same order and length as
  ``targetNames``.  A viewer blends textures with the morph weights:
  ``colour = T0 + sum_k w_k (T_{k+1} - T0)``.  (The expression textures are
  not bound to any material, which the Khronos validator reports as
  ``UNUSED_OBJECT`` *information*, not an error.)

shapes/ and textures/
---------------------
``shapes/<name>.obj`` + ``.mtl`` for ``"neutral"`` and every expression
(identical vertex count, order and UVs; positions in rig units), each MTL
naming ``../textures/<name>.png``.

rig.usda / rig.usdc
-------------------
A ``SkelRoot`` ``/Rig`` holding the ``Mesh`` ``/Rig/Face`` (``st`` primvar =
the OBJ-convention UVs, since USD's ``st`` runs bottom-up too; vertex
normals), one ``BlendShape`` per expression under the mesh (``offsets`` and
``normalOffsets`` in rig units), bound through ``SkelBindingAPI``, a
one-joint ``Skeleton`` ``/Rig/Skel`` and a ``SkelAnimation`` ``/Rig/Anim``
with ``blendShapes`` and zero ``blendShapeWeights``; ``metersPerUnit =
mm_per_unit / 1000``, ``upAxis = Y``.  A ``UsdPreviewSurface`` material reads
``textures/neutral.png`` (relative to the USD file, as written by
:func:`write_shapes` into the same folder); each BlendShape's
``customData["scanrig:texture"]`` names its expression texture.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np

from scanrig.core.fileio import atomic_path, to_uint8, write_bytes, write_png
from scanrig.rig import Rig

__all__ = ["vertex_normals", "write_glb", "write_shapes", "write_usd", "validate_glb", "find_node_modules",
           "png_bytes"]

# glTF constants
_FLOAT = 5126
_UNSIGNED_INT = 5125
_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963
_LINEAR = 9729
_LINEAR_MIPMAP_LINEAR = 9987
_CLAMP_TO_EDGE = 33071


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals, (V, 3) float32.

    A vertex with no (non-degenerate) triangle gets ``(0, 0, 1)`` so every
    normal is unit length, as glTF requires.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 x area
    n = np.zeros_like(v)
    for k in range(3):
        for c in range(3):
            n[:, c] += np.bincount(f[:, k], weights=fn[:, c], minlength=len(v))
    length = np.linalg.norm(n, axis=1)
    bad = ~(length > 1e-20)
    n[bad] = (0.0, 0.0, 1.0)
    length[bad] = 1.0
    n = (n / length[:, None]).astype(np.float32)
    # renormalise in float32 so |n| is 1 to float32 precision
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def png_bytes(image: np.ndarray) -> bytes:
    """RGB image (float [0, 1] or uint8) encoded as PNG bytes."""
    import cv2

    image = np.asarray(image)
    if image.dtype.kind == "f":
        image = to_uint8(image)
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def _check_rig(rig: Rig) -> None:
    v = len(rig.neutral)
    k = len(rig.names)
    if rig.shapes.shape != (k, v, 3):
        raise ValueError(f"rig.shapes has shape {rig.shapes.shape}, expected {(k, v, 3)}")
    if rig.uv.shape != (v, 2):
        raise ValueError(f"rig.uv has shape {rig.uv.shape}, expected {(v, 2)}")
    if len(rig.textures) != k:
        raise ValueError(f"rig.textures has {len(rig.textures)} images for {k} expressions")
    if len(set(rig.names)) != k or "neutral" in rig.names:
        raise ValueError("expression names must be unique and not 'neutral'")
    faces = np.asarray(rig.faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or (faces.size and (faces.min() < 0 or faces.max() >= v)):
        raise ValueError("rig.faces must be (F, 3) indices into the vertices")
    if not (np.isfinite(rig.neutral).all() and np.isfinite(rig.shapes).all()):
        raise ValueError("rig positions contain NaN or infinite values")


# ---------------------------------------------------------------------------
# glTF
# ---------------------------------------------------------------------------

class _BinBuilder:
    """Accumulates bufferViews and accessors in one 4-byte aligned binary buffer."""

    def __init__(self, gltf):
        self.gltf = gltf
        self.chunks: list[bytes] = []
        self.offset = 0

    def view(self, data: bytes, target: int | None = None) -> int:
        from pygltflib import BufferView

        self.gltf.bufferViews.append(BufferView(buffer=0, byteOffset=self.offset, byteLength=len(data),
                                                target=target))
        pad = -len(data) % 4
        self.chunks.append(data)
        if pad:
            self.chunks.append(b"\0" * pad)
        self.offset += len(data) + pad
        return len(self.gltf.bufferViews) - 1

    def accessor(self, array: np.ndarray, *, kind: str, target: int, bounds: bool = False,
                 name: str | None = None) -> int:
        from pygltflib import Accessor

        array = np.ascontiguousarray(array)
        component = _UNSIGNED_INT if array.dtype == np.uint32 else _FLOAT
        view = self.view(array.tobytes(), target)
        acc = Accessor(bufferView=view, byteOffset=0, componentType=component,
                       count=int(array.shape[0]), type=kind, name=name)
        if bounds and array.size:
            flat = array.reshape(array.shape[0], -1)
            acc.min = [float(x) for x in flat.min(axis=0)]
            acc.max = [float(x) for x in flat.max(axis=0)]
        self.gltf.accessors.append(acc)
        return len(self.gltf.accessors) - 1

    def blob(self) -> bytes:
        return b"".join(self.chunks)


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("scanrig")
    except Exception:  # pragma: no cover - not installed
        return "dev"


def glb_bytes(rig: Rig) -> bytes:
    """The GLB file of ``rig`` as bytes (see the module docstring for the layout)."""
    from pygltflib import (
        GLTF2,
        Asset,
        Attributes,
        Buffer,
        Image,
        Material,
        Mesh,
        Node,
        PbrMetallicRoughness,
        Primitive,
        Sampler,
        Scene,
        Texture,
        TextureInfo,
    )

    _check_rig(rig)
    scale = float(rig.mm_per_unit) / 1000.0
    neutral = np.asarray(rig.neutral, dtype=np.float64)
    faces = np.asarray(rig.faces, dtype=np.int64)
    k = len(rig.names)

    gltf = GLTF2()
    gltf.asset = Asset(version="2.0", generator=f"scanrig {_version()}")
    gltf.asset.extras = {
        "unit": "m",
        "sourceUnit": rig.unit,
        "metresPerSourceUnit": scale,
        "note": f"positions are in metres (glTF); the rig's own unit is {rig.unit!r}: divide by "
                f"{scale:g} to get it back",
    }
    b = _BinBuilder(gltf)
    indices = b.accessor(faces.reshape(-1, 1).astype(np.uint32), kind="SCALAR", target=_ELEMENT_ARRAY_BUFFER,
                         name="indices")
    pos = b.accessor((neutral * scale).astype(np.float32), kind="VEC3", target=_ARRAY_BUFFER, bounds=True,
                     name="neutral_position")
    n0 = vertex_normals(neutral, faces)
    nrm = b.accessor(n0, kind="VEC3", target=_ARRAY_BUFFER, name="neutral_normal")
    uv = np.asarray(rig.uv, dtype=np.float64)
    tex = b.accessor(np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1).astype(np.float32), kind="VEC2",
                     target=_ARRAY_BUFFER, name="texcoord")
    targets = []
    for i, name in enumerate(rig.names):
        shape = np.asarray(rig.shapes[i], dtype=np.float64)
        dpos = ((shape - neutral) * scale).astype(np.float32)
        dnrm = (vertex_normals(shape, faces) - n0).astype(np.float32)
        targets.append({
            "POSITION": b.accessor(dpos, kind="VEC3", target=_ARRAY_BUFFER, bounds=True, name=f"{name}_position"),
            "NORMAL": b.accessor(dnrm, kind="VEC3", target=_ARRAY_BUFFER, name=f"{name}_normal"),
        })
    images = [("neutral", rig.neutral_texture)] + list(zip(rig.names, rig.textures))
    for name, image in images:
        view = b.view(png_bytes(image))
        gltf.images.append(Image(bufferView=view, mimeType="image/png", name=name))
        gltf.textures.append(Texture(sampler=0, source=len(gltf.images) - 1, name=name))
    gltf.samplers.append(Sampler(magFilter=_LINEAR, minFilter=_LINEAR_MIPMAP_LINEAR, wrapS=_CLAMP_TO_EDGE,
                                 wrapT=_CLAMP_TO_EDGE))
    gltf.materials.append(Material(
        name="neutral",
        pbrMetallicRoughness=PbrMetallicRoughness(baseColorTexture=TextureInfo(index=0), metallicFactor=0.0,
                                                  roughnessFactor=1.0),
    ))
    prim = Primitive(attributes=Attributes(POSITION=pos, NORMAL=nrm, TEXCOORD_0=tex), indices=indices,
                     material=0, mode=4, targets=targets or None)
    mesh = Mesh(name="face", primitives=[prim], weights=[0.0] * k or None)
    mesh.extras = {"targetNames": list(rig.names), "neutralTexture": 0,
                   "targetTextures": list(range(1, k + 1))}
    gltf.meshes.append(mesh)
    gltf.nodes.append(Node(name="face", mesh=0))
    gltf.scenes.append(Scene(nodes=[0]))
    gltf.scene = 0
    blob = b.blob()
    gltf.buffers.append(Buffer(byteLength=len(blob)))
    gltf.set_binary_blob(blob)
    data = b"".join(gltf.save_to_bytes())
    if k == 0:
        # pygltflib drops empty lists; keep the (empty) extras lists that readers look for.
        data = _patch_empty_extras(data)
    return data


def _patch_empty_extras(data: bytes) -> bytes:
    """Re-emit a GLB whose JSON has mesh.extras with empty targetNames/targetTextures."""
    import struct

    json_len = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + json_len])
    doc["meshes"][0].setdefault("extras", {}).update({"targetNames": [], "targetTextures": [], "neutralTexture": 0})
    text = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 4)
    rest = data[20 + json_len:]
    total = 12 + 8 + len(text) + len(rest)
    return b"glTF" + struct.pack("<II", 2, total) + struct.pack("<I", len(text)) + b"JSON" + text + rest


def write_glb(path: str | Path, rig: Rig) -> None:
    """Write ``rig`` as a glTF 2.0 binary (layout and units: module docstring), atomically."""
    write_bytes(path, glb_bytes(rig))


# ---------------------------------------------------------------------------
# OBJ shapes
# ---------------------------------------------------------------------------

def write_shapes(out_dir: str | Path, rig: Rig) -> None:
    """Write ``shapes/<name>.obj`` + ``.mtl`` and ``textures/<name>.png`` for the
    neutral and every expression (identical vertex count and order, the
    artist UVs, positions in rig units), each file atomically."""
    from scanrig.scans import write_textured_obj

    _check_rig(rig)
    out_dir = Path(out_dir)
    (out_dir / "shapes").mkdir(parents=True, exist_ok=True)
    (out_dir / "textures").mkdir(parents=True, exist_ok=True)
    items = [("neutral", rig.neutral, rig.neutral_texture)]
    items += [(name, rig.shapes[i], rig.textures[i]) for i, name in enumerate(rig.names)]
    for name, verts, texture in items:
        write_textured_obj(out_dir / "shapes" / f"{name}.obj", verts, rig.faces, rig.uv, texture,
                           texture_name=f"../textures/{name}.png")


# ---------------------------------------------------------------------------
# USD
# ---------------------------------------------------------------------------

def _usd_name(name: str, used: set[str]) -> str:
    """A valid, unique USD prim name for an expression name."""
    import re

    base = re.sub(r"[^A-Za-z0-9_]", "_", name) or "shape"
    if base[0].isdigit():
        base = "_" + base
    out, i = base, 1
    while out in used:
        i += 1
        out = f"{base}_{i}"
    used.add(out)
    return out


def write_usd(path: str | Path, rig: Rig, *, texture: str | None = "textures/neutral.png") -> None:
    """Write ``rig`` as a UsdSkel blend-shape rig (``.usda`` or ``.usdc``), atomically.

    Parameters
    ----------
    texture : str or None
        Path of the neutral texture relative to the USD file; the PNG is
        (re)written there too (the same file :func:`write_shapes` writes), so
        the stage's asset references always resolve.  ``None``: no material.
    """
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt

    _check_rig(rig)
    path = Path(path)
    if path.suffix not in (".usda", ".usdc", ".usd"):
        raise ValueError(f"{path}: a USD file must end in .usda, .usdc or .usd")
    neutral = np.asarray(rig.neutral, dtype=np.float32)
    faces = np.asarray(rig.faces, dtype=np.int64)
    with atomic_path(path) as tmp:
        stage = Usd.Stage.CreateNew(str(tmp))
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, float(rig.mm_per_unit) / 1000.0)
        stage.SetMetadata("comment", f"scanrig {_version()} blendshape rig; unit {rig.unit!r}")
        root = UsdSkel.Root.Define(stage, "/Rig")
        stage.SetDefaultPrim(root.GetPrim())

        mesh = UsdGeom.Mesh.Define(stage, "/Rig/Face")
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(neutral))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, dtype=np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.reshape(-1).astype(np.int32)))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
        lo, hi = neutral.min(axis=0), neutral.max(axis=0)
        mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]))
        n0 = vertex_normals(neutral, faces)
        mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(n0))
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
        st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                     UsdGeom.Tokens.vertex)
        st.Set(Vt.Vec2fArray.FromNumpy(np.asarray(rig.uv, dtype=np.float32)))

        used: set[str] = set()
        shape_paths = []
        for i, name in enumerate(rig.names):
            prim_path = mesh.GetPath().AppendChild(_usd_name(name, used))
            bs = UsdSkel.BlendShape.Define(stage, prim_path)
            shape = np.asarray(rig.shapes[i], dtype=np.float32)
            bs.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy((shape.astype(np.float64) - neutral).astype(np.float32)))
            bs.CreateNormalOffsetsAttr(Vt.Vec3fArray.FromNumpy(vertex_normals(shape, faces) - n0))
            bs.GetPrim().SetCustomDataByKey("scanrig:name", name)
            bs.GetPrim().SetCustomDataByKey("scanrig:texture", f"textures/{name}.png")
            shape_paths.append(prim_path)

        skel = UsdSkel.Skeleton.Define(stage, "/Rig/Skel")
        skel.CreateJointsAttr(Vt.TokenArray(["root"]))
        skel.CreateBindTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1.0)]))
        skel.CreateRestTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1.0)]))
        anim = UsdSkel.Animation.Define(stage, "/Rig/Skel/Anim")
        anim.CreateJointsAttr(Vt.TokenArray(["root"]))
        anim.CreateTranslationsAttr(Vt.Vec3fArray([Gf.Vec3f(0, 0, 0)]))
        anim.CreateRotationsAttr(Vt.QuatfArray([Gf.Quatf(1, 0, 0, 0)]))
        anim.CreateScalesAttr(Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)]))
        tokens = [p.name for p in shape_paths]
        anim.CreateBlendShapesAttr(Vt.TokenArray(tokens))
        anim.CreateBlendShapeWeightsAttr(Vt.FloatArray(len(tokens)))
        UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])

        binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
        binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
        binding.CreateBlendShapesAttr(Vt.TokenArray(tokens))
        binding.CreateBlendShapeTargetsRel().SetTargets(shape_paths)
        binding.CreateJointIndicesPrimvar(constant=True, elementSize=1).Set(Vt.IntArray([0]))
        binding.CreateJointWeightsPrimvar(constant=True, elementSize=1).Set(Vt.FloatArray([1.0]))
        binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))

        if texture is not None:
            write_png(path.parent / texture, rig.neutral_texture)
            _bind_preview_material(stage, mesh, texture)
        stage.GetRootLayer().Save()
        del stage


def _bind_preview_material(stage, mesh, texture: str) -> None:
    from pxr import Sdf, UsdShade

    material = UsdShade.Material.Define(stage, "/Rig/Materials/neutral")
    surface = UsdShade.Shader.Define(stage, material.GetPath().AppendChild("Surface"))
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
    surface.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    reader = UsdShade.Shader.Define(stage, material.GetPath().AppendChild("StReader"))
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    image = UsdShade.Shader.Define(stage, material.GetPath().AppendChild("Texture"))
    image.CreateIdAttr("UsdUVTexture")
    image.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(f"./{texture}"))
    image.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
    image.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
        reader.ConnectableAPI(), "result")
    image.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(
        image.ConnectableAPI(), "rgb")
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)


# ---------------------------------------------------------------------------
# Khronos glTF validator
# ---------------------------------------------------------------------------

_SETUP_HINT = "run `make setup` (it runs `npm ci` in the scanrig checkout)"


def find_node_modules() -> Path | None:
    """The ``node_modules`` folder holding ``gltf-validator``.

    ``$SCANRIG_NODE_MODULES`` if set, else the first ``node_modules`` with a
    ``gltf-validator`` package found walking up from this package's folder,
    then from the current directory.
    """
    env = os.environ.get("SCANRIG_NODE_MODULES")
    if env:
        return Path(env)
    for start in (Path(__file__).resolve().parent, Path.cwd().resolve()):
        for folder in (start, *start.parents):
            candidate = folder / "node_modules"
            if (candidate / "gltf-validator" / "package.json").is_file():
                return candidate
    return None


def validate_glb(path: str | Path, *, timeout: float = 300.0) -> dict:
    """Validate a glTF/GLB file with the Khronos glTF-Validator.

    Runs ``node src/scanrig/js/validate_gltf.mjs`` (package data) on the file
    and returns the validator's report (``report["issues"]["numErrors"]``,
    ``["messages"]``...).

    Raises
    ------
    RuntimeError
        If node or the ``gltf-validator`` npm package is missing (the message
        says to run ``make setup``), or the validator could not run.
    FileNotFoundError
        If ``path`` does not exist.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    node = shutil.which("node")
    if node is None:
        raise RuntimeError(f"glTF validation needs Node.js (`node` is not on PATH): install Node 20+, then "
                           f"{_SETUP_HINT}")
    modules = find_node_modules()
    if modules is None or not (modules / "gltf-validator").is_dir():
        where = f"in {modules}" if modules is not None else "in any node_modules above the scanrig package"
        raise RuntimeError(f"the npm package gltf-validator is not installed ({where}): {_SETUP_HINT}, or set "
                           "SCANRIG_NODE_MODULES to the node_modules folder that has it")
    script = Path(__file__).resolve().parent / "js" / "validate_gltf.mjs"
    if not script.is_file():
        raise RuntimeError(f"{script}: validator script missing from the scanrig package (reinstall scanrig)")
    proc = subprocess.run([node, str(script), str(path), str(modules)], capture_output=True, text=True,
                          timeout=timeout)
    if proc.returncode == 2:
        raise RuntimeError(f"{proc.stderr.strip()}: {_SETUP_HINT}")
    if proc.returncode != 0:
        raise RuntimeError(f"{path}: glTF validator failed (exit {proc.returncode}): {proc.stderr.strip()}")
    try:
        return json.loads(proc.stdout)
    except json.JSONDecodeError as exc:
        raise RuntimeError(f"{path}: glTF validator printed no JSON report: {proc.stdout[:200]!r}") from exc
