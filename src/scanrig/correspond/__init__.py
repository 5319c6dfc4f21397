"""Stage 5, dense correspondence: every neutral pixel's source in an expression's maps.

The paper's three steps, one module each, composed by :func:`correspond`:

* :mod:`.prewarp`: the Delaunay landmark pre-warp (:func:`prewarp`), and inside a
  closing eye the pre-warp's say (:func:`eye_closure_weight`);
* :mod:`.jaw`: an open jaw's chin found on the geometry (:func:`track_chin`; turned first where
  nothing else carries a jaw that opens about its hinge), whose skin points pre-warp where the
  detector's jaw outline slides over the skin;
* :mod:`.flow`: the flow images and DIS optical flow with confidence and fill
  (:func:`dense_flow`, :func:`normalised_grey`), and the final field's smoothing
  (:func:`smooth_displacement`); :func:`correspond` runs a coarse pass on blurred images first,
  kept where its flow is consistent (:data:`COARSE_BLUR_PX`);
* :mod:`.warp`: resampling maps through a field (:func:`warp_maps`); points are read from fields
  with :func:`scanrig.core.sample_texture` (``outside="nan"``);
* :mod:`.edits`: the user's masks and pins (:class:`Edits`, :func:`load_edits`, :func:`parse_edits`);
* :mod:`.correspondence`: :class:`Correspondence` and :func:`correspond`.
"""

from .correspondence import (
    COARSE_BLUR_PX,
    COARSE_LIP_DROP_PX,
    COARSE_MAX_INCONSISTENCY_PX,
    LIP_HOLD,
    SMOOTHING_PX,
    Correspondence,
    correspond,
)
from .edits import EDITS_SUFFIX, Edits, find_edits, load_edits, parse_edits
from .flow import NEUTRAL_GREY, dense_flow, flow_image, normalised_grey, push_pull, smooth_displacement
from .jaw import ChinTrack, track_chin
from .prewarp import (
    CLOSED_LID_GAP_PX,
    CLOSING_EYE_RATIO,
    DETECTED_LID_BAND,
    LID_BAND,
    closing_eyes,
    eye_closure_weight,
    pin_closing_corners,
    prewarp,
    prewarp_field,
    prewarp_in_3d,
    uncross_lids,
)
from .warp import warp_maps

__all__ = [
    "CLOSED_LID_GAP_PX", "CLOSING_EYE_RATIO", "COARSE_BLUR_PX", "COARSE_LIP_DROP_PX", "COARSE_MAX_INCONSISTENCY_PX",
    "ChinTrack",
    "Correspondence", "DETECTED_LID_BAND", "EDITS_SUFFIX", "Edits", "LID_BAND", "LIP_HOLD", "NEUTRAL_GREY",
    "SMOOTHING_PX", "closing_eyes",
    "correspond", "dense_flow", "eye_closure_weight", "pin_closing_corners",
    "find_edits", "flow_image", "load_edits", "parse_edits", "normalised_grey", "prewarp", "prewarp_field",
    "prewarp_in_3d", "push_pull",
    "smooth_displacement", "track_chin", "uncross_lids", "warp_maps",
]
