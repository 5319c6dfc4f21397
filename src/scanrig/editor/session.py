"""The editor's state: per expression its edits, their undo history, and the re-solve.

An :class:`EditorSession` plans a build of SCANS_DIR (:func:`scanrig.pipeline.plan_build`) at an
interactive map resolution, computes (or reads from its cache) the neutral once
(:func:`scanrig.pipeline.run_neutral`), and per expression, on first use, the stages that edits
cannot change (landmarks, unit, rigid alignment, unwrap).  A *re-solve* then runs only what the
edits change: the correspondence (:func:`scanrig.correspond.correspond`), the rigid refinement
from it and the shape extraction, the same calls in the same order as
:func:`scanrig.pipeline.run_expression` (a test checks that both give the same shape).

Edits are held as the edits file's own JSON document (:func:`scanrig.correspond.load_edits`:
normalised map coordinates ``u = (x + 0.5) / W``, ``v = (y + 0.5) / H``, ``v`` down) and every
change is validated by that loader, so what the editor accepts is what ``scanrig build`` reads.
Hand-moved expression landmarks are held in the expression's own map pixels ``(x, y)`` and saved
as ``<name>.landmarks.json`` in the scan's frame and unit (lifted through the expression's
position map and the inverse of its alignment), which always wins over detection in a build;
moving landmarks re-runs the alignment and unwrap too, as the build will.

Nothing is written into SCANS_DIR but ``<name>.edits.json`` and ``<name>.landmarks.json``, and
only by :meth:`EditorSession.save`, atomically (:func:`scanrig.core.write_text`).
"""

from __future__ import annotations

import copy
import json
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import correspond, landmarks, unwrap
from ..core import InputError, N_LANDMARKS, ScanrigError, sample_map_valid, transform_points, write_text
from ..pipeline import (BuildOptions, NeutralStage, PreparedExpression, plan_build, prepare_expression,
                        run_neutral, solve_expression)
from ..scans import load_scan

__all__ = ["DEFAULT_RESOLUTION", "EditorSession", "ExpressionState", "Solve", "empty_edits"]

#: Map side (px) the editor solves at by default: the build's own, so the page shows what the build will
#: make.  A re-solve takes ~0.6 s there on 2 cores, ~0.35 s at 512 (``benchmarks/bench_editor.py``);
#: edits are resolution-independent (normalised), so a build at any resolution reads them.
DEFAULT_RESOLUTION = 1024

_HISTORY_LIMIT = 200


def empty_edits() -> dict:
    """An edits document with nothing in it (the edits file's JSON layout)."""
    return {"occlusion": {"source": [], "target": []}, "pins": []}


@dataclass
class Solve:
    """One expression's correspondence and extraction, as the page shows it.

    Attributes
    ----------
    source_xy : (H, W, 2) float32
        Per neutral pixel the expression map pixel ``(x, y)`` of the same skin (NaN: none).
    confidence : (H, W) float32
        Flow confidence in [0, 1], zero inside painted target occlusions.
    warped : FaceMaps
        The expression in the neutral's UV (after the rigid refinement), head frame, mm.
    shape_mm : (V, 3) float64
        The artist mesh's vertices for this expression, head frame, mm (before the build's
        rig-wide delta cleaning).
    filled : (V,) bool
        Vertices filled from their neighbours' displacement (no trusted data under them).
    stats : dict
        ``Correspondence.stats`` plus the refinement's figures.
    seconds : float
        Wall time of the re-solve (correspondence, refinement, extraction).
    """

    source_xy: np.ndarray
    confidence: np.ndarray
    warped: unwrap.FaceMaps
    shape_mm: np.ndarray
    filled: np.ndarray
    stats: dict
    seconds: float



@dataclass
class ExpressionState:
    """One expression in the editor.

    Attributes
    ----------
    name : str
    edits_path, landmarks_path : Path
        The files :meth:`EditorSession.save` writes (``SCANS_DIR/<name>.edits.json`` and
        ``<name>.landmarks.json``).
    history : list of dict
        Edit states, each ``{"edits": <edits file JSON>, "landmarks": None | [[x, y] | None] * 68}``
        (landmarks: None = as detected or as in the landmarks file; else every expression landmark
        in its own map pixels); ``history[index]`` is the current one.
    failure : ScanrigError or None
        Why this expression cannot be edited (a bad edits file: its :class:`InputError`, naming the
        file and the entry); cleared by :meth:`EditorSession.reload` once the file is fixed.
    """

    name: str
    edits_path: Path
    landmarks_path: Path
    history: list = field(default_factory=list)
    index: int = 0
    saved_index: int | None = 0
    failure: ScanrigError | None = None
    base: PreparedExpression | None = None  # prepared with the landmarks as detected or as in the landmarks file
    prepared: PreparedExpression | None = None
    prepared_for: str | None = None  # JSON of the landmarks state the preparation used
    solve: Solve | None = None
    solves: int = 0  # re-solves run so far (the page's image version)
    solved_for: str | None = None  # JSON of the state the solve used

    @property
    def current(self) -> dict:
        return self.history[self.index]

    @property
    def error(self) -> str | None:
        """:attr:`failure`'s message (file first), or None."""
        return None if self.failure is None else str(self.failure)

    @property
    def dirty(self) -> bool:
        return self.saved_index != self.index


