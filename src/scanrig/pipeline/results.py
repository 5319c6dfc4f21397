"""What the build's stages produce for the neutral and for each expression,
and how those results are stored in (and read back from) the build cache.

Kept apart from :mod:`scanrig.pipeline` so the orchestration reads on its own;
:mod:`scanrig.outputs` and :mod:`scanrig.report` consume these records.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import align, landmarks, mesh, unwrap
from ..core import to_uint8
from .cache import Cache


@dataclass
class NeutralStage:
    """Everything derived from the neutral scan alone."""

    scan_name: str
    mm_per_unit: float
    landmarks_source: str
    cylinder: unwrap.Cylinder
    maps: unwrap.FaceMaps
    landmarks_mm: np.ndarray  # (68, 3) head frame (NaN where invalid)
    landmarks_xy: np.ndarray  # (68, 2) neutral map pixels
    landmarks_valid: np.ndarray  # (68,) bool
    frontal: np.ndarray  # (h, w, 3) uint8 frontal render with landmarks drawn (report)
    artist: mesh.ArtistMesh
    region: np.ndarray  # (H, W) bool face region of the neutral map
    texture: np.ndarray  # (S, S, 3) float32 neutral texture in the artist layout
    texture_region: np.ndarray  # (S, S) bool face region in the texture layout
    timings: dict = field(default_factory=dict)
    # prepared for the expressions by pipeline.run_neutral (not cached: derived in well under a second)
    reference: align.NeutralReference | None = None  # the neutral's side of the rigid alignment
    regions: tuple[np.ndarray, np.ndarray] | None = None  # align.correspondence_regions: refinement masks
    lids: landmarks.Lids | None = None  # landmarks.refine_lids on the neutral map (None: manual landmarks)
    mm_per_pixel: float | None = None  # surface distance between neighbouring map pixels on the face (mm)
    # the rotation of the render its landmarks were detected in (head frame; None: manual landmarks
    # without a view): the expressions' landmarks are detected again in it once aligned
    view_rotation: np.ndarray | None = None
    # (H, W) bool: pixels without neutral data that the generated mesh spans (mesh.fill_neutral_holes;
    # None with an artist's mesh), where a closing eye's correspondence still follows its pre-warp
    bridged: np.ndarray | None = None


@dataclass
class ExpressionResult:
    """One expression's shape, texture, maps and quality figures."""

    name: str
    vertices_mm: np.ndarray  # (V, 3) head frame
    filled: np.ndarray  # (V,) bool: vertices filled from the surrounding displacement
    # 8-bit, what textures/<name>.png holds: a 62-expression build keeps 0.2 GB of them, not 0.8
    texture: np.ndarray  # (S, S, 3) uint8 sRGB values
    warped: unwrap.FaceMaps | None  # None once on disk: served from the cache, or moved to ``maps_file``
    frontal: np.ndarray  # (h, w, 3) uint8 frontal render with landmarks drawn
    displacement: np.ndarray  # (H, W) float16 mm, |warped - neutral| over the face region, NaN elsewhere (report)
    quality: dict
    timings: dict
    cached: bool = False
    maps_file: Path | None = None  # the warped maps' EXR, written as soon as computed (out of memory)
    correspondence: object | None = field(default=None, repr=False)  # correspond.Correspondence, not cached


@dataclass
class ExpressionFailure:
    """Why one expression is not in the rig: the stage that failed and its message.

    ``stage`` is one of ``"inputs"`` (its scan, landmarks or edits file could not be read),
    ``"landmarks"``, ``"align"``, ``"unwrap"``, ``"correspond"``, ``"refine"``, ``"extract"``;
    ``error`` names the file and what is wrong; ``internal`` marks an unexpected exception (a bug
    to report) rather than a problem with the input.
    """

    name: str
    stage: str
    error: str
    internal: bool = False
    exception: BaseException | None = field(default=None, repr=False, compare=False)  # what was raised (strict mode re-raises it)

    def to_dict(self) -> dict:
        return {"stage": self.stage, "error": self.error, "internal": self.internal}

    def __getstate__(self) -> dict:
        # sent between processes (scanrig batch) without ``exception``: a library's own errors may not unpickle
        return {**self.__dict__, "exception": None}


