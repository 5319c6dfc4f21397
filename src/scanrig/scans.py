"""Stage 1, load: read and validate textured face scans; write textured OBJs.

A scan is a triangle mesh with either a texture (per-vertex UVs and an image) or
per-vertex colours, in its own coordinate frame and unit.  Everything that is
wrong with a scan is reported here, naming the file, before any later stage
runs, so a bad input never leaves half-written outputs behind.

Convention
----------
UVs follow OBJ/glTF-agnostic "OBJ" convention: ``u`` to the right, ``v`` up,
origin at the bottom-left of the texture image.  The pixel sampled for
``(u, v)`` is ``x = u * W - 0.5``, ``y = (1 - v) * H - 0.5`` (pixel centres at
integers, see :mod:`scanrig.core.raster`).
"""

from __future__ import annotations

import re
import types
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .core import InputError, atomic_path, interpolate, lazy_kernels, read_image, sample_texture, write_png

#: File suffixes recognised as scans in a scans folder.
SCAN_SUFFIXES = (".obj", ".ply", ".glb", ".gltf")


@dataclass
class Scan:
    """One textured face scan, in its own frame and unit.

    Attributes
    ----------
    name : str
        Expression name (the file stem).
    path : Path
        File it was read from.
    vertices : (N, 3) float64
        Positions, scan frame, scan unit.
    faces : (F, 3) int64
        Triangles.
    uv : (N, 2) float32 or None
        Texture coordinates (OBJ convention, see module docstring).
    texture : (H, W, 3) float32 or None
        RGB texture in [0, 1] (sRGB-encoded values).
    vertex_colors : (N, 3) float32 or None
        RGB in [0, 1], used when there is no texture.
    """

    name: str
    path: Path
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None

    @property
    def has_texture(self) -> bool:
        return self.uv is not None and self.texture is not None


def find_scans(scans_dir: str | Path) -> dict[str, Path]:
    """Map expression name to scan file for every scan in ``scans_dir``.

    Raises
    ------
    InputError
        If the folder does not exist, holds no scan, or two files share a name.
    """
    scans_dir = Path(scans_dir)
    if not scans_dir.is_dir():
        raise InputError(scans_dir, "scans folder not found")
    found: dict[str, Path] = {}
    for path in sorted(scans_dir.iterdir()):
        if path.suffix.lower() not in SCAN_SUFFIXES or not path.is_file():
            continue
        name = path.stem
        if name in found:
            raise InputError(path, f"two scans are named {name!r} ({found[name].name} and {path.name}); "
                             "keep one file per expression name")
        found[name] = path
    if not found:
        raise InputError(scans_dir, f"no scans found (expected files ending in {', '.join(SCAN_SUFFIXES)})")
    return found


