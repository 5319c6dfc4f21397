"""Issue 13: a build refuses bad names and options before any work, counts its progress
steadily, and keeps every finished expression when it is interrupted (Ctrl-C) or killed.

The interrupt tests run ``scanrig build`` as a child process on the built-in subject's
scans at 256x256 (three expressions), signal it once the first expression is in the
cache, run it again and compare the result with an uninterrupted build.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from _ci import default_sigint
from scanrig.cli import app
from scanrig.core import InputError
from scanrig.pipeline import OPTION_RANGES, build, plan_build, BuildOptions, suggest_name
from scanrig.rig import SAFE_NAME_PATTERN, Rig
from scanrig.scans import write_textured_obj
from scanrig.synth import synthesize

EXPRESSIONS = ("jawOpen", "blink", "smile")
BUILD_ARGS = ("--resolution", "256", "--vertices", "1500", "--jobs", "1")


def _scan(folder, name):
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    write_textured_obj(folder / f"{name}.obj", v, np.array([[0, 1, 2], [0, 2, 3]]), v[:, :2],
                       np.full((4, 4, 3), 0.5, np.float32))


@pytest.fixture
def unreadable_scans(tmp_path):
    """Scans that any attempt to load fails on: an error about them means the options were not checked first."""
    scans = tmp_path / "scans"
    scans.mkdir()
    for name in ("neutral", "smile"):
        (scans / f"{name}.obj").write_text("this is not an OBJ file\n")
    return scans


# -- names ----------------------------------------------------------------------------------

def test_a_scan_name_the_rig_cannot_hold_is_refused_with_the_allowed_characters(tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    _scan(scans, "neutral")
    _scan(scans, "big smile é")
    with pytest.raises(InputError) as info:
        build(scans, tmp_path / "rig")
    assert info.value.path == scans / "big smile é.obj"
    message = str(info.value)
    assert "ASCII letters, digits and '_', then also '.' and '-'" in message
    assert "'big_smile_e.obj'" in message  # the suggested rename
    assert not (tmp_path / "rig").exists()


def test_the_suggested_name_is_one_the_rig_accepts():
    for name in ("big smile é", "-x", "çà/ü", "日本", "mouth.left"):
        assert SAFE_NAME_PATTERN.fullmatch(suggest_name(name)), name
    assert suggest_name("big smile é") == "big_smile_e"
    assert suggest_name("mouth.left") == "mouth.left"


def test_cli_refuses_a_bad_name_in_one_line(tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    _scan(scans, "neutral")
    _scan(scans, "smile!")
    result = CliRunner().invoke(app, ["build", str(scans), "-o", str(tmp_path / "rig")])
    assert result.exit_code == 2
    assert "smile!.obj: 'smile!' cannot be an expression name" in result.output
    assert "Traceback" not in result.output


# -- options --------------------------------------------------------------------------------

@pytest.mark.parametrize("options, flag", [({"vertices": 0}, "--vertices 0"),
                                           ({"texture_size": -1}, "--texture-size -1"),
                                           ({"texture_size": 1}, "--texture-size 1"),
                                           ({"jobs": 0}, "--jobs 0"),
                                           ({"resolution": 16}, "--resolution 16")])
def test_options_out_of_range_are_refused_before_any_scan_is_read(unreadable_scans, tmp_path, options, flag):
    name = next(iter(options)).replace("_", "-")
    lo, hi = OPTION_RANGES[next(iter(options))]
    with pytest.raises(InputError, match=f"^{flag} is out of range \\({lo}..{hi}\\)$"):
        build(unreadable_scans, tmp_path / "rig", **options)
    assert not (tmp_path / "rig").exists()
    value = str(next(iter(options.values())))
    result = CliRunner().invoke(app, ["build", str(unreadable_scans), "-o", str(tmp_path / "rig"), f"--{name}", value])
    assert result.exit_code == 2
    assert f"{flag} is out of range" in result.output
    assert "Traceback" not in result.output


def test_an_unknown_neutral_lists_the_scans_found_before_reading_any(unreadable_scans, tmp_path):
    with pytest.raises(InputError, match=r"no neutral scan named 'nothere' \(found: neutral, smile\)") as info:
        build(unreadable_scans, tmp_path / "rig", neutral="nothere")
    assert info.value.path == unreadable_scans


def test_a_plan_reads_no_scan(unreadable_scans, tmp_path):
    plan = plan_build(unreadable_scans, tmp_path / "rig", BuildOptions())
    assert plan.names == ["smile"] and plan.neutral == "neutral"
    assert not plan.is_cached("smile")
    assert not (tmp_path / "rig").exists()


# -- progress and interrupts on real scans ---------------------------------------------------

@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    root = tmp_path_factory.mktemp("robust")
    synthesize(root / "scans", subject="builtin", expressions=["neutral", *EXPRESSIONS], seed=0)
    return root / "scans"


@pytest.fixture(scope="module")
def reference(scans, tmp_path_factory):
    """An uninterrupted build, in this process, with its progress reports."""
    calls = []
    out = tmp_path_factory.mktemp("reference") / "rig"
    build(scans, out, resolution=256, vertices=1500, progress=lambda d, done, total: calls.append((d, done, total)))
    return Rig.load(out), calls


def test_progress_counts_each_step_once(reference):
    _, calls = reference
    dones = [done for _, done, _ in calls]
    totals = {total for _, _, total in calls}
    assert totals == {len(EXPRESSIONS) + 3}  # load the neutral, the neutral, each expression, writing
    assert dones == list(range(len(EXPRESSIONS) + 4)), calls  # 0, 1, ..., total: no skip, no repeat
    assert calls[-1][0] == "done"


def _run_cli(scans, out):
    return subprocess.Popen([sys.executable, "-c", "from scanrig.cli import app; app()", "build", str(scans),
                             "-o", str(out), *BUILD_ARGS], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default_sigint)


def _wait_for_first_expression(proc, out):
    deadline = time.monotonic() + 600  # a safety net for a hung child, not a timing assertion
    while not list((out / ".cache").glob("expression-*.npz")):
        assert proc.poll() is None, f"the build ended before caching an expression: {proc.communicate()}"
        assert time.monotonic() < deadline, "no expression cached after 600 s"
        time.sleep(0.2)


def _assert_same_rig(a: Rig, b: Rig):
    assert a.names == b.names
    np.testing.assert_allclose(b.neutral, a.neutral, atol=1e-6)
    np.testing.assert_allclose(b.shapes, a.shapes, atol=1e-6)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["sigint", "sigkill"])
def test_an_interrupted_build_keeps_finished_expressions_and_resumes(scans, reference, tmp_path, sig):
    out = tmp_path / "rig"
    proc = _run_cli(scans, out)
    _wait_for_first_expression(proc, out)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=600)
    kept = len(list((out / ".cache").glob("expression-*.npz")))
    assert kept >= 1
    if sig == signal.SIGINT:
        assert proc.returncode == 130, err
        m = re.search(r"interrupted: (\d+) of 3 expressions kept in \S*\.cache; run the same command again to resume",
                      " ".join(err.split()))
        assert m, err
        assert int(m[1]) == kept
    else:
        assert proc.returncode == -signal.SIGKILL
    assert not (out / "rig.json").exists()  # nothing but the cache was written

    rerun = subprocess.run([sys.executable, "-c", "from scanrig.cli import app; app()", "build", str(scans),
                            "-o", str(out), *BUILD_ARGS], capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    m = re.search(r"\((\d+) expressions? from the cache\)", " ".join(rerun.stderr.split()))
    assert m and int(m[1]) >= kept, rerun.stderr
    _assert_same_rig(reference[0], Rig.load(out))
