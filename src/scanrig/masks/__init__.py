"""Region masks of the blendshapes (equation 3), and the left/right split.

* :mod:`.regions`: four soft face regions from the landmarks, a partition of unity in UV;
* :mod:`.maskset`: :class:`MaskSet`, per-expression assignment from its displacement
  (:func:`assign_masks`), ``masks.json`` overrides, reading and writing;
* :mod:`.symmetry`: the face's midline and the split of symmetric expressions.
"""

from .maskset import (
    MIN_SHARE,
    MaskSet,
    assign_masks,
    load_masks,
    load_overrides,
    localize_shapes,
    sample_image,
    vertex_masks,
    write_masks,
)
from .regions import MIDLINE_LANDMARKS, REGIONS, FaceFrame2D, make_region_masks, region_values
from .symmetry import (
    ARKIT_BILATERAL,
    ARKIT_CENTRAL,
    Midline,
    auto_split,
    should_split,
    side_weight_image,
    split_left_right,
    split_names,
    split_texture,
    symmetry,
)

__all__ = [
    "ARKIT_BILATERAL", "ARKIT_CENTRAL", "FaceFrame2D", "MIDLINE_LANDMARKS", "MIN_SHARE", "MaskSet", "Midline",
    "REGIONS", "assign_masks", "auto_split", "load_masks", "load_overrides", "localize_shapes", "make_region_masks", "region_values",
    "sample_image", "should_split", "side_weight_image", "split_left_right", "split_names", "split_texture",
    "symmetry", "vertex_masks", "write_masks",
]
