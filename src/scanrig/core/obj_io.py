"""Reading Wavefront OBJ files: the user's artist mesh and other OBJ inputs.

:func:`read_obj` keeps the file's vertex order and its texture coordinates
per face corner, which :func:`scanrig.artist.load_artist_mesh` needs to give
the user's mesh back in the user's own topology and UV layout; ``rig.py`` and
the benchmark scorer (``bench/score.py``) read OBJs with it too.  Errors are
:class:`~scanrig.errors.InputError` naming the file and line.
:mod:`scanrig.extract` re-exports :func:`read_obj`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["read_obj"]

def read_obj(path: str | Path):
    """Read a Wavefront OBJ's geometry and texture coordinates, keeping vertex order.

    Polygons are fan-triangulated; ``v/vt/vn``, ``v//vn``, ``v/vt`` and
    negative (relative) indices are understood; everything else is ignored.

    Returns
    -------
    vertices : (N, 3) float64
    faces : (F, 3) int64
        Indices into ``vertices``.
    texcoords : (T, 2) float64 or None
    face_tex : (F, 3) int64 or None
        Indices into ``texcoords`` per corner (``None`` if no face has any).

    Raises
    ------
    InputError
        Missing or unreadable file, malformed lines, indices out of range,
        some faces with texture coordinates and some without.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "artist mesh file not found")
    try:
        text = path.read_text(errors="replace")
    except OSError as exc:
        raise InputError(path, f"cannot be read ({exc})") from exc
    verts: list[list[float]] = []
    tex: list[list[float]] = []
    faces: list[tuple[int, int, int]] = []
    ftex: list[tuple[int, int, int]] = []
    n_with_tex = n_without_tex = 0
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        tag = parts[0]
        try:
            if tag == "v":
                verts.append([float(parts[1]), float(parts[2]), float(parts[3])])
            elif tag == "vt":
                tex.append([float(parts[1]), float(parts[2]) if len(parts) > 2 else 0.0])
            elif tag == "f":
                corners = parts[1:]
                if len(corners) < 3:
                    raise ValueError("a face needs at least 3 corners")
                vi, ti = [], []
                for corner in corners:
                    fields = corner.split("/")
                    v = int(fields[0])
                    vi.append(v - 1 if v > 0 else len(verts) + v)
                    if len(fields) > 1 and fields[1]:
                        t = int(fields[1])
                        ti.append(t - 1 if t > 0 else len(tex) + t)
                if ti and len(ti) != len(vi):
                    raise ValueError("some corners of the face have texture coordinates and some not")
                if ti:
                    n_with_tex += 1
                else:
                    n_without_tex += 1
                for k in range(1, len(vi) - 1):
                    faces.append((vi[0], vi[k], vi[k + 1]))
                    if ti:
                        ftex.append((ti[0], ti[k], ti[k + 1]))
        except (ValueError, IndexError) as exc:
            raise InputError(path, f"line {lineno}: cannot parse {raw.strip()[:60]!r} ({exc})") from exc
    if not verts:
        raise InputError(path, "has no vertices ('v' lines): not a mesh")
    if not faces:
        raise InputError(path, "has no faces ('f' lines): an artist mesh must be a triangle/polygon mesh")
    if n_with_tex and n_without_tex:
        raise InputError(path, f"{n_without_tex} faces have no texture coordinates while {n_with_tex} have: "
                         "give every face UVs, or none")
    vertices = np.asarray(verts, dtype=np.float64)
    face_arr = np.asarray(faces, dtype=np.int64)
    if face_arr.min() < 0 or face_arr.max() >= len(vertices):
        raise InputError(path, "a face refers to a vertex that does not exist")
    if not np.isfinite(vertices).all():
        raise InputError(path, "vertices with NaN or infinite coordinates")
    texcoords = face_tex = None
    if n_with_tex:
        texcoords = np.asarray(tex, dtype=np.float64).reshape(-1, 2)
        face_tex = np.asarray(ftex, dtype=np.int64)
        if len(texcoords) == 0 or face_tex.min() < 0 or face_tex.max() >= len(texcoords):
            raise InputError(path, "a face refers to a texture coordinate ('vt') that does not exist")
        if not np.isfinite(texcoords).all():
            raise InputError(path, "texture coordinates with NaN or infinite values")
    return vertices, face_arr, texcoords, face_tex