def maps_arrays(prefix: str, maps: unwrap.FaceMaps) -> dict:
    return {f"{prefix}position": maps.position, f"{prefix}color": maps.color,
            f"{prefix}normal": maps.normal, f"{prefix}valid": maps.valid}


_OPTIONAL_ARTIST = ("surface", "neutral_valid", "source_index")
_OPTIONAL_NEUTRAL = ("view_rotation", "bridged")


def neutral_to_cache(cache: Cache, name: str, key: str, st: NeutralStage) -> None:
    a = st.artist
    cache.store("neutral", name, key, {
        **maps_arrays("maps_", st.maps), "landmarks_xy": st.landmarks_xy, "landmarks_mm": st.landmarks_mm, "landmarks_valid": st.landmarks_valid,
        "frontal": st.frontal, "region": st.region, "texture": st.texture, "texture_region": st.texture_region,
        "artist_vertices": a.vertices, "artist_faces": a.faces, "artist_map_xy": a.map_xy, "artist_uv": a.uv,
        **{f"artist_{k}": getattr(a, k) for k in _OPTIONAL_ARTIST if getattr(a, k) is not None},
        **{k: getattr(st, k) for k in _OPTIONAL_NEUTRAL if getattr(st, k) is not None},
    }, meta={"scan_name": st.scan_name, "mm_per_unit": st.mm_per_unit, "landmarks_source": st.landmarks_source,
             "cylinder": st.cylinder.to_dict(), "own_layout": bool(a.own_layout),
             "map_shape": list(a.map_shape), "timings": st.timings})


def neutral_from_cache(d: dict) -> NeutralStage:
    meta = d["meta"]
    maps = unwrap.FaceMaps(position=d["maps_position"], color=d["maps_color"], normal=d["maps_normal"],
                           valid=d["maps_valid"])
    artist = mesh.ArtistMesh(vertices=d["artist_vertices"], faces=d["artist_faces"], map_xy=d["artist_map_xy"],
                                uv=d["artist_uv"], own_layout=meta["own_layout"], map_shape=tuple(meta["map_shape"]),
                                **{k: d.get(f"artist_{k}") for k in _OPTIONAL_ARTIST})
    return NeutralStage(scan_name=meta["scan_name"], mm_per_unit=meta["mm_per_unit"],
                        landmarks_source=meta["landmarks_source"],
                        cylinder=unwrap.Cylinder.from_dict(meta["cylinder"]), maps=maps,
                        landmarks_mm=d["landmarks_mm"], landmarks_xy=d["landmarks_xy"],
                        landmarks_valid=d["landmarks_valid"], frontal=d["frontal"], artist=artist,
                        region=d["region"], texture=d["texture"], texture_region=d["texture_region"],
                        timings=meta["timings"], **{k: d.get(k) for k in _OPTIONAL_NEUTRAL})


def expression_to_cache(cache: Cache, name: str, key: str, r: ExpressionResult) -> None:
    cache.store("expression", name, key, {
        "vertices_mm": r.vertices_mm, "filled": r.filled, "texture": r.texture, "frontal": r.frontal,
        "displacement": r.displacement.astype(np.float16),
    }, meta={"quality": r.quality, "timings": r.timings})


def expression_from_cache(name: str, d: dict) -> ExpressionResult:
    return ExpressionResult(name=name, vertices_mm=d["vertices_mm"], filled=d["filled"],
                            texture=to_uint8(d["texture"]),  # entries of older builds hold floats
                            warped=None, frontal=d["frontal"], displacement=d["displacement"].astype(np.float16),
                            quality=d["meta"]["quality"], timings=d["meta"]["timings"], cached=True)
