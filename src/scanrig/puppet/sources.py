"""The frame sources of ``scanrig puppet``: a video file or webcam, a weights file, a live stream.

Each source is an iterator of :class:`SourceFrame` (the frame's index, its time
and the source's raw input for it) and turns a frame's input into the rig's
weights with :meth:`FrameSource.weights`.  The two steps are separate so that
:func:`scanrig.puppet.run_puppet`'s one loop can decide to stop before the
expensive part (the video solve) and can time that part alone.  That loop does
everything the sources share: stopping (``max_frames``, ``duration``, a
``stop`` callable), real-time pacing of recorded media, streaming to the
viewer, recording and timing.

* :class:`VideoSource`: RGB frames of a video file or a camera, solved by a
  :class:`VideoPuppeteer`; times are ``index / frame rate``.
* :class:`WeightFileSource`: the rows of a CSV/JSON weights file
  (:func:`read_weights`), mapped to the rig by name; times are the file's.
* :class:`LiveSource`: messages arriving on a :class:`LiveListener`; times are
  arrival times from the first message.  While nothing arrives it yields
  *idle* frames (``data`` None) every ``poll_seconds``, so the loop can check
  its stop conditions while waiting.

Every source is a context manager; leaving it closes the video or the listener.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..core import InputError
from ..rig import Rig
from .livelink import LiveFrame, LiveListener
from .solver import VideoPuppeteer
from .weight_files import read_weights
from .weights import NameMap, map_dict

__all__ = ["FrameSource", "LiveSource", "SourceFrame", "VideoSource", "WeightFileSource"]


@dataclass(frozen=True)
class SourceFrame:
    """One frame of a source, before it is turned into weights.

    Attributes
    ----------
    index : int
        Frame number, from 0 (for a live source: the number of frames received before it).
    time : float
        Seconds from the source's first frame (its own clock: video frame times, the
        file's times, or arrival times of a live stream).
    data : object or None
        The source's input for the frame: an (H, W, 3) uint8 RGB image (video), the
        frame's (K,) float32 rig weights (weights file), a :class:`LiveFrame` (live
        stream); None for an idle frame of a live source (nothing arrived yet).
    """

    index: int
    time: float
    data: Any

    @property
    def idle(self) -> bool:
        """No input: a live source's "still waiting", which only gives the loop a chance to stop."""
        return self.data is None


class FrameSource:
    """What :func:`scanrig.puppet.run_puppet` drives a rig from (see the module docstring).

    Subclasses implement :meth:`__iter__` and :meth:`weights`, and :meth:`close`
    when they hold a device or a socket.

    Attributes
    ----------
    recorded : bool
        The frames are recorded media (a file), read as fast as they are asked
        for; the loop paces them at their own times when running in real time.
        False for a camera or a live stream, which arrive in real time anyway.
    """

    recorded: bool = False

    def __iter__(self) -> Iterator[SourceFrame]:
        raise NotImplementedError

    def weights(self, frame: SourceFrame) -> np.ndarray:
        """The rig's weights (K,) float32 in [0, 1], in rig order, for a non-idle ``frame``."""
        raise NotImplementedError

    @property
    def observable(self) -> list[str]:
        """Rig expressions this source can drive (video: those that move landmarks; others: none listed)."""
        return []

    @property
    def detections(self) -> int:
        """Frames on which a face detector ran (video sources)."""
        return 0

    @property
    def frames_without_face(self) -> int:
        """Frames on which no face was found and the previous weights were repeated (video sources)."""
        return 0

    @property
    def focal_px(self) -> float | None:
        """Video sources with the flow refinement: the camera's focal length found over the frames
        (pixels, :class:`scanrig.puppet.FocalEstimate`); None otherwise."""
        return None

    def pending(self, frame: SourceFrame) -> int:
        """How many frames, from ``frame`` (just yielded) on, have already been received: what a
        stop request still records.  0 for media read on demand (a file, a camera: ``frame`` is
        not recorded); a live stream: ``frame`` unless idle, and the messages queued behind it."""
        return 0

    def close(self) -> None:
        """Release the device, file or socket the source holds."""

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


