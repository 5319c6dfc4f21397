"""Stage 8, export: a :class:`~scanrig.rig.Rig` as the files real tools load, one module per format.

Every file is written atomically (:func:`scanrig.core.atomic_path`): a failed or
interrupted export never leaves a partial file behind.  Every writer takes
``masked`` (bake the region masks in, so each target is
``Rig.evaluate({name: 1}) - neutral``; the low-level writers default to the raw
deltas the build keeps in RIG_DIR, which the viewer and :meth:`Rig.load` mask
themselves) and ``names`` (``"scan"`` or ``"arkit"``, :mod:`.names`).

* :mod:`.gltf`: ``rig.glb`` (morph targets, per-expression textures) and the Khronos validator;
* :mod:`.obj`: ``shapes/<name>.obj`` + ``.mtl`` and ``textures/<name>.png``;
* :mod:`.usd`: ``rig.usda`` / ``rig.usdc`` (UsdSkel blend shapes), ``.usdz`` packages, OpenUSD validation;
* :mod:`.fbx`: FBX with shape keys, written by Blender (:mod:`.blender_fbx`, run under ``.venv-blender``);
* :mod:`.names`: ARKit target names;
* :mod:`.files`: :func:`export_rig`, the ``scanrig export`` command's one call.
"""

from .fbx import BLENDER_HINT, BlenderMissingError, find_blender_python, run_blender_script, write_fbx
from .files import FORMATS, ExportResult, export_rig
from .gltf import find_node_modules, glb_bytes, validate_glb, write_glb
from .names import NAME_SCHEMES, NameTable, arkit_names, arkit_table_markdown, name_table
from .obj import write_shapes
from .prepare import check_rig, export_normals, prepared_rig
from .usd import validate_usd, write_usd, write_usdz

__all__ = [
    "BLENDER_HINT", "FORMATS", "NAME_SCHEMES", "BlenderMissingError", "ExportResult", "NameTable", "arkit_names",
    "arkit_table_markdown", "check_rig", "export_normals", "export_rig", "find_blender_python", "find_node_modules",
    "glb_bytes", "name_table", "prepared_rig", "run_blender_script", "validate_glb", "validate_usd", "write_fbx",
    "write_glb", "write_shapes", "write_usd", "write_usdz",
]
