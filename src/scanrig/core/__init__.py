"""What every stage shares: errors, file I/O, the rasteriser, image and map sampling, numba kernels, geometry,
the 68-point layout.

Nothing here knows about a stage; every stage may use it.

* :mod:`.errors`: :class:`InputError` (a user's file is wrong), :class:`StageError`
  (a stage cannot do its job on this input); every message starts with the file.
* :mod:`.fileio`: atomic writes (temp file, then rename), PNG and image I/O.
* :mod:`.obj_io`: :func:`read_obj` (vertex order and per-corner UVs kept).
* :mod:`.raster`: the numba z-buffer rasteriser returning a G-buffer.
* :mod:`.mapsample`: bilinear sampling: :func:`sample_texture` (``cv2.remap``, images and
  fields) and the exact :func:`sample_map`, :func:`sample_map_valid` (geometry from maps).
* :mod:`.jit`: :func:`lazy_kernels`, how every stage compiles its numba kernels on first use.
* :mod:`.geometry`: rigid motions, Kabsch, axis-angle, vertex normals.
* :mod:`.face68`: the 68-point landmark layout and its index groups.
* :mod:`.arkit`: ARKit's 52 shape names, their spellings, and what common scan names stand for.
"""

from .arkit import (
    ARKIT_BILATERAL,
    ARKIT_CENTRAL,
    ARKIT_NAMES,
    COMMON_EXPRESSIONS,
    arkit_name,
    arkit_sources,
    canonical_name,
    is_arkit,
)
from .errors import InputError, ScanrigError, StageError
from .face68 import (
    BROWS,
    CHIN,
    CONTOURS,
    EYE_CORNERS,
    INNER_EYE_CORNERS,
    INNER_LIPS,
    JAW,
    LEFT_BROW,
    LEFT_EYE,
    LID_PAIRS,
    MOUTH_AND_CHIN,
    MOUTH_CORNERS,
    N_LANDMARKS,
    NOSE_BOTTOM,
    NOSE_BRIDGE,
    NOSE_TIP,
    OUTER_EYE_CORNERS,
    OUTER_LIPS,
    RIGHT_BROW,
    RIGHT_EYE,
)
from .fileio import (
    as_unit_float,
    atomic_path,
    jsonable,
    png_bytes,
    read_image,
    read_image_uint8,
    to_uint8,
    write_bytes,
    write_png,
    write_text,
)
from .geometry import (
    cross_rows,
    rigid_from_points,
    rotate_points,
    rotation_angle_deg,
    rotation_from_vector,
    transform_points,
    vertex_normals,
)
from .jit import lazy_kernels
from .mapsample import sample_map, sample_map_valid, sample_texture
from .obj_io import read_obj
from .raster import GBuffer, interpolate, rasterize

__all__ = [
    "ARKIT_BILATERAL",
    "ARKIT_CENTRAL",
    "ARKIT_NAMES",
    "BROWS",
    "CHIN",
    "COMMON_EXPRESSIONS",
    "CONTOURS",
    "EYE_CORNERS",
    "INNER_EYE_CORNERS",
    "INNER_LIPS",
    "JAW",
    "LEFT_BROW",
    "LEFT_EYE",
    "LID_PAIRS",
    "MOUTH_AND_CHIN",
    "MOUTH_CORNERS",
    "NOSE_BOTTOM",
    "NOSE_BRIDGE",
    "NOSE_TIP",
    "N_LANDMARKS",
    "OUTER_EYE_CORNERS",
    "OUTER_LIPS",
    "RIGHT_BROW",
    "RIGHT_EYE",
    "GBuffer",
    "InputError",
    "ScanrigError",
    "StageError",
    "arkit_name",
    "arkit_sources",
    "as_unit_float",
    "atomic_path",
    "canonical_name",
    "cross_rows",
    "interpolate",
    "is_arkit",
    "jsonable",
    "lazy_kernels",
    "png_bytes",
    "rasterize",
    "read_image",
    "read_image_uint8",
    "read_obj",
    "rigid_from_points",
    "rotate_points",
    "rotation_angle_deg",
    "rotation_from_vector",
    "sample_map",
    "sample_map_valid",
    "sample_texture",
    "to_uint8",
    "transform_points",
    "vertex_normals",
    "write_bytes",
    "write_png",
    "write_text",
]
