"""glTF -> FBX through Blender: a script run as a file by Blender's own Python (``bpy``).

Not imported by scanrig (bpy lives in its own virtual environment, ``make
blender``, since it pins numpy<2): :func:`scanrig.export.write_fbx` runs::

    .venv-blender/bin/python blender_fbx.py IN.glb OUT.fbx TEXTURE.png

It imports ``IN.glb`` (morph targets become shape keys named from
``targetNames``; positions in metres, Blender's Z-up), clears the shape keys'
animation and values, points the material's image at ``TEXTURE.png`` (the
neutral texture written beside the FBX, referenced by a relative path) and
exports the mesh with its shape keys as FBX (Blender writes centimetres:
``UnitScaleFactor`` 100 in the file; importers convert back).  Imports only
``bpy`` and the standard library; prints one JSON line ``{"shape_keys": [...]}``.
"""

import json
import os
import sys

import bpy


def main(argv):
    src, dst, texture = argv
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=src)
    meshes = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    if len(meshes) != 1:
        raise SystemExit(f"{src}: expected one mesh, Blender imported {len(meshes)}")
    obj = meshes[0]
    keys = obj.data.shape_keys
    names = []
    if keys is not None:
        keys.animation_data_clear()  # else the values come from the glTF weights animation at frame 1
        for block in keys.key_blocks[1:]:
            block.value = 0.0
            names.append(block.name)
    for image in bpy.data.images:
        if image.packed_file is not None:
            image.unpack(method="REMOVE")
        image.filepath = texture
    bpy.ops.export_scene.fbx(filepath=dst, use_selection=False, object_types={"MESH"}, bake_anim=False,
                             add_leaf_bones=False, path_mode="RELATIVE", embed_textures=False,
                             mesh_smooth_type="OFF", use_mesh_modifiers=False)
    if not os.path.isfile(dst):
        raise SystemExit(f"{dst}: Blender wrote no FBX")
    print(json.dumps({"shape_keys": names}))


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:])
