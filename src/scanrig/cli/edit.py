"""The ``scanrig edit`` command (registered by :mod:`scanrig.cli`)::

    scanrig edit SCANS_DIR [--rig RIG_DIR] [--port 0] [--no-browser] [--resolution 1024] [--neutral neutral]

Register with ``app.command("edit")(edit_command)``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ..core import ScanrigError
from ..editor import DEFAULT_RESOLUTION, edit
from .console import fail


def edit_command(
    scans_dir: Annotated[Path, typer.Argument(help="The scans folder (`scanrig build`'s input).")],
    rig: Annotated[Path | None, typer.Option(
        "--rig", help="Rig folder for the page's \"rebuild rig\" button (`scanrig build` from the saved edits); "
                      "nothing is written there otherwise.")] = None,
    port: Annotated[int, typer.Option(help="Port on 127.0.0.1 (0: any free port).")] = 0,
    no_browser: Annotated[bool, typer.Option("--no-browser", help="Do not open a web browser.")] = False,
    resolution: Annotated[int, typer.Option(
        help="Map side (px) of the interactive re-solves; edits do not depend on it.")] = DEFAULT_RESOLUTION,
    neutral: Annotated[str, typer.Option(help="Name of the neutral scan.")] = "neutral",
) -> None:
    """Edit the correspondence of each expression in a web page: landmarks, pins, occlusion masks.

    Saving writes SCANS_DIR/<name>.edits.json (and <name>.landmarks.json when landmarks were
    edited), which a later `scanrig build` reads.
    """
    try:
        edit(scans_dir, rig_dir=rig, port=port, open_browser=not no_browser, resolution=resolution, neutral=neutral)
    except ScanrigError as exc:
        fail(exc)
