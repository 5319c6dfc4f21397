"""The machine a benchmark ran on, recorded beside its timings (``bench.json`` ``machine``)."""

from __future__ import annotations

import os
import platform
from pathlib import Path

from .._version import __version__

#: Libraries whose versions explain speed differences between machines (absent ones are left out).
KEY_LIBRARIES = ("numpy", "scipy", "cv2", "trimesh", "numba")


def machine_info() -> dict:
    """Platform, CPU model, usable cores, memory, Python, scanrig and key library versions.

    Returns
    -------
    dict
        ``platform``, ``python``, ``cpu`` (model name, ``"unknown"`` off Linux), ``cores``
        (the cores this process may run on), ``memory_gb`` (total, None off Linux),
        ``scanrig`` and ``versions`` (library -> version string).
    """
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count()
    return {"platform": platform.platform(), "python": platform.python_version(), "cpu": _cpu_model(),
            "cores": cores, "memory_gb": _memory_gb(), "scanrig": __version__, "versions": _library_versions()}


def _cpu_model() -> str:
    """The first ``model name`` of /proc/cpuinfo, ``"unknown"`` without one."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def _memory_gb() -> float | None:
    """Total memory from /proc/meminfo, GiB to one decimal; None without it."""
    mem_gb = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                mem_gb = round(int(line.split()[1]) / 1024 ** 2, 1)
    except OSError:
        pass
    return mem_gb


def _library_versions() -> dict[str, str]:
    """``__version__`` of each of :data:`KEY_LIBRARIES` that imports."""
    versions = {}
    for module in KEY_LIBRARIES:
        try:
            versions[module] = __import__(module).__version__
        except Exception:  # noqa: BLE001 - only informative
            pass
    return versions
