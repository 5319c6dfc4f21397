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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .core import InputError, atomic_path, interpolate, read_image, sample_texture, write_png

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

    Raises
    ------
    InputError
        No geometry, non-finite coordinates, a referenced texture file that is
        missing or unreadable, or neither texture nor vertex colours.
    """
    import trimesh  # heavy: trimesh (and its optional deps) on first use

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "scan file not found")
    obj_has_texture = _check_obj_textures(path) if path.suffix.lower() == ".obj" else True
    try:
        loaded = trimesh.load(path, process=False, maintain_order=True)
    except Exception as exc:  # trimesh raises many types on malformed files
        raise InputError(path, f"cannot be read as a mesh ({type(exc).__name__}: {exc})") from exc
    if isinstance(loaded, trimesh.Scene):
        meshes = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)] if loaded.geometry else []
        if not meshes:
            raise InputError(path, "holds no triangle geometry")
        mesh = meshes[0] if len(meshes) == 1 else trimesh.util.concatenate(meshes)
    elif isinstance(loaded, trimesh.Trimesh):
        mesh = loaded
    else:
        raise InputError(path, "holds no triangle geometry (a point cloud is not a scan)")

    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(vertices) < 3 or len(faces) == 0:
        raise InputError(path, "holds no triangle geometry")
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices).all(axis=1)).sum())
        raise InputError(path, f"{bad} vertices have NaN or infinite coordinates")

    uv = texture = colors = None
    visual = mesh.visual
    # trimesh invents a 2x2 placeholder image for an OBJ without map_Kd: not a texture.
    if isinstance(visual, trimesh.visual.texture.TextureVisuals) and obj_has_texture:
        image = getattr(visual.material, "baseColorTexture", None) or getattr(visual.material, "image", None)
        if visual.uv is not None and len(visual.uv) == len(vertices) and image is not None:
            uv = np.asarray(visual.uv, dtype=np.float32)
            texture = np.asarray(image.convert("RGB"), dtype=np.float32) / 255.0
            if not np.isfinite(uv).all():
                raise InputError(path, "texture coordinates contain NaN or infinite values")
    elif isinstance(visual, trimesh.visual.color.ColorVisuals) and visual.kind == "vertex":
        colors = np.asarray(visual.vertex_colors[:, :3], dtype=np.float32) / 255.0
    if texture is None and colors is None:
        raise InputError(path, "has no texture and no vertex colours: scanrig needs the scan's colour "
                         "(an OBJ with an MTL naming a texture image, a PLY with vertex colours, "
                         "or a textured glTF)")
    return Scan(name=name or path.stem, path=path, vertices=vertices, faces=faces,
                uv=uv, texture=texture, vertex_colors=colors)


def _check_obj_textures(path: Path) -> bool:
    """Fail clearly when an OBJ's MTL or texture image is missing or unreadable.

    trimesh silently drops a texture it cannot find, which would surface much
    later as a confusing "no colour" error.  Returns whether the OBJ references
    any texture image at all.
    """
    found = False
    text = path.read_text(errors="replace")
    for mtl_name in re.findall(r"^\s*mtllib\s+(.+?)\s*$", text, flags=re.M):
        mtl = path.parent / mtl_name
        if not mtl.is_file():
            raise InputError(path, f"material library {mtl_name!r} not found beside the scan")
        for tex_name in re.findall(r"^\s*map_Kd\s+(?:-\S+\s+\S+\s+)*(.+?)\s*$", mtl.read_text(errors="replace"),
                                   flags=re.M):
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
