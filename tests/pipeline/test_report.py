"""The report's verdict per expression, and what the page tells a reader."""

import pytest

from scanrig.pipeline import status
from scanrig.pipeline.report import CHECKS, colour_bar

GOOD = {"alignment_residual_mm": 0.3, "landmark_residual_mm": 3.0, "flow_confidence": 0.7,
        "filled_fraction": 0.1, "texture_psnr_db": 35.0}


def test_a_good_expression_is_ok():
    assert status(GOOD) == ("ok", [])


def test_each_figure_can_flag_an_expression():
    for key, bad in (("alignment_residual_mm", 2.0), ("flow_confidence", 0.1),
                     ("filled_fraction", 0.6), ("texture_psnr_db", 20.0)):
        level, reasons = status({**GOOD, key: bad})
        assert level == "bad" and len(reasons) == 1, key


def test_borderline_is_check_and_the_reason_names_the_limit():
    level, reasons = status({**GOOD, "alignment_residual_mm": 0.8})
    assert level == "check"
    assert reasons == ["alignment residual 0.8 mm > 0.75 mm"]
    level, reasons = status({**GOOD, "flow_confidence": 0.55})
    assert (level, reasons) == ("check", ["flow confidence 0.55 < 0.62"])


def test_the_landmark_residual_does_not_flag_an_expression():
    # On the population benchmark it does not predict the error (accurate expressions reach 21 mm):
    # the built-in demo was flagged on it alone (8.48 mm).
    assert status({**GOOD, "landmark_residual_mm": 8.48}) == ("ok", [])
    assert status({**GOOD, "landmark_residual_mm": float("nan")}) == ("ok", [])


def test_the_builtin_demo_figures_are_ok():
    # `make demo` (built-in subject, seed 0): every expression within 0.6 mm mean of the truth
    demo = {"alignment_residual_mm": 0.69, "landmark_residual_mm": 9.19, "flow_confidence": 0.67,
            "filled_fraction": 0.28, "texture_psnr_db": 29.7}  # the worst of each figure over its 9 expressions
    assert status(demo)[0] == "ok"


@pytest.mark.parametrize("check", CHECKS, ids=lambda c: c.key)
def test_every_check_says_what_it_measures_and_what_to_do(check):
    assert len(check.means) > 40 and len(check.next_step) > 40
    assert (check.check < check.bad) == check.larger_is_worse


def test_colour_bar_embeds_the_ramp_and_its_scale():
    bar = colour_bar(12.5, "mm")
    assert bar.count("data:image/png;base64,") == 1
    assert ">0<" in bar and ">6.25<" in bar and "12.5 mm" in bar and "no data" in bar
