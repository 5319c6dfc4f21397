"""Errors that scanrig shows to users.

Every error caused by bad input names the file at fault and says what is wrong
with it, so a user can fix the input without reading a traceback.
"""

from __future__ import annotations

from pathlib import Path


class ScanrigError(Exception):
    """Base class of errors meant for the user (printed without a traceback)."""


class InputError(ScanrigError):
    """A user-supplied file or folder is missing, malformed or unusable.

    Parameters
    ----------
    path : path-like or None
        The offending file; its name leads the message.
    problem : str
        What is wrong, and where possible how to fix it.
    """

    def __init__(self, path: str | Path | None, problem: str):
        self.path = Path(path) if path is not None else None
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path is not None else problem)

    def __reduce__(self):
        # sent between processes (scanrig batch's Dask workers): rebuilt from its own arguments,
        # not from Exception.args (the message), which __init__ does not take
        return type(self), (self.path, self.problem)


class StageError(InputError):
    """A pipeline stage could not produce a trustworthy result for one input
    scan (no face found, alignment clearly wrong...); names the scan."""
