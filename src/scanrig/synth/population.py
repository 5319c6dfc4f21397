"""A population of virtual subjects: people and capture set-ups drawn from a seed.

Two fixed subjects (the builtin head, ICT identity 0) say little about a new
user's face.  A :class:`Variation` names everything that makes one virtual
subject and its capture: the base head and its identity, the head's size, the
skin tone, glasses, stubble, make-up, a light baked into the texture, the
sensor, the scan unit, the head-pose range and a hair fringe.
:func:`draw_variation` draws one from a seed (the distribution is documented
there), :func:`make_subject` builds its :class:`Subject` and
:func:`synthesize_variation` writes its scans and ground truth exactly as
:func:`scanrig.synth.synthesize` does, with the variation recorded in
``synth.json``.

Frames: everything here is in the subject's canonical frame (millimetres,
``x`` towards the subject's left, ``y`` up, ``z`` out of the face).  The
albedo changes are painted per texel of the UV layout, at the texel's point on
the neutral surface: face features (rims, lips, beard area) are drawn in a
frontal orthographic projection of that point (a *frontal canvas*, in mm),
restricted to texels facing the front, so they follow the landmarks whatever
the UV layout.  Only skin texels change; the eyes, teeth and mouth interior
keep their colours.

What is *not* modelled: glasses are printed on the skin (no frame geometry, no
lenses, no reflections), stubble is colour only (no bumps), the baked light is
computed on the neutral and does not move with an expression, and the fringe
is a straight cut in the canonical frame (hair geometry is absent, not
modelled).
"""

from __future__ import annotations

import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from ..core import (
    BROWS,
    INNER_LIPS,
    JAW,
    LEFT_EYE,
    NOSE_BOTTOM,
    OUTER_LIPS,
    RIGHT_EYE,
    rasterize,
    sample_texture,
    vertex_normals,
)
from . import albedo as alb
from .builtin import builtin_subject
from .ict import ict_npz_path, ict_subject
from .scanner import MAX_POSE_DEG, MM_PER_UNIT, SENSORS
from .subject import Subject, freeze
from .writer import SynthResult, synthesize

# ---------------------------------------------------------------------------- the distribution

#: Bases a variation can start from.
BASES = ("ict", "builtin")
#: Sensors a drawn variation uses ("ideal" is no capture set-up anybody has).
POPULATION_SENSORS = ("structure", "realsense", "kinect1", "photogrammetry")
#: Units a drawn variation writes its scans in.
POPULATION_UNITS = ("mm", "cm", "m")
#: Chance of the procedural head instead of an ICT identity: the ICT mixes vary
#: the face, the builtin head keeps its different mesh and UV layout in play.
P_BUILTIN = 1.0 / 6.0
#: ICT identity weights are standard normal times this scale (1: the model's own spread).
IDENTITY_SCALE_RANGE = (0.6, 1.4)
#: Uniform head size factor: +-8 % spans most adult head sizes around the mean.
HEAD_SCALE_RANGE = (0.92, 1.08)
#: Chances of each appearance and capture trait (independent draws).
P_GLASSES = 0.30
P_STUBBLE = 0.30
P_MAKEUP = 0.25
P_LIGHT = 0.40
P_FRINGE = 0.30
#: Stubble density when present (below ~0.3 it hardly shows at a scanner's colour resolution).
STUBBLE_RANGE = (0.3, 1.0)
#: Baked light: azimuth (degrees, about y, 0 = from the front, + = from the subject's left),
#: elevation (degrees, + = from above: lamps and windows are rarely below the face), strength.
LIGHT_AZIMUTH_DEG = (-70.0, 70.0)
LIGHT_ELEVATION_DEG = (-10.0, 60.0)
LIGHT_STRENGTH_RANGE = (0.3, 0.8)
#: Fringe (fraction of the forehead, from the hairline down) when present; half the forehead is a heavy fringe.
FRINGE_RANGE = (0.15, 0.5)
#: Widest head-pose range drawn, (yaw, pitch, roll) degrees: a subject turning freely in front of a
#: hand-held scanner; the narrowest is today's :data:`~scanrig.synth.MAX_POSE_DEG`.
POSE_RANGE_MAX_DEG = (25.0, 15.0, 8.0)

# ---------------------------------------------------------------------------- the albedo changes

#: Skin tone scale: 0 very light, 1 very dark; the astronaut photo that gives both bases their albedo
#: is a light skin (Fitzpatrick II), at this value.
BASE_SKIN_TONE = 0.2
#: Melanin-like change of the linear reflectance: ``exp(-density * (tone - BASE_SKIN_TONE) * spectrum)``.
#: Darkening density: at tone 1 the photo's skin (~sRGB 0.85, 0.68, 0.58) becomes ~(0.28, 0.17, 0.12),
#: a very dark skin; lightening is weaker (very light skin reflects little more than the photo's).
DARKEN_DENSITY = 3.9
LIGHTEN_DENSITY = 1.5
#: Relative absorption of melanin in the R, G, B bands (it absorbs blue most, red least).
MELANIN_SPECTRUM = np.array([0.78, 0.91, 1.0])

