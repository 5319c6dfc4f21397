"""ARKit in, ARKit out: Live Link Face's 61 columns drive a rig named after its scans (blink,
smile, browsUp...), split halves by side, overridable by a mapping file, with a printed summary;
recordings can be written in ARKit names and read back."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from _synthrig import make_grid_rig
from scanrig.core import ARKIT_NAMES, canonical_name
from scanrig.puppet import LIVE_LINK_NAMES, NameMap, arkit_matrix, live_link_packet, parse_live_link, run_puppet

#: The demo rig's nine expressions (named after the capture session's scans).
SCAN_RIG = ["blink", "smile", "browsUp", "puff", "pucker", "sneer", "jawOpen", "mouthLeft", "surprise"]


def _live(values: dict[str, float]) -> np.ndarray:
    return np.array([values.get(n, 0.0) for n in LIVE_LINK_NAMES], np.float32)


def test_live_link_columns_drive_a_rig_named_after_its_scans():
    nm = NameMap(list(LIVE_LINK_NAMES), SCAN_RIG)
    assert nm.unfed == ["surprise"]  # no single ARKit shape is a surprise
    assert len(nm.unused) == 61 - 13
    w = dict(zip(SCAN_RIG, nm.apply(_live({
        "EyeBlinkLeft": 1.0, "EyeBlinkRight": 0.0,  # a wink: half a blink (the mean)
        "MouthSmileLeft": 0.8, "MouthSmileRight": 0.8,  # symmetric: exact
        "BrowInnerUp": 0.3, "BrowOuterUpLeft": 0.6, "BrowOuterUpRight": 0.9,
        "CheekPuff": 0.7, "MouthPucker": 0.4, "NoseSneerLeft": 0.2, "NoseSneerRight": 0.4,
        "JawOpen": 0.55, "MouthLeft": 0.35, "HeadYaw": 0.9}))))
    assert w["blink"] == pytest.approx(0.5) and w["smile"] == pytest.approx(0.8)
    assert w["browsUp"] == pytest.approx(0.6) and w["puff"] == pytest.approx(0.7)
    assert w["pucker"] == pytest.approx(0.4) and w["sneer"] == pytest.approx(0.3)
    assert w["jawOpen"] == pytest.approx(0.55) and w["mouthLeft"] == pytest.approx(0.35)
    assert w["surprise"] == 0


@pytest.mark.parametrize("spell", [lambda n: n, lambda n: n[0].lower() + n[1:],
                                   lambda n: n.replace("Left", "_L").replace("Right", "_R")])
def test_every_arkit_spelling_maps_alike(spell):
    names = [spell(n) for n in LIVE_LINK_NAMES[:52]]
    nm = NameMap(names, SCAN_RIG)
    np.testing.assert_array_equal(nm.matrix, NameMap(list(LIVE_LINK_NAMES[:52]), SCAN_RIG).matrix)


def test_split_halves_take_their_own_side():
    """ARKit's Left and scanrig's ``_L`` are both the subject's left (scanrig.masks: the midline's
    normal points to the subject's left), so a left wink closes blink_L only."""
    rig = ["blink_L", "blink_R", "smile_L", "smile_R", "browsUp_L", "browsUp_R"]
    nm = NameMap(list(LIVE_LINK_NAMES), rig)
    w = nm.apply(_live({"EyeBlinkLeft": 1.0, "MouthSmileRight": 0.6, "BrowOuterUpLeft": 0.4, "BrowInnerUp": 1.0}))
    np.testing.assert_allclose(w, [1.0, 0.0, 0.0, 0.6, 0.4, 0.0])  # the central BrowInnerUp feeds neither half
    assert nm.unfed == []


def test_a_mapping_file_overrides_the_table(tmp_path):
    # a column's entry replaces its built-in rule; a target named in the file takes only the file's sources
    mapping = {"jawopen": {"smile": 0.5}, "EyeBlinkLeft": None}
    nm = NameMap(list(LIVE_LINK_NAMES), SCAN_RIG, mapping)
    w = dict(zip(SCAN_RIG, nm.apply(_live({"JawOpen": 1.0, "MouthSmileLeft": 1.0, "EyeBlinkLeft": 1.0,
                                            "EyeBlinkRight": 0.4}))))
    assert w["smile"] == pytest.approx(0.5) and w["jawOpen"] == 0  # JawOpen now drives smile only
    assert w["blink"] == pytest.approx(0.4)  # EyeBlinkLeft ignored: blink is the right eye alone
    assert "jawOpen" in nm.unfed and "EyeBlinkLeft" in nm.unused


