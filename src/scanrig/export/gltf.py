"""glTF 2.0 binary export (``rig.glb``) and the Khronos glTF-Validator.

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

Masked or raw deltas (``masked``, :func:`.prepare.prepared_rig`): with
``masked=True`` each morph target is ``Rig.evaluate({name: 1}) - neutral`` (the
region masks baked in, what the viewer and recordings play) and its texture
``T0 + M_k (T_k - T0)``; with ``masked=False`` the raw, unmasked ones (the
build's ``rig.glb``, which the viewer masks itself).  ``mesh.extras.deltas``
and ``asset.extras.deltas`` say which (``"masked"`` / ``"raw"``);
``mesh.extras.names`` the name scheme (``"scan"`` / ``"arkit"``) and
``mesh.extras.sourceNames`` the rig's own name of each target.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np

from .._version import __version__
from ..core import png_bytes, write_bytes
from ..rig import Rig
from .prepare import export_normals, prepared_rig

# glTF constants
_FLOAT = 5126
_UNSIGNED_INT = 5125
_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963
_LINEAR = 9729
_LINEAR_MIPMAP_LINEAR = 9987
_CLAMP_TO_EDGE = 33071


class _BinBuilder:
    """Accumulates bufferViews and accessors in one 4-byte aligned binary buffer."""

    def __init__(self, gltf):
        self.gltf = gltf
        self.chunks: list[bytes] = []
        self.offset = 0

    def view(self, data: bytes, target: int | None = None) -> int:
        from pygltflib import BufferView  # heavy: pygltflib, only when writing glTF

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
        from pygltflib import Accessor  # heavy: pygltflib, only when writing glTF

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



def glb_bytes(rig: Rig, *, masked: bool = False, names: str = "scan") -> bytes:
    """The GLB file of ``rig`` as bytes (see the module docstring for the layout).

    Parameters
    ----------
    rig : Rig
    masked : bool
        Bake the region masks into the targets and textures (module docstring).
    names : {"scan", "arkit"}
        Target names (:func:`.names.arkit_names`).
    """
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
    )  # heavy: pygltflib, only when writing glTF

    rig, info = prepared_rig(rig, masked=masked, names=names)
    scale = float(rig.mm_per_unit) / 1000.0
    neutral = np.asarray(rig.neutral, dtype=np.float64)
    faces = np.asarray(rig.faces, dtype=np.int64)
    k = len(rig.names)

    gltf = GLTF2()
    gltf.asset = Asset(version="2.0", generator=f"scanrig {__version__}")
    gltf.asset.extras = {
        "unit": "m",
        "sourceUnit": rig.unit,
        "metresPerSourceUnit": scale,
        "note": f"positions are in metres (glTF); the rig's own unit is {rig.unit!r}: divide by "
                f"{scale:g} to get it back",
        "deltas": info["deltas"],
    }
    b = _BinBuilder(gltf)
    indices = b.accessor(faces.reshape(-1, 1).astype(np.uint32), kind="SCALAR", target=_ELEMENT_ARRAY_BUFFER,
                         name="indices")
    pos = b.accessor((neutral * scale).astype(np.float32), kind="VEC3", target=_ARRAY_BUFFER, bounds=True,
                     name="neutral_position")
    n0 = export_normals(neutral, faces)
    nrm = b.accessor(n0, kind="VEC3", target=_ARRAY_BUFFER, name="neutral_normal")
    uv = np.asarray(rig.uv, dtype=np.float64)
    tex = b.accessor(np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1).astype(np.float32), kind="VEC2",
                     target=_ARRAY_BUFFER, name="texcoord")
    targets = []
    for i, name in enumerate(rig.names):
        shape = np.asarray(rig.shapes[i], dtype=np.float64)
        dpos = ((shape - neutral) * scale).astype(np.float32)
        dnrm = (export_normals(shape, faces) - n0).astype(np.float32)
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
                   "targetTextures": list(range(1, k + 1)), **info,
                   "textureBlend": "colour = T[neutralTexture] + sum_k weights[k] * (T[targetTextures[k]] - "
                                   "T[neutralTexture]), in stored (sRGB) values"}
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

    json_len = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + json_len])
    doc["meshes"][0].setdefault("extras", {}).update({"targetNames": [], "targetTextures": [], "neutralTexture": 0,
                                                      "sourceNames": []})
    text = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 4)
    rest = data[20 + json_len:]
    total = 12 + 8 + len(text) + len(rest)
    return b"glTF" + struct.pack("<II", 2, total) + struct.pack("<I", len(text)) + b"JSON" + text + rest


def write_glb(path: str | Path, rig: Rig, *, masked: bool = False, names: str = "scan") -> None:
    """Write ``rig`` as a glTF 2.0 binary (layout, units, ``masked`` and ``names``: :func:`glb_bytes`),
    atomically."""
    write_bytes(path, glb_bytes(rig, masked=masked, names=names))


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
