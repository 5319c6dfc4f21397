"""`scanrig build` refuses bad inputs with a clear error and writes nothing."""

import json

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from scanrig.cli import app
from scanrig.core import InputError, StageError
from scanrig.pipeline import build
from scanrig.scans import write_textured_obj


def _scan(folder, name):
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    write_textured_obj(folder / f"{name}.obj", v, np.array([[0, 1, 2], [0, 2, 3]]), v[:, :2],
                       np.full((4, 4, 3), 0.5, np.float32))


def test_missing_neutral_names_the_folder_and_writes_nothing(tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    _scan(scans, "smile")
    _scan(scans, "jawOpen")
    with pytest.raises(InputError, match="no neutral scan named 'neutral'.*found: jawOpen, smile") as info:
        build(scans, tmp_path / "rig")
    assert info.value.path == scans
    assert not (tmp_path / "rig").exists()


def test_rig_folder_cannot_be_the_scans_folder(tmp_path):
    _scan(tmp_path, "neutral")
    _scan(tmp_path, "smile")
    before = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(InputError, match="never writes over its inputs"):
        build(tmp_path, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_strict_reports_a_bad_expression_scan_before_any_output(tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    _scan(scans, "neutral")
    _scan(scans, "smile")
    (scans / "smile.png").unlink()
    with pytest.raises(InputError, match=r"smile\.obj: texture image 'smile.png'.*not found"):
        build(scans, tmp_path / "rig", strict=True)
    assert not (tmp_path / "rig").exists()


def test_strict_reports_a_malformed_edits_file(tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    _scan(scans, "neutral")
    _scan(scans, "smile")
    (scans / "smile.edits.json").write_text("{not json")
    with pytest.raises(InputError) as info:
        build(scans, tmp_path / "rig", strict=True)
    assert info.value.path.name == "smile.edits.json"
    assert not (tmp_path / "rig").exists()


def test_cli_prints_one_line_error_and_exits_2(tmp_path):
    result = CliRunner().invoke(app, ["build", str(tmp_path / "nowhere"), "-o", str(tmp_path / "rig")])
    assert result.exit_code == 2
    assert "nowhere: scans folder not found" in result.output
    assert "Traceback" not in result.output


def test_scan_without_a_face_says_how_to_give_landmarks_and_writes_nothing(tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=90.0)
    v = np.asarray(sphere.vertices)
    uv = 0.5 + 0.5 * v[:, :2] / 90.0
    checker = np.indices((64, 64)).sum(axis=0) % 2
    tex = np.repeat(checker[..., None], 3, axis=2).astype(np.float32)
    write_textured_obj(scans / "neutral.obj", v, np.asarray(sphere.faces), uv, tex)
    _scan(scans, "smile")
    with pytest.raises(StageError, match=r"no face found.*neutral\.landmarks\.json") as info:
        build(scans, tmp_path / "rig")
    assert info.value.path == scans / "neutral.obj"
    assert not (tmp_path / "rig").exists()


def test_two_scans_with_one_name_are_refused(tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    _scan(scans, "neutral")
    _scan(scans, "smile")
    (scans / "smile.ply").write_bytes(b"ply\n")
    with pytest.raises(InputError, match="two scans are named 'smile'"):
        build(scans, tmp_path / "rig")
    assert not (tmp_path / "rig").exists()


@pytest.mark.parametrize("overrides, problem", [({"smile": ["eye_X"]}, r"unknown region\(s\) \['eye_X'\]"),
                                                ({"frown": "all"}, "'frown': no such expression"),
                                                ({"smile": []}, "unknown region")])
def test_bad_mask_override_is_refused_before_anything_is_computed(tmp_path, overrides, problem):
    scans = tmp_path / "scans"
    scans.mkdir()
    _scan(scans, "neutral")
    _scan(scans, "smile")
    (scans / "masks.json").write_text(json.dumps(overrides))
    with pytest.raises(InputError, match=problem) as info:
        build(scans, tmp_path / "rig")  # these scans have no face: a late check would fail elsewhere
    assert info.value.path.name == "masks.json"
    assert not (tmp_path / "rig").exists()
