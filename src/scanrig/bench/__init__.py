"""Benchmark: scanrig rigs scored against virtual subjects' exact ground truth.

* :mod:`scanrig.bench.score`: the scorer (correspondence error, motion, surface
  distance, texture drift);
* :mod:`scanrig.bench.nricp`: the template-fitting peer (non-rigid ICP
  of the neutral artist mesh onto each aligned expression scan, as commercial
  systems such as FaceShift do);
* :mod:`scanrig.bench.run`: the benchmark (``scanrig bench``, ``make bench``,
  ``python -m scanrig.bench``).
"""

from __future__ import annotations

from .nricp import template_fit
from .run import run_bench
from .score import score_rig, score_rig_dir, texture_drift

__all__ = ["run_bench", "score_rig", "score_rig_dir", "template_fit", "texture_drift"]