def load_scan(path: str | Path, *, name: str | None = None) -> Scan:
    """Read and validate one scan file (OBJ+MTL+image, PLY, glTF/GLB).

    A truncated or damaged OBJ is reported as such, with the line at fault,
    rather than as whatever trimesh makes of it: its last record is always
    checked, and every ``v``, ``vt`` and ``f`` record when trimesh fails or
    its mesh does not add up (:func:`_check_obj_records`; the good path pays
    nothing for it).  trimesh's own warnings on malformed files are kept
    inside this function: what they mean is checked on the mesh it returns.

    Raises
    ------
    InputError
        Naming the file: unreadable or damaged (a record with too few
        numbers, a file ending mid-record, faces naming vertices that do not
        exist), no geometry, non-finite coordinates, a referenced texture file
        that is missing or unreadable, or neither texture nor vertex colours.
    """
    import trimesh  # heavy: trimesh (and its optional deps) on first use

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "scan file not found")
    obj_text = _read_text(path) if path.suffix.lower() == ".obj" else None
    obj_has_texture = True
    if obj_text is not None:
        _check_obj_records(path, obj_text, last_only=True)
        obj_has_texture = _check_obj_textures(path, obj_text)
        simple = _read_simple_obj(path, obj_text) if obj_has_texture else None
        if simple is not None:
            vertices, faces, uv, texture = simple
            if not np.isfinite(vertices).all():
                bad = int((~np.isfinite(vertices).all(axis=1)).sum())
                raise InputError(path, f"{bad} vertices have NaN or infinite coordinates")
            if not np.isfinite(uv).all():
                raise InputError(path, "texture coordinates contain NaN or infinite values")
            return Scan(name=name or path.stem, path=path, vertices=vertices, faces=faces, uv=uv, texture=texture,
                        vertex_colors=None)

    def damaged(problem: str) -> InputError:
        """The error for a mesh that does not add up: the OBJ line at fault if there is one."""
        if obj_text is not None:
            _check_obj_records(path, obj_text)
            if obj_text and not obj_text.endswith(("\n", "\r")):  # cut off at a record boundary
                lineno = obj_text.count("\n") + 1
                return InputError(path, f"truncated: the file ends in the middle of line {lineno} (no final line "
                                  f"break): copy or export the scan again ({problem.removeprefix('damaged: ')})")
        return InputError(path, problem)
    try:
        with warnings.catch_warnings():
            # numpy and trimesh warn ("All-NaN slice", overflow...) on damaged files; the checks below
            # turn what matters into an InputError, so the warnings themselves never reach the user.
            warnings.simplefilter("ignore")
            loaded = trimesh.load(path, process=False, maintain_order=True)
            if isinstance(loaded, trimesh.Scene):
                meshes = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)] if loaded.geometry else []
                if len(meshes) > 1:
                    meshes = [trimesh.util.concatenate(meshes)]
                loaded = meshes[0] if meshes else None
    except Exception as exc:  # trimesh raises many types on malformed files
        raise damaged(f"cannot be read as a mesh, the file is damaged or not a {path.suffix[1:].upper()} "
                      f"({type(exc).__name__}: {str(exc)[:200]})") from exc
    if loaded is None:
        raise damaged("holds no triangle geometry")
    if not isinstance(loaded, trimesh.Trimesh):
        raise damaged("holds no triangle geometry (a point cloud is not a scan)")
    mesh = loaded

    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1:] != (3,) or len(vertices) < 3 or faces.ndim != 2 or len(faces) == 0:
        raise damaged("holds no triangle geometry")
    if faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= len(vertices):
        raise damaged(f"damaged: has faces referring to vertices that do not exist (it has {len(vertices)} "
                      "vertices)")
    if obj_text is not None:
        n_records = obj_text.count("\nf ") + obj_text.startswith("f ")
        if len(faces) < n_records:  # trimesh skipped faces it could not read
            raise damaged(f"damaged: only {len(faces)} of the {n_records} faces it lists could be read")
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices).all(axis=1)).sum())
        raise InputError(path, f"{bad} vertices have NaN or infinite coordinates")

    uv = texture = colors = None
    visual = mesh.visual
    # trimesh invents a 2x2 placeholder image for an OBJ without map_Kd: not a texture.
    if isinstance(visual, trimesh.visual.texture.TextureVisuals) and obj_has_texture:
        image = getattr(visual.material, "baseColorTexture", None) or getattr(visual.material, "image", None)
        if image is not None:
            uv_raw = None if visual.uv is None else np.asarray(visual.uv, dtype=np.float32)
            if uv_raw is None or uv_raw.shape != (len(vertices), 2):
                got = "none" if uv_raw is None else f"{len(uv_raw)}"
                raise damaged(f"damaged: it has a texture but its texture coordinates do not match its "
                              f"vertices ({got} UVs for {len(vertices)} vertices)")
            if not np.isfinite(uv_raw).all():
                raise InputError(path, "texture coordinates contain NaN or infinite values")
            try:
                texture = np.asarray(image.convert("RGB"), dtype=np.float32) / 255.0
            except Exception as exc:  # PIL decodes embedded images lazily: a damaged one fails here
                raise InputError(path, f"its texture image cannot be decoded ({type(exc).__name__}: {exc})") \
                    from None
            uv = uv_raw
    elif isinstance(visual, trimesh.visual.color.ColorVisuals) and visual.kind == "vertex":
        colors = np.asarray(visual.vertex_colors, dtype=np.float32)
        if colors.shape[:1] != (len(vertices),) or colors.ndim != 2 or colors.shape[1] < 3:
            raise damaged(f"damaged: its vertex colours do not match its vertices ({len(colors)} colours "
                          f"for {len(vertices)} vertices)")
        colors = colors[:, :3] / 255.0
    if texture is None and colors is None:
        raise damaged("has no texture and no vertex colours: scanrig needs the scan's colour "
                      "(an OBJ with an MTL naming a texture image, a PLY with vertex colours, "
                      "or a textured glTF)")
    return Scan(name=name or path.stem, path=path, vertices=vertices, faces=faces,
                uv=uv, texture=texture, vertex_colors=colors)


