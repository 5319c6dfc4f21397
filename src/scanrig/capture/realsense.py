"""Intel RealSense through pyrealsense2: live cameras and recordings (``.bag``, ``.db3``).

pyrealsense2 is imported only when used: it is not a dependency of scanrig
(``pip install pyrealsense2`` where a camera or recording is to be used).
Without it, or without a camera, the errors say so and how to go on.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..core import InputError, ScanrigError
from .source import ArrayFrames, Intrinsics


def import_realsense(path: str | Path | None = None):
    """``pyrealsense2``, or a clear error saying how to get it."""
    try:
        import pyrealsense2 as rs  # optional: pyrealsense2 (extra "realsense")
    except ImportError:
        what = "reading a RealSense .bag recording" if path is not None else "live capture"
        msg = (f"{what} needs Intel's pyrealsense2 package, which is not installed (pip install pyrealsense2; "
               "wheels exist for x86-64 Linux, Windows and macOS); or record frames and run "
               "scanrig capture FRAMES -o SCAN.obj")
        if path is not None:
            raise InputError(path, msg) from None
        raise ScanrigError(msg) from None
    return rs


class RealSenseCamera:
    """An Intel RealSense camera streaming 640x480 colour and depth (aligned to colour) at 30 fps."""

    def __init__(self, *, width: int = 640, height: int = 480, fps: int = 30):
        rs = import_realsense()
        if len(rs.context().query_devices()) == 0:
            raise ScanrigError("no RealSense camera found: connect one (USB 3 port), or capture from recorded "
                               "frames with scanrig capture FRAMES -o SCAN.obj")
        self.rs = rs
        self.pipe = rs.pipeline()
        cfg = rs.config()
        cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        try:
            profile = self.pipe.start(cfg)
        except RuntimeError as exc:
            raise ScanrigError(f"the RealSense camera could not start {width}x{height} at {fps} fps ({exc})") from exc
        scale = profile.get_device().first_depth_sensor().get_depth_scale()
        k = profile.get_stream(rs.stream.color).as_video_stream_profile().intrinsics
        self.intrinsics = Intrinsics(k.width, k.height, k.fx, k.fy, k.ppx, k.ppy, float(scale))
        self.align = rs.align(rs.stream.color)

    def frames(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        while True:
            fs = self.align.process(self.pipe.wait_for_frames(5000))
            c, d = fs.get_color_frame(), fs.get_depth_frame()
            if c and d:
                yield np.asanyarray(c.get_data()).copy(), np.asanyarray(d.get_data()).astype(np.uint16, copy=True)

    def close(self) -> None:
        self.pipe.stop()


def read_bag(path: Path, *, max_frames: int | None = None) -> ArrayFrames:
    """Read a RealSense recording (``.bag``, ``.db3``) into memory, depth aligned to colour when it is
    not registered already.

    Raises
    ------
    InputError
        pyrealsense2 missing, not a recording, no frame with both streams, empty depth.
    """
    rs = import_realsense(path)
    pipe = rs.pipeline()
    cfg = rs.config()
    try:
        rs.config.enable_device_from_file(cfg, str(path), repeat_playback=False)
        cfg.enable_all_streams()
        profile = pipe.start(cfg)
    except RuntimeError as exc:
        raise InputError(path, f"cannot be read as a RealSense recording with colour and depth ({exc})") from exc
    try:
        dev = profile.get_device()
        dev.as_playback().set_real_time(False)
        scale = dev.first_depth_sensor().get_depth_scale()
        dprof = profile.get_stream(rs.stream.depth).as_video_stream_profile()
        cprof = profile.get_stream(rs.stream.color).as_video_stream_profile()
        # depth already registered to colour (same intrinsics, identity extrinsics): no alignment needed
        di, ci = dprof.get_intrinsics(), cprof.get_intrinsics()
        same = all(getattr(di, a) == getattr(ci, a) for a in ("width", "height", "fx", "fy", "ppx", "ppy"))
        try:
            ext = dprof.get_extrinsics_to(cprof)
            identity = np.allclose(np.reshape(ext.rotation, (3, 3)), np.eye(3)) and np.allclose(ext.translation, 0)
        except RuntimeError:
            identity = False
        align = None if same and identity else rs.align(rs.stream.color)
        colors, depths, numbers = [], [], []
        intr = None
        while max_frames is None or len(colors) < max_frames:
            try:
                fs = pipe.wait_for_frames(2000)
            except RuntimeError:
                break  # end of the recording
            if align is not None:
                fs = align.process(fs)
            c, d = fs.get_color_frame(), fs.get_depth_frame()
            if not c or not d:
                continue
            if intr is None:
                k = c.profile.as_video_stream_profile().intrinsics
                intr = Intrinsics(k.width, k.height, k.fx, k.fy, k.ppx, k.ppy, float(scale))
            img = np.asanyarray(c.get_data())
            fmt = c.profile.format()
            if fmt == rs.format.bgr8:
                img = img[..., ::-1]
            elif fmt == rs.format.rgba8:
                img = img[..., :3]
            elif fmt == rs.format.bgra8:
                img = img[..., 2::-1]
            elif fmt != rs.format.rgb8:
                raise InputError(path, f"colour stream format {fmt} is not supported (record rgb8 or bgr8)")
            colors.append(np.ascontiguousarray(img))
            depths.append(np.asanyarray(d.get_data()).astype(np.uint16, copy=True))
            numbers.append(int(c.get_frame_number()))
    finally:
        pipe.stop()
    if intr is None:
        raise InputError(path, "holds no frame pair with both colour and depth")
    if not any(d.any() for d in depths[:: max(1, len(depths) // 10)]):
        why = " after aligning them to colour (are the depth-to-colour extrinsics recorded?)" if align else ""
        raise InputError(path, f"its depth frames are empty{why}")
    # frames are named by the camera's frame counter, as the recording has it (a frame the recorder
    # dropped leaves a gap instead of renaming every later one); by their order where it repeats
    names = [f"{n:06d}" for n in numbers] if len(set(numbers)) == len(numbers) else None
    return ArrayFrames(path, intr, colors, depths, names=names, layout="realsense-bag")
