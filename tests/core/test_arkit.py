"""The ARKit table: 52 names, spellings, and what scan names stand for."""

from scanrig.core import (
    ARKIT_BILATERAL,
    ARKIT_CENTRAL,
    ARKIT_NAMES,
    arkit_name,
    arkit_sources,
    canonical_name,
    is_arkit,
)
from scanrig.puppet import LIVE_LINK_NAMES


def test_the_52_names_are_apples_order_and_the_bases_cover_them():
    assert len(ARKIT_NAMES) == len(set(ARKIT_NAMES)) == 52
    assert [canonical_name(n) for n in ARKIT_NAMES] == [canonical_name(n) for n in LIVE_LINK_NAMES[:52]]
    expanded = {b + s for b in ARKIT_BILATERAL for s in ("Left", "Right")} | set(ARKIT_CENTRAL)
    assert expanded == set(ARKIT_NAMES)


def test_spellings_meet():
    assert is_arkit("eyeBlink_L") and is_arkit("EyeBlinkLeft") and is_arkit("eyeblink_left")
    assert not is_arkit("blink") and not is_arkit("surprise")
    assert arkit_name("EyeBlinkLeft") == arkit_name("eyeBlink_L") == "eyeBlinkLeft"


def test_scan_names_and_split_halves():
    assert arkit_sources("blink") == ("eyeBlinkLeft", "eyeBlinkRight")
    assert arkit_name("blink") is None  # two shapes
    assert arkit_name("smile_L") == "mouthSmileLeft" and arkit_name("smile_R") == "mouthSmileRight"
    assert arkit_sources("browsUp") == ("browInnerUp", "browOuterUpLeft", "browOuterUpRight")
    assert arkit_sources("browsUp_R") == ("browOuterUpRight",)
    assert arkit_name("puff") == "cheekPuff" and arkit_name("pucker") == "mouthPucker"
    assert arkit_name("jawOpen") == "jawOpen" and arkit_name("mouthLeft") == "mouthLeft"
    assert arkit_sources("surprise") == () and arkit_sources("smileBlink") == ()