#: Frontal canvas resolution (mm per pixel) and its margin around the landmarks (mm).
CANVAS_MM = 0.25
CANVAS_MARGIN_MM = 45.0
#: Non-skin charts keep their colour this many texels around them (a bilinear footprint and some).
PAINT_MARGIN_PX = 2
#: Texels count as facing the front from this normal z component, fully from the second.
FRONT_NZ = (0.0, 0.2)
#: Texels behind this depth relative to the jaw-top landmarks (0, 16) are the back of the head.
BEHIND_JAW_TOP_MM = 20.0

#: Glasses frame colour (sRGB) and opacity: a black acetate frame.
FRAME_RGB = np.array([0.045, 0.04, 0.04])
FRAME_ALPHA = 0.95
#: Frame front (rims and bridge) and temple arms width, mm (a medium acetate frame).
RIM_MM = 3.0
ARM_MM = 2.5
#: Lens half-width and half-height as fractions of the eye's corner-to-corner width
#: (an eye ~30 mm wide: a ~50 x 34 mm lens), and the lens centre below the eye centre.
LENS_HALF_WIDTH = 0.85
LENS_HALF_HEIGHT = 0.58
LENS_DROP = 0.06
#: The bridge sits this fraction of the lens half-height above the lens centres, arched by BRIDGE_ARCH_MM.
BRIDGE_HEIGHT = 0.45
BRIDGE_ARCH_MM = 2.5
#: The temple arms run back this far behind the jaw-top landmarks (towards the ears), mm.
ARM_BEHIND_JAW_TOP_MM = 25.0

#: Stubble: the darkest fraction of texels taken by hairs at density 1, the hairs' colour and opacity,
#: the grey-blue shadow of shaved beard (per channel, at density 1), and the beard area's feather (mm).
STUBBLE_COVER = 0.4
STUBBLE_RGB = np.array([0.07, 0.055, 0.045])
STUBBLE_ALPHA = 0.85
STUBBLE_SHADOW = np.array([0.26, 0.23, 0.18])
STUBBLE_FEATHER_MM = 2.5
#: The beard area: jaw points 2-14 (not the sideburns) pushed this far out past the jaw line (under the
#: chin), mm; its cheek line runs from jaw point 2 / 14 to the point this fraction of the way from the
#: mouth corner to jaw point 4 / 12, then up the nasolabial fold to the nostrils.
STUBBLE_PAST_JAW_MM = 6.0
STUBBLE_CHEEK = 0.4
#: Lips kept clear of stubble by this margin, mm.
STUBBLE_LIP_MARGIN_MM = 1.5

#: Make-up: lipstick (sRGB, opacity), eye shadow (sRGB, opacity, reach towards the brow as a fraction of
#: the lid-to-brow distance) and eyeliner (sRGB, opacity, width mm).
LIPSTICK_RGB = np.array([0.62, 0.11, 0.17])
LIPSTICK_ALPHA = 0.75
EYESHADOW_RGB = np.array([0.46, 0.30, 0.42])
EYESHADOW_ALPHA = 0.55
EYESHADOW_REACH = 0.55
EYESHADOW_FEATHER_MM = 2.5
EYELINER_RGB = np.array([0.03, 0.025, 0.025])
EYELINER_ALPHA = 0.85
EYELINER_MM = 1.0

#: Baked light: the shading is ``1 - s + s * (AMBIENT + (1 - AMBIENT) * max(n.l, 0) * visible)``;
#: AMBIENT is the sky and wall fill a room gives the side away from the lamp.
LIGHT_AMBIENT = 0.3
#: Shadow map resolution (mm per pixel), depth bias (mm, more at grazing light), the soft-shadow ramp (mm)
#: and the percentage-closer filter's tap spacing (mm): a lamp ~1 m away gives a ~1-2 mm penumbra.
SHADOW_MM = 0.5
SHADOW_BIAS_MM = (1.0, 2.0)
SHADOW_RAMP_MM = 1.5
SHADOW_PCF_MM = 0.75

#: The bases' albedos paint the frontal hairline this far above the highest brow landmark (ict.py,
#: builtin.py); the forehead a fringe covers runs from the brows to there.
HAIRLINE_ABOVE_BROWS_MM = 32.0
#: The fringe's hair colour covers the front of the head from this far below the cut (so the scan's
#: border texels are hair) to as far above the hairline (where the base's hair takes over), with a
#: ragged edge of this amplitude (mm) and clump size (mm).
FRINGE_BORDER_MM = 4.0
FRINGE_RAGGED_MM = 1.5
FRINGE_CLUMP_MM = 2.5
#: Hair colour of the fringe: the median albedo this far above the hairline, on front-facing texels.
HAIR_SAMPLE_ABOVE_MM = 15.0
#: Fallback hair colour (sRGB) when no texel is there.
HAIR_RGB = np.array([0.33, 0.22, 0.13])

#: Named random streams of one variation (the albedo's noise never shares the scanner's streams).
_STREAM_STUBBLE = zlib.crc32(b"population.stubble")
_STREAM_FRINGE = zlib.crc32(b"population.fringe")


