"""The report's verdict per expression."""

from scanrig.pipeline import status

GOOD = {"alignment_residual_mm": 0.3, "landmark_residual_mm": 3.0, "flow_confidence": 0.7,
        "filled_fraction": 0.1, "texture_psnr_db": 35.0}


def test_a_good_expression_is_ok():
    assert status(GOOD) == ("ok", [])


def test_each_figure_can_flag_an_expression():
    for key, bad in (("alignment_residual_mm", 2.0), ("landmark_residual_mm", 20.0), ("flow_confidence", 0.1),
                     ("filled_fraction", 0.6), ("texture_psnr_db", 20.0)):
        level, reasons = status({**GOOD, key: bad})
        assert level == "bad" and len(reasons) == 1, key


def test_borderline_is_check():
    level, reasons = status({**GOOD, "alignment_residual_mm": 1.0})
    assert level == "check" and "alignment residual" in reasons[0]
