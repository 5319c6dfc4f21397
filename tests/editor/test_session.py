"""The editor's session: edits change the solve where they should, history, files, the build reads them."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _editor import RESOLUTION

from scanrig.core import InputError, sample_texture
from scanrig.correspond import load_edits
from scanrig.editor import EditorSession, edit, empty_edits
from scanrig.landmarks import load_manual_landmarks
from scanrig.pipeline import BuildOptions, ExpressionResult, plan_build, run_expression, run_neutral

NAME = "jawOpen"


@pytest.fixture(autouse=True)
def clean(session, scans):
    """Every test starts from no edits (and leaves no edits file behind)."""
    session.reload(NAME)
    yield
    for suffix in (".edits.json", ".landmarks.json"):
        (scans / f"{NAME}{suffix}").unlink(missing_ok=True)
    session.reload(NAME)


def _uv(xy):
    return [(float(xy[0]) + 0.5) / RESOLUTION, (float(xy[1]) + 0.5) / RESOLUTION]


def _square(cx, cy, r):
    return [_uv((cx - r, cy - r)), _uv((cx + r, cy - r)), _uv((cx + r, cy + r)), _uv((cx - r, cy + r))]


def _source_at(solve, xy):
    return sample_texture(solve.source_xy, np.array([xy], np.float64), outside="nan")[0]


def _face_point(session, landmark: int, dy: float = 0.0):
    """A neutral map pixel near ``landmark`` (integer, so fields are read at a pixel centre)."""
    x, y = session.neutral.landmarks_xy[landmark]
    return np.array([round(x), round(y + dy)], np.float64)


def test_a_pin_moves_the_warp_where_it_should(session):
    target = _face_point(session, 8, dy=-10)  # on the chin, which the jaw moves
    before = _source_at(session.solve(NAME), target)
    assert np.isfinite(before).all()
    wanted = before + np.array([0.0, 6.0])  # 6 px further down the expression map
    doc = empty_edits()
    doc["pins"] = [{"source": _uv(wanted), "target": _uv(target)}]
    session.apply(NAME, edits=doc)
    sol = session.solve(NAME)
    after = _source_at(sol, target)
    assert np.linalg.norm(before - wanted) > 5.0
    assert np.linalg.norm(after - wanted) < 1.5, (before, after, wanted)
    assert sol.stats["pins"]["count"] == 1
    # the warped expression shows there what the expression map shows at the pinned source point
    source_maps = session.prepared(NAME)[0]
    tx, ty = target.astype(int)
    expected = sample_texture(source_maps.color, np.array([after], np.float64))[0]
    assert np.abs(sol.warped.color[ty, tx] - expected).max() < 0.02


def test_a_painted_target_mask_removes_that_region_from_the_flow(session):
    cx, cy = _face_point(session, 48)  # a mouth corner
    inside = np.zeros(session.shape, bool)
    inside[int(cy) - 4:int(cy) + 5, int(cx) - 4:int(cx) + 5] = True
    conf_before = session.solve(NAME).confidence[inside]
    doc = empty_edits()
    doc["occlusion"]["target"] = [_square(cx, cy, 6)]
    session.apply(NAME, edits=doc)
    conf_after = session.solve(NAME).confidence[inside]
    assert conf_before.mean() > 0.2
    assert conf_after.max() == 0.0
    assert not session.solve(NAME).warped.valid[inside].any()


def test_a_painted_source_mask_is_never_read(session):
    cx, cy = session.prepared(NAME)[1][57]  # the lower lip in the expression's own map
    doc = empty_edits()
    doc["occlusion"]["source"] = [_square(cx, cy, 8)]
    session.apply(NAME, edits=doc)
    sol = session.solve(NAME)
    sx, sy = sol.source_xy[..., 0], sol.source_xy[..., 1]
    lands = (np.abs(sx - cx) < 6) & (np.abs(sy - cy) < 6)
    assert lands.sum() > 10  # some neutral skin still maps there...
    assert not sol.warped.valid[lands].any()  # ... but is not trusted: the flow saw no data


def test_undo_redo(session):
    a, b = empty_edits(), empty_edits()
    a["pins"] = [{"source": [0.5, 0.6], "target": [0.5, 0.6]}]
    b["pins"] = a["pins"] + [{"source": [0.45, 0.55], "target": [0.45, 0.56]}]
    session.apply(NAME, edits=a)
    session.apply(NAME, edits=b)
    assert session.solve(NAME).stats["pins"]["count"] == 2
    session.undo(NAME)
    assert session.get(NAME).current["edits"]["pins"] == a["pins"]
    assert session.solve(NAME).stats["pins"]["count"] == 1
    session.redo(NAME)
    assert session.solve(NAME).stats["pins"]["count"] == 2
    session.undo(NAME)
    session.undo(NAME)
    assert session.solve(NAME).stats["pins"]["count"] == 0
    session.undo(NAME)  # at the first state: no-op
    assert session.get(NAME).index == 0
    session.redo(NAME)
    c = empty_edits()
    session.apply(NAME, edits={**c, "occlusion": {"source": [], "target": [_square(100, 100, 5)]}})
    session.redo(NAME)  # the new edit dropped the redo states
    assert session.get(NAME).current["edits"]["pins"] == []
    assert len(session.get(NAME).current["edits"]["occlusion"]["target"]) == 1


@pytest.mark.parametrize("doc, entry", [
    ({"pins": [{"source": [1.2, 0.5], "target": [0.5, 0.5]}]}, "pins[0].source"),
    ({"occlusion": {"target": [[[0.1, 0.1], [0.2, 0.2]]]}}, "occlusion.target[0]"),
    ({"pins": [{"source": [0.5, 0.5]}]}, "pins[0]"),
    ({"pinz": []}, "top level"),
])
def test_bad_edits_are_refused_naming_the_file_and_the_entry(session, scans, doc, entry):
    with pytest.raises(InputError) as info:
        session.apply(NAME, edits=doc)
    assert str(info.value).startswith(str(scans / f"{NAME}.edits.json"))
    assert entry in str(info.value)
    assert session.get(NAME).index == 0  # nothing applied


def test_a_bad_edits_file_is_reported_in_the_session_and_the_cli(session, scans, work):
    path = scans / f"{NAME}.edits.json"
    path.write_text(json.dumps({"pins": [{"source": [0.5, -0.1], "target": [0.5, 0.5]}]}))
    st = session.reload(NAME)
    assert st.error.startswith(str(path)) and "pins[0].source" in st.error
    with pytest.raises(InputError, match=r"pins\[0\]\.source"):
        session.solve(NAME)
    import io

    out = io.StringIO()
    server = edit(scans, open_browser=False, block=False, out=out, resolution=RESOLUTION)
    try:
        assert f"error: {path}: pins[0].source" in out.getvalue()
    finally:
        server.stop()
        server.session.close()


def test_edits_survive_a_reload_and_the_build_reads_them(session, scans, work):
    cx, cy = _face_point(session, 48)
    doc = empty_edits()
    doc["pins"] = [{"source": _uv((cx, cy + 3)), "target": _uv((cx, cy))}]
    doc["occlusion"]["target"] = [_square(cx + 20, cy, 5)]
    session.apply(NAME, edits=doc)
    before = sorted(p.name for p in scans.iterdir())
    written = session.save(NAME)
    assert written == [scans / f"{NAME}.edits.json"]
    assert sorted(p.name for p in scans.iterdir()) == sorted(before + [f"{NAME}.edits.json"])
    ed = load_edits(written[0])
    assert np.allclose(ed.pins[0], [doc["pins"][0]["source"], doc["pins"][0]["target"]])
    assert not session.get(NAME).dirty

    with EditorSession(scans, resolution=RESOLUTION, work_dir=work) as again:  # a reload from the files
        assert again.get(NAME).current["edits"] == doc
        assert np.allclose(again.solve(NAME).shape_mm, session.solve(NAME).shape_mm, atol=1e-4)

    # the build reads the file: plan_build finds it, run_expression gives the editor's shape
    plan = plan_build(scans, work / "rig", BuildOptions(resolution=RESOLUTION))
    assert np.allclose(plan.edits[NAME].pins, ed.pins)
    res = run_expression(plan, run_neutral(plan), NAME)
    assert isinstance(res, ExpressionResult), res
    assert np.allclose(res.vertices_mm, session.solve(NAME).shape_mm, atol=1e-3)


def test_moved_landmarks_are_saved_in_the_scan_frame_and_read_back(session, scans, work):
    lm = [list(p) if np.isfinite(p).all() else None for p in session.prepared(NAME)[1]]
    lm[57] = [lm[57][0], lm[57][1] + 3.0]
    session.apply(NAME, landmarks_xy=lm)
    assert session.prepared(NAME)[1][57][1] == pytest.approx(lm[57][1], abs=1.0)
    written = session.save(NAME)
    assert scans / f"{NAME}.landmarks.json" in written
    manual = load_manual_landmarks(scans / f"{NAME}.landmarks.json")
    assert manual.valid.sum() == sum(p is not None for p in lm)
    with EditorSession(scans, resolution=RESOLUTION, work_dir=work) as again:
        again_xy = again.prepared(NAME)[1]
        assert np.abs(again_xy[57] - np.array(lm[57])).max() < 1.0


def test_deleting_a_landmark_leaves_it_out_of_the_pre_warp(session):
    lm = [list(p) if np.isfinite(p).all() else None for p in session.prepared(NAME)[1]]
    assert session.prepared(NAME)[2][30]
    lm[30] = None  # the nose tip
    session.apply(NAME, landmarks_xy=lm)
    assert not session.prepared(NAME)[2][30]
    assert session.solve(NAME).stats["landmarks"]["valid"] < 68
