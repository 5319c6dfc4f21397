"""The virtual subject: one person's neutral head, its albedo, landmarks and
expressions, in a canonical frame.

Canonical frame: millimetres, ``x`` towards the subject's left (the viewer's
right in a frontal view), ``y`` up, ``z`` out of the face, origin near the head
centre.  Expressions are full vertex arrays in the same topology.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

#: Expressions every subject provides (``smileBlink`` = smile + blink).
CORE_EXPRESSIONS = ("neutral", "jawOpen", "smile", "blink", "browsUp", "puff", "pucker", "mouthLeft", "sneer",
                    "smileBlink")


@dataclass
class Subject:
    """A virtual subject (see the module docstring for the frame).

    Attributes
    ----------
    name : str
    vertices : (M, 3) float64
        Neutral positions, canonical frame, millimetres.
    faces : (T, 3) int64
        Triangles, outward facing (counter-clockwise seen from outside).
    uv : (M, 2) float32
        Per-vertex texture coordinates into ``albedo`` (OBJ convention, v up).
    albedo : (S, S, 3) float32
        Diffuse colour in [0, 1] (sRGB values), no lighting baked in.
    landmarks : (68,) int64
        Vertex indices of the dlib / iBUG 68 landmarks.
    skin : (M,) bool
        Skin vertices (False for the mouth interior, teeth, eyeballs, eye sockets).
    face : (M,) bool
        Scoring region "face skin": forehead to chin, roughly ear to ear.
    expressions : dict name -> (M, 3) float64
        Vertex positions of each expression, including ``"neutral"``.
    meta : dict
        Free-form facts about how the subject was made (sizes, timings, seeds).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    albedo: np.ndarray
    landmarks: np.ndarray
    skin: np.ndarray
    face: np.ndarray
    expressions: dict[str, np.ndarray]
    meta: dict = field(default_factory=dict)

    @property
    def expression_names(self) -> list[str]:
        return list(self.expressions)

    @property
    def face_is_skin(self) -> np.ndarray:
        """(T,) bool: triangles whose three vertices are skin."""
        return self.skin[self.faces].all(axis=1)

    def expression(self, name: str) -> np.ndarray:
        """Vertex positions of expression ``name`` (ICT ``_L``/``_R`` and ARKit
        ``Left``/``Right`` spellings both accepted)."""
        return self.expressions[resolve_expression_name(name, self.expressions)]

    def select(self, names) -> list[str]:
        """Canonical names for ``names`` in the given order, neutral first if present.

        ``None``: the core set (:data:`CORE_EXPRESSIONS`, those the subject has);
        ``"all"``: every expression of the subject.
        """
        if names is None:
            out = [n for n in CORE_EXPRESSIONS if n in self.expressions]
        elif (isinstance(names, str) and names == "all") or (not isinstance(names, str) and list(names) == ["all"]):
            out = list(self.expressions)
        elif isinstance(names, str):
            out = [resolve_expression_name(names, self.expressions)]
        else:
            out = [resolve_expression_name(n, self.expressions) for n in names]
        seen: list[str] = []
        for n in out:
            if n not in seen:
                seen.append(n)
        if "neutral" in seen:
            seen.remove("neutral")
            seen.insert(0, "neutral")
        return seen

    def validate(self) -> None:
        """Raise ValueError when an array has the wrong shape, type or range."""
        m = len(self.vertices)
        checks = [
            (self.vertices.shape == (m, 3), "vertices must be (M, 3)"),
            (self.faces.ndim == 2 and self.faces.shape[1] == 3, "faces must be (T, 3)"),
            (self.faces.min() >= 0 and self.faces.max() < m, "faces index out of range"),
            (self.uv.shape == (m, 2), "uv must be (M, 2)"),
            (self.albedo.ndim == 3 and self.albedo.shape[2] == 3, "albedo must be (S, S, 3)"),
            (self.landmarks.shape == (68,), "landmarks must be (68,)"),
            (self.skin.shape == (m,) and self.skin.dtype == bool, "skin must be (M,) bool"),
            (self.face.shape == (m,) and self.face.dtype == bool, "face must be (M,) bool"),
            ("neutral" in self.expressions, "expressions must include 'neutral'"),
            (all(v.shape == (m, 3) for v in self.expressions.values()), "expressions must be (M, 3)"),
            (bool(np.all(self.face <= self.skin)), "face must be a subset of skin"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"subject {self.name!r}: {msg}")


def _norm_key(name: str) -> str:
    """Spelling-insensitive key: 'eyeBlinkLeft', 'eyeBlink_L', 'eye_blink_left' -> 'eyeblink_l'."""
    s = name.strip()
    s = re.sub(r"(?:_?)(Left|left|LEFT)$", "_L", s)
    s = re.sub(r"(?:_?)(Right|right|RIGHT)$", "_R", s)
    return s.replace("_", "").lower()


def resolve_expression_name(name: str, available) -> str:
    """The key of ``available`` meaning ``name``.

    Exact names first; then case/underscore-insensitive, with ``Left``/``Right``
    suffixes read as ``_L``/``_R``.

    Raises
    ------
    KeyError
        Listing the available names.
    """
    if name in available:
        return name
    key = _norm_key(name)
    for cand in available:
        if _norm_key(cand) == key:
            return cand
    raise KeyError(f"unknown expression {name!r}; available: {', '.join(available)}")


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit triangle normals (T, 3)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    ln = np.linalg.norm(fn, axis=1, keepdims=True)
    return fn / np.where(ln > 0, ln, 1.0)


def freeze(subject: Subject) -> Subject:
    """Make a subject's arrays read-only (cached subjects are shared)."""
    for arr in (subject.vertices, subject.faces, subject.uv, subject.albedo, subject.landmarks, subject.skin,
                subject.face, *subject.expressions.values()):
        arr.flags.writeable = False
    return subject
