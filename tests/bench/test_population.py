"""The population benchmark: seeds, lid closure, the summary's verdict, and one real subject end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scanrig.bench import (
    SEALED_SEEDS,
    TUNING_SEEDS,
    lid_closure,
    population_seeds,
    run_population_bench,
    summarize_population,
)


def test_tuning_and_sealed_seeds_never_meet():
    assert not set(TUNING_SEEDS) & set(SEALED_SEEDS)
    assert not set(population_seeds(40, sealed=False)) & set(population_seeds(40, sealed=True))
    assert population_seeds(3, sealed=True) == list(SEALED_SEEDS[:3])
    assert len(set(population_seeds(30, sealed=False))) == 30


def test_lid_closure_measures_the_opening_between_facing_lid_vertices():
    neutral = np.zeros((8, 3))
    neutral[4:, 1] = 10.0  # four lower-lid vertices 10 mm below four upper-lid vertices
    lmv = np.full(68, -1)
    for k, (up, lo) in enumerate(((37, 41), (38, 40), (43, 47), (44, 46))):
        lmv[up], lmv[lo] = k + 4, k
    half = neutral.copy()
    half[:2, 1] = 5.0  # the right eye's lower lid rises halfway; the left eye stays open
    assert lid_closure(neutral, neutral, lmv, "right") == pytest.approx(0.0)
    assert lid_closure(neutral, half, lmv, "right") == pytest.approx(0.5)
    assert lid_closure(neutral, half, lmv, "left") == pytest.approx(0.0)
    assert lid_closure(neutral, np.full_like(neutral, 3.0), lmv, "left") == pytest.approx(1.0)
    assert lid_closure(neutral, half, np.full(68, -1), "right") is None


def _subject(means, p95s, *, peer=None, rot=0.1, disp=0.1, closure=0.95, stage=0.5, failed=None):
    ex = {f"e{i}": {"error_mm": {"mean": m, "p95": p}, "rigid": {"rotation_deg": 0.1, "displacement_mm": 0.1},
                    "alignment": {"rotation_deg": rot, "displacement_mm": disp}}
          for i, (m, p) in enumerate(zip(means, p95s))}
    out = {"score": {"expressions": ex}, "lid_closure": {"blink right": closure}, "true_lid_closure": {"blink right": 1.0},
           "stage_median_s": stage, "failed": failed or {}}
    if peer is not None:
        out["peer_score"] = {"expressions": {k: {"error_mm": {"mean": peer, "p95": 3 * peer}} for k in ex}}
    return out


def test_summary_names_the_worst_subject_and_pair_and_judges_every_target():
    subjects = {1: _subject([0.4, 0.5], [1.0, 1.2], peer=2.0), 2: _subject([0.6, 1.2], [1.5, 3.0], peer=2.0),
                3: {"seed": 3, "error": "ValueError: boom"}}
    s = summarize_population(subjects)
    assert s["worst_subject"] == {"seed": 2, "mean_mm": pytest.approx(0.9)}
    assert s["worst_pair"]["seed"] == 2 and s["worst_pair"]["mean_mm"] == 1.2
    assert s["pairs_within"] == pytest.approx(0.75) and s["subjects_failed"] == [3]
    assert s["peer_ratio"] == pytest.approx(2.0 / np.mean([0.4, 0.5, 0.6, 1.2]))
    # each expression over the subjects: e1 is 0.5 / 1.2 on subject 1 (within) and 1.2 / 3.0 on 2 (not)
    e1 = s["per_expression"]["e1"]
    assert e1["subjects"] == 2 and e1["mean_mm"] == pytest.approx(0.85) and e1["p95_mm"] == pytest.approx(2.1)
    assert e1["within"] == pytest.approx(0.5) and e1["worst"] == {"seed": 2, "mean_mm": 1.2, "p95_mm": 3.0}
    assert s["lid_closure_median"] == pytest.approx(0.95)
    v = {k.split(" ")[0] + k.split(" ")[1]: x["pass"] for k, x in s["verdict"].items()}
    assert not all(v.values())  # a failed subject, 75 % of pairs, a 2.4x ratio: not the targets
    good = summarize_population({1: _subject([0.4, 0.5], [1.0, 1.2], peer=2.0)})
    assert all(x["pass"] for x in good["verdict"].values()), good["verdict"]
    for bad in (dict(rot=0.3), dict(disp=0.5), dict(closure=0.5), dict(stage=1.5), dict(failed={"x": {}})):
        s = summarize_population({1: _subject([0.4, 0.5], [1.0, 1.2], peer=2.0, **bad)})
        assert not all(x["pass"] for x in s["verdict"].values()), bad
    # the alignment against the true poses is judged; the static skin's rigid part is a diagnostic
    s = summarize_population({1: _subject([0.4, 0.5], [1.0, 1.2], peer=2.0, rot=0.3)})
    assert s["rotation_deg_max"] == 0.3 and s["static_rigid_rotation_deg_max"] == 0.1


@pytest.mark.slow
def test_one_drawn_subject_end_to_end(tmp_path, ict_dir, monkeypatch):
    monkeypatch.setenv("SCANRIG_ICT_DIR", str(ict_dir))  # the first tuning subject is an ICT identity
    out = run_population_bench(tmp_path / "out", n=1, quick=True, peer=False)
    report = json.loads((tmp_path / "out" / "population.json").read_text())
    assert (tmp_path / "out" / "population.md").read_text().startswith("# scanrig population benchmark")
    (seed, subject), = report["subjects"].items()
    assert int(seed) == TUNING_SEEDS[0] and "error" not in subject, subject
    assert subject["variation"]["seed"] == TUNING_SEEDS[0]
    means = [e["error_mm"]["mean"] for e in subject["score"]["expressions"].values()]
    # accuracy is the benchmark's verdict, not this test's: here, every built expression has a sane score
    assert len(means) + len(subject["failed"]) == 3 and all(0.0 < m < 10.0 for m in means), means
    assert out["summary"]["built_pairs"] == len(means)
    assert subject["stage_median_s"] > 0
    # the alignment the build applied, against the true poses: recorded and sane for every expression
    turns = [e["alignment"]["rotation_deg"] for e in subject["score"]["expressions"].values()]
    assert len(turns) == len(means) and all(0.0 <= t < 3.0 for t in turns), turns
    assert {"blink right", "blink left"} <= set(subject["true_lid_closure"]), subject["true_lid_closure"]