# One OBJ record each: v x y z [w | r g b], vt u [v [w]], f with 3+ corners v, v/vt, v//vn or v/vt/vn.
_NUM = r"[-+]?(?:\d+\.?\d*(?:[eE][-+]?\d+)?|\.\d+(?:[eE][-+]?\d+)?|(?i:nan|inf(?:inity)?))"
_CORNER = r"-?\d+(?:/-?\d+(?:/-?\d+)?|//-?\d+)?"
_BAD_OBJ_RECORD = re.compile(
    rf"^(?:v(?![ \t]+{_NUM}(?:[ \t]+{_NUM}){{2,6}}[ \t\r]*(?:#.*)?$)"
    rf"|vt(?![ \t]+{_NUM}(?:[ \t]+{_NUM}){{0,2}}[ \t\r]*(?:#.*)?$)"
    rf"|f(?![ \t]+{_CORNER}(?:[ \t]+{_CORNER}){{2,}}[ \t]*(?:#.*)?$))[ \t].*$|^(?:v|vt|f)\r?$",
    flags=re.M)
_NEEDS = {"v": "a vertex needs 3 numbers", "vt": "a texture coordinate needs 1 to 3 numbers",
          "f": "a face needs at least 3 vertex indices"}


#: The OBJ records :func:`_read_simple_obj` reads (with ``v``, ``vt`` and ``f``); any other makes it decline.
_SIMPLE_OBJ_OTHER = ("#", "mtllib ", "usemtl ", "o ", "g ", "s ")


@lazy_kernels
def _obj_kernels() -> types.SimpleNamespace:
    """The OBJ reader's number parser, compiled on first use (cached on disk).

    ``parse_numbers(buf, start, end, out, integers)`` reads the whitespace-separated numbers of
    the bytes ``buf[start:end]`` (``v`` / ``vt`` / ``f`` lines: their keywords are skipped, and
    ``/`` separates a face corner's indices) into ``out`` and returns how many it read, or -1
    where a token is outside what it reads exactly: then the caller reads the block with
    numpy.  Why not ``np.fromstring``: it holds the GIL (with the blocks' copies, most of a 30 MB
    photogrammetry scan's 0.64 s load against 0.27 s with this), while the other expression of
    ``scanrig build --jobs 2`` waits; this runs without it.
    Exact: a decimal of at most 15 significant digits and a power of ten within 1e+-22 is one
    correctly rounded product or quotient of two exactly represented doubles (Clinger's fast
    path, the one strtod takes first), so it equals what numpy and Python's ``float`` read;
    anything else (more digits, larger exponents, ``nan``, ``//``) returns -1.
    """
    import numba  # heavy: numba compiles on first use

    @numba.njit(cache=True, nogil=True)
    def parse_numbers(buf, start, end, out, integers):
        powers = np.empty(23)  # 1e0 .. 1e22, each exact in float64 (and so each product by 10)
        powers[0] = 1.0
        for k in range(1, 23):
            powers[k] = powers[k - 1] * 10.0
        n, i, line_start = 0, start, True
        while i < end:
            c = buf[i]
            if c == 32 or c == 9 or c == 10 or c == 13:  # space, tab, newline, carriage return
                line_start = line_start or c == 10
                i += 1
                continue
            if c == 47:  # "/" between a corner's indices, in faces only, never two together
                if not integers or (i + 1 < end and buf[i + 1] == 47):
                    return -1
                i += 1
                continue
            if 97 <= c <= 122:  # a record's keyword: letters first on a line, then a space
                if not line_start:
                    return -1
                while i < end and 97 <= buf[i] <= 122:
                    i += 1
                if i < end and buf[i] != 32 and buf[i] != 9:
                    return -1
                line_start = False
                continue
            line_start = False
            negative = c == 45
            if c == 45 or c == 43:
                i += 1
            mantissa, significant, exponent, digits = 0, 0, 0, 0
            while i < end and 48 <= buf[i] <= 57:
                d = buf[i] - 48
                if mantissa > 0 or d > 0:
                    significant += 1
                mantissa = mantissa * 10 + d
                digits += 1
                i += 1
            if i < end and buf[i] == 46:  # "."
                if integers:
                    return -1
                i += 1
                while i < end and 48 <= buf[i] <= 57:
                    d = buf[i] - 48
                    if mantissa > 0 or d > 0:
                        significant += 1
                    mantissa = mantissa * 10 + d
                    exponent -= 1
                    digits += 1
                    i += 1
            if digits == 0 or significant > 15:
                return -1
            if i < end and (buf[i] == 101 or buf[i] == 69):  # "e", "E"
                if integers:
                    return -1
                i += 1
                sign = 1
                if i < end and (buf[i] == 45 or buf[i] == 43):
                    sign = -1 if buf[i] == 45 else 1
                    i += 1
                e, e_digits = 0, 0
                while i < end and 48 <= buf[i] <= 57 and e_digits < 5:
                    e = e * 10 + (buf[i] - 48)
                    e_digits += 1
                    i += 1
                if e_digits == 0:
                    return -1
                exponent += sign * e
            if i < end and not (buf[i] == 32 or buf[i] == 9 or buf[i] == 10 or buf[i] == 13 or buf[i] == 47):
                return -1
            if n >= out.shape[0]:
                return -1
            if mantissa == 0:
                value = 0.0
            elif exponent >= 0:
                if exponent > 22:
                    return -1
                value = mantissa * powers[exponent]
            else:
                if exponent < -22:
                    return -1
                value = mantissa / powers[-exponent]
            out[n] = -value if negative else value
            n += 1
        return n

    return types.SimpleNamespace(parse_numbers=parse_numbers)


