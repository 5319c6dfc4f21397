"""The ``scanrig export`` command (registered by :mod:`scanrig.cli`)::

    scanrig export RIG_DIR --format gltf|usd|usdz|fbx|obj [--names scan|arkit] [--raw] -o OUT

Register with ``app.command("export")(export_command)``.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from ..core import ScanrigError
from ..export import export_rig
from .console import console, fail


class Format(str, Enum):
    gltf = "gltf"
    usd = "usd"
    usdz = "usdz"
    fbx = "fbx"
    obj = "obj"


class Names(str, Enum):
    scan = "scan"
    arkit = "arkit"


def export_command(
    rig_dir: Annotated[Path, typer.Argument(help="A rig folder written by `scanrig build`.")],
    format: Annotated[Format, typer.Option(
        "--format", "-f", help="gltf (.glb), usd (.usda/.usdc + textures/), usdz, fbx (by Blender: `make blender`; "
                               "+ textures/), obj (a folder: shapes/, textures/).")],
    out: Annotated[Path, typer.Option(
        "-o", "--out", help="The file to write (the folder for obj), outside RIG_DIR.")],
    names: Annotated[Names, typer.Option(
        help="Target names: the scan file names, or Apple ARKit's 52 (unmapped expressions keep their own "
             "names and are listed).")] = Names.scan,
    raw: Annotated[bool, typer.Option(
        "--raw", help="Export the unmasked deltas (default: masked, what the viewer and Rig.evaluate play); the "
                      "file's metadata says which.")] = False,
) -> None:
    """Export a rig for other tools: targets equal to what the viewer plays, scan or ARKit names."""
    try:
        res = export_rig(rig_dir, out, format=format.value, names=names.value, masked=not raw)
    except ScanrigError as exc:
        fail(exc)
    renamed = [(s, e) for s, e in zip(res.names.source, res.names.exported) if s != e]
    for s, e in renamed:
        console.print(f"  {s} -> {e}", highlight=False)
    for name, why in res.names.unmapped:
        console.print(f"[yellow]not an ARKit name:[/] {name} ({why}); kept as {name!r}", highlight=False)
    console.print(f"{len(res.names.exported)} targets, {res.deltas} deltas, {names.value} "
                  f"names", highlight=False)
    print(f"{res.format}: {res.out}")
