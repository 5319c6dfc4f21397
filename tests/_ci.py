"""What a test does when something it needs is missing: skip on a user's machine, fail under ``CI=true``.

CI must never let a test skip silently (the brief): there, a missing browser, data folder,
optional package or Blender fails the run loudly, with the same message a user sees as the skip reason.
"""

from __future__ import annotations

import os
from typing import NoReturn

import pytest


def unavailable(message: str) -> NoReturn:
    """Skip the calling test with ``message``; under ``CI=true``, fail it with the same message."""
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"CI=true but {message}", pytrace=False)
    pytest.skip(message)


def require_module(name: str):
    """Import an optional test dependency; skip without it, but fail under CI=true."""
    import importlib

    try:
        return importlib.import_module(name)
    except ImportError:
        message = f"{name} is not installed (pip install -e '.[test]')"
        unavailable(message)


def default_sigint() -> None:
    """``preexec_fn`` for a child that a test stops with SIGINT (Ctrl-C): SIGINT at its default.

    A process started in the background by a shell without job control (``nohup cmd &`` in a
    script, some CI runners) ignores SIGINT, and its children inherit that: Python then installs
    no KeyboardInterrupt handler in them, and a Ctrl-C test would wait for nothing.
    """
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)
