"""Stage 3, rigid alignment of every expression scan to the neutral, in millimetres.

* :mod:`.rigid`: the landmark initialisation and the robust point-to-plane ICP on the
  upper face (:func:`align_to_neutral`, :func:`prepare_neutral`), its checks;
* :mod:`.refine`: after stage 5, the corrective rigid motion from the texture
  correspondence (:func:`refine_with_correspondence`, :func:`transform_maps`).
"""

from .refine import (
    REFINE_MAX_CORRECTION_MM,
    REFINE_MAX_POINTS,
    correspondence_regions,
    mid_face_mask,
    refine_with_correspondence,
    skull_sides_mask,
    transform_maps,
)
from .rigid import (
    RIGID_LANDMARKS,
    Alignment,
    NeutralReference,
    align_to_neutral,
    landmark_frame,
    prepare_neutral,
    upper_face_mask,
)

__all__ = [
    "Alignment", "NeutralReference", "REFINE_MAX_CORRECTION_MM", "REFINE_MAX_POINTS", "RIGID_LANDMARKS",
    "align_to_neutral", "correspondence_regions", "landmark_frame", "mid_face_mask", "prepare_neutral",
    "refine_with_correspondence", "skull_sides_mask", "transform_maps", "upper_face_mask",
]
