"""FBX export through Blender (``bpy`` 4.5 LTS in its own virtual environment).

FBX has no open writer in Python; Blender's is the reference one.  bpy pins
numpy<2, so it cannot share scanrig's environment: ``make blender`` creates
``.venv-blender`` in the checkout, and :func:`write_fbx` runs the script
:mod:`.blender_fbx` (executed as a file, importing nothing from scanrig) under
its Python in a subprocess.  The rig goes to Blender as a temporary GLB
(:func:`.gltf.glb_bytes`, metres) and comes out as:

* ``OUT.fbx``: one mesh with one **shape key** per expression (named like the
  GLB's targets), no animation; Blender writes FBX in centimetres (the file's
  ``UnitScaleFactor`` is 100; importers such as Blender, Maya, Unreal convert
  back) and Y-up;
* ``textures/<name>.png`` **beside** ``OUT.fbx``: the neutral texture (the FBX
  material's diffuse map, a relative path) and each shape key's texture under
  the shape key's name (FBX has no slot for them; blend as
  ``T0 + sum_k w_k (T_k - T0)``).

The interpreter is ``$SCANRIG_BLENDER_PYTHON`` if set, else
``.venv-blender/bin/python`` in the first folder above this package or the
current directory that has one.
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
from pathlib import Path

from ..core import ScanrigError, atomic_path, write_png
from ..rig import Rig
from .gltf import glb_bytes
from .prepare import prepared_rig

#: How to get Blender's Python, for error messages.
BLENDER_HINT = "run `make blender` in the scanrig checkout (it creates .venv-blender with bpy 4.5), or set " \
               "SCANRIG_BLENDER_PYTHON to a Python 3.11 that has bpy"


class BlenderMissingError(ScanrigError):
    """Blender's Python (bpy) is not installed where scanrig looks for it."""


def find_blender_python() -> Path | None:
    """The Python that has ``bpy``: ``$SCANRIG_BLENDER_PYTHON``, else the first
    ``.venv-blender/bin/python`` walking up from this package's folder, then from
    the current directory; None when there is none."""
    env = os.environ.get("SCANRIG_BLENDER_PYTHON")
    if env:
        return Path(env)
    for start in (Path(__file__).resolve().parent, Path.cwd().resolve()):
        for folder in (start, *start.parents):
            candidate = folder / ".venv-blender" / "bin" / "python"
            if candidate.is_file():
                return candidate
    return None


def blender_python() -> Path:
    """:func:`find_blender_python`, or raise :class:`BlenderMissingError` (naming ``make blender``)."""
    python = find_blender_python()
    if python is None or not python.is_file():
        where = f" ({python} does not exist)" if python is not None else ""
        raise BlenderMissingError(f"FBX export needs Blender's Python module bpy, which is not installed{where}: "
                                  f"{BLENDER_HINT}")
    return python


def run_blender_script(script: str | Path, *args: str, timeout: float = 600.0) -> str:
    """Run ``script`` (a file) under Blender's Python with ``args``; return its stdout.

    Raises
    ------
    BlenderMissingError
        When there is no Blender Python (the message names ``make blender``).
    scanrig.core.ScanrigError
        When the script fails (with the end of Blender's output).
    """
    python = blender_python()
    proc = subprocess.run([str(python), str(script), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)
    if proc.returncode != 0:
        tail = "\n".join((proc.stderr.strip() or proc.stdout.strip()).splitlines()[-8:])
        if "No module named 'bpy'" in tail:
            raise BlenderMissingError(f"{python} has no bpy module: {BLENDER_HINT}")
        raise ScanrigError(f"Blender ({python}) failed running {Path(script).name} (exit {proc.returncode}): {tail}")
    return proc.stdout


def write_fbx(path: str | Path, rig: Rig, *, masked: bool = False, names: str = "scan",
              timeout: float = 600.0) -> list[str]:
    """Write ``rig`` as ``path`` (FBX, shape keys) and ``textures/*.png`` beside it, by Blender.

    Parameters
    ----------
    path : path-like
        The ``.fbx`` to write (atomically); ``textures/`` is written in its folder.
    rig : Rig
    masked : bool
        Bake the region masks into the shape keys and textures.
    names : {"scan", "arkit"}
        Shape-key names (:func:`.names.arkit_names`).
    timeout : float
        Seconds Blender may take.

    Returns
    -------
    list of str
        The shape-key names Blender wrote, in rig order.

    Raises
    ------
    BlenderMissingError
        Without ``.venv-blender`` (``make blender``).
    """
    path = Path(path)
    if path.suffix.lower() != ".fbx":
        raise ValueError(f"{path}: an FBX file must end in .fbx")
    baked, _ = prepared_rig(rig, masked=masked, names=names)
    blender_python()  # BlenderMissingError before anything is written
    tex_dir = path.parent / "textures"
    write_png(tex_dir / "neutral.png", baked.neutral_texture)
    for name, image in zip(baked.names, baked.textures):
        write_png(tex_dir / f"{name}.png", image)
    script = Path(__file__).resolve().parent / "blender_fbx.py"
    with tempfile.TemporaryDirectory(prefix="scanrig-fbx-") as tmp:
        glb = Path(tmp) / "rig.glb"
        glb.write_bytes(glb_bytes(rig, masked=masked, names=names))
        with atomic_path(path) as out:
            stdout = run_blender_script(script, glb, out, (tex_dir / "neutral.png").resolve(), timeout=timeout)
    lines = [line for line in stdout.splitlines() if line.startswith("{")]
    written = json.loads(lines[-1])["shape_keys"] if lines else []
    if written != list(baked.names):
        raise ScanrigError(f"{path}: Blender wrote shape keys {written}, expected {list(baked.names)}")
    return written
