"""Stage 0, capture: RGB-D frames of a held expression fused into one textured scan.

* :mod:`.source`: :class:`FrameSource`, :class:`Intrinsics`, in-memory frames;
* :mod:`.frames`: frames folders and TUM RGB-D folders, their bad-input checks (:func:`open_frames`);
* :mod:`.realsense`: Intel RealSense recordings and cameras (optional ``pyrealsense2``);
* :mod:`.track`: the landmark reference, frame-to-map ICP, frame rejection;
* :mod:`.fusion`, :mod:`.kernels`: the cylindrical head map and its numba kernels;
* :mod:`.mesh`, :mod:`.texture`: the fused map to a mesh, multi-view texture;
* :mod:`.session`: :func:`capture`, :func:`capture_frames`, :func:`capture_session`;
* :mod:`.live`: guided live capture (:func:`capture_live`, :class:`LiveFusion`).
"""

from .frames import TUM_DEPTH_SCALE, open_frames
from .live import LiveFusion, capture_live
from .session import CaptureOptions, capture, capture_frames, capture_session

__all__ = [
    "CaptureOptions", "LiveFusion", "TUM_DEPTH_SCALE", "capture", "capture_frames", "capture_live",
    "capture_session", "open_frames",
]