def _obj_numbers(data: bytes, buf: np.ndarray, span: tuple[int, int], count: int, *, keyword: bytes,
                 integers: bool = False) -> np.ndarray | None:
    """The ``count`` numbers of one OBJ block (``data[span[0]:span[1]]``, every line ``keyword``
    records): float64, or int64 with ``integers`` (face corners, ``/``-separated); None where
    numpy cannot read them either (a token that is not a number, ``//``)."""
    out = np.empty(count, np.float64)
    if _obj_kernels().parse_numbers(buf, span[0], span[1], out, integers) == count:
        return out.astype(np.int64) if integers else out
    block = data[span[0]:span[1]].replace(keyword + b" ", b" ")  # numpy's reader, holding the GIL
    if integers:
        if b"//" in block:
            return None
        block = block.replace(b"/", b" ")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # where a record stops parsing numpy warns or raises
            return np.fromstring(block, dtype=np.int64 if integers else np.float64, sep=" ")
    except ValueError:  # a record that is not numbers: trimesh's path names the line
        return None


def _read_simple_obj(path: Path, text: str):
    """A textured OBJ in the common one-index layout, read with numpy: (vertices, faces, uv, texture) or None.

    The layout: one material library with one material naming one texture, used once (``usemtl``),
    at most one object, ``v x y z``, ``vt u v`` (as
    many as ``v``) and triangles ``f a/a b/b c/c`` whose texture index is the vertex index (what
    :func:`write_textured_obj` and ``scanrig synth`` write).  That is the whole grammar; for
    anything else (split texture indices, polygons, normals, vertex colours, several objects or
    materials, a record it cannot read) it returns None and the caller reads the file with
    trimesh, whose result it equals array for array where it does read (tested; like trimesh it
    keeps the vertices up to the last one a face uses, and a vertex no face uses before that is
    left to trimesh).  Why: trimesh's parser is Python that holds the GIL, 0.4-0.9 s for a 10-22 MB
    scan, while the expression beside it in ``scanrig build --jobs 2`` waits; this loads the same
    scan in half the time or less, the texture's decoding included.
    """
    from PIL import Image  # trimesh decodes textures with PIL: the same pixels

    libraries = obj_material_libraries(text)
    if len(libraries) != 1:
        return None
    mtl = path.parent / libraries[0]
    mtl_text = mtl.read_text(errors="replace")
    textures = mtl_texture_names(mtl_text)
    if len(textures) != 1 or len(re.findall(r"^\s*newmtl\s", mtl_text, flags=re.M)) != 1:
        return None
    data = text.encode()
    buf = np.frombuffer(data, dtype=np.uint8)
    ends = np.append(np.flatnonzero(buf == 10), len(buf))  # each line's end (its newline)
    starts = np.insert(ends[:-1] + 1, 0, 0)
    padded = np.append(buf, np.zeros(3, np.uint8))  # the first three bytes of every line, past the end too
    c0, c1, c2 = padded[starts], padded[starts + 1], padded[starts + 2]
    kinds = {"v": (c0 == ord("v")) & (c1 == ord(" ")), "vt": (c0 == ord("v")) & (c1 == ord("t")) & (c2 == ord(" ")),
             "f": (c0 == ord("f")) & (c1 == ord(" "))}
    other = np.flatnonzero(~(kinds["v"] | kinds["vt"] | kinds["f"]))
    objects = materials = 0
    for i in other:  # the few other lines, one by one
        line = data[starts[i]:ends[i]].decode(errors="replace").strip()
        if not line:
            continue
        if not line.startswith(_SIMPLE_OBJ_OTHER):
            return None
        objects += line.startswith(("o ", "g "))
        materials += line.startswith("usemtl ")
    spans, counts = {}, {}
    for kind, is_kind in kinds.items():
        rows = np.flatnonzero(is_kind)
        if len(rows) == 0 or rows[-1] - rows[0] + 1 != len(rows):  # missing, or not in one run of lines
            return None
        spans[kind] = (int(starts[rows[0]]), int(ends[rows[-1]]))
        counts[kind] = len(rows)
    if objects > 1 or materials != 1 or counts["vt"] != counts["v"]:
        return None
    vertices = _obj_numbers(data, buf, spans["v"], 3 * counts["v"], keyword=b"v")
    uv = _obj_numbers(data, buf, spans["vt"], 2 * counts["vt"], keyword=b"vt")
    corners = _obj_numbers(data, buf, spans["f"], 6 * counts["f"], keyword=b"f", integers=True)
    if any(a is None for a in (vertices, uv, corners)):
        return None
    if vertices.size != 3 * counts["v"] or uv.size != 2 * counts["vt"] or corners.size != 6 * counts["f"]:
        return None
    corners = corners.reshape(-1, 3, 2)
    if not np.array_equal(corners[..., 0], corners[..., 1]) or corners.min() < 1 or corners.max() > counts["v"]:
        return None
    faces = corners[..., 0] - 1
    kept = int(faces.max()) + 1  # trimesh keeps the vertices up to the last one a face uses
    if not (np.bincount(faces.ravel(), minlength=kept) > 0).all():
        return None  # a vertex no face uses, before that: trimesh's path decides what that is
    try:
        with Image.open(mtl.parent / textures[0]) as image:
            texture = np.asarray(image.convert("RGB"), dtype=np.float32) / 255.0
    except Exception:  # an image PIL cannot read: trimesh's path says what is wrong with it
        return None
    return vertices.reshape(-1, 3)[:kept], faces, uv.reshape(-1, 2)[:kept].astype(np.float32), texture


