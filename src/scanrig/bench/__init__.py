"""Benchmark: scanrig rigs scored against virtual subjects' exact ground truth.

* :mod:`scanrig.bench.score`: the scorer (correspondence error, motion, surface
  distance, texture drift);
* :mod:`scanrig.bench.nricp`: template fitting (non-rigid ICP of the neutral artist
  mesh onto each aligned expression scan, as commercial systems such as FaceShift do);
* :mod:`scanrig.bench.peer`: the template-fitting peer run on a built rig's scans,
  in worker processes;
* :mod:`scanrig.bench.alignment`: stage 3's rigid alignments against the exact ones;
* :mod:`scanrig.bench.runners`: builds in child processes (their own peak memory), timing medians;
* :mod:`scanrig.bench.subject`: build and score one virtual subject;
* :mod:`scanrig.bench.verdict`: the product's targets, the ``--quick`` floor, pass/fail;
* :mod:`scanrig.bench.report`: bench.md and the JSON form of the report;
* :mod:`scanrig.bench.machine`: the machine the benchmark ran on;
* :mod:`scanrig.bench.run`: the benchmark over subjects (``scanrig bench``, ``make bench``,
  ``python -m scanrig.bench``).
"""

from __future__ import annotations

from .machine import machine_info
from .nricp import template_fit
from .population import SEALED_SEEDS, TUNING_SEEDS, lid_closure, lid_closures, population_seeds, summarize_population
from .report import markdown
from .run import run_bench, run_population_bench
from .runners import timing_summary
from .score import score_rig, score_rig_dir, texture_drift
from .verdict import QUICK_FLOOR, TARGETS, accuracy_check, verdict

__all__ = [
    "QUICK_FLOOR", "SEALED_SEEDS", "TARGETS", "TUNING_SEEDS", "lid_closure", "lid_closures", "population_seeds",
    "run_population_bench",
    "summarize_population", "accuracy_check", "machine_info", "markdown", "run_bench", "score_rig",
    "score_rig_dir", "template_fit", "texture_drift", "timing_summary", "verdict",
]
