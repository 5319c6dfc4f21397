"""Stage 8, export: a :class:`~scanrig.rig.Rig` as the files real tools load, one module per format.

Every file is written atomically (:func:`scanrig.core.atomic_path`): a failed or
interrupted export never leaves a partial file behind.

* :mod:`.gltf`: ``rig.glb`` (morph targets, per-expression textures) and the Khronos validator;
* :mod:`.obj`: ``shapes/<name>.obj`` + ``.mtl`` and ``textures/<name>.png``;
* :mod:`.usd`: ``rig.usda`` / ``rig.usdc`` (UsdSkel blend shapes).
"""

from .gltf import find_node_modules, glb_bytes, validate_glb, write_glb
from .obj import write_shapes
from .prepare import check_rig, export_normals
from .usd import write_usd

__all__ = ["check_rig", "export_normals", "find_node_modules", "glb_bytes", "validate_glb", "write_glb", "write_shapes", "write_usd"]
