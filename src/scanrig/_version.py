"""The package version, in one place: ``pyproject.toml`` reads it, and the cache keys on it
(and on :func:`code_digest`)."""

import functools
import hashlib
from pathlib import Path

__version__ = "0.1.3"


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """SHA-256 of scanrig's own Python sources (names and bytes): a changed scanrig never serves
    what the previous one computed, even at the same version (a checkout between releases, a
    benchmark's work folder kept across changes).  About 10 ms, once per process."""
    package = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(package.rglob("*.py")):
        h.update(path.relative_to(package).as_posix().encode())
        h.update(b"\0")
        h.update(path.read_bytes())
    return h.hexdigest()