@dataclass(frozen=True)
class BakedLight:
    """A directional light baked into the albedo (shading with cast shadows).

    Attributes
    ----------
    direction : (3,) float
        Vector towards the light, canonical frame (normalised on creation unless within 1e-3 of unit).
    strength : float
        0 (no effect) to 1 (the side away from the light down to :data:`LIGHT_AMBIENT`).
    """

    direction: tuple[float, float, float]
    strength: float

    def __post_init__(self):
        d = np.asarray(self.direction, np.float64).reshape(-1)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) < 1e-9:
            raise ValueError(f"light direction must be a non-zero 3-vector, got {self.direction!r}")
        if not 0.0 <= float(self.strength) <= 1.0:
            raise ValueError(f"light strength must be in [0, 1], got {self.strength!r}")
        if abs(np.linalg.norm(d) - 1.0) > 1e-3:  # a drawn, rounded direction is kept as written
            d = d / np.linalg.norm(d)
        object.__setattr__(self, "direction", tuple(float(x) for x in d))
        object.__setattr__(self, "strength", float(self.strength))


@dataclass(frozen=True)
class Variation:
    """Everything that makes one virtual subject and its capture.

    The defaults change nothing: ``Variation(seed=s)`` makes ICT identity 0 with its own mesh
    and albedo, scanned with :func:`scanrig.synth.synthesize`'s default options (its scans still
    differ from ``synthesize(subject="ict")``'s: the subject's name, :attr:`name`, keys the
    scans' random streams).

    Attributes
    ----------
    seed : int
        The draw's seed; also seeds the scans and the albedo's noise (stubble, fringe edge).
    base : {"ict", "builtin"}
        The head the subject starts from.
    identity_seed : int or None
        ICT identity mix seed (None: the generic ICT head); ignored for ``"builtin"`` (drawn as None).
    identity_scale : float or None
        Spread of the ICT identity weights (1: the model's own); None only for ``"builtin"``.
    head_scale : float
        Uniform scale of the whole head about the canonical origin (the head centre); the
        ground truth is the scaled subject.
    skin_tone : float
        0 (very light) to 1 (very dark); :data:`BASE_SKIN_TONE` leaves the albedo as it is.
    glasses : bool
        Dark frame rims around both eyes, a bridge over the nose and the temple arms, printed
        on the skin of the albedo (a texture problem for the scanner, no geometry).
    stubble : float
        0 (none) to 1: density of dark speckle on the chin, upper lip and jaw.
    makeup : bool
        Lipstick, eye shadow and eyeliner.
    light : BakedLight or None
        A directional light with cast shadows baked into the albedo (from the neutral's normals).
    sensor : str
        One of :data:`scanrig.synth.SENSORS`.
    unit : {"mm", "cm", "m"}
        Unit of the scan files.
    max_pose_deg : (yaw, pitch, roll) degrees
        Head-pose range of the scans.
    fringe : float
        Fraction (0 to < 1) of the forehead, from the hairline down, hidden by a hair fringe:
        the scans have no geometry above that line and its border texels are hair.
    """

    seed: int
    base: str = "ict"
    identity_seed: int | None = 0
    identity_scale: float | None = 1.0
    head_scale: float = 1.0
    skin_tone: float = BASE_SKIN_TONE
    glasses: bool = False
    stubble: float = 0.0
    makeup: bool = False
    light: BakedLight | None = None
    sensor: str = "structure"
    unit: str = "mm"
    max_pose_deg: tuple[float, float, float] = MAX_POSE_DEG
    fringe: float = 0.0

    def __post_init__(self):
        if self.base not in BASES:
            raise ValueError(f"unknown base {self.base!r}; choose one of {', '.join(BASES)}")
        if self.base == "ict" and self.identity_scale is None:
            raise ValueError("an ICT variation needs an identity_scale")
        if self.sensor not in SENSORS:
            raise ValueError(f"unknown sensor {self.sensor!r}; choose one of {', '.join(SENSORS)}")
        if self.unit not in MM_PER_UNIT:
            raise ValueError(f"unknown unit {self.unit!r}; choose one of {', '.join(MM_PER_UNIT)}")
        pose = tuple(float(a) for a in self.max_pose_deg)
        checks = [
            (float(self.head_scale) > 0, "head_scale must be positive"),
            (0.0 <= float(self.skin_tone) <= 1.0, "skin_tone must be in [0, 1]"),
            (0.0 <= float(self.stubble) <= 1.0, "stubble must be in [0, 1]"),
            (0.0 <= float(self.fringe) < 1.0, "fringe must be in [0, 1)"),
            (len(pose) == 3 and min(pose) >= 0.0, "max_pose_deg must be three angles >= 0"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"variation {self.seed}: {msg}")
        light = self.light
        if isinstance(light, dict):
            light = BakedLight(**light)
        object.__setattr__(self, "light", light)
        object.__setattr__(self, "max_pose_deg", pose)

    @property
    def name(self) -> str:
        """The subject's name (``"ict-v17"``); it also keys the scans' random streams."""
        return f"{self.base}-v{self.seed}"

    def to_dict(self) -> dict:
        """JSON types only; :meth:`from_dict` gives the variation back."""
        d = asdict(self)
        d["max_pose_deg"] = list(self.max_pose_deg)
        if self.light is not None:
            d["light"] = dict(direction=list(self.light.direction), strength=self.light.strength)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Variation:
        """The inverse of :meth:`to_dict` (e.g. from ``synth.json``'s ``variation``)."""
        return cls(**d)


def draw_variation(seed: int) -> Variation:
    """A deterministic draw from ``np.random.default_rng(seed)``: same seed, same variation.

    Distribution (independent draws, in this order; each value is drawn whether it is used or not,
    so a trait's draw never shifts another's):

    ============== =======================================================================
    base           ``"builtin"`` with probability 1/6, else ``"ict"``
    identity_seed  uniform integer in [0, 2**31 - 1) (ICT only; None for builtin)
    identity_scale uniform in [0.6, 1.4] (ICT only; None for builtin)
    head_scale     uniform in [0.92, 1.08]
    skin_tone      uniform in [0, 1]
    glasses        30 %
    stubble        30 %: density uniform in [0.3, 1.0]; else 0
    makeup         25 %
    light          40 %: azimuth uniform in +-70 deg, elevation in [-10, 60] deg, strength in [0.3, 0.8]
    fringe         30 %: uniform in [0.15, 0.5]; else 0
    sensor         uniform over structure, realsense, kinect1, photogrammetry
    unit           uniform over mm, cm, m
    max_pose_deg   each angle uniform between today's default (8, 6, 4) and (25, 15, 8)
    ============== =======================================================================

    Floats are rounded (3 decimals, the light direction 4) so ``to_dict`` reads well.
    """
    rng = np.random.default_rng(int(seed))
    builtin = rng.random() < P_BUILTIN
    identity_seed = int(rng.integers(0, 2**31 - 1))
    identity_scale = _r3(rng.uniform(*IDENTITY_SCALE_RANGE))
    head_scale = _r3(rng.uniform(*HEAD_SCALE_RANGE))
    skin_tone = _r3(rng.uniform(0.0, 1.0))
    glasses = bool(rng.random() < P_GLASSES)
    stubble_on, stubble = rng.random() < P_STUBBLE, _r3(rng.uniform(*STUBBLE_RANGE))
    makeup = bool(rng.random() < P_MAKEUP)
    light_on = rng.random() < P_LIGHT
    az, el = np.radians(rng.uniform(*LIGHT_AZIMUTH_DEG)), np.radians(rng.uniform(*LIGHT_ELEVATION_DEG))
    strength = _r3(rng.uniform(*LIGHT_STRENGTH_RANGE))
    fringe_on, fringe = rng.random() < P_FRINGE, _r3(rng.uniform(*FRINGE_RANGE))
    sensor = POPULATION_SENSORS[int(rng.integers(len(POPULATION_SENSORS)))]
    unit = POPULATION_UNITS[int(rng.integers(len(POPULATION_UNITS)))]
    lo, hi = np.asarray(MAX_POSE_DEG), np.asarray(POSE_RANGE_MAX_DEG)
    pose = tuple(round(float(a), 1) for a in lo + rng.uniform(0.0, 1.0, 3) * (hi - lo))
    direction = np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
    light = BakedLight(tuple(round(float(x), 4) for x in direction), strength) if light_on else None
    return Variation(seed=int(seed), base="builtin" if builtin else "ict",
                     identity_seed=None if builtin else identity_seed,
                     identity_scale=None if builtin else identity_scale, head_scale=head_scale,
                     skin_tone=skin_tone, glasses=glasses, stubble=stubble if stubble_on else 0.0, makeup=makeup,
                     light=light, sensor=sensor, unit=unit, max_pose_deg=pose, fringe=fringe if fringe_on else 0.0)


def _r3(x) -> float:
    return round(float(x), 3)


# ---------------------------------------------------------------------------- the subject

def make_subject(variation: Variation, *, ict_dir=None) -> Subject:
    """The variation's subject: its base head, identity and head scale, with the albedo changes applied.

    Parameters
    ----------
    variation : Variation
    ict_dir : ICT-FaceKit folder (None: ``$SCANRIG_ICT_DIR`` or ``../shared/data/ict-facekit``).

    Returns
    -------
    Subject
        A new, frozen subject named :attr:`Variation.name` (the cached base subjects are not
        touched): vertices and expressions times ``head_scale`` (canonical frame, mm), the
        albedo (S, S, 3) float32 repainted; ``meta`` is the base's plus ``variation``,
        ``hairline_mm`` and ``fringe_line_mm``.

    Raises
    ------
    scanrig.errors.InputError
        ICT data missing (names the path).
    """
    if variation.base == "builtin":
        base = builtin_subject()
    else:
        base = ict_subject(str(ict_npz_path(ict_dir).parent), variation.identity_seed,
                           float(variation.identity_scale))
    s = float(variation.head_scale)
    vertices = np.asarray(base.vertices, np.float64) * s
    expressions = {k: np.asarray(v, np.float64) * s for k, v in base.expressions.items()}
    hairline = _hairline_mm(vertices, base.landmarks, s)
    line = _fringe_line(variation, vertices, base.landmarks)
    tex = _paint_albedo(variation, base, vertices, line)
    meta = dict(base.meta, variation=variation.to_dict(), hairline_mm=round(hairline, 3),
                fringe_line_mm=None if line is None else round(line, 3))
    subj = Subject(name=variation.name, vertices=vertices, faces=base.faces, uv=base.uv, albedo=tex,
                   landmarks=base.landmarks, skin=base.skin, face=base.face, expressions=expressions, meta=meta)
    subj.validate()
    return freeze(subj)


def _hairline_mm(vertices: np.ndarray, landmarks: np.ndarray, head_scale: float) -> float:
    """Canonical height (mm) of the frontal hairline the bases paint, for a head scaled by ``head_scale``."""
    return float(vertices[landmarks[list(BROWS)], 1].max() + HAIRLINE_ABOVE_BROWS_MM * head_scale)


def _fringe_line(variation: Variation, vertices: np.ndarray, landmarks: np.ndarray) -> float | None:
    """Canonical height (mm) of a variation's fringe, scans have no geometry above it: ``fringe`` of the
    forehead (brows to hairline) below the hairline of the scaled neutral ``vertices`` (M, 3) with
    landmark vertices ``landmarks`` (68,); None without a fringe."""
    if variation.fringe <= 0:
        return None
    brows = float(vertices[landmarks[list(BROWS)], 1].max())
    hairline = _hairline_mm(vertices, landmarks, float(variation.head_scale))
    return hairline - float(variation.fringe) * (hairline - brows)


def synthesize_variation(out_dir: str | Path, variation: Variation, *, expressions=None, ict_dir=None,
                         progress=None) -> SynthResult:
    """Write a variation's fused scans and ground truth: :func:`scanrig.synth.synthesize`'s layout.

    The scans use the variation's sensor, unit, seed and pose range, and lose their geometry
    above the fringe line (the subject's ``meta["fringe_line_mm"]``); the ground truth keeps the
    whole subject.  ``synth.json`` records ``variation`` (:meth:`Variation.to_dict`) and the
    subject's ``meta``.  ``expressions`` and ``progress`` are ``synthesize``'s.
    """
    subj = make_subject(variation, ict_dir=ict_dir)
    return synthesize(out_dir, subject=subj, expressions=expressions, sensor=variation.sensor, seed=variation.seed,
                      unit=variation.unit, max_pose_deg=variation.max_pose_deg,
                      hide_above_mm=subj.meta["fringe_line_mm"], extra_info=dict(variation=variation.to_dict()),
                      progress=progress)


# ---------------------------------------------------------------------------- albedo painting

@dataclass
class _Texels:
    """Every texel's point on the neutral skin (nearest skin texel for the uncovered ones).

    ``pos`` (S, S, 3) mm and ``nrm`` (S, S, 3) unit, canonical frame; ``skin`` (S, S) covered by skin
    triangles; ``paint`` (S, S): texels the changes may touch: those nearer to a skin texel than to a
    non-skin one (triangles with no skin vertex: eyes, teeth, mouth interior), and not within
    PAINT_MARGIN_PX of a non-skin texel, so bilinear lookups at those charts' borders keep their colour.
    Triangles joining skin to non-skin (seams across the atlas) count for neither.
    """

    pos: np.ndarray
    nrm: np.ndarray
    skin: np.ndarray
    paint: np.ndarray


def _texels(base: Subject, vertices: np.ndarray) -> _Texels:
    size = base.albedo.shape[1], base.albedo.shape[0]
    nrm = vertex_normals(vertices, base.faces)
    skin_f = base.face_is_skin
    skin, (pos, tn) = alb.rasterize_uv(base.uv, base.faces, size, [vertices, nrm], face_mask=skin_f)
    other, _ = alb.rasterize_uv(base.uv, base.faces, size, [], face_mask=~base.skin[base.faces].any(axis=1))
    other &= ~skin
    nearest_skin = alb.nearest_fill(skin.astype(np.float32), skin | other) > 0.5
    k = 2 * PAINT_MARGIN_PX + 1
    margin = cv2.dilate(other.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    tn /= np.maximum(np.linalg.norm(tn, axis=-1, keepdims=True), 1e-9)
    return _Texels(pos=alb.nearest_fill(pos, skin), nrm=alb.nearest_fill(tn, skin), skin=skin,
                   paint=nearest_skin & ~margin)


class _Canvas:
    """A frontal orthographic canvas (mm) around the landmarks; OpenCV draws on it in fixed point."""

    SHIFT = 4  # OpenCV's fractional bits: 1/16 pixel

    def __init__(self, lm: np.ndarray):
        self.lo = lm[:, :2].min(0) - CANVAS_MARGIN_MM
        self.hi = lm[:, :2].max(0) + CANVAS_MARGIN_MM
        self.w, self.h = (int(np.ceil(d / CANVAS_MM)) for d in self.hi - self.lo)

    def px(self, xy_mm: np.ndarray) -> np.ndarray:
        """Canvas pixels (x = column, y = row, centres at integers) of canonical (x, y) mm."""
        xy = np.asarray(xy_mm, np.float64)
        return np.stack([(xy[..., 0] - self.lo[0]) / CANVAS_MM - 0.5, (self.hi[1] - xy[..., 1]) / CANVAS_MM - 0.5], -1)

    def fixed(self, xy_mm: np.ndarray) -> np.ndarray:
        return np.round(self.px(xy_mm) * (1 << self.SHIFT)).astype(np.int32)

    def blank(self) -> np.ndarray:
        return np.zeros((self.h, self.w), np.uint8)

    def thickness(self, mm: float) -> int:
        return max(1, int(round(mm / CANVAS_MM)))

    def fill(self, img: np.ndarray, pts_mm: np.ndarray, value: int = 255) -> None:
        cv2.fillPoly(img, [self.fixed(pts_mm)], value, lineType=cv2.LINE_AA, shift=self.SHIFT)

    def line(self, img: np.ndarray, pts_mm: np.ndarray, width_mm: float, *, closed: bool = False) -> None:
        cv2.polylines(img, [self.fixed(pts_mm)], closed, 255, self.thickness(width_mm), lineType=cv2.LINE_AA,
                      shift=self.SHIFT)

    def sample(self, img: np.ndarray, texels: _Texels, *, feather_mm: float = 0.0) -> np.ndarray:
        """(S, S) float32 in [0, 1]: the canvas at every texel's frontal position."""
        f = img.astype(np.float32) / 255.0
        if feather_mm > 0:
            f = cv2.GaussianBlur(f, (0, 0), feather_mm / CANVAS_MM)
        return sample_texture(f, self.px(texels.pos[..., :2]).astype(np.float32))


def _paint_albedo(variation: Variation, base: Subject, vertices: np.ndarray, fringe_line: float | None) -> np.ndarray:
    """The base albedo with the variation's changes, in order: skin tone, stubble, make-up, fringe
    hair, glasses, light (each on a copy; the base's array is never written)."""
    tex = np.array(base.albedo, dtype=np.float32, copy=True)
    changes = (variation.skin_tone != BASE_SKIN_TONE or variation.stubble > 0 or variation.makeup
               or fringe_line is not None or variation.glasses or variation.light is not None)
    if not changes:
        return tex
    texels = _texels(base, vertices)
    lm = vertices[base.landmarks]
    canvas = _Canvas(lm)
    jaw_top_z = float(lm[[0, 16], 2].mean())
    front = (np.clip((texels.nrm[..., 2] - FRONT_NZ[0]) / (FRONT_NZ[1] - FRONT_NZ[0]), 0.0, 1.0)
             * (texels.pos[..., 2] > jaw_top_z - BEHIND_JAW_TOP_MM))
    if variation.skin_tone != BASE_SKIN_TONE:
        tex = _skin_tone(tex, float(variation.skin_tone))
    if variation.stubble > 0:
        rng = np.random.default_rng([int(variation.seed), _STREAM_STUBBLE])
        tex = _stubble(tex, texels, canvas, lm, float(variation.stubble), rng, jaw_top_z)
    if variation.makeup:
        tex = _makeup(tex, texels, canvas, lm, front)
    if fringe_line is not None:
        rng = np.random.default_rng([int(variation.seed), _STREAM_FRINGE])
        hairline = _hairline_mm(vertices, base.landmarks, float(variation.head_scale))
        tex = _fringe_hair(tex, texels, fringe_line, hairline, rng, jaw_top_z)
    if variation.glasses:
        tex = _glasses(tex, texels, canvas, lm, front, jaw_top_z)
    if variation.light is not None:
        tex = _light(tex, texels, base, vertices, variation.light)
    out = np.where(texels.paint[..., None], tex, base.albedo)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def _to_linear(c: np.ndarray) -> np.ndarray:
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def _to_srgb(c: np.ndarray) -> np.ndarray:
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055).astype(np.float32)


def _blend(tex: np.ndarray, colour: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    a = np.clip(alpha, 0.0, 1.0)[..., None].astype(np.float32)
    return tex * (1.0 - a) + np.asarray(colour, np.float32) * a


def _skin_tone(tex: np.ndarray, tone: float) -> np.ndarray:
    """Melanin-like change: the linear reflectance times ``exp(-m * MELANIN_SPECTRUM)``; the factor is
    the same for every texel, so the texture's relative detail is kept and the change is monotonic."""
    d = tone - BASE_SKIN_TONE
    m = d * (DARKEN_DENSITY if d > 0 else LIGHTEN_DENSITY)
    gain = np.exp(-m * MELANIN_SPECTRUM).astype(np.float32)
    return _to_srgb(_to_linear(tex) * gain)


def _lum(tex: np.ndarray) -> np.ndarray:
    return tex @ np.array([0.299, 0.587, 0.114], np.float32)


def _stubble(tex, texels: _Texels, canvas: _Canvas, lm, density: float, rng, jaw_top_z: float) -> np.ndarray:
    """Dark speckle and a shaved-beard shadow over the chin, upper lip and jaw."""
    centre = lm[30, :2]
    jaw = lm[list(JAW[2:15]), :2].copy()
    out_dir = jaw - centre
    jaw += STUBBLE_PAST_JAW_MM * out_dir / np.linalg.norm(out_dir, axis=1, keepdims=True)
    cheek_r = lm[48, :2] + STUBBLE_CHEEK * (lm[4, :2] - lm[48, :2])
    cheek_l = lm[54, :2] + STUBBLE_CHEEK * (lm[12, :2] - lm[54, :2])
    nose = lm[list(NOSE_BOTTOM), :2][::-1]  # 35 .. 31: the subject's left to right
    area = canvas.blank()
    canvas.fill(area, np.concatenate([jaw, cheek_l[None], nose, cheek_r[None]]))
    lips = canvas.blank()
    canvas.fill(lips, lm[list(OUTER_LIPS), :2])
    canvas.line(lips, lm[list(OUTER_LIPS), :2], 2 * STUBBLE_LIP_MARGIN_MM, closed=True)
    area[lips > 0] = 0
    facing = np.clip((texels.nrm[..., 2] + 0.5) / 0.3, 0.0, 1.0) * (texels.pos[..., 2] > jaw_top_z - BEHIND_JAW_TOP_MM)
    region = canvas.sample(area, texels, feather_mm=STUBBLE_FEATHER_MM) * facing * density
    shadow = 1.0 - region[..., None] * STUBBLE_SHADOW.astype(np.float32)
    hairs = rng.random(region.shape) < STUBBLE_COVER * region
    return _blend(tex * shadow, STUBBLE_RGB, hairs * STUBBLE_ALPHA)


def _tinted(tex: np.ndarray, colour: np.ndarray, region: np.ndarray) -> np.ndarray:
    """``colour`` modulated by the texture's own brightness over ``region`` (the detail kept)."""
    lum = _lum(tex)
    sel = region > 0.5
    ref = float(np.median(lum[sel])) if sel.any() else float(np.median(lum))
    return np.asarray(colour, np.float32) * np.clip(lum / max(ref, 1e-3), 0.0, 2.0)[..., None]


def _makeup(tex, texels: _Texels, canvas: _Canvas, lm, front) -> np.ndarray:
    """Lipstick over the lips, eye shadow between the upper lids and the brows, eyeliner on the lids."""
    lips = canvas.blank()
    canvas.fill(lips, lm[list(OUTER_LIPS), :2])
    canvas.fill(lips, lm[list(INNER_LIPS), :2], 0)
    lip_a = canvas.sample(lips, texels, feather_mm=0.6) * front
    tex = _blend(tex, _tinted(tex, LIPSTICK_RGB, lip_a), lip_a * LIPSTICK_ALPHA)
    shadow, liner = canvas.blank(), canvas.blank()
    for lid, brow in (((36, 37, 38, 39), ((17, 18), (19,), (20,), (21,))),
                      ((42, 43, 44, 45), ((22,), (23,), (24,), (25, 26)))):
        lid_xy = lm[list(lid), :2]
        brow_xy = np.stack([lm[list(b), :2].mean(0) for b in brow])
        top = lid_xy + EYESHADOW_REACH * (brow_xy - lid_xy)
        canvas.fill(shadow, np.concatenate([lid_xy, top[::-1]]))
        canvas.line(liner, lid_xy, EYELINER_MM)
    sh_a = canvas.sample(shadow, texels, feather_mm=EYESHADOW_FEATHER_MM) * front
    tex = _blend(tex, _tinted(tex, EYESHADOW_RGB, sh_a), sh_a * EYESHADOW_ALPHA)
    return _blend(tex, EYELINER_RGB, canvas.sample(liner, texels, feather_mm=0.3) * front * EYELINER_ALPHA)


def _glasses(tex, texels: _Texels, canvas: _Canvas, lm, front, jaw_top_z: float) -> np.ndarray:
    """Rims around both eyes, a bridge over the nose (frontal canvas) and the temple arms (a band at the
    rims' height on the sides of the head), in the frame colour."""
    frame = canvas.blank()
    lenses = []
    for eye, (outer, inner) in ((RIGHT_EYE, (36, 39)), (LEFT_EYE, (45, 42))):
        width = float(np.linalg.norm(lm[outer, :2] - lm[inner, :2]))
        c = lm[list(eye), :2].mean(0) - np.array([0.0, LENS_DROP * width])
        a, b = LENS_HALF_WIDTH * width, LENS_HALF_HEIGHT * width
        tilt = np.degrees(np.arctan2(lm[inner, 1] - lm[outer, 1], lm[inner, 0] - lm[outer, 0]))
        tilt = tilt if outer == 36 else tilt - 180.0
        one = 1 << _Canvas.SHIFT
        cv2.ellipse(frame, tuple(int(v) for v in canvas.fixed(c)), (int(round(a / CANVAS_MM * one)),
                    int(round(b / CANVAS_MM * one))), -tilt, 0, 360, 255, canvas.thickness(RIM_MM),
                    lineType=cv2.LINE_AA, shift=_Canvas.SHIFT)
        lenses.append((c, a, b))
    (cr, ar, br), (cl, al, bl) = lenses
    y_r, y_l = cr[1] + BRIDGE_HEIGHT * br, cl[1] + BRIDGE_HEIGHT * bl
    x_r, x_l = cr[0] + ar * np.sqrt(1 - BRIDGE_HEIGHT ** 2), cl[0] - al * np.sqrt(1 - BRIDGE_HEIGHT ** 2)
    t = np.linspace(0.0, 1.0, 9)
    bridge = np.stack([x_r + t * (x_l - x_r), y_r + t * (y_l - y_r) + BRIDGE_ARCH_MM * np.sin(np.pi * t)], -1)
    canvas.line(frame, bridge, RIM_MM)
    alpha = canvas.sample(frame, texels, feather_mm=0.3) * front
    # temple arms: from the lens's outer edge back to the ears, at the height of the rims' top part
    p = texels.pos
    for c, a, b, side in ((cr, ar, br, -1.0), (cl, al, bl, 1.0)):
        y_arm = c[1] + BRIDGE_HEIGHT * b
        x_edge = abs(c[0]) + a - RIM_MM
        band = np.clip(0.5 + (0.5 * ARM_MM - np.abs(p[..., 1] - y_arm)) / 0.3, 0.0, 1.0)
        arm = band * (side * p[..., 0] > x_edge) * (p[..., 2] > jaw_top_z - ARM_BEHIND_JAW_TOP_MM) * \
            (p[..., 2] < lm[list(RIGHT_EYE + LEFT_EYE), 2].max())
        alpha = np.maximum(alpha, arm)
    return _blend(tex, FRAME_RGB, alpha * FRAME_ALPHA)


def _fringe_hair(tex, texels: _Texels, line: float, hairline: float, rng, jaw_top_z: float) -> np.ndarray:
    """Hair colour (the subject's own, with strands) on the front of the head from a ragged edge
    FRINGE_BORDER_MM below the fringe line up to the hairline, so the scan's last rows under the
    fringe are hair."""
    p, n = texels.pos, texels.nrm
    top = texels.skin & (p[..., 1] > hairline + HAIR_SAMPLE_ABOVE_MM) & (n[..., 2] > 0.2)
    hair = np.median(tex[top], axis=0) if top.sum() > 100 else HAIR_RGB
    # 1-D noise along x (0.25 mm samples over +-200 mm): clumps for the edge, strands for the colour
    xs = np.arange(-200.0, 200.0, 0.25)
    clumps = cv2.GaussianBlur(rng.standard_normal((1, len(xs))).astype(np.float32), (0, 0), FRINGE_CLUMP_MM / 0.25)[0]
    clumps /= max(float(clumps.std()), 1e-6)
    strands = cv2.GaussianBlur(rng.standard_normal((1, len(xs))).astype(np.float32), (0, 0), 0.4 / 0.25)[0]
    strands /= max(float(strands.std()), 1e-6)
    edge = line - FRINGE_BORDER_MM + FRINGE_RAGGED_MM * np.interp(p[..., 0], xs, clumps)
    below = np.clip((p[..., 1] - edge) / 0.6 + 0.5, 0.0, 1.0)
    above = np.clip((hairline + FRINGE_BORDER_MM - p[..., 1]) / 3.0, 0.0, 1.0)
    a = below * above * (p[..., 2] > jaw_top_z - BEHIND_JAW_TOP_MM)
    col = np.asarray(hair, np.float32) * (1.0 + 0.12 * np.interp(p[..., 0], xs, strands))[..., None]
    return _blend(tex, col.astype(np.float32), a)


def _light(tex, texels: _Texels, base: Subject, vertices: np.ndarray, light: BakedLight) -> np.ndarray:
    """Lambert shading of the neutral's normals times a shadow-map visibility (cast shadows: the nose's,
    the brows' and the jaw's), in linear light."""
    ld = np.asarray(light.direction, np.float64)
    ld /= np.linalg.norm(ld)
    up = np.array([0.0, 1.0, 0.0]) if abs(ld[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(up, ld)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(ld, e1)
    # shadow map: the neutral seen from the light (orthographic), depth = distance along -light
    uv = np.stack([vertices @ e1, vertices @ e2], 1)
    lo = uv.min(0) - 2.0
    w, h = (int(np.ceil(d / SHADOW_MM)) + 1 for d in uv.max(0) + 2.0 - lo)

    def to_px(q):
        return np.stack([(q[..., 0] - lo[0]) / SHADOW_MM, (q[..., 1] - lo[1]) / SHADOW_MM], -1)

    gb = rasterize(to_px(uv), -(vertices @ ld), base.faces, width=w, height=h)
    depth = np.where(np.isfinite(gb.depth), gb.depth, 1e6).astype(np.float32)
    p, n = texels.pos.astype(np.float64), texels.nrm.astype(np.float64)
    ndl = np.clip(n @ ld, 0.0, None)
    d_tex = -(p @ ld)
    q = to_px(np.stack([p @ e1, p @ e2], -1))
    bias = SHADOW_BIAS_MM[0] + SHADOW_BIAS_MM[1] * (1.0 - ndl)
    vis = np.zeros(ndl.shape, np.float64)
    taps = [(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)]
    for dx, dy in taps:
        qq = q + np.array([dx, dy]) * SHADOW_PCF_MM / SHADOW_MM
        occluder = sample_texture(depth, qq.astype(np.float32))
        vis += np.clip(1.0 - (d_tex - occluder - bias) / SHADOW_RAMP_MM, 0.0, 1.0)
    vis /= len(taps)
    s = light.strength
    shade = (1.0 - s) + s * (LIGHT_AMBIENT + (1.0 - LIGHT_AMBIENT) * ndl * vis)
    return _to_srgb(_to_linear(tex) * shade[..., None].astype(np.float32))
