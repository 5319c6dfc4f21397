"""Write a built rig into RIG_DIR as one consistent set of files.

Every file is first written into ``RIG_DIR/.staging/`` and only when all of
them exist are they renamed into place, so a failed or interrupted build never
leaves a half-written rig (at worst a stale ``.staging`` folder, removed by the
next build).  Outputs of expressions no longer in the rig are removed.

Layout::

    RIG_DIR/rig.glb              glTF 2.0, morph targets (masks applied) + per-expression textures
    RIG_DIR/rig.usda             USD with UsdSkel blend shapes (masks applied)
    RIG_DIR/rig.json             manifest: names, unit, scale, timings, quality, failed expressions
    RIG_DIR/report.html          visual quality report
    RIG_DIR/shapes/<name>.obj    neutral and every expression, unmasked (+ .mtl): what Rig.load reads
    RIG_DIR/textures/<name>.png  matching textures
    RIG_DIR/maps/<name>.exr      cylindrical maps in the neutral UV space
    RIG_DIR/masks/<region>.png   region masks in the texture layout (16-bit)
"""

from __future__ import annotations

import json
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from .. import export, masks, unwrap
from ..core import write_text
from ..rig import Rig
from .report import write_report


def write_outputs(out_dir: Path, rig: Rig, neutral, results, *, failed=(), jobs: int = 1) -> None:
    """Write the rig, maps and report; see the module docstring for the layout.

    Parameters
    ----------
    out_dir : Path
    rig : Rig
    neutral : pipeline.NeutralStage
    results : list of pipeline.ExpressionResult
        In ``rig.names`` order; ``warped`` is None for cached results, whose
        map is already in ``out_dir/maps``, and for results whose maps were
        written to ``maps_file`` as soon as computed.
    failed : sequence of pipeline.ExpressionFailure
        Expressions left out of the rig, shown at the top of the report.
    jobs : int
        Files written at once: the shapes, ``rig.glb`` and the report are independent, and
        most of their time is image encoding, which runs outside the GIL.
    """

    out_dir.mkdir(parents=True, exist_ok=True)
    staging = out_dir / ".staging"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    try:
        unwrap.write_maps(staging / "maps" / f"{neutral.scan_name}.exr", neutral.maps)
        for r in results:
            if r.warped is not None:
                unwrap.write_maps(staging / "maps" / f"{r.name}.exr", r.warped)
            elif r.maps_file is not None:
                _place(r.maps_file, staging / "maps" / f"{r.name}.exr")
        if rig.masks is not None:
            rig.metadata["masks"] = masks.write_masks(staging, rig.names, rig.masks)
        # what clients load plays what the viewer and Rig.evaluate play: the masks applied.  USD on
        # this thread, before the others start: pxr's first import hung beside other working threads.
        export.write_usd(staging / "rig.usda", rig, masked=True)
        writers = [
            lambda: export.write_shapes(staging, rig),
            lambda: export.write_glb(staging / "rig.glb", rig, masked=True),
            lambda: write_report(staging / "report.html", rig, neutral, results, failed=failed),
        ]
        with ThreadPoolExecutor(max_workers=max(1, jobs), thread_name_prefix="scanrig-write") as pool:
            for written in [pool.submit(w) for w in writers]:
                written.result()  # the first failure is raised, after every writer has ended
        write_text(staging / "rig.json", json.dumps(rig.metadata, indent=2))
        _commit(staging, out_dir)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    keep = {"neutral", neutral.scan_name, *rig.names, *(rig.masks.regions if rig.masks is not None else [])}
    for sub, suffixes in (("shapes", (".obj", ".mtl")), ("textures", (".png",)), ("maps", (".exr",)),
                          ("masks", (".png",))):
        folder = out_dir / sub
        if folder.is_dir():
            for f in folder.iterdir():
                if f.suffix in suffixes and f.stem not in keep:
                    f.unlink()


def _place(src: Path, dst: Path) -> None:
    """``src`` at ``dst`` too: a hard link where the file system allows one, else a copy."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def _commit(staging: Path, out_dir: Path) -> None:
    """Rename every staged file onto its final path (each rename is atomic)."""
    for src in sorted(staging.rglob("*")):
        if src.is_file():
            dst = out_dir / src.relative_to(staging)
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dst)

