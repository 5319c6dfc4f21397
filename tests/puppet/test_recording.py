"""A live recording is never lost: ``scanrig puppet RIG --listen PORT --record OUT`` as a real
process, fed real Live Link Face UDP packets, ended by SIGINT, SIGTERM, --duration, --frames,
and killed outright (the CSV on disk keeps what was flushed)."""

from __future__ import annotations

import csv
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from _synthrig import make_grid_rig
from scanrig.export import validate_glb
from scanrig.puppet import live_link_packet, read_weights

# a real command line: the same entry point as the `scanrig` console script
COMMAND = [sys.executable, "-c", "from scanrig.cli import app; app()", "puppet"]


@pytest.fixture(scope="module")
def grid_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("grid")
    make_grid_rig(out, n=41, size=64, mask_size=64)
    return out


class Session:
    """A running ``scanrig puppet --listen 0 --no-view`` and the lines it prints."""

    def __init__(self, rig, out, *extra: str):
        self.proc = subprocess.Popen([*COMMAND, str(rig), "--listen", "0", "--no-view", "--record", str(out),
                                      *extra], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: queue.Queue[str] = queue.Queue()
        self.log: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()
        self.port = int(self.wait_for(r"listening on 127\.0\.0\.1 UDP (\d+)").group(1))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def wait_for(self, pattern: str, timeout: float = 60.0) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                assert self.proc.poll() is None or not self.lines.empty(), "\n".join(self.log)
                continue
            self.log.append(line)
            m = re.search(pattern, line)
            if m:
                return m
        raise AssertionError(f"no line matching {pattern!r}:\n" + "\n".join(self.log))

    def send(self, n: int, *, start: int = 0, rate: float = 1000.0, garbage: bool = True) -> None:
        """``n`` Live Link Face packets, JawOpen = frame / 2000, at ``rate`` per second (plus garbage)."""
        t0 = time.perf_counter()
        for i in range(start, start + n):
            try:
                self.sock.sendto(live_link_packet({"JawOpen": i / 2000, "EyeBlinkLeft": 0.25}, frame=i),
                                 ("127.0.0.1", self.port))
                if garbage and i % 50 == 0:
                    self.sock.sendto(bytes([6, 0, 0]) + bytes(range(i % 200)), ("127.0.0.1", self.port))
            except ConnectionRefusedError:  # the session has ended (--frames): nobody listens any more
                return
            while time.perf_counter() - t0 < (i - start + 1) / rate:
                pass

    def finish(self, timeout: float = 60.0) -> tuple[int, str]:
        try:
            self.proc.wait(timeout=timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            self.sock.close()
        time.sleep(0.1)
        while not self.lines.empty():
            self.log.append(self.lines.get())
        return self.proc.returncode, "\n".join(self.log)


def _csv_rows(path) -> list[list[str]]:
    with open(path, newline="") as f:
        return list(csv.reader(f))


def _wait_for_rows(path, n: int, timeout: float = 20.0) -> None:
    """Until ``path`` holds n frames (the CSV is flushed at least every second)."""
    deadline = time.monotonic() + timeout
    got = 0
    while time.monotonic() < deadline:
        got = len(_csv_rows(path)) - 1 if path.is_file() else 0
        if got >= n:
            return
        time.sleep(0.1)
    raise AssertionError(f"{path} has {got} frames, not {n}, after {timeout} s")


def _check_recording(out, n: int) -> None:
    """OUT.csv holds frames 0..n-1 in order, OUT.glb is valid and animates the same n frames."""
    rows = _csv_rows(out.with_suffix(".csv"))
    header = rows[0]
    assert header[:2] == ["frame", "time"] and "jawOpen" in header
    assert len(rows) == n + 1
    jaw = np.array([float(r[header.index("jawOpen")]) for r in rows[1:]])
    np.testing.assert_allclose(jaw, np.arange(n) / 2000, atol=1e-5)  # every packet, in order
    np.testing.assert_allclose([float(r[header.index("eyeBlink_L")]) for r in rows[1:]], 0.25, atol=1e-5)
    report = validate_glb(out.with_suffix(".glb"))
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]
    from pygltflib import GLTF2

    g = GLTF2().load(str(out.with_suffix(".glb")))
    assert g.accessors[g.animations[0].samplers[0].input].count == n


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_ends_the_session_and_writes_the_recording(grid_dir, tmp_path, sig):
    out = tmp_path / "take"
    session = Session(grid_dir, out)
    session.send(1500)  # 1.5 s at 1,000 packets per second, with garbage packets among them
    _wait_for_rows(out.with_suffix(".csv"), 1500)  # written as they came, before any ending
    session.proc.send_signal(sig)
    code, log = session.finish()
    assert code == 0, log
    assert f"stopped by {sig.name}" in log and "recorded:" in log, log
    assert re.search(r"ignored \d+ message\(s\): Live Link packet", log), log  # the garbage, counted
    _check_recording(out, 1500)


def test_frames_and_duration_end_a_session_by_themselves(grid_dir, tmp_path):
    out = tmp_path / "five"
    session = Session(grid_dir, out, "--frames", "5")
    session.send(50, rate=200)
    code, log = session.finish()
    assert code == 0, log
    _check_recording(out, 5)  # the first five packets

    out = tmp_path / "timed"
    session = Session(grid_dir, out, "--duration", "3")
    session.send(300, rate=300)  # all within the first 1 s of the 3 s
    code, log = session.finish(timeout=30)
    assert code == 0, log
    _check_recording(out, 300)
    assert "stopped by" not in log


def test_a_session_without_any_message_ends_at_its_duration(grid_dir, tmp_path):
    session = Session(grid_dir, tmp_path / "silent", "--duration", "1")
    code, log = session.finish(timeout=30)
    assert code == 2 and "nothing to record" in log, log  # a user error (scanrig.cli.console.fail)
    assert not (tmp_path / "silent.csv").exists() and not (tmp_path / "silent.glb").exists()


def test_a_killed_session_keeps_the_frames_flushed_to_disk(grid_dir, tmp_path):
    out = tmp_path / "crash"
    session = Session(grid_dir, out)
    session.send(400, rate=400)
    _wait_for_rows(out.with_suffix(".csv"), 400)  # on disk within about a second
    session.proc.kill()  # SIGKILL: no chance to clean up
    session.finish()
    assert not out.with_suffix(".glb").exists()
    track = read_weights(out.with_suffix(".csv"))  # what is on disk is a readable weights file
    assert len(track.times) == 400
    np.testing.assert_allclose(track.values[:, track.names.index("jawOpen")], np.arange(400) / 2000, atol=1e-5)


def test_a_stop_request_still_records_the_messages_already_received(grid_dir, tmp_path):
    """The frames queued behind the one that saw the stop request were received: they are recorded."""
    from scanrig.puppet import run_puppet

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stop, first = threading.Event(), threading.Event()

    def on_frame(index, t, weights):
        if index == 0:  # five more arrive and wait in the queue, then the stop request
            first.set()
            for i in range(1, 6):
                sender.sendto(live_link_packet({"JawOpen": i / 10}), ("127.0.0.1", port))
            time.sleep(0.5)
            stop.set()

    result = {}
    th = threading.Thread(target=lambda: result.update(res=run_puppet(
        grid_dir, listen=port, record=tmp_path / "q", stop=stop.is_set, on_frame=on_frame, duration=30)))
    th.start()
    deadline = time.monotonic() + 20
    while th.is_alive() and time.monotonic() < deadline:
        sender.sendto(live_link_packet({"JawOpen": 0.0}), ("127.0.0.1", port))  # until one is taken
        if first.wait(1.0):
            break
    th.join(timeout=30)
    sender.close()
    res = result["res"]
    jaw = np.round(res.weights[:, res.names.index("jawOpen")], 5)
    assert 0.1 in jaw, jaw
    start = int(np.flatnonzero(jaw == 0.1)[0])
    np.testing.assert_allclose(jaw[start:], np.arange(1, 6) / 10, atol=1e-6)  # all five, and nothing after
    assert len(_csv_rows(tmp_path / "q.csv")) == res.frames + 1
