"""Weights files fail loudly: every bad row, number or timecode is an InputError naming the file
and its line; a hypothesis fuzz of the CSV and JSON loaders never ends in another exception."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest

from _ci import require_module
from scanrig.core import InputError, ScanrigError
from scanrig.puppet import read_weights

HEADER = "Timecode,BlendShapeCount,EyeBlinkLeft,JawOpen"


def _live_link_csv(rows: list[str]) -> str:
    return "\n".join([HEADER, *rows]) + "\n"


GOOD_ROWS = [f"00:00:01:{i:02d}.000,61,0.{i},0.5" for i in range(5)]


def test_a_good_live_link_csv_reads():
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "take.csv"
        path.write_text(_live_link_csv(GOOD_ROWS) + "\n\n")  # trailing blank lines are fine
        track = read_weights(path)
    assert track.names == ["EyeBlinkLeft", "JawOpen"]
    np.testing.assert_allclose(track.times, np.arange(5) / 60)
    np.testing.assert_allclose(track.values[:, 0], [0, 0.1, 0.2, 0.3, 0.4], atol=1e-6)


@pytest.mark.parametrize(("rows", "line", "words"), [
    (GOOD_ROWS[:4] + ["00:00:01:04.000,61,0.4"], 6, "short row"),  # truncated last row
    (GOOD_ROWS[:2] + ["00:00:01:02.000,61,0.4,0.5,0.9"] + GOOD_ROWS[3:], 4, "over-long"),
    (GOOD_ROWS[:3] + ["00:00:01:03.000,61,zero,0.5"], 5, "not a number"),
    (GOOD_ROWS[:1] + ["00:00:01:01.000,61,nan,0.5"], 3, "not a finite number"),
    (GOOD_ROWS[:1] + ["00:00:01:01.000,61,,0.5"], 3, "empty"),
    (GOOD_ROWS[:2] + ["00:00:01,61,0.1,0.5"], 4, "not HH:MM:SS:FF"),
    (GOOD_ROWS[:2] + ["00:00:01:75.000,61,0.1,0.5"], 4, "does not fit 60 frames/s"),
    (GOOD_ROWS[:3] + ["00:00:00:10.000,61,0.1,0.5"], 5, "before the previous frame"),  # a cut timecode
    (GOOD_ROWS[:1] + ["00:61:00:00.000,61,0.1,0.5"], 3, "out of range"),
])
def test_bad_rows_name_the_file_and_the_line(tmp_path, rows, line, words):
    path = tmp_path / "take.csv"
    path.write_text(_live_link_csv(rows))
    with pytest.raises(InputError) as err:
        read_weights(path)
    message = str(err.value)
    assert message.startswith(str(path)), message
    assert f"line {line}:" in message and words in message, message


def test_line_numbers_count_blank_lines_and_the_header(tmp_path):
    path = tmp_path / "w.csv"
    path.write_text("time,jawOpen\n\n0.0,0.1\n\n\n0.1,x\n")
    with pytest.raises(InputError, match=r"line 6: column jawOpen: 'x' is not a number"):
        read_weights(path)


@pytest.mark.parametrize(("text", "words"), [
    ("time,jawOpen,jawOpen\n0,1,1\n", "twice"),
    ("time,,jawOpen\n0,1,1\n", "has no name"),
    ("time\n0\n", "no weight columns"),
    ("time,jawOpen\n", "at least one frame"),
])
def test_bad_headers(tmp_path, text, words):
    path = tmp_path / "w.csv"
    path.write_text(text)
    with pytest.raises(InputError, match=words):
        read_weights(path)


def test_a_timecode_passing_midnight_keeps_counting(tmp_path):
    path = tmp_path / "w.csv"
    path.write_text(_live_link_csv(["23:59:59:58.000,61,0,0", "23:59:59:59.000,61,0,0", "00:00:00:00.000,61,0,0"]))
    np.testing.assert_allclose(read_weights(path).times, [0, 1 / 60, 2 / 60])


@pytest.mark.parametrize(("data", "words"), [
    ({"names": ["a", "b"], "frames": [[0.1, 0.2], [0.3]]}, r"frames\[1\]: expected a list of 2 values"),
    ({"names": ["a"], "frames": [[0.1], [True]]}, r"frames\[1\]: true is not a number"),
    ({"names": ["a"], "frames": [[0.1], [0.2]], "times": [0.5, 0.1]}, r"frames\[1\]: time 0.1 s is before"),
    ({"frames": [{"time": 0, "weights": {"a": 0.1}}, {"time": 1, "weights": {"a": "x"}}]}, r"frames\[1\]\.a"),
    ({"frames": [{"time": 0, "a": 1}, {"time": float("nan"), "a": 1}]}, r"frames\[1\]\.time"),
    ([{"a": 1e400}], "not a finite"),
    ({"frames": [{"a": 1}, 3]}, r"frames\[1\] is not an object"),
])
def test_bad_json_names_the_file_and_the_frame(tmp_path, data, words):
    path = tmp_path / "w.json"
    path.write_text(json.dumps(data).replace("Infinity", "1e400"))
    with pytest.raises(InputError, match=words) as err:
        read_weights(path)
    assert str(err.value).startswith(str(path))


def test_deeply_nested_json_is_an_input_error(tmp_path):
    path = tmp_path / "w.json"
    path.write_text("[" * 100_000)
    with pytest.raises(InputError, match="nested too deeply|not valid JSON"):
        read_weights(path)


# --------------------------------------------------------------------------------------
# Fuzzing
# --------------------------------------------------------------------------------------

_CSV_SEEDS = [
    _live_link_csv(GOOD_ROWS),
    "frame,time,jawOpen,eyeBlink_L\n0,0.000000,0.10000,0.20000\n1,0.033333,0.30000,0.40000\n",
    "jawOpen,mouthSmile\n0.1,0.2\n0.3,0.4\n",
]
_JSON_SEEDS = [
    json.dumps({"fps": 30, "frames": [{"time": 0.0, "weights": {"jawOpen": 0.5}}, {"weights": {"smile": 1}}]}),
    json.dumps({"names": ["a", "b"], "frames": [[0.1, 0.2], [0.3, 0.4]], "times": [0, 0.1]}),
    json.dumps([{"jawOpen": 0.1, "time": 0}, {"jawOpen": 0.2, "time": 0.1}]),
]
_CASES = {"run": 0, "errors": 0}


def _check_loader(path: Path) -> None:
    """One fuzz case: a valid track, or an InputError naming the file; nothing else."""
    _CASES["run"] += 1
    try:
        track = read_weights(path)
    except ScanrigError as exc:
        _CASES["errors"] += 1
        assert isinstance(exc, InputError) and str(exc).startswith(str(path)), str(exc)
        return
    assert len(track.times) == len(track.values) > 0
    assert track.values.shape[1] == len(track.names) > 0
    assert np.isfinite(track.times).all() and np.isfinite(track.values).all()
    assert track.times[0] == 0 and (np.diff(track.times) >= 0).all()


def test_fuzzed_weight_files_end_in_an_input_error_naming_the_file():
    hypothesis = require_module("hypothesis")
    st = hypothesis.strategies
    cells = st.sampled_from(["", "0.5", "nan", "inf", "-1e39", "1e39", "x", "00:00:01:30.5", "99:99:99:99",
                             "00:00:00:00", "\"", "\x00", "1,2", " ", "1e400", "-0", "TRUE", "\ufeff"])

    @st.composite
    def mutated(draw, seeds):
        text = draw(st.sampled_from(seeds))
        for _ in range(draw(st.integers(1, 6))):
            op = draw(st.sampled_from(["cut", "insert", "delete", "cell", "line", "dup"]))
            i = draw(st.integers(0, len(text)))
            if op == "cut":
                text = text[:i]
            elif op == "insert":
                text = text[:i] + draw(st.text(max_size=8)) + text[i:]
            elif op == "delete":
                text = text[:i] + text[i + draw(st.integers(1, 10)):]
            elif op == "cell":
                text = text[:i] + draw(cells) + text[i:]
            elif op == "line":
                lines = text.split("\n")
                lines.insert(draw(st.integers(0, len(lines))), ",".join(draw(st.lists(cells, max_size=6))))
                text = "\n".join(lines)
            else:
                lines = text.split("\n")
                text = "\n".join(lines + lines[1:])
        return text

    json_values = st.recursive(
        st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers(-10**400, 10**400) | st.text(max_size=5),
        lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
            st.sampled_from(["names", "frames", "times", "fps", "time", "t", "frame", "weights", "a", ""]),
            inner, max_size=4), max_leaves=20)

    with tempfile.TemporaryDirectory() as tmp:
        csv_path, json_path, raw_path = Path(tmp) / "w.csv", Path(tmp) / "w.json", Path(tmp) / "w.bin"

        @hypothesis.settings(max_examples=1500, deadline=None, database=None,
                             suppress_health_check=list(hypothesis.HealthCheck))
        @hypothesis.given(st.one_of(mutated(_CSV_SEEDS), mutated(_JSON_SEEDS)))
        def text_files(text):
            for path in (csv_path, json_path):
                path.write_text(text, encoding="utf-8", errors="surrogatepass")
                _check_loader(path)

        @hypothesis.settings(max_examples=500, deadline=None, database=None,
                             suppress_health_check=list(hypothesis.HealthCheck))
        @hypothesis.given(json_values)
        def json_files(value):
            json_path.write_text(json.dumps(value))
            _check_loader(json_path)

        @hypothesis.settings(max_examples=300, deadline=None, database=None,
                             suppress_health_check=list(hypothesis.HealthCheck))
        @hypothesis.given(st.binary(max_size=200))
        def binary_files(data):
            raw_path.write_bytes(data)
            _check_loader(raw_path)

        text_files()
        json_files()
        binary_files()
    print(f"fuzzed weights loaders: {_CASES['run']} cases, {_CASES['errors']} InputErrors, "
          f"{_CASES['run'] - _CASES['errors']} valid tracks")
    assert _CASES["run"] >= 3000 and _CASES["errors"] > 1000
