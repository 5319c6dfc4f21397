"""Command-line interface: ``scanrig build | synth | bench``.

User errors (:class:`scanrig.errors.ScanrigError`) print one clear line naming
the file and exit with status 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from .._version import __version__
from ..bench import run_bench, run_population_bench
from ..core import ScanrigError
from ..pipeline import BuildInterrupted
from ..pipeline import build as run_build
from ..puppet import puppet
from ..synth import synthesize, write_session
from ..viewer import view
from .batch import batch_command
from .capture import capture_command
from .edit import edit_command
from .export import export_command
from .console import console, fail, plural, progress_bar

#: Exit status of ``scanrig build`` when some expressions failed and the rig holds the others.
PARTIAL_RIG_EXIT = 3
#: Exit status of ``scanrig build`` stopped by Ctrl-C (128 + SIGINT, as shells report it).
INTERRUPTED_EXIT = 130

# Plain help (not rich's panels): flags then read "--no-cache  Recompute ..." without a "<bool>" metavar.
app = typer.Typer(add_completion=False, no_args_is_help=True, rich_markup_mode=None,
                  help="Turn 3D scans of facial expressions into a photoreal blendshape rig.")


def _print_version(value: bool) -> None:
    if value:
        print(f"scanrig {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[bool | None, typer.Option("--version", callback=_print_version, is_eager=True,
                                                 help="Print the version and exit.")] = None,
) -> None:
    """Turn 3D scans of facial expressions into a photoreal blendshape rig."""


@app.command()
def build(
    scans_dir: Annotated[Path, typer.Argument(help="Folder with one scan per expression (neutral.obj, jawOpen.obj, ...).")],
    out: Annotated[Path, typer.Option("-o", "--out", help="Rig folder to write.")],
    neutral: Annotated[str, typer.Option(help="Name of the neutral scan (file stem).")] = "neutral",
    resolution: Annotated[int, typer.Option(help="Side of the cylindrical maps, pixels.")] = 1024,
    artist_mesh: Annotated[Path | None, typer.Option(help="OBJ in the neutral scan's frame to use as the rig mesh.")] = None,
    vertices: Annotated[int | None, typer.Option(help="Vertex count of the decimated artist mesh (default 12000; not with --artist-mesh).")] = None,
    texture_size: Annotated[int | None, typer.Option(help="Side of the output textures (default: resolution).")] = None,
    jobs: Annotated[int, typer.Option("--jobs", "-j", help="Expressions processed in parallel.")] = 1,
    no_cache: Annotated[bool, typer.Option("--no-cache", help="Recompute everything, ignoring RIG_DIR/.cache.")] = False,
    split_symmetric: Annotated[bool, typer.Option("--split-symmetric", help="Split symmetric expressions into <name>_L and <name>_R.")] = False,
    strict: Annotated[bool, typer.Option("--strict", help="Stop at the first expression that fails, writing nothing (default: leave it out, build the rest, exit 3).")] = False,
) -> None:
    """Build a rig: scans folder in, RIG_DIR with rig.glb, shapes/, textures/, maps/, rig.json, report.html out.

    Options and scan names are checked before any scan is loaded.  Each expression is kept in
    RIG_DIR/.cache as soon as it is built: after Ctrl-C (or a crash) the same command resumes.

    Exit status: 0 every expression built; 2 nothing written (bad input, or --strict and an
    expression failed); 3 a partial rig: the expressions that failed are named, left out of the
    rig and listed under "failed" in rig.json and in report.html; 130 interrupted (Ctrl-C).
    """
    if artist_mesh is not None and vertices is not None:
        fail(ScanrigError("--artist-mesh and --vertices exclude each other"))
    try:
        with progress_bar("build") as progress:
            rig = run_build(scans_dir, out, neutral=neutral, resolution=resolution, artist_mesh=artist_mesh,
                            vertices=12000 if vertices is None else vertices, texture_size=texture_size, jobs=jobs, use_cache=not no_cache,
                            split_symmetric=split_symmetric, progress=progress, strict=strict)
    except ScanrigError as exc:
        fail(exc)
    except BuildInterrupted as stop:  # running expressions finished and were kept; the rest cancelled
        console.print(f"[bold yellow]interrupted:[/] {stop.kept} of {plural(stop.total, 'expression')} kept in "
                      f"{escape(str(stop.cache_dir))}; run the same command again to resume", highlight=False,
                      soft_wrap=True)
        raise typer.Exit(INTERRUPTED_EXIT) from None
    t = rig.metadata["timings"]
    cached = sum(q.get("cached", False) for q in rig.metadata["quality"].values())
    console.print(f"rig: {plural(len(rig.names), 'expression')}, {len(rig.neutral)} vertices, unit {rig.unit}; "
                  f"{t['total_s']:.1f} s ({plural(cached, 'expression')} from the cache)",
                  highlight=False, soft_wrap=True)
    failed = rig.metadata.get("failed") or {}
    for name, why in failed.items():
        console.print(f"[bold red]failed:[/] {escape(name)} ({why['stage']}): {escape(why['error'])}",
                      highlight=False, soft_wrap=True)
    print(f"rig:    {out / 'rig.glb'}")
    print(f"report: {out / 'report.html'}")
    if failed:
        console.print(f"[bold yellow]partial rig:[/] {len(failed)} of {len(failed) + len(rig.names)} "
                      "expressions left out (exit status 3); --strict stops at the first failure instead")
        raise typer.Exit(PARTIAL_RIG_EXIT)


@app.command()
def synth(
    out_dir: Annotated[Path, typer.Argument(help="Folder to write the scans (and ground truth) into.")],
    subject: Annotated[str, typer.Option(help="builtin (made by scanrig's own code) or ict (ICT-FaceKit).")] = "builtin",
    expressions: Annotated[str | None, typer.Option(help="Comma-separated expression names (default: the standard set).")] = None,
    sensor: Annotated[str, typer.Option(help="kinect1, realsense, structure or photogrammetry.")] = "structure",
    seed: Annotated[int, typer.Option(help="Random seed (head poses, noise, identity).")] = 0,
    unit: Annotated[str, typer.Option(help="Unit of the written scans: mm, cm or m.")] = "mm",
    lighting: Annotated[bool, typer.Option(help="Bake a fixed light into the textures (shading varies with pose).")] = False,
    ict_dir: Annotated[Path | None, typer.Option(help="ICT-FaceKit folder (default $SCANRIG_ICT_DIR or ../shared/data/ict-facekit).")] = None,
    frames: Annotated[bool, typer.Option("--frames", help="Also write raw RGB-D frames per expression (OUT_DIR/frames/<name>/, the `scanrig capture` input).")] = False,
    n_frames: Annotated[int, typer.Option(help="Frames per expression with --frames.")] = 300,
) -> None:
    """Make a virtual subject's expression scans (and optionally raw RGB-D frames) with exact ground truth."""
    names = [e.strip() for e in expressions.split(",") if e.strip()] if expressions else None
    raw_sensors = ("kinect1", "realsense", "structure")
    if frames and sensor not in raw_sensors:
        fail(ScanrigError(f"--frames simulates an RGB-D sensor: choose --sensor from {', '.join(raw_sensors)}"))
    try:
        with progress_bar("synth") as progress:
            result = synthesize(out_dir, subject=subject, expressions=names, sensor=sensor, seed=seed, unit=unit,
                                lighting=lighting, ict_dir=ict_dir, progress=progress)
        if frames:
            with progress_bar("frames") as progress:
                write_session(out_dir / "frames", subject=subject, expressions=result.expressions, sensor=sensor,
                              seed=seed, n_frames=n_frames, ict_dir=ict_dir, progress=progress)
    except ScanrigError as exc:
        fail(exc)
    console.print(f"synth: {plural(len(result.expressions), 'scan')} of the {subject} subject ({sensor}) in {out_dir}"
                  + (f", raw frames in {out_dir / 'frames'}" if frames else ""))


