"""Atomic file output and small image helpers.

Outputs are written to a temporary file in the destination folder and renamed
into place, so an interrupted or failed run never leaves a half-written file,
and a reader never sees one.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError


def _process_umask() -> int:
    """The process's umask, read without changing it (``/proc``), else by setting and restoring it."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


#: Read once at import: umask changes while running are not followed (reading it is not thread-safe
#: where /proc is missing).
_UMASK = _process_umask()


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    The temporary file keeps ``path``'s suffix so libraries that pick a format
    from the extension (OpenCV, trimesh, OpenEXR) still work.  On error the
    temporary file is removed and ``path`` is left untouched.  The file gets
    the mode an ordinary ``open(path, "w")`` would give it (0666 less the
    umask; an existing file's own mode when replacing one), not ``mkstemp``'s 0600.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        try:
            mode = path.stat().st_mode & 0o7777
        except FileNotFoundError:
            mode = 0o666 & ~_UMASK
        os.chmod(tmp_path, mode)
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | Path, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    write_bytes(path, text.encode("utf-8"))


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Float image in [0, 1] (any shape) to uint8, rounding and clipping; a uint8 image as it is."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image
    return np.clip(np.rint(np.asarray(image, dtype=np.float32) * 255.0), 0, 255).astype(np.uint8)


def as_unit_float(image: np.ndarray) -> np.ndarray:
    """An image as float32 in [0, 1]: uint8 / 255, uint16 / 65535, a float image as it is (no copy)."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image.astype(np.float32) / np.float32(255.0)
    if image.dtype == np.uint16:
        return image.astype(np.float32) / np.float32(65535.0)
    return image.astype(np.float32, copy=False)


def png_bytes(image: np.ndarray) -> bytes:
    """Encode an image as PNG bytes.

    ``image`` is (H, W), (H, W, 3) or (H, W, 4), uint8 or uint16, or float in
    [0, 1] (converted to uint8).  Channels are RGB(A) order.
    """
    image = np.asarray(image)
    if image.dtype.kind == "f":
        image = to_uint8(image)
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)
    elif image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGBA2BGRA)
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ValueError(f"PNG encoding failed for an image of shape {image.shape}, dtype {image.dtype}")
    return buf.tobytes()


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Write an image atomically as PNG (what :func:`png_bytes` accepts)."""
    write_bytes(path, png_bytes(image))


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as RGB float32 in [0, 1], shape (H, W, 3).

    Raises
    ------
    scanrig.errors.InputError
        If the file is missing or cannot be decoded.
    """
    return as_unit_float(_read_rgb(path))


def read_image_uint8(path: str | Path) -> np.ndarray:
    """Read an image file as RGB uint8, shape (H, W, 3) (16-bit images rounded to 8 bits);
    raises as :func:`read_image`."""
    image = _read_rgb(path)
    if image.dtype == np.uint16:
        return ((image.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
    if image.dtype != np.uint8:
        raise InputError(path, f"is a {image.dtype} image: an 8- or 16-bit one is needed here")
    return image


def _read_rgb(path: str | Path) -> np.ndarray:
    """(H, W, 3) RGB of an image file as decoded (uint8 or uint16); alpha dropped, grey repeated."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "image file not found")
    data = np.fromfile(path, dtype=np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise InputError(path, "not a readable image (corrupt or unsupported format)")
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    elif image.shape[2] == 4:
        image = image[:, :, :3]
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def jsonable(x):
    """``x`` with numpy values, tuples and paths made JSON types (for ``json.dumps``).

    Non-finite floats become None, so the output is strict JSON (``NaN`` is not).
    """
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if np.isfinite(v) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, Path):
        return str(x)
    return x
