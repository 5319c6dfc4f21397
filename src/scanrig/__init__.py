"""scanrig: 3D scans of facial expressions to a photoreal blendshape rig.

The public API is short; each stage's own interface is its subpackage
(``scanrig.landmarks``, ``scanrig.align``, ``scanrig.correspond``, ...), see
ARCHITECTURE.md.

>>> import scanrig
>>> rig = scanrig.build("scans/", "rig/")          # doctest: +SKIP
>>> rig.names, rig.shapes.shape                      # doctest: +SKIP
"""

from ._version import __version__
from .core import InputError, ScanrigError, StageError
from .pipeline import build
from .rig import Rig
from .scans import Scan, find_scans, load_scan

__all__ = ["InputError", "Rig", "Scan", "ScanrigError", "StageError", "__version__", "build", "find_scans", "load_scan"]
