"""The CLI's console: one rich console on stderr, progress bars, and the one-line error exit."""

from __future__ import annotations

from contextlib import contextmanager

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

console = Console(stderr=True)


def plural(count: int, noun: str) -> str:
    """``"1 expression"``, ``"3 expressions"`` (English nouns that take an ``s``)."""
    return f"{count} {noun}" + ("" if count == 1 else "s")


@contextmanager
def progress_bar(label: str):
    """A rich progress bar; yields a ``(description, done, total)`` callback."""
    bar = Progress(TextColumn(f"[bold]{label}[/]"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("{task.description}"), TimeElapsedColumn(), console=console,
                   disable=not console.is_terminal)
    with bar:
        task = bar.add_task("", total=None)

        def callback(description: str, done: int, total: int) -> None:
            bar.update(task, description=description, completed=done, total=total)
            if bar.disable:
                console.print(f"{label}: [{done}/{total}] {description}", highlight=False)

        yield callback


def fail(exc: Exception) -> None:
    """Print ``exc`` as one red line and exit with status 2 (a user error, not a bug)."""
    console.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
    raise typer.Exit(2)
