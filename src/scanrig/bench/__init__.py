"""Benchmark: scanrig rigs scored against virtual subjects' exact ground truth.

* :mod:`scanrig.bench.score`: the scorer (correspondence error, motion, surface
  distance, texture drift);
* :mod:`scanrig.bench.template_fit`: the template-fitting peer (non-rigid ICP
  of the neutral artist mesh onto each aligned expression scan, as commercial
  systems such as FaceShift do);
* :mod:`scanrig.bench.run`: the benchmark (``scanrig bench``, ``make bench``,
  ``python -m scanrig.bench``).
"""

from __future__ import annotations

__all__ = ["run_bench", "score_rig", "score_rig_dir", "template_fit", "texture_drift"]


def __getattr__(name):  # lazy: importing the package must not pull in trimesh/numba
    if name in ("score_rig", "score_rig_dir", "texture_drift"):
        from scanrig.bench import score

        return getattr(score, name)
    if name == "template_fit":
        from scanrig.bench.template_fit import template_fit

        return template_fit
    if name == "run_bench":
        from scanrig.bench.run import run_bench

        return run_bench
    raise AttributeError(name)