@app.command()
def bench(
    out: Annotated[Path, typer.Option(help="Folder for bench.json and bench.md.")] = Path("bench-results"),
    quick: Annotated[bool, typer.Option(help="Small and fast (CI): fewer expressions, lower resolution.")] = False,
    subject: Annotated[str, typer.Option(help="builtin, ict or all.")] = "all",
    runs: Annotated[int, typer.Option(help="Timed repetitions of the build (median reported).")] = 3,
    population: Annotated[int, typer.Option(help="Benchmark N > 0 virtual subjects drawn from seeds instead (population.md); 0: the two-subject benchmark.")] = 0,
    sealed: Annotated[bool, typer.Option("--sealed", help="With --population: the sealed seeds, for reporting (never tune on them).")] = False,
    no_peer: Annotated[bool, typer.Option("--no-peer", help="With --population: skip template fitting.")] = False,
    keep: Annotated[bool, typer.Option("--keep", help="Keep the scans and rigs in OUT/work (for a look at the worst subject) instead of a temporary folder.")] = False,
) -> None:
    """Benchmark accuracy and speed against ground truth and the template-fitting peer."""
    try:
        if population:
            summary = run_population_bench(out, n=population, sealed=sealed, quick=quick, peer=not no_peer,
                                           console=console, keep=keep)
        else:
            summary = run_bench(out, quick=quick, subject=subject, runs=runs, console=console, keep=keep)
    except ScanrigError as exc:
        fail(exc)
    print(json.dumps(summary.get("verdict", {}), indent=2))
    if not summary.get("passed", True):
        raise typer.Exit(1)


app.command("capture")(capture_command)
app.command("batch")(batch_command)
app.command("export")(export_command)
app.command("edit")(edit_command)


