"""Apple ARKit's 52 face shapes, their spellings, and what common scan names stand for.

One table for every stage that speaks ARKit: the puppet (Live Link Face weights in, a rig named
after its scans out), the exporters (``--names arkit``) and the symmetric split (which names
come in left/right pairs).

Convention
----------
Left and right are the **subject's own** sides, as in ARKit.  Names are compared with
:func:`canonical_name`, so ``eyeBlinkLeft`` (Swift constant), ``eyeBlink_L`` (raw string,
ICT-FaceKit, Face Cap) and ``EyeBlinkLeft`` (Live Link Face) are the same shape; never by index,
since Apple, MediaPipe and Face Cap order them differently.
"""

from __future__ import annotations

import re

__all__ = [
    "ARKIT_BILATERAL", "ARKIT_CENTRAL", "ARKIT_NAMES", "COMMON_EXPRESSIONS", "arkit_name", "arkit_sources",
    "canonical_name", "is_arkit",
]

#: ARKit expressions that come in subject-left/right pairs (the base name, without the side).
ARKIT_BILATERAL = ("eyeBlink", "eyeLookDown", "eyeLookIn", "eyeLookOut", "eyeLookUp", "eyeSquint", "eyeWide",
                   "mouthSmile", "mouthFrown", "mouthDimple", "mouthStretch", "mouthPress", "mouthLowerDown",
                   "mouthUpperUp", "browDown", "browOuterUp", "cheekSquint", "noseSneer")
#: ARKit expressions on the midline, never split.
ARKIT_CENTRAL = ("jawForward", "jawOpen", "jawLeft", "jawRight", "mouthClose", "mouthFunnel", "mouthPucker",
                 "mouthLeft", "mouthRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower",
                 "mouthShrugUpper", "browInnerUp", "cheekPuff", "tongueOut")

#: The 52 shapes in Apple's ``ARFaceAnchor.BlendShapeLocation`` order (the Live Link Face order),
#: spelled as Swift constants.
ARKIT_NAMES = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft", "eyeSquintLeft",
    "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
    "eyeSquintRight", "eyeWideRight", "jawForward", "jawLeft", "jawRight", "jawOpen", "mouthClose",
    "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight", "mouthSmileLeft", "mouthSmileRight",
    "mouthFrownLeft", "mouthFrownRight", "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft",
    "mouthStretchRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
    "mouthUpperUpRight", "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft", "noseSneerRight", "tongueOut",
)

#: What the usual scan names of a capture session stand for in ARKit shapes (base names: a paired
#: ARKit shape means both sides).  A scan named after an ARKit shape needs no entry.  Expressions
#: that combine several (``surprise``, ``smileBlink``) have none: no single ARKit shape is them.
COMMON_EXPRESSIONS: dict[str, tuple[str, ...]] = {
    "blink": ("eyeBlink",),
    "eyesClosed": ("eyeBlink",),
    "squint": ("eyeSquint",),
    "eyesWide": ("eyeWide",),
    "smile": ("mouthSmile",),
    "frown": ("mouthFrown",),
    "dimple": ("mouthDimple",),
    "stretch": ("mouthStretch",),
    "press": ("mouthPress",),
    "browsUp": ("browInnerUp", "browOuterUp"),
    "browUp": ("browInnerUp", "browOuterUp"),
    "browsDown": ("browDown",),
    "puff": ("cheekPuff",),
    "pucker": ("mouthPucker",),
    "kiss": ("mouthPucker",),
    "funnel": ("mouthFunnel",),
    "sneer": ("noseSneer",),
    "tongue": ("tongueOut",),
}

_LEFT = re.compile(r"(?:[\s_.\-]+(?:l|left)|left)$")
_RIGHT = re.compile(r"(?:[\s_.\-]+(?:r|right)|right)$")
_SIDE = re.compile(r"(?:[\s_.\-]+(?:l|r|left|right)|left|right)$", re.IGNORECASE)


def canonical_name(name: str) -> str:
    """A spelling-independent key for an expression name.

    Case, separators and the side suffix's spelling are ignored, so ARKit's
    Swift constants, raw strings and Live Link's capitalised names meet:
    ``eyeBlinkLeft``, ``eyeBlink_L``, ``EyeBlinkLeft`` and ``eyeblink_left``
    all give ``"eyeblinkleft"``.
    """
    s = str(name).strip().lower()
    s = _LEFT.sub("left", s)
    s = _RIGHT.sub("right", s)
    return re.sub(r"[^a-z0-9]", "", s)


_BY_CANONICAL = {canonical_name(n): n for n in ARKIT_NAMES}
_BASES = {canonical_name(b): b for b in ARKIT_BILATERAL + ARKIT_CENTRAL}
_COMMON = {canonical_name(k): v for k, v in COMMON_EXPRESSIONS.items()}


def is_arkit(name: str) -> bool:
    """Whether ``name`` is one of the 52 ARKit shapes, in any of its spellings."""
    return canonical_name(name) in _BY_CANONICAL


def _split_side(name: str) -> tuple[str, str | None]:
    """``("smile", "Left")`` for ``smile_L``; ``(name, None)`` without a side suffix."""
    m = _SIDE.search(name.strip())
    if m is None or m.start() == 0:
        return name.strip(), None
    side = "Left" if m.group(0).lower().lstrip(" _.-").startswith("l") else "Right"
    return name.strip()[:m.start()], side


def arkit_sources(expression: str) -> tuple[str, ...]:
    """The ARKit shapes (Swift spelling) that expression ``expression`` of a rig stands for.

    ``"jawOpen"`` -> ``("jawOpen",)``; ``"blink"`` -> both ``eyeBlink`` sides; ``"smile_L"`` (a
    half from the symmetric split) -> ``("mouthSmileLeft",)``; ``"browsUp_R"`` ->
    ``("browOuterUpRight",)`` (the central ``browInnerUp`` belongs to neither half); ``()`` when
    the name is not an ARKit shape nor a :data:`COMMON_EXPRESSIONS` name.
    """
    direct = _BY_CANONICAL.get(canonical_name(expression))
    if direct is not None:
        return (direct,)
    base, side = _split_side(expression)
    key = canonical_name(base)
    bases = (_BASES[key],) if key in _BASES else _COMMON.get(key, ())
    out: list[str] = []
    for b in bases:
        if b in ARKIT_CENTRAL:
            if side is None:
                out.append(b)
        else:
            out.extend([b + side] if side else [b + "Left", b + "Right"])
    return tuple(out)


def arkit_name(expression: str) -> str | None:
    """The one ARKit shape that expression ``expression`` is, or None (no shape, or several: an
    unsplit ``smile`` is both ``mouthSmileLeft`` and ``mouthSmileRight``)."""
    sources = arkit_sources(expression)
    return sources[0] if len(sources) == 1 else None
