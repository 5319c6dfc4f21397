"""One failing expression never costs the user the rig: it is left out, named and reported.

The built-in virtual subject's scans at 512x512 with two expressions deliberately broken among
good ones: ``smile`` is replaced by a sphere (no face: the landmark stage fails) and ``puff``'s
texture is a corrupt file (its scan cannot be read).  ``--strict`` restores stop-at-the-first
failure with nothing written; a bad neutral still stops the build.
"""

from __future__ import annotations

import json
import shutil

import pytest
from typer.testing import CliRunner

from _synthrig import write_faceless_scan
from scanrig.bench.score import score_rig_object
from scanrig.cli import app
from scanrig.cli.main import PARTIAL_RIG_EXIT
from scanrig.core import InputError, StageError
from scanrig.pipeline import build
from scanrig.synth import synthesize

pytestmark = pytest.mark.slow

GOOD = ("jawOpen", "blink")
BROKEN = {"smile": "landmarks", "puff": "inputs"}


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    root = tmp_path_factory.mktemp("partial")
    synthesize(root / "scans", subject="builtin", expressions=["neutral", *GOOD, *BROKEN], seed=0)
    write_faceless_scan(root / "scans" / "smile.obj")
    (root / "scans" / "puff.png").write_bytes(b"\x89PNG\r\n\x1a\n not a png")
    return root / "scans"


@pytest.fixture(scope="module")
def partial(scans, tmp_path_factory):
    out = tmp_path_factory.mktemp("rig") / "rig"
    return out, build(scans, out, resolution=512, jobs=2)


def test_the_rig_is_built_from_the_good_expressions(partial, scans):
    out, rig = partial
    assert sorted(rig.names) == sorted(GOOD)
    scores = score_rig_object(rig, scans)
    for name in GOOD:  # the good expressions are as accurate as in a rig without the broken ones
        assert scores["expressions"][name]["error_mm"]["mean"] < 1.0, (name, scores["expressions"][name])
    for sub, suffix in (("shapes", ".obj"), ("textures", ".png"), ("maps", ".exr")):
        assert {p.stem for p in (out / sub).glob(f"*{suffix}")} == {"neutral", *GOOD}


def test_each_failure_is_named_with_its_stage_and_reason(partial):
    out, rig = partial
    manifest = json.loads((out / "rig.json").read_text())
    assert manifest["failed"] == rig.metadata["failed"]
    assert set(manifest["failed"]) == set(BROKEN)
    for name, stage in BROKEN.items():
        why = manifest["failed"][name]
        assert why["stage"] == stage and not why["internal"], why
    assert "smile.obj" in manifest["failed"]["smile"]["error"]
    assert "no face found" in manifest["failed"]["smile"]["error"]
    assert "puff.png" in manifest["failed"]["puff"]["error"]
    assert manifest["expressions"] == rig.names
    page = (out / "report.html").read_text()
    assert "Not in the rig: 2 expressions" in page
    assert all(name in page for name in BROKEN)


def test_cli_names_the_failures_and_exits_with_the_partial_rig_status(scans, partial):
    out, _ = partial  # the good expressions come from this rig's cache
    result = CliRunner().invoke(app, ["build", str(scans), "-o", str(out), "--resolution", "512"])
    assert result.exit_code == PARTIAL_RIG_EXIT == 3, result.output
    assert "failed: smile (landmarks)" in result.output and "failed: puff (inputs)" in result.output
    assert "partial rig: 2 of 4 expressions left out" in result.output
    assert (out / "rig.glb").is_file()


def test_strict_stops_at_the_first_failure_and_writes_nothing(scans, tmp_path):
    with pytest.raises(InputError, match=r"puff\.png|smile\.obj"):
        build(scans, tmp_path / "rig", resolution=512, strict=True)
    assert not (tmp_path / "rig").exists()
    result = CliRunner().invoke(app, ["build", str(scans), "-o", str(tmp_path / "rig2"), "--resolution", "512",
                                      "--strict"])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert not (tmp_path / "rig2").exists()


def test_no_good_expression_is_an_error_that_names_every_failure(scans, tmp_path):
    only_bad = tmp_path / "scans"
    only_bad.mkdir()
    for f in scans.iterdir():
        if f.stem.split(".")[0] in ("neutral", *BROKEN):
            shutil.copy(f, only_bad / f.name)
    with pytest.raises(StageError, match=r"no expression could be built: .*puff.*smile|no expression .*smile.*puff"):
        build(only_bad, tmp_path / "rig", resolution=512)
    assert not (tmp_path / "rig").exists()


def test_a_bad_neutral_still_stops_the_build(scans, tmp_path):
    bad = tmp_path / "scans"
    shutil.copytree(scans, bad)
    write_faceless_scan(bad / "neutral.obj")
    with pytest.raises(StageError, match=r"neutral\.obj: .*no face found"):
        build(bad, tmp_path / "rig", resolution=512)
    assert not (tmp_path / "rig").exists()
