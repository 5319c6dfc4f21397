"""Frame sources: what a recording gives the capture stage, whatever its storage.

:class:`FrameSource` is random access to a recording's colour and depth
frames with their :class:`Intrinsics`; :class:`ArrayFrames` holds frames in
memory (RealSense recordings, live capture, tests).  File layouts (frames
folders, TUM RGB-D) are in :mod:`.frames`, RealSense in :mod:`.realsense`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from ..core import InputError


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the colour camera (depth is registered to it)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float  # metres per depth unit

    def to_dict(self) -> dict:
        return asdict(self)

    def project(self, p: np.ndarray) -> np.ndarray:
        """Camera points (N, 3) to pixel coordinates (N, 2)."""
        p = np.asarray(p, dtype=np.float64)
        z = p[:, 2]
        return np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], 1)


class FrameSource:
    """Random access to a recording's frames (subclasses give the storage).

    Attributes
    ----------
    path : Path
        The recording (folder or file), for messages.
    layout : str
    intrinsics : Intrinsics
    names : list of str
        One label per frame (the colour file name), capture order.
    notes : list of str
        Facts about how the recording was read (defaults assumed...).
    """

    path: Path
    layout: str
    intrinsics: Intrinsics
    names: list[str]
    notes: list[str]

    def __len__(self) -> int:
        return len(self.names)

    def depth_path(self, i: int) -> Path:
        return self.path

    def color_path(self, i: int) -> Path:
        return self.path

    def depth(self, i: int) -> np.ndarray:
        """(H, W) uint16 raw depth of frame ``i`` (metres = value * depth_scale)."""
        raise NotImplementedError

    def color(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB colour of frame ``i``."""
        raise NotImplementedError

    def check_depth(self, img: np.ndarray | None, i: int) -> np.ndarray:
        p = self.depth_path(i)
        if img is None:
            raise InputError(p, "depth image cannot be decoded (corrupt file)")
        if img.ndim != 2 or img.dtype != np.uint16:
            raise InputError(p, f"depth must be a 16-bit single-channel image, got {img.dtype} with shape "
                             f"{img.shape}")
        k = self.intrinsics
        if img.shape != (k.height, k.width):
            raise InputError(p, f"depth is {img.shape[1]}x{img.shape[0]}, the intrinsics say {k.width}x{k.height}")
        return img

    def check_color(self, img: np.ndarray | None, i: int) -> np.ndarray:
        p = self.color_path(i)
        if img is None:
            raise InputError(p, "colour image cannot be decoded (corrupt file)")
        if img.dtype != np.uint8:
            raise InputError(p, f"colour must be 8-bit, got {img.dtype}")
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
        elif img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
        else:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        k = self.intrinsics
        if img.shape[:2] != (k.height, k.width):
            raise InputError(p, f"colour is {img.shape[1]}x{img.shape[0]}, the intrinsics say {k.width}x{k.height}")
        return img


class ArrayFrames(FrameSource):
    """Frames held in memory (RealSense bags, live capture, tests)."""

    def __init__(self, path: str | Path, intrinsics: Intrinsics, colors: list[np.ndarray], depths: list[np.ndarray],
                 *, names: list[str] | None = None, layout: str = "memory", notes: list[str] | None = None):
        self.path = Path(path)
        self.layout = layout
        self.intrinsics = intrinsics
        self._colors = colors
        self._depths = depths
        self.names = names or [f"{i:06d}" for i in range(len(colors))]
        self.notes = notes or []

    def depth(self, i: int) -> np.ndarray:
        return self.check_depth(self._depths[i], i)

    def color(self, i: int) -> np.ndarray:
        img = self._colors[i]
        if img is None or img.dtype != np.uint8 or img.ndim != 3:
            raise InputError(self.path, f"frame {self.names[i]}: colour must be (H, W, 3) uint8 RGB")
        return img