def _read_text(path: Path) -> str:
    try:
        return path.read_text(errors="replace")
    except OSError as exc:
        raise InputError(path, f"cannot be read ({exc.strerror or exc})") from None


def _check_obj_records(path: Path, text: str, *, last_only: bool = False) -> None:
    """Raise InputError if an OBJ's ``v``, ``vt`` or ``f`` record is malformed.

    A record with too few or non-numeric fields is a damaged file; when it is
    the last line and the file does not end with a newline, the file was cut
    short (truncated).  The whole-file check is one regex search (about 1.5 s
    for a 300k-vertex scan, so it runs only when something is already wrong);
    ``last_only`` checks just the last line (a truncated copy), for free.
    """
    start = 0
    if last_only:
        body = text.rstrip()
        start = body.rfind("\n") + 1
    m = _BAD_OBJ_RECORD.search(text, start)
    if m is None:
        return
    line = m.group(0)
    lineno = text.count("\n", 0, m.start()) + 1
    tag = line.split(None, 1)[0]
    if m.end() >= len(text.rstrip("\r")) and not text.endswith("\n"):
        raise InputError(path, f"truncated: the file ends in the middle of line {lineno} ({line.strip()[:60]!r}; "
                         f"{_NEEDS[tag]}): copy or export the scan again")
    raise InputError(path, f"damaged: line {lineno} ({line.strip()[:60]!r}) is not a valid {tag!r} record "
                     f"({_NEEDS[tag]})")