@app.command("view")
def view_command(
    rig_dir: Annotated[Path, typer.Argument(help="Rig folder (or a .glb, e.g. a puppet --record output).")],
    port: Annotated[int, typer.Option(help="Port (0: any free port).")] = 0,
    host: Annotated[str, typer.Option(help="Address to bind; keep the default to stay local, 0.0.0.0 for a headset on the LAN (prints a warning and the URLs).")] = "127.0.0.1",
    scans: Annotated[Path | None, typer.Option(help="Scans folder, for the side-by-side with the input scans.")] = None,
    no_browser: Annotated[bool, typer.Option("--no-browser", help="Do not open a web browser.")] = False,
    https: Annotated[bool, typer.Option("--https", help="Serve HTTPS (WebXR needs it off localhost) with a self-signed certificate made on first use; prints its fingerprint.")] = False,
) -> None:
    """Show a rig in the web browser: sliders, masks, live weights, side by side, Enter VR."""
    try:
        view(rig_dir, host=host, port=port, scans=scans, open_browser=not no_browser, https=https)
    except (ScanrigError, RuntimeError) as exc:  # RuntimeError: three.js not installed
        fail(exc)


@app.command("puppet")
def puppet_command(
    rig_dir: Annotated[Path, typer.Argument(help="Rig folder to drive.")],
    video: Annotated[Path | None, typer.Option(help="Video file of a face.")] = None,
    camera: Annotated[int | None, typer.Option(help="Webcam index (0 = the default camera).")] = None,
    weights: Annotated[Path | None, typer.Option(help="CSV/JSON of per-frame weights (e.g. Live Link Face CSV).")] = None,
    listen: Annotated[int | None, typer.Option(help="Local port to receive weights on (UDP and WebSocket; Live Link Face uses 11111).")] = None,
    listen_host: Annotated[str, typer.Option(help="Address for --listen (0.0.0.0 to accept a phone on the LAN).")] = "127.0.0.1",
    mapping: Annotated[Path | None, typer.Option(help="JSON/CSV mapping of source names to rig expressions.")] = None,
    record: Annotated[Path | None, typer.Option(help="Write OUT.glb (rig + weights animation) and OUT.csv.")] = None,
    no_masks: Annotated[bool, typer.Option("--no-masks", help="Use the unmasked expressions (equation 1).")] = False,
    no_view: Annotated[bool, typer.Option("--no-view", help="Do not start a viewer.")] = False,
    no_browser: Annotated[bool, typer.Option("--no-browser", help="Start the viewer but open no browser.")] = False,
    viewer: Annotated[str | None, typer.Option(help="URL of an open `scanrig view` to drive instead of starting one.")] = None,
    port: Annotated[int, typer.Option(help="Port of the viewer started here (0: any free port).")] = 0,
    fps: Annotated[float | None, typer.Option(help="Frame rate of a weights file without times.")] = None,
    tracker: Annotated[str, typer.Option(help="Video/webcam landmark tracker: auto (MediaPipe's Face Mesh, 478 points, when installed; else dlib), mediapipe or dlib (68 points).")] = "auto",
    landmarks_only: Annotated[bool, typer.Option("--landmarks-only", help="Video/webcam: solve from the landmarks only, without the optical-flow refinement (faster on a slow machine, follows blinks and puckers less).")] = False,
    duration: Annotated[float | None, typer.Option(min=0.0, help="End the session after S seconds (a live stream: from its first message, or of listening while none came).")] = None,
    frames: Annotated[int | None, typer.Option(min=1, help="End the session after N frames.")] = None,
    record_names: Annotated[str, typer.Option(help="Columns of OUT.csv, scan or arkit: the rig's expressions (scan) or Apple's 52 ARKit shapes (arkit).")] = "scan",
    no_neutral_adaptation: Annotated[bool, typer.Option("--no-neutral-adaptation", help="Video/webcam: keep the rig's own neutral (by default the landmark model's neutral moves onto the calmest 15 % of the last 20 s, from 1 s into the video: the face at rest as the tracker sees it). For a performance that never rests.")] = False,
    no_rest_baseline: Annotated[bool, typer.Option("--no-rest-baseline", help="Video/webcam: keep each expression's level at rest (by default the 10th percentile of its weight over the last 20 s is removed from 2 s into the video, so a rig/face mismatch does not hold an expression on).")] = False,
) -> None:
    """Drive a rig live from video, a webcam or streamed weights; optionally record it.

    Weights are mapped to the rig by name, ARKit / Live Link Face names included (blink <- mean of
    EyeBlinkLeft and EyeBlinkRight...); every run prints which columns drive which expressions.
    A recording ends with --duration, --frames, the end of the input, Ctrl-C or SIGTERM, and is
    written in every case (OUT.csv as frames arrive, flushed every second; OUT.glb at the end).
    """
    try:
        puppet(rig_dir, video=video, camera=camera, weights=weights, listen=listen, listen_host=listen_host,
               mapping=mapping, record=record, no_masks=no_masks, view=not no_view,
               open_browser=not no_browser, port=port, viewer_url=viewer, fps=fps, dense=not landmarks_only,
               duration=duration, frames=frames, record_names=record_names, rest_baseline=not no_rest_baseline,
               tracker=tracker, adapt_neutral=not no_neutral_adaptation)
    except (ScanrigError, RuntimeError, ConnectionError) as exc:  # no camera, viewer unreachable
        fail(exc)


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
