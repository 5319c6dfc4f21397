"""The ``scanrig capture`` command (registered by :mod:`scanrig.cli`)::

    scanrig capture FRAMES -o SCANS_DIR/<expression>.obj
    scanrig capture --session SESSION_DIR -o SCANS_DIR
    scanrig capture --realsense [--expressions neutral,smile,...] -o SCANS_DIR

Register with ``app.command("capture")(capture_command)``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ..capture import CaptureOptions, capture_frames, capture_live, capture_session
from ..core import ScanrigError
from .console import console, fail, progress_bar


def capture_command(
    frames: Annotated[Path | None, typer.Argument(
        help="Recorded frames of one expression: a frames folder (intrinsics.json, color/, depth/), a TUM RGB-D "
             "folder or a RealSense .bag.")] = None,
    out: Annotated[Path | None, typer.Option(
        "-o", "--out", help="The scan to write (SCANS_DIR/<expression>.obj), or the scans folder with --session "
                            "and --realsense.")] = None,
    session: Annotated[Path | None, typer.Option(
        help="Capture a whole session: a folder with one recording per expression, named after it.")] = None,
    realsense: Annotated[bool, typer.Option(
        "--realsense", help="Capture live from an attached Intel RealSense camera, prompting for each expression.")
    ] = False,
    expressions: Annotated[str | None, typer.Option(
        help="Comma-separated expression names (--realsense: default 'neutral'; --session: default all).")] = None,
    frame_step: Annotated[int, typer.Option(help="Fuse every k-th frame only (faster, noisier).")] = 1,
) -> None:
    """Fuse RGB-D frames of a held expression into a textured scan (OBJ + MTL + PNG + <name>.capture.json)."""
    modes = [frames is not None, session is not None, realsense]
    if sum(modes) != 1:
        fail(ScanrigError("give exactly one of FRAMES, --session SESSION_DIR or --realsense"))
    if out is None:
        fail(ScanrigError("-o/--out is required (the .obj to write, or the scans folder)"))
    names = [e.strip() for e in expressions.split(",") if e.strip()] if expressions else None
    opt = CaptureOptions(frame_step=frame_step)
    try:
        if frames is not None:
            with progress_bar("capture") as progress:
                res = capture_frames(frames, out, options=opt, progress=progress)
            results = {res.name: res}
        elif session is not None:
            with progress_bar("capture") as progress:
                results = capture_session(session, out, expressions=names, options=opt, progress=progress)
        else:
            def status(name: str, info: dict) -> None:
                console.print(f"\r{name}: {info['state']}, {info['good_frames']} good frames, map "
                              f"{info['coverage']:.0%} full", end="", highlight=False)

            results = capture_live(out, names or ["neutral"], options=opt, status=status)
            console.print()
    except ScanrigError as exc:
        fail(exc)
    for name, res in results.items():
        t = res.timings.get("total_s", res.timings.get("processing_s", 0.0))
        console.print(f"{name}: {len(res.used)} frames fused, {len(res.rejected)} rejected, reference "
                      f"{res.reference_frame}, {len(res.vertices)} vertices, {t:.1f} s", highlight=False)
        print(f"scan: {res.obj_path}")
