"""A batch's outcome per subject: the table printed, ``batch.json`` and ``batch.html``."""

from __future__ import annotations

import html
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..core import write_text

#: A subject's outcome: every expression built / some left out (the rig holds the rest) / no rig.
STATUSES = ("ok", "partial", "failed")


@dataclass
class SubjectReport:
    """One subject's line of the batch table.

    ``why`` is empty when ``ok``; else the failed expressions with their stage and error, or the
    reason there is no rig.  ``seconds`` is the wall time from the batch's start to the subject's
    rig being written (or its failure being known).
    """

    subject: str
    status: str
    why: str = ""
    seconds: float = 0.0
    expressions: list[str] = field(default_factory=list)
    failed: dict = field(default_factory=dict)  # expression -> ExpressionFailure.to_dict()
    cached: int = 0  # expressions served from the cache
    rig_dir: str = ""


@dataclass
class BatchSummary:
    """Every subject's report, the scheduler used, the batch's wall time (s) and the compute time
    of each task on its worker (Dask's task stream), by kind."""

    subjects: list[SubjectReport]
    scheduler: str
    dashboard: str | None
    workers: int
    seconds: float
    tasks: int
    task_seconds: dict = field(default_factory=dict)  # kind (neutral, expression, write) -> compute s per task

    @property
    def ok(self) -> bool:
        return all(s.status == "ok" for s in self.subjects)

    def to_dict(self) -> dict:
        return {"scheduler": self.scheduler, "dashboard": self.dashboard, "workers": self.workers,
                "seconds": round(self.seconds, 3), "tasks": self.tasks, "task_seconds": self.task_seconds,
                "subjects": [asdict(s) for s in self.subjects]}

    def write(self, out_dir: Path) -> None:
        """``out_dir/batch.json`` and ``out_dir/batch.html``, each written atomically."""
        write_text(out_dir / "batch.json", json.dumps(self.to_dict(), indent=2))
        write_text(out_dir / "batch.html", self.html())

    def html(self) -> str:
        rows = "\n".join(
            f"<tr class='{s.status}'><td><a href='{html.escape(s.subject)}/report.html'>{html.escape(s.subject)}</a>"
            f"</td><td>{s.status}</td><td>{len(s.expressions)}</td><td>{s.cached}</td><td>{s.seconds:.1f}</td>"
            f"<td>{html.escape(s.why)}</td></tr>" for s in self.subjects)
        return ("<!doctype html><meta charset='utf-8'><title>scanrig batch</title>"
                "<style>body{font-family:sans-serif}td,th{padding:2px 8px;text-align:left}"
                ".ok td:nth-child(2){color:green}.partial td:nth-child(2){color:#b80}"
                ".failed td:nth-child(2){color:#c00}</style>"
                f"<h1>scanrig batch</h1><p>{len(self.subjects)} subjects, {self.tasks} tasks on {self.workers} "
                f"worker(s) of {html.escape(self.scheduler)}, {self.seconds:.1f} s</p>"
                "<table><tr><th>subject</th><th>status</th><th>expressions</th><th>from the cache</th>"
                f"<th>done after (s)</th><th>why</th></tr>\n{rows}</table>\n")
