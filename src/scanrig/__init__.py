"""scanrig: 3D scans of facial expressions to a photoreal blendshape rig.

>>> import scanrig
>>> rig = scanrig.build("scans/", "rig/")          # doctest: +SKIP
>>> rig.names, rig.shapes.shape                      # doctest: +SKIP
"""

from __future__ import annotations

__version__ = "0.1.3"

from scanrig.core.errors import InputError, ScanrigError, StageError  # noqa: E402
from scanrig.rig import Rig  # noqa: E402


def build(scans_dir, out_dir, **options) -> Rig:
    """Build a rig from a scans folder into ``out_dir``; see :func:`scanrig.pipeline.build`."""
    from scanrig.pipeline.build import build as _build

    return _build(scans_dir, out_dir, **options)


__all__ = ["InputError", "Rig", "ScanrigError", "StageError", "__version__", "build"]
