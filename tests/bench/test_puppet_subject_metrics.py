"""The metrics of ``benchmarks/bench_puppet_subject.py`` (weights recovered from a video against the truth).

The benchmark itself (scans, builds, videos) is run by ``make bench-puppet-subject``, never here;
this checks that its figures mean what its docstring says, on small made-up arrays.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_puppet_subject.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_puppet_subject", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_metrics_of_exact_halved_zero_and_absent_answers(bench):
    rng = np.random.default_rng(0)
    n = 200
    truth = np.zeros((n, 4))
    truth[50:100, 0] = rng.uniform(0.5, 1.0, 50)
    truth[80:150, 1] = rng.uniform(0.2, 1.0, 70)
    truth[10:40, 2] = 1.0
    rec = truth.copy()
    rec[:, 1] *= 0.5  # too little of expression 1
    rec[:, 2] = 0.0  # expression 2 never found
    rec[:, 3] = 0.2  # expression 3 never acts, but fires all along
    m = bench.weight_metrics(truth, rec, ["a", "b", "c", "surprise"], observable=["a", "b", "c"])
    a, b, c, s = (m["expressions"][k] for k in ("a", "b", "c", "surprise"))
    assert a["mae"] == 0 and a["r"] == 1 and a["gain"] == 1 and a["false_firing"] == 0
    assert b["gain"] == pytest.approx(0.5, abs=1e-3) and b["r"] == pytest.approx(1.0)
    assert c["mae"] == c["mae_zeros"] == pytest.approx(30 / n)  # zeros answer: MAE = mean true weight
    assert c["r"] is None and c["gain"] == 0
    assert s["mae_zeros"] == 0 and s["r"] is None and s["gain"] is None and not s["acts"]
    assert s["false_firing"] == pytest.approx(0.2) and m["absent_from_video"] == {"surprise": pytest.approx(0.2)}
    assert m["worst"][0]["expression"] == "surprise"
    assert m["observable"]["mae"] == pytest.approx(np.mean([a["mae"], b["mae"], c["mae"]]), abs=1e-4)
    assert not s["observable"] and a["observable"]
    # the expressions that act in the video, and the held-out one that never does
    assert m["moving"]["mae"] == pytest.approx(np.mean([a["mae"], b["mae"], c["mae"]]), abs=1e-4)
    assert m["static"]["mae"] == pytest.approx(0.2)


def test_held_out_expressions_a_subject_lacks_are_left_out(bench):
    class Subject:  # what subject_expressions reads of a synth subject
        expressions = ["neutral", "jawOpen", "smile", "blink", "mouthRight"]

        def select(self, names):
            if names[0] not in self.expressions:
                raise KeyError(names[0])
            return list(names)

    names, held = bench.subject_expressions(Subject(), ("mouthRight", "jawForward"))
    assert names == ["neutral", "jawOpen", "smile", "blink", "mouthRight"] and held == ["mouthRight"]
