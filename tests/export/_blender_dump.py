"""Run under Blender's Python (``.venv-blender/bin/python _blender_dump.py OUT.npz FILE...``), not by pytest.

Imports each FILE (``.glb``, ``.usda``/``.usdc``/``.usdz``, ``.fbx``) into an empty scene
and, for its mesh, sets each shape key alone to 1 and records the evaluated
vertices in world coordinates (metres, Blender's Z-up).  ``OUT.npz`` holds
``"<i>:basis"`` and ``"<i>:<shape key>"`` arrays (V, 3) for file ``i``, and
``"<i>:names"``, the shape-key names in order.  Imports only bpy, numpy and the
standard library.
"""

import sys
from pathlib import Path

import bpy
import numpy as np


def import_file(path: Path) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    suffix = path.suffix.lower()
    if suffix == ".glb":
        bpy.ops.import_scene.gltf(filepath=str(path))
    elif suffix in (".usda", ".usdc", ".usd", ".usdz"):
        bpy.ops.wm.usd_import(filepath=str(path))
    elif suffix == ".fbx":
        bpy.ops.import_scene.fbx(filepath=str(path))
    else:
        raise SystemExit(f"{path}: cannot import")


def evaluated(obj) -> np.ndarray:
    dg = bpy.context.evaluated_depsgraph_get()
    dg.update()
    ev = obj.evaluated_get(dg)
    mesh = ev.to_mesh()
    co = np.empty(len(mesh.vertices) * 3, np.float64)
    mesh.vertices.foreach_get("co", co)
    m = np.array(ev.matrix_world, np.float64)
    ev.to_mesh_clear()
    co = co.reshape(-1, 3)
    return co @ m[:3, :3].T + m[:3, 3]


def main(out: str, files: list[str]) -> None:
    result = {}
    for i, f in enumerate(files):
        import_file(Path(f))
        meshes = [o for o in bpy.context.scene.objects if o.type == "MESH"]
        if len(meshes) != 1:
            raise SystemExit(f"{f}: {len(meshes)} meshes imported")
        obj = meshes[0]
        keys = obj.data.shape_keys
        blocks = list(keys.key_blocks[1:]) if keys is not None else []
        if keys is not None:
            keys.animation_data_clear()
        for ad_owner in (obj, obj.parent):
            if ad_owner is not None:
                ad_owner.animation_data_clear()
        for b in blocks:
            b.value = 0.0
        result[f"{i}:basis"] = evaluated(obj)
        for b in blocks:
            b.value = 1.0
            result[f"{i}:{b.name}"] = evaluated(obj)
            b.value = 0.0
        result[f"{i}:names"] = np.array([b.name for b in blocks])
    np.savez(out, **result)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
