"""``scanrig export``: a built rig as the file a client tool wants, in one call.

=========  ============================  ==============================================
format     OUT                           written
=========  ============================  ==============================================
``gltf``   ``NAME.glb``                  one file; textures embedded (:mod:`.gltf`)
``usd``    ``NAME.usda`` / ``.usdc``     the stage + ``textures/<name>.png`` beside it
``usdz``   ``NAME.usdz``                 one package (``rig.usdc`` + ``textures/``)
``fbx``    ``NAME.fbx``                  by Blender + ``textures/<name>.png`` beside it
``obj``    a folder                      ``shapes/<name>.obj`` + ``.mtl``, ``textures/``,
                                         ``export.json``
=========  ============================  ==============================================

Targets are **masked** by default (``Rig.evaluate({name: 1})``, what the viewer
plays); ``masked=False`` (``--raw``) writes the unmasked deltas, and every
format records which (glTF ``extras.deltas``, USD ``customData
scanrig:deltas``, ``export.json``; FBX carries no metadata: its file name is
the user's).  OUT must lie outside RIG_DIR, so an export never overwrites the
rig's own files (``shapes/``, ``textures/``, ``rig.glb``...).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from ..core import InputError, write_text
from ..rig import Rig
from .fbx import write_fbx
from .gltf import write_glb
from .names import NameTable, name_table
from .obj import write_shapes
from .usd import write_usd, write_usdz

#: ``scanrig export --format`` values and the OUT suffixes each accepts (None: a folder).
FORMATS: dict[str, tuple[str, ...] | None] = {
    "gltf": (".glb",), "usd": (".usda", ".usdc", ".usd"), "usdz": (".usdz",), "fbx": (".fbx",), "obj": None,
}


@dataclass
class ExportResult:
    """What :func:`export_rig` wrote.

    Attributes
    ----------
    out : Path
        The file (or, for ``obj``, the folder) written.
    format : str
    deltas : str
        ``"masked"`` or ``"raw"``.
    names : NameTable
        Each expression's exported name (and, for ARKit names, :attr:`NameTable.unmapped`).
    side_files : list of Path
        Files written beside ``out`` (textures).
    """

    out: Path
    format: str
    deltas: str
    names: NameTable
    side_files: list[Path] = field(default_factory=list)


def _check_out(rig_dir: Path, out: Path, fmt: str) -> None:
    if fmt not in FORMATS:
        raise InputError(out, f"unknown export format {fmt!r} (use one of {', '.join(FORMATS)})")
    suffixes = FORMATS[fmt]
    if suffixes is not None and out.suffix.lower() not in suffixes:
        raise InputError(out, f"a {fmt} export must end in {' or '.join(suffixes)}")
    if suffixes is None and out.exists() and not out.is_dir():
        raise InputError(out, "an obj export is a folder, and this is a file")
    rig_root, target = rig_dir.resolve(), out.resolve()
    if target == rig_root or rig_root in target.parents:
        raise InputError(out, f"is inside the rig folder {rig_dir}: write exports outside it, so the rig's own "
                              "files are never overwritten")


def export_rig(rig_dir: str | Path, out: str | Path, *, format: str, names: str = "scan",
               masked: bool = True) -> ExportResult:
    """Export the rig in ``rig_dir`` as ``format`` to ``out`` (table: module docstring).

    Parameters
    ----------
    rig_dir : path-like
        A RIG_DIR written by ``scanrig build`` (:meth:`Rig.load`).
    out : path-like
        The file to write, or the folder for ``obj``; outside ``rig_dir``.
    format : {"gltf", "usd", "usdz", "fbx", "obj"}
    names : {"scan", "arkit"}
        Target names (:func:`.names.arkit_names` for the ARKit rule).
    masked : bool
        Masked deltas (True, what the viewer plays) or raw ones.

    Raises
    ------
    scanrig.core.InputError
        Bad RIG_DIR, OUT inside RIG_DIR, wrong OUT suffix.
    scanrig.export.BlenderMissingError
        ``fbx`` without ``.venv-blender`` (``make blender``).
    """
    rig_dir, out = Path(rig_dir), Path(out)
    _check_out(rig_dir, out, format)
    rig = Rig.load(rig_dir)
    table = name_table(rig.names, names)
    deltas = "masked" if masked else "raw"
    side: list[Path] = []
    tex = out.parent / "textures"
    if format == "gltf":
        write_glb(out, rig, masked=masked, names=names)
    elif format == "usd":
        write_usd(out, rig, masked=masked, names=names, expression_textures=True)
        side = [tex / f"{n}.png" for n in ("neutral", *table.exported)]
    elif format == "usdz":
        write_usdz(out, rig, masked=masked, names=names)
    elif format == "fbx":
        write_fbx(out, rig, masked=masked, names=names)
        side = [tex / f"{n}.png" for n in ("neutral", *table.exported)]
    else:
        info = write_shapes(out, rig, masked=masked, names=names)
        manifest = {"deltas": deltas, "names": names, "unit": rig.unit, "mm_per_unit": rig.mm_per_unit,
                    "expressions": list(table.exported), "sourceNames": info["sourceNames"],
                    "shapes": "shapes/<name>.obj (positions in the rig's unit)",
                    "textures": "textures/<name>.png; colour = T_neutral + sum_k w_k (T_k - T_neutral)"}
        write_text(out / "export.json", json.dumps(manifest, indent=2))
    return ExportResult(out=out, format=format, deltas=deltas, names=table, side_files=side)
