"""The ``scanrig batch`` command (registered by :mod:`scanrig.cli`)::

    scanrig batch SUBJECTS_DIR -o OUT_DIR [--scheduler tcp://HOST:8786 | --local N] [--retries K]

Register with ``app.command("batch")(batch_command)``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from ..batch import run_batch
from ..core import ScanrigError
from .console import console, fail, progress_bar

#: Exit status when some subject is partial or failed (as ``scanrig build``'s partial rig).
INCOMPLETE_EXIT = 3


def batch_command(
    subjects: Annotated[Path, typer.Argument(
        help="Folder with one scans folder per subject (named after it), or a CSV manifest with a 'path' "
             "column (and optionally 'name').")],
    out: Annotated[Path, typer.Option("-o", "--out", help="Output folder: OUT_DIR/<subject>/ per subject, "
                                                          "batch.json and batch.html.")],
    scheduler: Annotated[str | None, typer.Option(help="Address of a running Dask scheduler (tcp://HOST:8786); "
                                                       "default: a local cluster.")] = None,
    local: Annotated[int, typer.Option(help="Worker processes of the local cluster (without --scheduler).")] = 2,
    retries: Annotated[int, typer.Option(help="Retries of a task whose worker died or that crashed.")] = 0,
    neutral: Annotated[str, typer.Option(help="Name of every subject's neutral scan (file stem).")] = "neutral",
    resolution: Annotated[int, typer.Option(help="Side of the cylindrical maps, pixels.")] = 1024,
    vertices: Annotated[int, typer.Option(help="Vertex count of the decimated artist mesh.")] = 12000,
    texture_size: Annotated[int | None, typer.Option(help="Side of the output textures (default: resolution).")] = None,
    no_cache: Annotated[bool, typer.Option("--no-cache", help="Recompute everything, ignoring each rig's .cache.")] = False,
) -> None:
    """Build many subjects' rigs on Dask workers: one task per (subject, neutral) and per (subject, expression).

    Each OUT_DIR/<subject> is what `scanrig build` of that subject writes; reruns reuse the caches.
    Exit status: 0 every subject ok; 2 bad input (nothing run); 3 some subject partial or failed
    (see the table, OUT_DIR/batch.json and batch.html); 130 interrupted (finished expressions are
    kept in the caches).
    """
    def connected(address: str, dashboard: str | None) -> None:
        console.print(f"dask scheduler {escape(address)}" + (f", dashboard {escape(dashboard)}" if dashboard else ""),
                      highlight=False, soft_wrap=True)

    try:
        with progress_bar("batch") as progress:
            summary = run_batch(subjects, out, scheduler=scheduler if scheduler else None, local=local,
                                retries=retries, neutral=neutral, resolution=resolution, vertices=vertices,
                                texture_size=texture_size, use_cache=not no_cache, progress=progress,
                                on_connect=connected)
    except ScanrigError as exc:
        fail(exc)
    except KeyboardInterrupt:
        console.print("[bold yellow]interrupted:[/] finished expressions are kept in each OUT_DIR/<subject>/.cache; "
                      "run the same command again to resume", highlight=False, soft_wrap=True)
        raise typer.Exit(130) from None
    table = Table("subject", "status", "expressions", "from the cache", "done after (s)", "why")
    colour = {"ok": "green", "partial": "yellow", "failed": "red"}
    for s in summary.subjects:
        table.add_row(escape(s.subject), f"[{colour[s.status]}]{s.status}[/]", str(len(s.expressions)), str(s.cached),
                      f"{s.seconds:.1f}", escape(s.why))
    console.print(table)
    console.print(f"batch: {len(summary.subjects)} subjects, {summary.tasks} tasks on {summary.workers} worker(s), "
                  f"{summary.seconds:.1f} s; {out / 'batch.json'}, {out / 'batch.html'}", highlight=False, soft_wrap=True)
    if not summary.ok:
        raise typer.Exit(INCOMPLETE_EXIT)