class EditorSession:
    """Per-expression edit state of one scans folder, and the re-solve.

    Parameters
    ----------
    scans_dir : path-like
        The scans folder (``scanrig build``'s input); only edits and landmarks files are written there.
    resolution : int
        Map side of the interactive solves (128..8192; default :data:`DEFAULT_RESOLUTION`).
    neutral : str
        Name of the neutral scan.
    work_dir : path-like, optional
        Where the neutral and the expressions' stages are cached between sessions; by default a
        temporary folder removed by :meth:`close`.  Never the scans folder.
    detector : LandmarkDetector, optional
        As for :func:`scanrig.pipeline.build` (default dlib's).

    Raises
    ------
    InputError
        Bad scans folder or options (:func:`scanrig.pipeline.plan_build`), a bad neutral.
    """

    def __init__(self, scans_dir, *, resolution: int = DEFAULT_RESOLUTION, neutral: str = "neutral",
                 work_dir=None, detector=None):
        self.scans_dir = Path(scans_dir)
        if work_dir is not None and Path(work_dir).resolve().is_relative_to(self.scans_dir.resolve()):
            raise InputError(work_dir, "the editor's work folder must be outside the scans folder: only edits "
                             "and landmarks files are written there")
        self._own_work = work_dir is None
        self.work_dir = Path(tempfile.mkdtemp(prefix="scanrig-edit-")) if work_dir is None else Path(work_dir)
        self.lock = threading.RLock()
        try:
            self.options = BuildOptions(neutral=neutral, resolution=int(resolution), use_cache=True)
            self.plan = plan_build(self.scans_dir, self.work_dir, self.options, detector=detector)
            self.neutral: NeutralStage = run_neutral(self.plan)
        except BaseException:
            self.close()
            raise
        self.names = [n for n in self.plan.paths if n != neutral]
        self.expressions: dict[str, ExpressionState] = {}
        for name in self.names:
            path = self.plan.paths[name]
            st = ExpressionState(name=name, edits_path=path.with_name(f"{path.stem}{correspond.EDITS_SUFFIX}"),
                                 landmarks_path=landmarks.manual_landmarks_path(path))
            self._read_files(st)
            self.expressions[name] = st

    # -- lifetime -------------------------------------------------------------------------------
    def close(self) -> None:
        """Remove the temporary work folder (when the session made it)."""
        if self._own_work:
            shutil.rmtree(self.work_dir, ignore_errors=True)

    def __enter__(self) -> EditorSession:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the maps."""
        return tuple(self.neutral.maps.valid.shape)

    def get(self, name: str) -> ExpressionState:
        """The state of expression ``name``; KeyError when there is none."""
        return self.expressions[name]

    # -- files ----------------------------------------------------------------------------------
    def _read_files(self, st: ExpressionState) -> None:
        st.failure = None
        doc = empty_edits()
        try:
            if st.edits_path.is_file():
                correspond.load_edits(st.edits_path)  # the build's own validation
                doc = _normalised_doc(json.loads(st.edits_path.read_text(encoding="utf-8")))
            if st.landmarks_path.is_file():
                landmarks.load_manual_landmarks(st.landmarks_path)
        except InputError as exc:
            st.failure = exc
        st.history = [{"edits": doc, "landmarks": None}]
        st.index, st.saved_index = 0, 0
        st.base = st.prepared = st.solve = None
        st.prepared_for = st.solved_for = None

    def reload(self, name: str) -> ExpressionState:
        """Read expression ``name``'s edits and landmarks files again, dropping unsaved edits and history."""
        with self.lock:
            st = self.get(name)
            self._read_files(st)
            return st

    def save(self, name: str) -> list[Path]:
        """Write expression ``name``'s current edits to the files ``scanrig build`` reads, atomically.

        ``<name>.edits.json`` always (validated by :func:`scanrig.correspond.parse_edits` first);
        ``<name>.landmarks.json`` only when landmarks were moved, added or deleted: each landmark
        lifted from the expression's map onto its surface, then into the scan's frame and unit.

        Returns
        -------
        list of Path
            The files written.

        Raises
        ------
        InputError
            The edits do not validate (naming the edits file and the entry), or a moved
            landmark lies where the expression's map has no surface (naming the landmarks file).
        """
        with self.lock:
            st = self.get(name)
            if st.failure is not None:
                raise st.failure
            state = st.current
            self.edits_of(name, state["edits"])
            written = []
            lm_text = None
            if state["landmarks"] is not None:
                lm_text = landmarks.landmarks_to_json(self._scan_landmarks(st, state["landmarks"]))
            write_text(st.edits_path, json.dumps(state["edits"], indent=1) + "\n")
            written.append(st.edits_path)
            if lm_text is not None:
                write_text(st.landmarks_path, lm_text)
                written.append(st.landmarks_path)
            st.saved_index = st.index
            return written

    def _scan_landmarks(self, st: ExpressionState, points_xy: list) -> landmarks.Landmarks:
        """Map-pixel landmarks of the expression (its own UV) -> scan frame and unit (through the
        alignment of the landmarks as detected, or as in the file)."""
        prep = self._prepare(st, None)
        xy = np.array([p if p is not None else [np.nan, np.nan] for p in points_xy], np.float64)
        known = np.isfinite(xy).all(axis=1)
        same = known & prep.landmarks.valid & (np.abs(np.nan_to_num(xy - _map_landmarks(prep), nan=1.0)) < 1e-6).all(1)
        pos, ok = sample_map_valid(prep.maps.position, prep.maps.valid, np.nan_to_num(xy))
        # a point beside a hole: the nearest pixel's surface point
        h, w = prep.maps.valid.shape
        near = np.clip(np.rint(np.nan_to_num(xy)).astype(int), 0, [w - 1, h - 1])
        near_ok = prep.maps.valid[near[:, 1], near[:, 0]]
        pos = np.where((~ok & near_ok)[:, None], prep.maps.position[near[:, 1], near[:, 0]], pos)
        ok = ok | near_ok
        bad = np.flatnonzero(known & ~same & ~ok)
        if bad.size:
            raise InputError(st.landmarks_path, f"landmark(s) {', '.join(map(str, bad[:8]))} lie where the scan "
                             f"{st.name} has no surface: move them onto the face")
        scan_mm = transform_points(np.linalg.inv(prep.alignment.matrix), pos)
        pts = np.where(known[:, None], scan_mm / prep.mm_per_unit, np.nan)
        pts[same] = prep.landmarks.points[same]  # untouched landmarks exactly as detected (or as in the file)
        return landmarks.Landmarks(points=pts, valid=known, image_points=np.full((N_LANDMARKS, 2), np.nan),
                                   source="manual")

    # -- edits and history ----------------------------------------------------------------------
    def edits_of(self, name: str, doc: dict) -> correspond.Edits:
        """``doc`` (the edits file's JSON) validated by :func:`scanrig.correspond.parse_edits` (the build's rules).

        Raises
        ------
        InputError
            Naming expression ``name``'s edits file and the offending entry.
        """
        return correspond.parse_edits(doc, self.get(name).edits_path)

    def apply(self, name: str, *, edits: dict | None = None, landmarks_xy: list | None = None) -> ExpressionState:
        """Make a new edit state the current one (one undo step), dropping any redo states.

        Parameters
        ----------
        name : str
        edits : dict, optional
            The whole edits document (the edits file's JSON); unchanged when None.
        landmarks_xy : list, optional
            68 entries ``[x, y]`` (expression map pixels) or None (no landmark); unchanged when None.

        Raises
        ------
        InputError
            Bad edits (naming the edits file and the entry) or landmarks (naming the landmarks file).
        """
        with self.lock:
            st = self.get(name)
            if st.failure is not None:
                raise st.failure
            new = copy.deepcopy(st.current)
            if edits is not None:
                self.edits_of(name, edits)
                new["edits"] = _normalised_doc(edits)
            if landmarks_xy is not None:
                new["landmarks"] = self._checked_landmarks(st, landmarks_xy)
            if new == st.current:
                return st
            del st.history[st.index + 1:]
            if st.saved_index is not None and st.saved_index > st.index:
                st.saved_index = None  # the saved state is gone from the history
            st.history.append(new)
            if len(st.history) > _HISTORY_LIMIT:
                st.history.pop(0)
                st.saved_index = None if not st.saved_index else st.saved_index - 1
            st.index = len(st.history) - 1
            return st

    def _checked_landmarks(self, st: ExpressionState, points: list) -> list:
        h, w = self.shape
        if not isinstance(points, list) or len(points) != N_LANDMARKS:
            raise InputError(st.landmarks_path, f"landmarks: expected a list of {N_LANDMARKS} entries [x, y] or null")
        out = []
        for i, p in enumerate(points):
            if p is None:
                out.append(None)
                continue
            ok = (isinstance(p, list) and len(p) == 2 and all(isinstance(c, (int, float)) and not isinstance(c, bool)
                                                             for c in p))
            if not ok or not (np.isfinite(p).all() and -0.5 <= p[0] <= w - 0.5 and -0.5 <= p[1] <= h - 0.5):
                raise InputError(st.landmarks_path, f"landmark {i}: {json.dumps(p)[:60]} is not a point [x, y] "
                                 f"inside the {w}x{h} map")
            out.append([float(p[0]), float(p[1])])
        return out

    def undo(self, name: str) -> ExpressionState:
        """Step back one edit state (no-op at the first)."""
        with self.lock:
            st = self.get(name)
            st.index = max(0, st.index - 1)
            return st

    def redo(self, name: str) -> ExpressionState:
        """Step forward one edit state (no-op at the last)."""
        with self.lock:
            st = self.get(name)
            st.index = min(len(st.history) - 1, st.index + 1)
            return st

    # -- the stages -----------------------------------------------------------------------------
    def _prepare(self, st: ExpressionState, landmarks_xy: list | None) -> PreparedExpression:
        """Landmarks, unit, rigid alignment and unwrap of the expression (cached per landmarks state):
        :func:`scanrig.pipeline.prepare_expression`, with the edited landmarks when there are any."""
        if st.base is None:  # the scan as detected (or its landmarks file): read once
            scan = load_scan(self.plan.paths[st.name], name=st.name)
            st.base = prepare_expression(scan, self.neutral, detector=self.plan.detector)
        if landmarks_xy is None:
            return st.base
        key = json.dumps(landmarks_xy)
        if st.prepared is None or st.prepared_for != key:
            points = self._scan_landmarks(st, landmarks_xy)
            st.prepared = prepare_expression(st.base.scan, self.neutral, detector=self.plan.detector, points=points)
            st.prepared_for = key
        return st.prepared

    def prepared(self, name: str):
        """Expression ``name``'s maps before correspondence and its landmarks (computed on first use).

        Returns
        -------
        maps : FaceMaps
            The expression in its own cylindrical UV (the neutral's cylinder), head frame, mm.
        landmarks_xy : (68, 2) float64
            Its landmarks in map pixels, NaN where not found.
        usable : (68,) bool
            Landmarks the pre-warp uses (found in both scans, no alignment outlier).
        """
        with self.lock:
            st = self._editable(name)
            prep = self._prepare(st, st.current["landmarks"])
            return prep.maps, _map_landmarks(prep), prep.usable

    def _editable(self, name: str) -> ExpressionState:
        st = self.get(name)
        if st.failure is not None:
            raise st.failure
        return st

    def solve(self, name: str) -> Solve:
        """Re-solve expression ``name`` with its current edits: correspondence, refinement, extraction.

        Reuses the neutral and the expression's prepared maps; runs again only when the edits
        changed since the last solve.

        Raises
        ------
        InputError, StageError
            The expression's files are bad, or a stage cannot process it (naming the scan).
        """
        with self.lock:
            st = self._editable(name)
            state = st.current
            key = json.dumps(state, sort_keys=True)
            if st.solve is not None and st.solved_for == key:
                return st.solve
            t0 = time.perf_counter()
            prep = self._prepare(st, state["landmarks"])
            edits = self.edits_of(name, state["edits"])
            st.solve = self._solve(prep, edits)
            st.solve.seconds = time.perf_counter() - t0  # with the preparation when the landmarks changed
            st.solves += 1
            st.solved_for = key
            return st.solve

    def _solve(self, prep: PreparedExpression, edits: correspond.Edits) -> Solve:
        """The build's stages 5-7 (:func:`scanrig.pipeline.solve_expression`) on prepared maps."""
        t0 = time.perf_counter()
        res = solve_expression(prep, self.neutral, edits=None if edits.is_empty else edits, options=self.options)
        corr = res.correspondence
        return Solve(source_xy=corr.source_xy, confidence=corr.confidence, warped=res.warped,
                     shape_mm=res.vertices_mm, filled=np.asarray(res.filled, bool), stats=dict(corr.stats),
                     seconds=time.perf_counter() - t0)


def _map_landmarks(prep: PreparedExpression) -> np.ndarray:
    """(68, 2) the expression's landmarks in its map, pixels; NaN where not found."""
    return np.where(prep.landmarks.valid[:, None], prep.landmarks_xy, np.nan)


def _normalised_doc(doc: dict) -> dict:
    """The edits document with both top-level keys and both occlusion sides present, numbers as floats."""
    occ = doc.get("occlusion", {}) or {}
    return {"occlusion": {side: [[[float(c) for c in p] for p in poly] for poly in occ.get(side, [])]
                          for side in ("source", "target")},
            "pins": [{"source": [float(c) for c in pin["source"]], "target": [float(c) for c in pin["target"]]}
                     for pin in doc.get("pins", [])]}
