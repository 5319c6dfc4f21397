"""``scanrig batch``: three virtual subjects (one with a broken expression) on Dask workers.

Each subject's rig must equal a plain ``build`` of its scans, the broken expression must be
reported, a rerun must be served from the caches, and the same must work with a scheduler and
a worker started as separate ``dask`` processes on 127.0.0.1.  Scans at 256x256, two or three
expressions per subject, to stay small.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from _synthrig import write_faceless_scan
from scanrig.batch import find_subjects, run_batch
from scanrig.cli import app
from scanrig.core import InputError
from scanrig.pipeline import build
from scanrig.rig import Rig
from scanrig.synth import synthesize

pytestmark = pytest.mark.slow

OPTIONS = {"resolution": 256, "vertices": 1500}


@pytest.fixture(scope="module")
def subjects(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch") / "subjects"
    for seed, name in enumerate(("s0", "s1", "s2")):
        synthesize(root / name, subject="builtin", expressions=["neutral", "jawOpen", "blink"], seed=seed)
    write_faceless_scan(root / "s1" / "smile.obj")  # no face: its landmark stage fails, the rest of s1 is built
    return root


@pytest.fixture(scope="module")
def first(subjects, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "batch"
    return out, run_batch(subjects, out, local=2, **OPTIONS)


def _assert_same_rig(a: Rig, b: Rig):
    assert a.names == b.names
    np.testing.assert_allclose(b.neutral, a.neutral, atol=1e-6)
    np.testing.assert_allclose(b.shapes, a.shapes, atol=1e-6)


def test_each_subject_is_reported_and_the_broken_expression_named(first):
    out, summary = first
    by = {s.subject: s for s in summary.subjects}
    assert [by[n].status for n in ("s0", "s1", "s2")] == ["ok", "partial", "ok"]
    assert list(by["s1"].failed) == ["smile"] and by["s1"].failed["smile"]["stage"] == "landmarks"
    assert "smile (landmarks)" in by["s1"].why
    assert by["s0"].expressions == ["blink", "jawOpen"]
    assert summary.workers == 2
    assert summary.tasks == 3 * 2 + (2 + 3 + 2)  # per subject a neutral and a writer; one task per expression
    timed = summary.task_seconds
    assert (len(timed["neutral"]), len(timed["expression"]), len(timed["write"])) == (3, 7, 3)
    assert min(timed["neutral"]) > 0 and min(timed["expression"]) > 0
    on_disk = json.loads((out / "batch.json").read_text())
    assert [s["status"] for s in on_disk["subjects"]] == ["ok", "partial", "ok"]
    assert "smile (landmarks)" in (out / "batch.html").read_text()


def test_each_subject_equals_a_plain_build(first, subjects, tmp_path):
    out, _ = first
    for name in ("s0", "s1", "s2"):
        plain = build(subjects / name, tmp_path / name, **OPTIONS)
        batch = Rig.load(out / name)
        _assert_same_rig(Rig.load(tmp_path / name), batch)
        assert json.loads((out / name / "rig.json").read_text())["failed"].keys() == plain.metadata["failed"].keys()


def test_a_rerun_is_served_from_the_cache(first, subjects):
    out, summary = first
    again = run_batch(subjects, out, local=2, **OPTIONS)
    assert [s.status for s in again.subjects] == [s.status for s in summary.subjects]
    for s in again.subjects:
        assert s.cached == len(s.expressions) > 0


def test_scheduler_and_worker_as_separate_processes(first, subjects, tmp_path):
    out, _ = first
    dask = Path(sys.executable).with_name("dask")
    assert dask.is_file(), f"{dask} not found: pip install 'dask[distributed]'"
    manifest = tmp_path / "subjects.csv"  # one subject, through a manifest
    manifest.write_text(f"name,path\nfirst,{subjects / 's0'}\n")
    file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(file)], stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 120  # a safety net for a scheduler that never starts, not a timing check
        while not file.is_file():
            assert procs[0].poll() is None and time.monotonic() < deadline, "dask scheduler did not start"
            time.sleep(0.2)
        time.sleep(0.2)
        address = json.loads(file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        procs.append(subprocess.Popen([str(dask), "worker", address, "--nthreads", "1", "--nworkers", "1",
                                       "--no-dashboard", "--host", "127.0.0.1"], stderr=subprocess.DEVNULL))
        result = CliRunner().invoke(app, ["batch", str(manifest), "-o", str(tmp_path / "out"), "--scheduler", address,
                                          "--resolution", "256", "--vertices", "1500"])
        assert result.exit_code == 0, result.output
        assert f"dask scheduler {address}" in " ".join(result.output.split())
    finally:
        for p in reversed(procs):
            p.terminate()
            p.wait(timeout=60)
    _assert_same_rig(Rig.load(out / "s0"), Rig.load(tmp_path / "out" / "first"))


def test_bad_subject_sources_are_refused(tmp_path):
    with pytest.raises(InputError, match="not found"):
        find_subjects(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no subjects"):
        find_subjects(tmp_path / "empty")
    (tmp_path / "m.csv").write_text("folder\nx\n")
    with pytest.raises(InputError, match="needs a 'path' column"):
        find_subjects(tmp_path / "m.csv")
    (tmp_path / "bad name").mkdir()
    with pytest.raises(InputError, match="'bad name' is not a plain file name"):
        find_subjects(tmp_path)
