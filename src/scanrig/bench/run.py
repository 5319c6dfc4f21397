"""The benchmark: ``scanrig bench`` / ``make bench`` / ``python -m scanrig.bench``.

:func:`run_bench` runs :func:`~scanrig.bench.subject.bench_subject` (synthesise, build, score,
compare with template fitting, ablations) for each virtual subject (``builtin``, ``ict``),
then judges the results against the product's targets (:mod:`scanrig.bench.verdict`:
``TARGETS``, and ``QUICK_FLOOR`` for ``--quick``).  Results go to ``OUT/bench.json``
(everything) and ``OUT/bench.md`` (tables, :mod:`scanrig.bench.report`).

:func:`run_population_bench` runs the population benchmark (:mod:`scanrig.bench.population`):
many subjects drawn from seeds, a tuning set and a sealed set.

:func:`main` is the command line, and also starts the benchmark's child processes:
``_build`` (:func:`~scanrig.bench.runners.build_child_main`) and ``_peer``
(:func:`~scanrig.bench.peer.peer_worker_main`).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from rich.console import Console

from ..core import InputError, ScanrigError, jsonable, write_text
from .machine import machine_info
from .peer import peer_worker_main
from .population import population_markdown, population_seeds, run_population
from .report import markdown
from .runners import build_child_main
from .subject import bench_subject
from .verdict import QUICK_FLOOR, TARGETS, verdict

SUBJECTS = ("builtin", "ict")


@contextmanager
def _work_folder(out: Path, *, keep: bool, work_dir: str | Path | None) -> Iterator[Path]:
    """The scratch folder for scans and rigs: ``work_dir``, ``out/work`` to keep, else a temporary one."""
    if work_dir is not None:
        yield Path(work_dir)
    elif keep:
        yield out / "work"
    else:
        tmp = tempfile.mkdtemp(prefix="scanrig-bench-")
        try:
            yield Path(tmp)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)


def run_bench(out: str | Path, *, quick: bool = False, subject: str = "all", runs: int = 3, console=None,
              keep: bool = False, work_dir: str | Path | None = None) -> dict:
    """Run the benchmark; write ``out/bench.json`` and ``out/bench.md``; return the summary.

    Parameters
    ----------
    out : path
        Folder for the results (created).
    quick : bool
        CI size: the builtin subject, 5 expressions, 512x512 maps, one build; asserts
        ``QUICK_FLOOR`` instead of ``TARGETS`` (:mod:`scanrig.bench.verdict`).
    subject : "builtin", "ict" or "all"
        ``--quick`` always uses the builtin subject.
    runs : int
        Timed repetitions of the build (medians reported); none in quick mode, where
        the cold build's figures are reported.
    console : rich Console, optional
        Progress lines go there (stderr by default).
    keep : bool
        Keep the scans and rigs (in ``out/work``) instead of a temporary folder.
    work_dir : path, optional
        The scratch folder to use (kept) instead.

    Returns
    -------
    dict
        ``verdict`` (target -> value, threshold, pass), ``passed``, ``files``, ``total_s``.
    """
    if console is None:
        console = Console(stderr=True)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if subject not in (*SUBJECTS, "all"):
        raise InputError(None, f"--subject {subject!r}: choose builtin, ict or all")
    subjects = ["builtin"] if quick else (list(SUBJECTS) if subject == "all" else [subject])
    runs = 0 if quick else max(1, int(runs))
    start = time.perf_counter()

    def log(msg: str) -> None:
        console.print(f"bench [{time.perf_counter() - start:6.1f} s] {msg}", highlight=False)

    results = {}
    with _work_folder(out, keep=keep, work_dir=work_dir) as work:
        for sub in subjects:
            try:
                results[sub] = bench_subject(sub, work, quick=quick, runs=runs, log=log)
            except (ScanrigError, ValueError) as exc:
                results[sub] = {"subject": sub, "error": f"{type(exc).__name__}: {exc}"}
                log(f"{sub}: {exc}")
    v = verdict(results, quick=quick)
    report = {"quick": quick, "machine": machine_info(), "subjects": results, "verdict": v,
              "passed": bool(v) and all(x["pass"] for x in v.values()), "total_s": time.perf_counter() - start,
              "targets": QUICK_FLOOR if quick else TARGETS}
    files = [out / "bench.json", out / "bench.md"]
    write_text(files[0], json.dumps(jsonable(report), indent=1))
    write_text(files[1], markdown(report))
    log(f"done in {report['total_s']:.0f} s: {files[1]} ({'passed' if report['passed'] else 'FAILED'})")
    for k, x in v.items():
        console.print(f"  {'PASS' if x['pass'] else 'FAIL'}  {k}: {x['value']} ({x['threshold']})", highlight=False)
    return {"verdict": v, "passed": report["passed"], "total_s": report["total_s"], "files": [str(f) for f in files]}


#: The child processes the benchmark starts (``python -m scanrig.bench NAME ...``): name -> entry point.
def run_population_bench(out: str | Path, *, n: int, sealed: bool = False, quick: bool = False, peer: bool = True,
                         console=None, keep: bool = False, work_dir: str | Path | None = None) -> dict:
    """The population benchmark (:mod:`scanrig.bench.population`) of ``n`` subjects.

    Writes ``out/population.json`` (everything) and ``out/population.md`` (the verdict, one row
    per subject) and returns ``{"verdict", "passed", "summary", "files", "total_s"}``.

    Parameters
    ----------
    n : int
        Subjects, the first ``n`` seeds of the set.
    sealed : bool
        Use :data:`~scanrig.bench.population.SEALED_SEEDS` (for reporting; never for tuning)
        instead of :data:`~scanrig.bench.population.TUNING_SEEDS`.
    quick : bool
        CI size: 4 expressions per subject, 512x512 maps.
    peer : bool
        Also fit the template-fitting peer to every subject's scans.
    """
    if console is None:
        console = Console(stderr=True)
    if n < 1:
        raise InputError(None, f"--population {n}: give at least one subject")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = population_seeds(n, sealed=sealed)
    start = time.perf_counter()

    def log(msg: str) -> None:
        console.print(f"population [{time.perf_counter() - start:6.1f} s] {msg}", highlight=False)

    with _work_folder(out, keep=keep, work_dir=work_dir) as work:
        report = run_population(work, seeds=seeds, quick=quick, peer=peer, log=log)
    report.update(sealed=sealed, quick=quick, machine=machine_info(), total_s=time.perf_counter() - start)
    files = [out / "population.json", out / "population.md"]
    write_text(files[0], json.dumps(jsonable(report), indent=1))
    write_text(files[1], population_markdown(report))
    v = report["summary"].get("verdict", {})
    passed = bool(v) and all(x["pass"] for x in v.values())
    log(f"done in {report['total_s']:.0f} s: {files[1]} ({'passed' if passed else 'FAILED'})")
    for k, x in v.items():
        console.print(f"  {'PASS' if x['pass'] else 'FAIL'}  {k}: {x['value']}", highlight=False)
    return {"verdict": v, "passed": passed, "summary": report["summary"], "total_s": report["total_s"],
            "files": [str(f) for f in files]}


CHILDREN = {"_build": build_child_main, "_peer": peer_worker_main}


def main(argv: list[str] | None = None) -> int:
    """``python -m scanrig.bench [--quick] [--subject S] [--runs N] [--out DIR]``.

    Returns 0 when every target passes, 1 when one fails, 2 on an input error.
    """
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in CHILDREN:
        return CHILDREN[argv[0]](argv[1:])
    p = argparse.ArgumentParser(prog="python -m scanrig.bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="bench-results", help="folder for bench.json and bench.md")
    p.add_argument("--quick", action="store_true", help="small and fast (CI)")
    p.add_argument("--subject", default="all", help="builtin, ict or all")
    p.add_argument("--runs", type=int, default=3, help="timed repetitions of the build")
    p.add_argument("--keep", action="store_true", help="keep scans and rigs in OUT/work")
    p.add_argument("--population", type=int, default=0, help="benchmark N subjects drawn from seeds instead")
    p.add_argument("--sealed", action="store_true", help="with --population: the sealed seeds (reporting only)")
    p.add_argument("--no-peer", action="store_true", help="with --population: no template fitting")
    a = p.parse_args(argv)
    try:
        if a.population:
            summary = run_population_bench(a.out, n=a.population, sealed=a.sealed, quick=a.quick,
                                           peer=not a.no_peer, keep=a.keep)
        else:
            summary = run_bench(a.out, quick=a.quick, subject=a.subject, runs=a.runs, keep=a.keep)
    except ScanrigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(jsonable(summary["verdict"]), indent=2))
    return 0 if summary["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