class VideoSource(FrameSource):
    """Frames of a video file or a camera, solved for the rig's weights by a :class:`VideoPuppeteer`.

    Parameters
    ----------
    rig : Rig
        The rig to drive (loaded with textures if ``calibrate`` or ``dense``).
    video, camera :
        Exactly one: a video file, or a camera index.
    masks, calibrate, dense, rest_baseline, tracker, adapt_neutral, progress :
        Passed to :class:`VideoPuppeteer` (``progress`` is its calibration
        progress, ``(done, total)`` after each render).

    Raises
    ------
    InputError
        The video file is missing or unreadable, or the camera cannot be opened.

    Notes
    -----
    Times are ``index / fps`` with the container's frame rate, or 30 frames/s
    when it gives none or an implausible one (outside 1..240).
    """

    def __init__(self, rig: Rig, *, video: str | Path | None = None, camera: int | None = None,
                 masks: bool = True, calibrate: bool = True, dense: bool = True, rest_baseline: bool = True,
                 tracker: str = "auto", adapt_neutral: bool = True,
                 progress: Callable[[int, int], None] | None = None, calibration_cache: str | Path | None = None):

        if (video is None) == (camera is None):
            raise ValueError("give exactly one of video and camera")
        self.recorded = video is not None
        if video is not None:
            if not Path(video).is_file():
                raise InputError(video, "video file not found")
            self.capture = cv2.VideoCapture(str(video))
        else:
            self.capture = cv2.VideoCapture(int(camera))
        if not self.capture.isOpened():
            raise InputError(video, "cannot be opened as a video" if video is not None
                             else f"camera {camera} cannot be opened")
        fps = self.capture.get(cv2.CAP_PROP_FPS) or 30.0
        self.fps = fps if 1.0 <= fps <= 240.0 else 30.0
        try:
            self.puppeteer = VideoPuppeteer(rig, masks=masks, calibrate=calibrate, dense=dense,
                                            rest_baseline=rest_baseline, tracker=tracker,
                                            adapt_neutral=adapt_neutral, progress=progress,
                                            calibration_cache=calibration_cache)
        except BaseException:
            self.capture.release()
            raise
        self.rig_names = list(rig.names)
        self._tracked: dict[int, tuple] = {}  # frame index -> its track(), run ahead
        self._pool: ThreadPoolExecutor | None = None

    def __iter__(self) -> Iterator[SourceFrame]:
        """Decoded frames.  With a tracker that needs nothing from the solve
        (:attr:`VideoPuppeteer.tracks_ahead`), the next frame is decoded and tracked on a worker
        thread while the caller solves this one: decoding, MediaPipe and the solve's OpenCV
        and numpy work release the GIL, so on two cores a frame costs the longer of the two
        instead of their sum."""
        if not self.puppeteer.tracks_ahead:
            index = 0
            while True:
                frame = self._read(index)
                if frame is None:
                    return
                yield frame
                index += 1
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="scanrig-track") as pool:
            self._pool = pool  # close() waits for it before releasing the capture it reads
            ahead = pool.submit(self._read_and_track, 0)
            while True:
                item = ahead.result()
                if item is None:
                    return
                frame, tracked = item
                ahead = pool.submit(self._read_and_track, frame.index + 1)
                self._tracked[frame.index] = tracked
                yield frame

    def _read(self, index: int) -> SourceFrame | None:
        ok, bgr = self.capture.read()
        if not ok:
            return None
        return SourceFrame(index, index / self.fps, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))

    def _read_and_track(self, index: int):
        frame = self._read(index)
        return None if frame is None else (frame, self.puppeteer.track(frame.data))

    def weights(self, frame: SourceFrame) -> np.ndarray:
        """Landmarks, pose and expression solve of the frame; without a face, the previous weights."""
        tracked = self._tracked.pop(frame.index, None)  # run ahead on the worker, or None
        result = self.puppeteer.process(frame.data, frame.index, frame.time, tracked=tracked)
        return result.weights if result.weights is not None else self.puppeteer.last

    @property
    def observable(self) -> list[str]:
        return [n for n, seen in zip(self.rig_names, self.puppeteer.solver.observable) if seen]

    @property
    def detections(self) -> int:
        return self.puppeteer.tracker.detections

    @property
    def frames_without_face(self) -> int:
        return self.puppeteer.lost

    @property
    def focal_px(self) -> float | None:
        focal = self.puppeteer.solver.focal
        return None if focal is None else focal.px

    def close(self) -> None:
        if self._pool is not None:  # a frame still being read and tracked ahead (the loop ended early)
            self._pool.shutdown(wait=True)
        self.capture.release()
        self.puppeteer.close()


