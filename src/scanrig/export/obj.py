"""OBJ export: ``shapes/<name>.obj`` + ``.mtl`` and ``textures/<name>.png``.

``shapes/<name>.obj`` + ``.mtl`` for ``"neutral"`` and every expression
(identical vertex count, order and UVs; positions in rig units), each MTL
naming ``../textures/<name>.png``.  With ``masked=True`` the expression shapes
and textures have the region masks baked in (:func:`.prepare.prepared_rig`);
the build's own ``RIG_DIR/shapes`` are raw (``masked=False``), since
:meth:`scanrig.rig.Rig.load` reads them and applies the masks itself.
"""

from __future__ import annotations

from pathlib import Path

from ..rig import Rig
from ..scans import write_textured_obj
from .prepare import prepared_rig


def write_shapes(out_dir: str | Path, rig: Rig, *, masked: bool = False, names: str = "scan") -> dict:
    """Write ``shapes/<name>.obj`` + ``.mtl`` and ``textures/<name>.png`` for the
    neutral and every expression (identical vertex count and order, the
    artist UVs, positions in rig units), each file atomically.

    Parameters
    ----------
    out_dir : path-like
        Folder that gets ``shapes/`` and ``textures/``.
    rig : Rig
    masked : bool
        Bake the region masks into the shapes and textures.
    names : {"scan", "arkit"}
        File names: the rig's expression names or their ARKit names.

    Returns
    -------
    dict
        What :func:`.prepare.prepared_rig` records (``deltas``, ``names``, ``sourceNames``).
    """
    rig, info = prepared_rig(rig, masked=masked, names=names)
    out_dir = Path(out_dir)
    (out_dir / "shapes").mkdir(parents=True, exist_ok=True)
    (out_dir / "textures").mkdir(parents=True, exist_ok=True)
    items = [("neutral", rig.neutral, rig.neutral_texture)]
    items += [(name, rig.shapes[i], rig.textures[i]) for i, name in enumerate(rig.names)]
    for name, verts, texture in items:
        write_textured_obj(out_dir / "shapes" / f"{name}.obj", verts, rig.faces, rig.uv, texture,
                           texture_name=f"../textures/{name}.png")
    return info
