"""The subjects of a batch: one scans folder each, from a folder of folders or a CSV manifest."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

from ..core import InputError
from ..rig import SAFE_NAME_PATTERN


@dataclass(frozen=True)
class Subject:
    """One subject of a batch: its name (its output folder's) and its scans folder."""

    name: str
    scans_dir: Path


def find_subjects(source: str | Path) -> list[Subject]:
    """The subjects in ``source``, sorted by name.

    Parameters
    ----------
    source : path-like
        A folder whose sub-folders are scans folders (named after their subject; hidden
        folders are skipped), or a CSV manifest with a ``path`` column (scans folders, relative
        to the manifest's folder) and an optional ``name`` column (default: the folder's name).

    Raises
    ------
    InputError
        ``source`` missing, no subject in it, a manifest without a ``path`` column, two
        subjects with one name, or a name that is not a plain file name.
    """
    source = Path(source)
    if source.is_file():
        subjects = _from_manifest(source)
    elif source.is_dir():
        subjects = [Subject(p.name, p) for p in sorted(source.iterdir()) if p.is_dir() and not p.name.startswith(".")]
    else:
        raise InputError(source, "subjects folder or manifest not found")
    if not subjects:
        raise InputError(source, "no subjects: expected one scans folder per subject (or a CSV manifest)")
    seen: set[str] = set()
    for s in subjects:
        if not SAFE_NAME_PATTERN.fullmatch(s.name):
            raise InputError(source, f"subject name {s.name!r} is not a plain file name (ASCII letters, digits "
                             "and '_', then also '.' and '-'): rename its folder or give a name column")
        if s.name in seen:
            raise InputError(source, f"two subjects are named {s.name!r}")
        seen.add(s.name)
    return sorted(subjects, key=lambda s: s.name)


def _from_manifest(path: Path) -> list[Subject]:
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if rows and "path" not in rows[0]:
        raise InputError(path, f"manifest needs a 'path' column (has: {', '.join(rows[0])})")
    out = []
    for row in rows:
        folder = (path.parent / row["path"].strip()).resolve()
        out.append(Subject((row.get("name") or "").strip() or folder.name, folder))
    return out
