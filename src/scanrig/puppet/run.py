"""``scanrig puppet``: drive a rig in real time from video, a webcam, or streamed weights.

From video (method paper, section 6: real-time facial performance capture)
-------------------------------------------------------------------------
Per frame: landmarks (:class:`MeshTracker`: MediaPipe's Face Mesh, 478 points; or
:class:`LandmarkTracker`: dlib's 68), a One-Euro filter on the landmarks
(temporal smoothing without lag on fast motion), then head pose and expression
weights by bounded least squares against the rig's landmark model as the tracker
sees it (:class:`PoseExpressionSolver`, :func:`calibrate_landmarks`):

    x_i = s * (R (L0_i + sum_k w_k dL_k,i))[:2] + t,   0 <= w_k <= 1

with a weak-perspective camera (scale ``s``, rotation ``R``, image translation
``t``), ``L0`` the neutral's landmarks and ``dL_k`` each expression's
(masked) offsets there.  Pose (Gauss-Newton from the previous frame) and
weights (a box-constrained quadratic program, solved exactly by an active set,
with a pull towards the previous frame's weights) alternate a few times per
frame.  Expressions that barely move any landmark cannot be seen in 2D
landmarks and are held at 0 (:attr:`PoseExpressionSolver.observable`).

From weights
------------
A CSV/JSON file of per-frame weights or a live UDP/WebSocket stream
(:mod:`scanrig.puppet.weight_files`, :mod:`scanrig.puppet.livelink`), mapped
to the rig's expressions by name (:mod:`scanrig.puppet.weights`).

Output
------
Weights stream to the viewer over its WebSocket (:mod:`scanrig.viewer`), and
``--record OUT`` writes ``OUT.csv`` and ``OUT.glb`` (the rig, masks baked in,
with a ``weights`` animation).

Modules
-------
The video source's parts have their own modules in this package:
:mod:`~scanrig.puppet.tracking` (landmarks and their smoothing),
:mod:`~scanrig.puppet.solver` (the pose and expression solve,
:class:`VideoPuppeteer`), :mod:`~scanrig.puppet.calibration`,
:mod:`~scanrig.puppet.dense` and :mod:`~scanrig.puppet.render`.  Each source is
an iterator of frames (:mod:`scanrig.puppet.sources`); this module opens one
and runs the loop that stops, paces, streams, records and times the frames of
every source alike (:func:`run_puppet`, :func:`puppet`).
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
import webbrowser
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core import InputError
from ..export import glb_bytes
from ..rig import Rig
from ..viewer import ViewerServer, websocket
from .sources import FrameSource, LiveSource, SourceFrame, VideoSource, WeightFileSource
from .weights import Recorder, load_mapping

__all__ = ["PuppetResult", "puppet", "recording_glb", "run_puppet", "sys_stdin_interactive"]


# -------------------------------------------------------------------------------------------------
# Running it
# -------------------------------------------------------------------------------------------------

@dataclass
class PuppetResult:
    """What a puppeteering run produced.

    Attributes
    ----------
    names : list of str
        The rig's expressions, the columns of :attr:`weights`.
    times : (N,) float64
        Each output frame's time, seconds from the source's first frame.
    weights : (N, K) float32
        Each output frame's weights, in [0, 1].
    frames : int
        N.
    seconds : float
        Wall time from opening the source (including a video's landmark
        calibration) to closing it.
    fps : float
        Video sources: frames per second the loop gets through, one over the
        median time between two frames' weights (decoding, tracking, solving,
        streaming, recording; real-time pacing left out; a camera's own frame
        rate bounds it).  Weight files and live streams, whose frames cost
        next to nothing: frames per second of the source's own work (the name
        mapping).  With a single video frame, likewise.
    detections, frames_without_face : int
        Video sources: frames on which the face detector ran, and frames on
        which no face was found.
    observable : list of str
        Video sources: the expressions the landmarks can see.
    focal_px : float or None
        Video sources with the flow refinement: the camera's focal length found over the
        frames, pixels (:class:`scanrig.puppet.FocalEstimate`).
    outputs : list of Path
        The recording's files (``OUT.glb``, ``OUT.csv``), when recording.
    """

    names: list[str]
    times: np.ndarray
    weights: np.ndarray  # (N, K)
    frames: int
    seconds: float
    fps: float
    detections: int = 0
    frames_without_face: int = 0
    observable: list[str] = field(default_factory=list)
    focal_px: float | None = None
    outputs: list[Path] = field(default_factory=list)


def run_puppet(rig_dir: str | Path, *, video: str | Path | None = None, camera: int | None = None,
               weights: str | Path | None = None, listen: int | None = None, listen_host: str = "127.0.0.1",
               mapping: str | Path | None = None, record: str | Path | None = None, masks: bool = True,
               viewer=None, realtime: bool | None = None, max_frames: int | None = None,
               duration: float | None = None, fps: float | None = None, calibrate: bool = True,
               dense: bool = True, rest_baseline: bool = True, tracker: str = "auto",
               adapt_neutral: bool = True, calibration_progress: Callable[[int, int], None] | None = None,
               on_frame: Callable[[int, float, np.ndarray], None] | None = None,
               stop: Callable[[], bool] | None = None, record_names: str = "scan",
               log: Callable[[str], None] | None = None) -> PuppetResult:
    """Drive a rig from one source and stream/record the weights.

    Opens the source (:mod:`scanrig.puppet.sources`), then one loop for every
    source: stop when asked, turn the frame into weights, send them to the
    viewer, ``on_frame`` and the recording, and pace recorded media in real time.

    Parameters
    ----------
    rig_dir : path-like
        The rig folder.
    video, camera, weights, listen :
        Exactly one source: a video file, a camera index, a weights file, or a
        local port to listen on (UDP and WebSocket).
    listen_host : str
        Address for ``listen`` (loopback by default).
    mapping : path-like, optional
        Name mapping file for weights sources.
    record : path-like, optional
        ``OUT``: write ``OUT.csv`` as the frames come (flushed at least every second,
        :class:`Recorder`) and ``OUT.glb`` at the end, however the run ends: its
        limits, the end of the input, ``stop``, or a KeyboardInterrupt (re-raised after
        the recording is written).  An exception keeps ``OUT.csv`` (no ``OUT.glb``).
    masks : bool
        Solve with (and bake into the recording) the masked expressions.
    viewer : ViewerServer, optional
        Open viewer to stream the weights to.
    realtime : bool, optional
        Pace file sources at their own frame rate (default: when a viewer is given).
    max_frames, duration :
        Stop after this many frames / seconds of the source's time (a live stream:
        from its first message, or from the start of listening while none has come).
    fps : float, optional
        Frame rate of weights files without times.
    calibrate : bool
        Video sources: solve against the rig's landmarks as the detector sees
        them (:func:`scanrig.puppet.calibrate_landmarks`; the calibration is kept
        in ``RIG_DIR/.cache`` for the next start with the same rig and tracker).
    dense : bool
        Video sources: refine every frame by the optical flow between the
        rig's render and the frame (:mod:`scanrig.puppet.dense`); False:
        landmarks only (faster, follows blinks and puckers less).
    rest_baseline : bool
        Video sources: remove each expression's level at rest, the 10th
        percentile of its weight over the last 20 s, from 2 s into the video
        (:class:`RestBaseline`), so that a mismatch between the rig and the
        face (glasses, lids) does not hold an expression on; an expression
        held for most of 20 s fades.
    adapt_neutral : bool
        Video sources: move the landmark model's neutral onto the face at rest, learned from
        the calmest frames (:class:`scanrig.puppet.NeutralAdapter`).  Off for a performance
        that never rests (it would take the mildest expression for the rest).
    tracker : {"auto", "mediapipe", "dlib"}
        Video sources: the landmark tracker (:func:`scanrig.puppet.make_tracker`; ``auto`` is
        MediaPipe's Face Mesh when it imports, else dlib).
    calibration_progress : callable, optional
        ``(done, total)`` after each render of the landmark calibration.
    on_frame : callable, optional
        Called as ``on_frame(index, time, weights)`` per output frame.
    stop : callable, optional
        Polled before each frame (a live source: also every 0.1 s while waiting);
        return True to end the run.  The frames a live source has already received
        (:meth:`FrameSource.pending`) are still processed and recorded.
    record_names : {"scan", "arkit"}
        Columns of ``OUT.csv``: the rig's expressions, or Apple's 52 ARKit shapes
        (:func:`scanrig.puppet.arkit_matrix`).
    log : callable, optional
        Gets the run's messages (the name mapping, rejected messages), one str each.

    Raises
    ------
    InputError
        Not exactly one source; a source that cannot be opened or read; a
        recording without frames.
    """

    if sum(s is not None for s in (video, camera, weights, listen)) != 1:
        raise InputError(None, "give exactly one of --video, --camera, --weights, --listen")
    if record_names not in ("scan", "arkit"):
        raise InputError(None, f"record names {record_names!r}: give 'scan' or 'arkit'")
    rig_dir = Path(rig_dir)
    say = log or (lambda text: None)
    from_video = video is not None or camera is not None
    rig = Rig.load(rig_dir, textures=record is not None or (from_video and (calibrate or dense)))
    names = list(rig.names)
    map_table = load_mapping(mapping) if mapping is not None else None
    realtime = (viewer is not None) if realtime is None else realtime
    wall_start = time.perf_counter()
    started = False  # a frame came in (before: a live source's duration is the time listening)

    def finished(frame: SourceFrame) -> str | None:
        elapsed = frame.time if started or not frame.idle else time.perf_counter() - wall_start
        if (max_frames is not None and frame.index >= max_frames) or (duration is not None and elapsed >= duration):
            return "limit"
        return "stop" if stop is not None and stop() else None

    times, rows = [], []
    weights_seconds = 0.0
    intervals, last_done = [], None  # wall time between two frames' weights, pacing left out
    start = time.perf_counter()
    recorder = None
    interrupted = False
    with _open_source(rig, video=video, camera=camera, weights=weights, listen=listen, listen_host=listen_host,
                      mapping=map_table, fps=fps, masks=masks, calibrate=calibrate, dense=dense,
                      rest_baseline=rest_baseline, tracker=tracker, adapt_neutral=adapt_neutral,
                      calibration_progress=calibration_progress, say=say,
                      calibration_cache=Path(rig_dir) / ".cache") as source:
        if record is not None:
            recorder = Recorder(names, record, arkit=record_names == "arkit")
            if recorder.not_recorded:
                say(f"recording in ARKit names: no ARKit shape for {', '.join(recorder.not_recorded)} "
                    "(in OUT.glb only)")
        try:
            wall_start = time.perf_counter()
            drain = None  # after a stop request: frames already received, still to record
            for frame in source:
                if drain is None:
                    why = finished(frame)
                    if why == "limit":
                        break
                    if why == "stop":
                        drain = source.pending(frame)
                if drain is not None:
                    if frame.idle or drain == 0 or (max_frames is not None and frame.index >= max_frames):
                        break
                    drain -= 1
                if frame.idle:
                    if recorder is not None:
                        recorder.tick()
                    last_done = None  # waiting for a live source is not work
                    continue
                started = True
                weights_start = time.perf_counter()
                rig_weights = source.weights(frame)
                weights_seconds += time.perf_counter() - weights_start
                times.append(frame.time)
                rows.append(rig_weights)
                if recorder is not None:
                    recorder.add(frame.time, rig_weights)
                if viewer is not None:
                    viewer.publish_weights(rig_weights, time=frame.time, frame=frame.index)
                if on_frame is not None:
                    on_frame(frame.index, frame.time, rig_weights)
                done = time.perf_counter()
                if last_done is not None:
                    intervals.append(done - last_done)
                last_done = done
                if realtime and source.recorded:
                    ahead = wall_start + frame.time - time.perf_counter()
                    if ahead > 0:
                        time.sleep(ahead)
                        last_done = time.perf_counter()
        except KeyboardInterrupt:
            interrupted = True  # finish the recording below, then re-raise
        except BaseException:
            if recorder is not None:
                recorder.close()  # OUT.csv keeps every frame received
            raise
        listener = getattr(source, "listener", None)
        if listener is not None:
            for reason, count in sorted(listener.rejected.items()):
                say(f"ignored {count} message(s): {reason}")
            if listener.dropped:
                say(f"dropped {listener.dropped} message(s): they came faster than they were processed")
    result = PuppetResult(
        names=names, times=np.asarray(times, np.float64),
        weights=np.stack(rows) if rows else np.zeros((0, len(names)), np.float32),
        frames=len(times), seconds=time.perf_counter() - start,
        fps=(1.0 / float(np.median(intervals)) if from_video and intervals and np.median(intervals) > 0 else
             len(times) / weights_seconds if weights_seconds > 0 else float("inf")),
        detections=source.detections, frames_without_face=source.frames_without_face,
        observable=source.observable, focal_px=source.focal_px)
    if recorder is not None:
        try:
            glb = recording_glb(rig_dir, rig, masks=masks) if recorder.rows else b""
            result.outputs = list(recorder.finish(glb))
        finally:
            recorder.close()
    if interrupted:
        raise KeyboardInterrupt
    return result


def _open_source(rig: Rig, *, video, camera, weights, listen, listen_host: str, mapping: dict | None,
                 fps: float | None, masks: bool, calibrate: bool, dense: bool, rest_baseline: bool, tracker: str,
                 adapt_neutral: bool,
                 calibration_progress: Callable[[int, int], None] | None,
                 say: Callable[[str], None], calibration_cache: Path | None = None) -> FrameSource:
    """The one source of :func:`run_puppet`'s arguments, opened (a live source says where it
    listens; weights sources tell ``say`` their name mapping)."""

    if video is not None or camera is not None:
        return VideoSource(rig, video=video, camera=camera, masks=masks, calibrate=calibrate, dense=dense,
                           rest_baseline=rest_baseline, tracker=tracker, adapt_neutral=adapt_neutral,
                           progress=calibration_progress, calibration_cache=calibration_cache)
    if weights is not None:
        source = WeightFileSource(weights, list(rig.names), mapping=mapping, fps=fps)
        say(source.name_map.summary())
        return source
    shown = []

    def announce(name_map) -> None:  # the first few name sets of a stream (more: a sender's garbage)
        shown.append(1)
        if len(shown) <= 4:
            say(name_map.summary() if len(shown) < 4 else "mapping: further name sets are not shown")

    source = LiveSource(listen, list(rig.names), host=listen_host, mapping=mapping, on_mapping=announce)
    print(f"scanrig puppet: listening on {listen_host} UDP {source.listener.udp_port}, "
          f"WebSocket ws://{listen_host}:{source.listener.ws_port}/", flush=True)
    return source


def recording_glb(rig_dir: Path, rig: Rig, *, masks: bool = True) -> bytes:
    """The GLB a recording animates: the rig with its masks baked into the targets and textures
    (so any glTF player shows what the viewer showed), or ``rig.glb`` itself for an unmasked rig."""

    if rig.masks is None or not masks:
        return (Path(rig_dir) / "rig.glb").read_bytes()
    return glb_bytes(rig, masked=True)  # each texture baked as it is written, not all K at once


# -------------------------------------------------------------------------------------------------
# CLI
# -------------------------------------------------------------------------------------------------

def puppet(rig_dir: Path, *, video: Path | None = None, camera: int | None = None, weights: Path | None = None,
           listen: int | None = None, listen_host: str = "127.0.0.1", mapping: Path | None = None,
           record: Path | None = None, no_masks: bool = False, view: bool = True, open_browser: bool = True,
           port: int = 0, viewer_url: str | None = None, fps: float | None = None,
           dense: bool = True, duration: float | None = None, frames: int | None = None,
           record_names: str = "scan", rest_baseline: bool = True, tracker: str = "auto",
           adapt_neutral: bool = True) -> PuppetResult | None:
    """What ``scanrig puppet`` runs (see :func:`register`): a viewer (own, or ``viewer_url``), then
    :func:`run_puppet`, then a one-line summary.

    Ctrl-C (SIGINT) and SIGTERM (a service stop) end the run like ``duration`` and ``frames``
    do: the loop stops at the next frame (a live source: within 0.1 s), the recording of
    everything received is written (``OUT.csv``, ``OUT.glb``) and the command exits 0.  A
    second signal while that is being written aborts it (``OUT.csv`` keeps the frames on disk).
    Returns None when aborted so.
    """

    server = None
    remote = None
    if viewer_url:
        remote = _RemoteViewer(viewer_url)
    elif view:
        server = ViewerServer(rig_dir, port=port).start()
        print(f"scanrig viewer: {server.url}", flush=True)
        if open_browser:
            webbrowser.open(server.url)
    started = time.perf_counter()

    def calibrating(done: int, total: int) -> None:
        if done == 1:
            print(f"puppet: calibrating the landmark model on {total} renders of the rig", flush=True)
        elif done == total:
            print(f"puppet: calibrated in {time.perf_counter() - started:.1f} s", flush=True)

    res = None
    with _StopOnSignals() as stop:
        try:
            res = run_puppet(rig_dir, video=video, camera=camera, weights=weights, listen=listen,
                             listen_host=listen_host, mapping=mapping, record=record, masks=not no_masks,
                             viewer=server or remote, fps=fps, dense=dense, rest_baseline=rest_baseline,
                             tracker=tracker, adapt_neutral=adapt_neutral, calibration_progress=calibrating,
                             duration=duration, max_frames=frames, record_names=record_names, stop=stop,
                             log=lambda text: print(text, flush=True))
        except KeyboardInterrupt:
            res = None
        finally:
            if remote is not None:
                remote.close()
    if res is not None:
        print(f"puppet: {res.frames} frames, {res.fps:.1f} frames/s processing"
              + (f", face detection on {res.detections} frames" if video is not None or camera is not None else "")
              + (f", camera focal length {res.focal_px:.0f} px" if res.focal_px is not None else "")
              + (f"; stopped by {stop.signal_name}" if stop.signal_name else ""), flush=True)
        for p in res.outputs:
            print(f"recorded: {p}", flush=True)
    if server is not None:
        if res is not None and not stop.signal_name and sys_stdin_interactive():
            print("viewer still open; Ctrl-C to quit", flush=True)
            try:
                while True:
                    time.sleep(3600)
            except KeyboardInterrupt:
                pass
        server.stop()
    return res


class _StopOnSignals:
    """SIGINT and SIGTERM, while inside: the first asks the run to stop (calling the object
    says whether one came), the second raises KeyboardInterrupt.  The previous handlers are
    restored on leaving.  Outside the main thread (where Python cannot take signals) it only
    answers False."""

    def __init__(self):
        self.signal_name: str | None = None
        self._previous: dict = {}

    def __call__(self) -> bool:
        return self.signal_name is not None

    def _handle(self, signum, _frame) -> None:
        if self.signal_name is not None:
            raise KeyboardInterrupt
        self.signal_name = signal.Signals(signum).name
        print(f"puppet: {self.signal_name}: stopping and writing what was received "
              f"(again to abort)", file=sys.stderr, flush=True)

    def __enter__(self) -> _StopOnSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc_info) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def sys_stdin_interactive() -> bool:
    """Whether a person is at the terminal (stdin is a TTY): then the viewer stays open after the run."""
    return sys.stdin is not None and sys.stdin.isatty()


class _RemoteViewer:
    """Publishes weights to an already open ``scanrig view`` over its WebSocket."""

    def __init__(self, url: str):

        url = url.rstrip("/")
        if url.startswith("http://"):
            url = "ws://" + url[len("http://"):]
        if not url.endswith("/ws"):
            url += "/ws"
        self.ws = websocket.connect(url)

    def publish_weights(self, w, *, time=None, frame=None) -> None:

        msg = {"type": "weights", "values": [round(float(v), 5) for v in np.asarray(w).reshape(-1)]}
        if time is not None:
            msg["time"] = float(time)
        if frame is not None:
            msg["frame"] = int(frame)
        self.ws.send_text(json.dumps(msg, separators=(",", ":")))

    def close(self) -> None:
        self.ws.close()
