"""``run_batch``: many subjects' rigs, one Dask task per (subject, neutral) and per (subject, expression).

Per subject, in this process: :func:`scanrig.pipeline.plan_build` (bad options or inputs
fail that subject at once, before any task).  On the workers:

* ``neutral`` task: :func:`scanrig.pipeline.run_neutral`;
* one task per expression: :func:`scanrig.pipeline.run_expression`, given the neutral task's
  future, so Dask computes the neutral once and ships its result to the workers that need it
  (it is never recomputed per task, nor sent through this process);
* ``write`` task: :func:`scanrig.pipeline.write_rig`, the writer of ``scanrig build``, so
  each subject's folder holds what ``scanrig build`` of its scans writes.

Every stage reads and writes ``OUT_DIR/<subject>/.cache`` (each expression is cached as
soon as it is built), so a rerun, or a run after a crash, computes only what is missing.
The workers must see the scans and ``OUT_DIR`` at the same paths (one machine, or a shared
file system).
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

from ..core import InputError, ScanrigError
from ..pipeline import (BuildOptions, BuildPlan, ExpressionFailure, ExpressionResult, NeutralStage, plan_build,
                        run_expression, run_neutral, write_rig)
from .subjects import find_subjects
from .summary import BatchSummary, SubjectReport


class SubjectFailed(ScanrigError):
    """A subject's neutral could not be processed, or none of its expressions was built.

    Raised inside Dask tasks in place of scanrig's own errors (which need their path to be
    rebuilt): the message is the original's.
    """


def run_batch(subjects: str | Path, out_dir: str | Path, *, scheduler: str | None = None, local: int = 2,
              retries: int = 0, neutral: str = "neutral", resolution: int = 1024, vertices: int = 12000,
              texture_size: int | None = None, use_cache: bool = True,
              progress: Callable[[str, int, int], None] | None = None,
              on_connect: Callable[[str, str | None], None] | None = None) -> BatchSummary:
    """Build every subject's rig on Dask workers; see the module docstring.

    Parameters
    ----------
    subjects : path-like
        A folder of scans folders (one per subject) or a CSV manifest (:func:`find_subjects`).
    out_dir : path-like
        Each subject's rig goes to ``out_dir/<subject>``; ``batch.json`` and ``batch.html`` beside.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://HOST:8786``); by default a
        ``LocalCluster`` of ``local`` worker processes (one thread each) is started on 127.0.0.1.
    local : int
        Worker processes of the local cluster (1..256).
    retries : int
        Times a task is retried after its worker died or it raised unexpectedly (0..10); an
        expression that fails on its input is reported, not retried.
    neutral, resolution, vertices, texture_size, use_cache
        As for :func:`scanrig.pipeline.build`, for every subject.
    progress : callable, optional
        ``progress(description, done, total)`` as each task finishes.
    on_connect : callable, optional
        ``on_connect(scheduler_address, dashboard_link)`` once the cluster is up.

    Returns
    -------
    BatchSummary
        Also written as ``out_dir/batch.json`` and ``out_dir/batch.html``.

    Raises
    ------
    InputError
        No subjects, a bad manifest, or an option out of range (bad inputs of one subject fail
        only that subject).
    """
    from dask.distributed import as_completed, get_task_stream  # heavy: dask, only for batches

    report = progress or (lambda *_: None)
    if not 1 <= int(local) <= 256:
        raise InputError(None, f"--local {local} is out of range (1..256)")
    if not 0 <= int(retries) <= 10:
        raise InputError(None, f"--retries {retries} is out of range (0..10)")
    BuildOptions(neutral=neutral, resolution=resolution, vertices=vertices, texture_size=texture_size).check()
    found = find_subjects(subjects)
    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    reports: dict[str, SubjectReport] = {}
    plans: dict[str, BuildPlan] = {}
    for s in found:
        opts = BuildOptions(neutral=neutral, resolution=resolution, vertices=vertices, texture_size=texture_size,
                            use_cache=use_cache)
        try:
            plans[s.name] = plan_build(s.scans_dir, out_dir / s.name, opts)
        except ScanrigError as exc:
            reports[s.name] = SubjectReport(s.name, "failed", why=str(exc))
    out_dir.mkdir(parents=True, exist_ok=True)

    with _client(scheduler, local) as client:
        address, dashboard = client.scheduler.address, client.dashboard_link
        if on_connect is not None:
            on_connect(address, dashboard)
        token = uuid.uuid4().hex[:8]  # task keys unique to this batch on a shared scheduler
        with get_task_stream(client) as stream:  # each task's compute time on its worker
            writers, labels = {}, {}
            for name, plan in plans.items():
                nf = client.submit(_neutral_task, plan, key=f"neutral-{name}-{token}", retries=retries)
                labels[nf] = f"{name}: neutral"
                efs = []
                for e in plan.names:
                    ef = client.submit(run_expression, plan, nf, e, key=f"expression-{name}-{e}-{token}",
                                       retries=retries)
                    labels[ef] = f"{name}: {e}"
                    efs.append(ef)
                wf = client.submit(_write_task, plan, nf, *efs, key=f"write-{name}-{token}", retries=retries)
                labels[wf] = f"{name}: rig written"
                writers[wf] = name
            for done, future in enumerate(as_completed(list(labels)), start=1):
                failed = future.status == "error"
                report(labels[future] + (" failed" if failed else ""), done, len(labels))
                if future in writers:
                    name = writers[future]
                    seconds = time.perf_counter() - t0
                    if failed:
                        reports[name] = SubjectReport(name, "failed", why=_reason(future.exception()),
                                                      seconds=seconds)
                    else:
                        r = future.result()
                        why = "; ".join(f"{n} ({f['stage']}): {f['error']}" for n, f in r["failed"].items())
                        reports[name] = SubjectReport(name, "partial" if r["failed"] else "ok", why=why,
                                                      seconds=seconds, expressions=r["expressions"],
                                                      failed=r["failed"], cached=r["cached"],
                                                      rig_dir=str(plans[name].out_dir))
        task_seconds = _task_seconds(stream.data)
        workers = len(client.scheduler_info().get("workers", {}))
    summary = BatchSummary(subjects=[reports[s.name] for s in found], scheduler=address, dashboard=dashboard,
                           workers=workers, seconds=time.perf_counter() - t0, tasks=len(labels),
                           task_seconds=task_seconds)
    summary.write(out_dir)
    return summary


@contextmanager
def _client(scheduler: str | None, local: int):
    """A Dask client of ``scheduler``, or of a local cluster of ``local`` processes (closed after)."""
    from dask.distributed import Client, LocalCluster  # heavy: dask, only for batches

    if scheduler:
        try:
            client = Client(scheduler, timeout="30s")
        except OSError as exc:
            raise InputError(None, f"--scheduler {scheduler}: cannot connect ({exc})") from None
        with client:
            yield client
        return
    with LocalCluster(n_workers=local, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0") as cluster, Client(cluster) as client:
        yield client


def _task_seconds(records: list[dict]) -> dict[str, list[float]]:
    """Compute seconds of each finished task, by kind (``neutral``, ``expression``, ``write``), from
    Dask's task stream (the first part of a key names its kind: see the ``key=`` of each submit)."""
    out: dict[str, list[float]] = {"neutral": [], "expression": [], "write": []}
    for rec in records:
        kind = str(rec.get("key", "")).split("-", 1)[0]
        compute = sum(ss["stop"] - ss["start"] for ss in rec.get("startstops", ()) if ss.get("action") == "compute")
        if kind in out:
            out[kind].append(round(float(compute), 4))
    return out


def _reason(exc: BaseException | None) -> str:
    if isinstance(exc, ScanrigError):
        return str(exc)
    return f"{type(exc).__name__}: {exc}"


def _neutral_task(plan: BuildPlan) -> NeutralStage:
    """:func:`run_neutral` as a task: scanrig's errors re-raised as :class:`SubjectFailed`."""
    try:
        return run_neutral(plan)
    except ScanrigError as exc:
        raise SubjectFailed(str(exc)) from None


def _write_task(plan: BuildPlan, neutral: NeutralStage, *outs: ExpressionResult | ExpressionFailure) -> dict:
    """:func:`write_rig` as a task; returns what the batch table needs (not the rig: it stays on disk)."""
    built = [o for o in outs if isinstance(o, ExpressionResult)]
    failures = [o for o in outs if isinstance(o, ExpressionFailure)]
    try:
        rig = write_rig(plan, neutral, built, failures)
    except ScanrigError as exc:
        raise SubjectFailed(str(exc)) from None
    return {"expressions": list(rig.names), "failed": rig.metadata["failed"],
            "cached": sum(bool(r.cached) for r in built)}