def test_the_summary_says_what_drives_what():
    text = NameMap(list(LIVE_LINK_NAMES), SCAN_RIG, {"NoSuchColumn": "blink"}).summary()
    assert "13 of 61 source columns drive 8 of 9 rig expressions" in text
    assert "blink" in text and "<- mean(EyeBlinkLeft, EyeBlinkRight)" in text
    assert "puff" in text and "<- CheekPuff" in text
    assert "unfed expressions (1, held at 0): surprise" in text
    assert "unused columns (48): EyeLookDownLeft" in text and "HeadYaw" in text
    assert "mapping entries for columns this source does not have: NoSuchColumn" in text


def test_arkit_matrix_inverts_the_mapping():
    m = arkit_matrix(SCAN_RIG)
    assert m.shape == (52, len(SCAN_RIG))
    row = {canonical_name(a): m[i] for i, a in enumerate(ARKIT_NAMES)}
    k = SCAN_RIG.index
    assert row["eyeblinkleft"][k("blink")] and row["eyeblinkright"][k("blink")]
    assert row["browinnerup"][k("browsUp")] and row["browouterupright"][k("browsUp")]
    assert not m[:, k("surprise")].any()
    # a recording in ARKit names read back through the name map gives back the rig's weights
    w = np.linspace(0.1, 0.9, len(SCAN_RIG)).astype(np.float32)
    w[k("surprise")] = 0
    arkit = (m * w[None, :]).max(axis=1)
    np.testing.assert_allclose(NameMap(list(ARKIT_NAMES), SCAN_RIG).apply(arkit), w, atol=1e-6)


@pytest.fixture(scope="module")
def grid_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("grid")
    make_grid_rig(out, n=41, size=64, mask_size=64)
    return out


def test_recording_in_arkit_names_and_the_printed_mapping(grid_dir, tmp_path, capsys):
    src = tmp_path / "take.csv"
    lines = ["Timecode,BlendShapeCount," + ",".join(LIVE_LINK_NAMES)]
    for i in range(10):
        values = _live({"JawOpen": i / 10, "EyeBlinkLeft": 0.5, "MouthSmileLeft": 0.2, "MouthSmileRight": 0.6})
        lines.append(f"00:00:02:{i:02d}.000,61," + ",".join(f"{v:g}" for v in values))
    src.write_text("\n".join(lines) + "\n")
    res = run_puppet(grid_dir, weights=src, record=tmp_path / "rec", record_names="arkit",
                     log=lambda text: print(text))
    printed = capsys.readouterr().out
    assert "jawOpen" in printed and "<- JawOpen" in printed and "unused columns" in printed
    assert "no ARKit shape for leaky" in printed  # the grid rig's non-ARKit expression
    with open(tmp_path / "rec.csv", newline="") as f:
        table = list(csv.reader(f))
    assert table[0] == ["frame", "time", *ARKIT_NAMES]
    col = {n: j for j, n in enumerate(table[0])}
    got = np.array([[float(x) for x in r] for r in table[1:]])
    np.testing.assert_allclose(got[:, col["jawOpen"]], np.arange(10) / 10, atol=1e-5)
    np.testing.assert_allclose(got[:, col["eyeBlinkLeft"]], 0.5, atol=1e-5)
    np.testing.assert_allclose(got[:, col["mouthSmileLeft"]], 0.4, atol=1e-5)  # the rig's one mouthSmile
    assert got[:, col["tongueOut"]].max() == 0
    # and back: the ARKit recording drives the same rig to the same weights
    again = run_puppet(grid_dir, weights=tmp_path / "rec.csv")
    np.testing.assert_allclose(again.weights[:, res.names.index("jawOpen")],
                               res.weights[:, res.names.index("jawOpen")], atol=1e-5)
    np.testing.assert_allclose(again.weights[:, res.names.index("mouthSmile")], 0.4, atol=1e-5)


def test_live_link_packets_are_checked_against_the_layout():
    from scanrig.puppet import check_live_link

    good = live_link_packet({"JawOpen": 0.5}, frame=30, fps=60)
    subject, seconds, values = parse_live_link(good)
    assert seconds == pytest.approx(0.5) and values["JawOpen"] == pytest.approx(0.5)
    bad = {
        "version": bytes([5]) + good[1:],
        "length": good + b"\0",
        "count": good[:-4 * 61 - 1] + bytes([52]) + good[-4 * 61:-4 * 9],
        "rate": good.replace((60).to_bytes(4, "big") + (1).to_bytes(4, "big"),
                             (0).to_bytes(4, "big") + (1).to_bytes(4, "big")),
        "nan": good[:-4] + b"\x7f\xc0\x00\x00",
        "name": good[:1] + (10_000).to_bytes(4, "big") + good[5:],
    }
    for what, packet in bad.items():
        reason = check_live_link(packet)
        assert isinstance(reason, str), what
        assert parse_live_link(packet) is None, what
    assert "version 5" in check_live_link(bad["version"]) and "52 values" in check_live_link(bad["count"])
    assert json.loads(json.dumps(values))  # plain floats