def obj_material_libraries(text: str) -> list[str]:
    """The material libraries an OBJ's ``mtllib`` records name, in file order.

    Each record's rest of line is one file name (names with spaces are kept whole).  Found with
    ``str.find`` rather than a multi-line regex: ``^\\s*mtllib`` is tried at every line start,
    45 ms on a 10 MB scan, which every build pays once per scan for its cache keys and again on
    loading.
    """
    names = []
    at = text.find("mtllib")
    while at >= 0:
        line_start = text.rfind("\n", 0, at) + 1
        line_end = text.find("\n", at)
        line_end = len(text) if line_end < 0 else line_end
        rest = text[at + 6:line_end]
        if not text[line_start:at].strip() and rest[:1].isspace() and rest.strip():
            names.append(rest.strip())
        at = text.find("mtllib", line_end)
    return names


def mtl_texture_names(text: str) -> list[str]:
    """The colour textures (``map_Kd``, options such as ``-s 1 1 1`` skipped) a material library names."""
    return re.findall(r"^\s*map_Kd\s+(?:-\S+\s+\S+\s+)*(.+?)\s*$", text, flags=re.M)


def _check_obj_textures(path: Path, text: str) -> bool:
    """Fail clearly when an OBJ's MTL or texture image is missing or unreadable.

    trimesh silently drops a texture it cannot find, which would surface much
    later as a confusing "no colour" error.  Returns whether the OBJ references
    any texture image at all.
    """
    found = False
    for mtl_name in obj_material_libraries(text):
        mtl = path.parent / mtl_name
        if not mtl.is_file():
            raise InputError(path, f"material library {mtl_name!r} not found beside the scan")
        for tex_name in mtl_texture_names(mtl.read_text(errors="replace")):
            tex = mtl.parent / tex_name
            if not tex.is_file():
                raise InputError(path, f"texture image {tex_name!r} (named in {mtl.name}) not found")
            read_image(tex)  # raises InputError naming the image if it is corrupt
            found = True
    return found


def uv_to_pixels(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """OBJ-convention UVs (N, 2) to texture pixel coordinates (N, 2) (x, y)."""
    uv = np.asarray(uv, dtype=np.float64)
    return np.stack([uv[:, 0] * width - 0.5, (1.0 - uv[:, 1]) * height - 0.5], axis=1)


def shade(scan: Scan, gbuffer) -> np.ndarray:
    """Colour (H, W, 3) float32 of a scan rasterised into ``gbuffer``.

    Texture lookup through interpolated UVs for textured scans, interpolated
    vertex colours otherwise; zeros where the G-buffer is empty.
    """

    if scan.has_texture:
        h, w = scan.texture.shape[:2]
        tex_xy = interpolate(gbuffer, scan.faces, uv_to_pixels(scan.uv, w, h))
        color = sample_texture(scan.texture, tex_xy)
        color[~gbuffer.mask] = 0.0
        return color
    return interpolate(gbuffer, scan.faces, scan.vertex_colors)


def write_textured_obj(path: str | Path, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray,
                       texture: np.ndarray, *, texture_name: str | None = None) -> None:
    """Write an OBJ + MTL + PNG triple, each file atomically.

    Parameters
    ----------
    path : path-like
        The ``.obj`` to write; the MTL gets the same stem, the texture
        ``texture_name`` (default ``<stem>.png``) in the same folder.
    vertices : (N, 3) float
    faces : (F, 3) int
    uv : (N, 2) float
        Per-vertex UVs, OBJ convention (shared indices for ``v`` and ``vt``).
    texture : (H, W, 3) float in [0, 1] or uint8
    """
    path = Path(path)
    texture_name = texture_name or f"{path.stem}.png"
    tex_path = path.parent / texture_name
    write_png(tex_path, texture)
    mtl_text = (f"newmtl {path.stem}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\n"
                f"map_Kd {Path(texture_name).as_posix()}\n")
    with atomic_path(path.with_suffix(".mtl")) as tmp:
        tmp.write_text(mtl_text)
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(uv, dtype=np.float64)
    f1 = np.repeat(np.asarray(faces, dtype=np.int64) + 1, 2, axis=1)  # v/vt pairs share indices
    # One C-level %-format per block: ~10x faster than a Python loop over lines.
    text = "".join([
        f"mtllib {path.stem}.mtl\no {path.stem}\n",
        ("v %.6f %.6f %.6f\n" * len(v)) % tuple(v.ravel()),
        ("vt %.7f %.7f\n" * len(t)) % tuple(t.ravel()),
        f"usemtl {path.stem}\n",
        ("f %d/%d %d/%d %d/%d\n" * len(f1)) % tuple(f1.ravel()),
    ])
    with atomic_path(path) as tmp:
        tmp.write_text(text)
