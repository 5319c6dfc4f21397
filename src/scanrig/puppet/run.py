"""``scanrig puppet``: drive a rig in real time from video, a webcam, or streamed weights.

From video (method paper, section 6: real-time facial performance capture)
-------------------------------------------------------------------------
Per frame: 68 landmarks (:class:`LandmarkTracker`: dlib's HOG face detector
only when tracking is lost, otherwise the 68-point predictor on a box placed
from the previous frame's landmarks), a One-Euro filter on the landmarks
(temporal smoothing without lag on fast motion), then head pose and expression
weights by bounded least squares against the rig's own landmark vertices
(:class:`PoseExpressionSolver`):

    x_i = s * (R (L0_i + sum_k w_k dL_k,i))[:2] + t,   0 <= w_k <= 1

with a weak-perspective camera (scale ``s``, rotation ``R``, image translation
``t``), ``L0`` the neutral's landmark vertices and ``dL_k`` each expression's
(masked) offsets there.  Pose (Gauss-Newton from the previous frame) and
weights (a box-constrained quadratic program, solved exactly by an active set,
with a pull towards the previous frame's weights) alternate a few times per
frame.  Expressions that barely move any landmark cannot be seen in 2D
landmarks and are held at 0 (:attr:`PoseExpressionSolver.observable`).

From weights
------------
A CSV/JSON file of per-frame weights or a live UDP/WebSocket stream
(:mod:`scanrig.weights_io`), mapped to the rig's expressions by name.

Output
------
Weights stream to the viewer over its WebSocket (:mod:`scanrig.viewer`), and
``--record OUT`` writes ``OUT.csv`` and ``OUT.glb`` (the rig, masks baked in,
with a ``weights`` animation).

Modules
-------
The video source's parts have their own modules, whose public names are
re-exported here: :mod:`scanrig.tracking` (landmarks and their smoothing),
:mod:`scanrig.retarget` (the pose and expression solve, landmark calibration,
:class:`VideoPuppeteer`) and :mod:`scanrig.render` (rendering a rig, for the
calibration and the benchmarks).  This module runs a source and streams or
records its weights (:func:`run_puppet`, :func:`puppet`).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..core import InputError
from ..export import glb_bytes
from ..rig import Rig
from ..viewer import ViewerServer, websocket
from .livelink import LiveListener
from .weight_files import read_weights
from .weights import NameMap, Recorder, load_mapping, map_dict
from .solver import VideoPuppeteer

__all__ = ["PuppetResult", "puppet", "recording_glb", "run_puppet", "sys_stdin_interactive"]


# -------------------------------------------------------------------------------------------------
# Running it
# -------------------------------------------------------------------------------------------------

@dataclass
class PuppetResult:
    """What a puppeteering run produced."""

    names: list[str]
    times: np.ndarray
    weights: np.ndarray  # (N, K)
    frames: int
    seconds: float  # wall time of the processing loop
    fps: float  # frames processed per second (processing only, excluding any real-time pacing)
    detections: int = 0
    frames_without_face: int = 0
    observable: list[str] = field(default_factory=list)
    outputs: list[Path] = field(default_factory=list)


def _video_frames(cap, fps: float) -> Iterator[tuple[int, float, np.ndarray]]:

    i = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            return
        yield i, i / fps, cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
        i += 1


def run_puppet(rig_dir: str | Path, *, video: str | Path | None = None, camera: int | None = None,
               weights: str | Path | None = None, listen: int | None = None, listen_host: str = "127.0.0.1",
               mapping: str | Path | None = None, record: str | Path | None = None, masks: bool = True,
               viewer=None, realtime: bool | None = None, max_frames: int | None = None,
               duration: float | None = None, fps: float | None = None, calibrate: bool = True,
               dense: bool = True, calibration_progress: Callable[[int, int], None] | None = None,
               on_frame: Callable[[int, float, np.ndarray], None] | None = None,
               stop: Callable[[], bool] | None = None) -> PuppetResult:
    """Drive a rig from one source and stream/record the weights.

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
        ``OUT``: write ``OUT.csv`` and ``OUT.glb``.
    masks : bool
        Solve with (and bake into the recording) the masked expressions.
    viewer : ViewerServer, optional
        Open viewer to stream the weights to.
    realtime : bool, optional
        Pace file sources at their own frame rate (default: when a viewer is given).
    max_frames, duration :
        Stop after this many frames / seconds (live sources: required to end
        without Ctrl-C unless ``stop`` says so).
    fps : float, optional
        Frame rate of weights files without times.
    calibrate : bool
        Video sources: solve against the rig's landmarks as the detector sees
        them (:func:`scanrig.calibration.calibrate_landmarks`).
    dense : bool
        Video sources: refine every frame by the optical flow between the
        rig's render and the frame (:mod:`scanrig.retarget_dense`); False:
        landmarks only (faster, follows blinks and puckers less).
    calibration_progress : callable, optional
        ``(done, total)`` after each render of the landmark calibration.
    on_frame : callable, optional
        Called as ``on_frame(index, time, weights)`` per output frame.
    stop : callable, optional
        Polled; return True to end the run.
    """

    sources = [s for s in (video, camera, weights, listen) if s is not None]
    if len(sources) != 1:
        raise InputError(None, "give exactly one of --video, --camera, --weights, --listen")
    rig_dir = Path(rig_dir)
    from_video = video is not None or camera is not None
    rig = Rig.load(rig_dir, textures=record is not None or (from_video and (calibrate or dense)))
    names = list(rig.names)
    recorder = Recorder(names) if record is not None else None
    map_table = load_mapping(mapping) if mapping is not None else None
    realtime = (viewer is not None) if realtime is None else realtime
    result = PuppetResult(names=names, times=np.zeros(0), weights=np.zeros((0, len(names))), frames=0,
                          seconds=0.0, fps=0.0)
    times, rows = [], []
    busy = 0.0

    def emit(i: int, t: float, w: np.ndarray) -> None:
        times.append(t)
        rows.append(w)
        if recorder is not None:
            recorder.add(t, w)
        if viewer is not None:
            viewer.publish_weights(w, time=t, frame=i)
        if on_frame is not None:
            on_frame(i, t, w)

    def done(i: int, t: float) -> bool:
        return ((max_frames is not None and i >= max_frames) or (duration is not None and t >= duration)
                or (stop is not None and stop()))

    start = time.perf_counter()
    if video is not None or camera is not None:

        if video is not None:
            if not Path(video).is_file():
                raise InputError(video, "video file not found")
            cap = cv2.VideoCapture(str(video))
        else:
            cap = cv2.VideoCapture(int(camera))
        if not cap.isOpened():
            raise InputError(video if video is not None else None,
                             "cannot be opened as a video" if video is not None else f"camera {camera} cannot be opened")
        vfps = cap.get(cv2.CAP_PROP_FPS) or 30.0
        vfps = vfps if 1.0 <= vfps <= 240.0 else 30.0
        puppeteer = VideoPuppeteer(rig, masks=masks, calibrate=calibrate, dense=dense,
                                   progress=calibration_progress)
        result.observable = [n for n, o in zip(names, puppeteer.solver.observable) if o]
        wall0 = time.perf_counter()
        try:
            for i, t, frame in _video_frames(cap, vfps):
                if done(i, t):
                    break
                t0 = time.perf_counter()
                fr = puppeteer.process(frame, i, t)
                w = fr.weights if fr.weights is not None else puppeteer.last
                busy += time.perf_counter() - t0
                emit(i, t, w)
                if realtime and video is not None:
                    lag = wall0 + t - time.perf_counter()
                    if lag > 0:
                        time.sleep(lag)
        finally:
            cap.release()
        result.detections = puppeteer.tracker.detections
        result.frames_without_face = puppeteer.lost
    elif weights is not None:
        track = read_weights(weights, fps=fps)
        nm = NameMap(track.names, names, map_table)
        if not (nm.matrix != 0).any():
            raise InputError(weights, f"none of its columns ({', '.join(track.names[:8])}...) names an expression "
                             f"of the rig ({', '.join(names)}); give a --mapping file")
        mapped = nm.apply(track.values)
        wall0 = time.perf_counter()
        for i, (t, w) in enumerate(zip(track.times, mapped)):
            if done(i, float(t)):
                break
            emit(i, float(t), w)
            if realtime:
                lag = wall0 + float(t) - time.perf_counter()
                if lag > 0:
                    time.sleep(lag)
        busy = time.perf_counter() - wall0
    else:
        listener = LiveListener(int(listen), host=listen_host)
        print(f"scanrig puppet: listening on {listen_host} UDP {listener.udp_port}, "
              f"WebSocket ws://{listen_host}:{listener.ws_port}/", flush=True)
        cache: dict = {}
        i = 0
        t_first = None
        try:
            while True:
                fr = listener.get(timeout=0.1)
                if fr is None:
                    if done(i, (time.perf_counter() - t_first) if t_first else 0.0):
                        break
                    continue
                t_first = fr.arrival if t_first is None else t_first
                t = fr.arrival - t_first
                if done(i, t):
                    break
                t0 = time.perf_counter()
                if fr.weights is not None:
                    w = map_dict(fr.weights, names, map_table, cache)
                else:
                    v = np.zeros(len(names), np.float32)
                    vals = np.asarray(fr.values[:len(names)], np.float32)
                    v[:len(vals)] = vals
                    w = np.clip(v, 0, 1)
                busy += time.perf_counter() - t0
                emit(i, t, w)
                i += 1
        finally:
            listener.close()
    result.seconds = time.perf_counter() - start
    result.frames = len(times)
    result.times = np.asarray(times, np.float64)
    result.weights = np.stack(rows) if rows else np.zeros((0, len(names)), np.float32)
    result.fps = result.frames / busy if busy > 0 else float("inf")
    if recorder is not None:
        if not recorder.rows:
            raise InputError(None, "nothing to record: no frames came in")
        glb = recording_glb(rig_dir, rig, masks=masks)
        result.outputs = list(recorder.write(record, glb))
    return result


def recording_glb(rig_dir: Path, rig: Rig, *, masks: bool = True) -> bytes:
    """The GLB a recording animates: the rig with its masks baked into the targets and textures
    (so any glTF player shows what the viewer showed), or ``rig.glb`` itself for an unmasked rig."""

    if rig.masks is None or not masks:
        return (Path(rig_dir) / "rig.glb").read_bytes()
    return glb_bytes(rig.baked(masks=True))


# -------------------------------------------------------------------------------------------------
# CLI
# -------------------------------------------------------------------------------------------------

def puppet(rig_dir: Path, *, video: Path | None = None, camera: int | None = None, weights: Path | None = None,
           listen: int | None = None, listen_host: str = "127.0.0.1", mapping: Path | None = None,
           record: Path | None = None, no_masks: bool = False, view: bool = True, open_browser: bool = True,
           port: int = 0, viewer_url: str | None = None, fps: float | None = None,
           dense: bool = True) -> PuppetResult:
    """What ``scanrig puppet`` runs (see :func:`register`): a viewer (own, or ``viewer_url``), then
    :func:`run_puppet`, then a one-line summary."""
    import webbrowser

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

    try:
        res = run_puppet(rig_dir, video=video, camera=camera, weights=weights, listen=listen,
                         listen_host=listen_host, mapping=mapping, record=record, masks=not no_masks,
                         viewer=server or remote, fps=fps, dense=dense, calibration_progress=calibrating)
    except KeyboardInterrupt:
        res = None
    finally:
        if remote is not None:
            remote.close()
    if res is not None:
        print(f"puppet: {res.frames} frames, {res.fps:.1f} frames/s processing"
              + (f", face detection on {res.detections} frames" if video is not None or camera is not None else ""),
              flush=True)
        for p in res.outputs:
            print(f"recorded: {p}", flush=True)
    if server is not None:
        if res is not None and sys_stdin_interactive():
            print("viewer still open; Ctrl-C to quit", flush=True)
            try:
                while True:
                    time.sleep(3600)
            except KeyboardInterrupt:
                pass
        server.stop()
    return res


def sys_stdin_interactive() -> bool:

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
