"""The 68-point facial landmark layout (iBUG 300-W / dlib), and its named index groups.

Convention: indices are 0-based into a (68, 2) or (68, 3) array; "right" and
"left" are the **subject's** (the subject's right eye is on the image's left
in a frontal photo).  Groups are tuples so they can index numpy arrays
(``points[list(RIGHT_EYE)]``) and be concatenated (``RIGHT_EYE + LEFT_EYE``).
"""

from __future__ import annotations

#: Number of landmarks.
N_LANDMARKS = 68
JAW = tuple(range(0, 17))
#: The chin: the three lowest jaw points.
CHIN = (7, 8, 9)
RIGHT_BROW = tuple(range(17, 22))
LEFT_BROW = tuple(range(22, 27))
BROWS = RIGHT_BROW + LEFT_BROW
NOSE_BRIDGE = tuple(range(27, 31))
NOSE_BOTTOM = tuple(range(31, 36))
NOSE_TIP = 30
RIGHT_EYE = tuple(range(36, 42))
LEFT_EYE = tuple(range(42, 48))
OUTER_LIPS = tuple(range(48, 60))
INNER_LIPS = tuple(range(60, 68))
#: Outer eye corners (exocanthion), right then left, and inner corners (endocanthion).
OUTER_EYE_CORNERS = (36, 45)
INNER_EYE_CORNERS = (39, 42)
#: The four eye corners in index order (36, 39, 42, 45).
EYE_CORNERS = (36, 39, 42, 45)
MOUTH_CORNERS = (48, 54)
#: Facing upper and lower lid points, ``(upper, lower)``: the right eye's two pairs, then the left's.
LID_PAIRS = ((37, 41), (38, 40), (43, 47), (44, 46))
MOUTH_AND_CHIN = OUTER_LIPS + INNER_LIPS + CHIN
#: The layout's contours, ``(indices in order, closed)``: the jaw line, each brow, the nose bridge,
#: the nostrils' line, each eye and each lip line (the eyes and lips are closed loops).
CONTOURS = ((JAW, False), (RIGHT_BROW, False), (LEFT_BROW, False), (NOSE_BRIDGE, False), (NOSE_BOTTOM, False),
            (RIGHT_EYE, True), (LEFT_EYE, True), (OUTER_LIPS, True), (INNER_LIPS, True))

__all__ = ["BROWS", "CHIN", "CONTOURS", "EYE_CORNERS", "INNER_EYE_CORNERS", "INNER_LIPS", "JAW", "LEFT_BROW",
           "LEFT_EYE", "LID_PAIRS",
           "MOUTH_AND_CHIN", "MOUTH_CORNERS", "NOSE_BOTTOM", "NOSE_BRIDGE", "NOSE_TIP", "N_LANDMARKS",
           "OUTER_EYE_CORNERS", "OUTER_LIPS", "RIGHT_BROW", "RIGHT_EYE"]
