"""Content-addressed cache of per-scan results, so a re-run only redoes what changed.

A result is stored under a key that hashes everything it depends on: the bytes
of every input file involved (scan, material, texture, landmark and edits JSON),
the build parameters, the scanrig version and its code.  Editing one scan changes only
the keys of the results that read it; editing the neutral changes them all.

Entries are ``.npz`` files in ``RIG_DIR/.cache/``, written atomically; an
unreadable entry is treated as a miss and recomputed.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import numpy as np

from .._version import __version__, code_digest
from ..core import atomic_path
from ..scans import mtl_texture_names, obj_material_libraries


def scan_inputs(scan_path: Path) -> list[Path]:
    """Every file a scan's result depends on: the scan, its MTL and textures,
    and the optional ``.landmarks.json`` / ``.edits.json`` beside it."""
    files = [scan_path]
    if scan_path.suffix.lower() == ".obj":
        for mtl_name in obj_material_libraries(scan_path.read_text(errors="replace")):
            mtl = scan_path.parent / mtl_name
            if mtl.is_file():
                files.append(mtl)
                for tex in mtl_texture_names(mtl.read_text(errors="replace")):
                    if (mtl.parent / tex).is_file():
                        files.append(mtl.parent / tex)
    for suffix in (".landmarks.json", ".edits.json"):
        extra = scan_path.with_name(scan_path.stem + suffix)
        if extra.is_file():
            files.append(extra)
    return files


def digest_files(paths: list[Path]) -> str:
    """SHA-256 over the names and bytes of ``paths`` (order-sensitive)."""
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode())
        h.update(b"\0")
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        h.update(b"\1")
    return h.hexdigest()


def make_key(*parts) -> str:
    """Key from JSON-able parts (digests, parameters), the scanrig version and :func:`code_digest`."""
    payload = json.dumps([__version__, code_digest(), *parts], sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()[:32]


class Cache:
    """A folder of ``<stage>-<name>-<key>.npz`` entries.

    Parameters
    ----------
    folder : Path
        Usually ``RIG_DIR/.cache``.
    enabled : bool
        When False every lookup misses and nothing is stored.
    """

    def __init__(self, folder: Path, *, enabled: bool = True):
        self.folder = Path(folder)
        self.enabled = enabled

    def path(self, stage: str, name: str, key: str, *, suffix: str = ".npz") -> Path:
        """The entry's file, or with another ``suffix`` a companion file of it (an expression's
        ``.exr`` maps), removed with the entry when a newer key of that stage and name is stored."""
        return self.folder / f"{stage}-{name}-{key}{suffix}"

    def load(self, stage: str, name: str, key: str) -> dict | None:
        """The stored arrays (and JSON metadata under ``"meta"``) or None."""
        if not self.enabled:
            return None
        path = self.path(stage, name, key)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                out = {k: data[k] for k in data.files}
        except Exception:
            return None
        if "meta" in out:
            out["meta"] = json.loads(str(out["meta"]))
        return out

    def store(self, stage: str, name: str, key: str, arrays: dict, meta: dict | None = None) -> None:
        """Store ``arrays`` (name -> ndarray) and JSON-able ``meta``; drop older
        entries of the same stage and name, and their companion files (see :meth:`path`)."""
        if not self.enabled:
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        prefix = f"{stage}-{name}-"
        for old in self.folder.glob(f"{prefix}*"):
            m = re.fullmatch(r"([0-9a-f]{32})\.\w+", old.name[len(prefix):])
            if m and m[1] != key and old.is_file():
                old.unlink(missing_ok=True)
        payload = dict(arrays)
        if meta is not None:
            payload["meta"] = np.array(json.dumps(meta, default=_json_default))
        with atomic_path(self.path(stage, name, key)) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **payload)


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON-able: {type(value).__name__}")