class WeightFileSource(FrameSource):
    """The frames of a CSV/JSON weights file (:func:`read_weights`), mapped to the rig by name.

    Parameters
    ----------
    path : path-like
        The weights file.
    rig_names : list of str
        The rig's expressions, in rig order.
    mapping : dict, optional
        A name mapping as :func:`load_mapping` reads it (see :class:`NameMap`).
    fps : float, optional
        Frame rate of a file without times.

    Raises
    ------
    InputError
        The file is unreadable, or none of its columns maps to an expression of the rig.

    Notes
    -----
    The whole track is mapped once, up front: :attr:`rig_weights` (N, K), by
    :attr:`name_map` (its :meth:`NameMap.summary` says which column drives what).
    """

    recorded = True

    def __init__(self, path: str | Path, rig_names: list[str], *, mapping: dict | None = None,
                 fps: float | None = None):

        self.track = read_weights(path, fps=fps)
        self.name_map = name_map = NameMap(self.track.names, rig_names, mapping)
        if not (name_map.matrix != 0).any():
            raise InputError(path, f"none of its columns ({', '.join(self.track.names[:8])}...) names an "
                             f"expression of the rig ({', '.join(rig_names)}); give a --mapping file")
        self.rig_weights = name_map.apply(self.track.values)

    def __iter__(self) -> Iterator[SourceFrame]:

        for index, (t, row) in enumerate(zip(self.track.times, self.rig_weights)):
            yield SourceFrame(index, float(t), row)

    def weights(self, frame: SourceFrame) -> np.ndarray:
        return frame.data


class LiveSource(FrameSource):
    """Weights streamed to a local port (UDP and WebSocket, :class:`LiveListener`), mapped by name.

    Endless: the loop ends it (``max_frames``, ``duration``, ``stop``, or Ctrl-C).

    Parameters
    ----------
    port : int
        Port to listen on (0: any free port, see ``listener.udp_port`` and ``listener.ws_port``).
    rig_names : list of str
        The rig's expressions, in rig order.
    host : str
        Address to bind (loopback by default).
    mapping : dict, optional
        A name mapping as :func:`load_mapping` reads it, for messages with names.
    poll_seconds : float
        Longest wait for a message before an idle frame.
    on_mapping : callable, optional
        Called with each new :class:`NameMap`, when messages with a new set of names
        first arrive (a Live Link Face stream: once, on its first packet).

    Notes
    -----
    An idle frame's time is the time since the first message (0 before any),
    so ``duration`` can end a stream that has gone quiet.  Messages with names
    are mapped by :func:`map_dict`; messages of bare values are taken in rig
    order, cut or padded with zeros to the rig's expressions.
    """

    def __init__(self, port: int, rig_names: list[str], *, host: str = "127.0.0.1",
                 mapping: dict | None = None, poll_seconds: float = 0.1,
                 on_mapping: Callable[[NameMap], None] | None = None):

        self.listener = LiveListener(int(port), host=host)
        self.rig_names = list(rig_names)
        self.mapping = mapping
        self.poll_seconds = poll_seconds
        self.on_mapping = on_mapping
        self._name_maps: dict = {}

    def __iter__(self) -> Iterator[SourceFrame]:

        index = 0
        first_arrival = None
        while True:
            message = self.listener.get(timeout=self.poll_seconds)
            if message is None:
                waited = time.perf_counter() - first_arrival if first_arrival is not None else 0.0
                yield SourceFrame(index, waited, None)
                continue
            if first_arrival is None:
                first_arrival = message.arrival
            yield SourceFrame(index, message.arrival - first_arrival, message)
            index += 1

    def weights(self, frame: SourceFrame) -> np.ndarray:

        message: LiveFrame = frame.data
        if message.weights is not None:
            if len(self._name_maps) >= 256:  # messages with ever new names: keep memory flat
                self._name_maps.clear()
            known = len(self._name_maps)
            out = map_dict(message.weights, self.rig_names, self.mapping, self._name_maps)
            if len(self._name_maps) > known and self.on_mapping is not None:
                self.on_mapping(self._name_maps[tuple(message.weights)])
            return out
        padded = np.zeros(len(self.rig_names), np.float32)
        given = np.asarray(message.values[:len(self.rig_names)], np.float32)
        padded[:len(given)] = given
        return np.clip(padded, 0, 1)

    def pending(self, frame: SourceFrame) -> int:
        return self.listener.frames.qsize() + (0 if frame.idle else 1)

    def close(self) -> None:
        self.listener.close()
