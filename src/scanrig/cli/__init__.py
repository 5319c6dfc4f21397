"""The command line: ``scanrig build | synth | bench | capture | view | puppet``."""

from .capture import capture_command
from .main import app

__all__ = ["app", "capture_command"]
