"""Batches: many subjects' rigs built by Dask workers (``scanrig batch``).

* :mod:`.subjects`: the subjects of a batch (a folder of scans folders, or a CSV manifest);
* :mod:`.run`: :func:`run_batch`, one Dask task per (subject, neutral) and per (subject,
  expression), each subject's rig written by the same stage functions as ``scanrig build``;
* :mod:`.summary`: the per-subject table, ``batch.json`` and ``batch.html``.
"""

from .run import SubjectFailed, run_batch
from .subjects import Subject, find_subjects
from .summary import BatchSummary, SubjectReport

__all__ = ["BatchSummary", "Subject", "SubjectFailed", "SubjectReport", "find_subjects", "run_batch"]
