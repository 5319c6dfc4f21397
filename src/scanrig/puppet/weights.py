"""Expression weights: name mapping and recordings.

Sources
-------
* :func:`read_weights` (:mod:`scanrig.puppet.weight_files`): a CSV or JSON of
  per-frame weights (an export of a phone face-tracking app such as Live Link
  Face's CSV, or scanrig's own recording), read strictly: a bad row is an error
  naming the file and the line.
* :class:`LiveListener` (:mod:`scanrig.puppet.livelink`): a live stream on a
  local port, UDP and WebSocket on the same port number: Live Link Face packets
  (binary, checked against the layout in :func:`check_live_link`) or JSON
  messages (:func:`parse_json_message`).

Mapping
-------
:class:`NameMap` maps source names to the rig's expressions: by name, with
ARKit's spellings unified (:func:`scanrig.core.canonical_name`), an unsplit
source name driving both halves of a split rig expression (``mouthSmile`` ->
``mouthSmile_L`` and ``mouthSmile_R``), the two sides of a source driving an
unsplit rig expression, and the built-in ARKit table for rig expressions named
after their scans (``blink`` <- ``EyeBlinkLeft`` and ``EyeBlinkRight``, ``puff``
<- ``CheekPuff``...; :data:`scanrig.core.COMMON_EXPRESSIONS`).  A mapping file
overrides that (JSON ``{"source": "target"}``, ``{"source": ["t1", "t2"]}``,
``{"source": {"target": scale}}`` or ``{"source": null}`` to ignore it; or a CSV
``source,target[,scale]``).  A rig expression fed by several sources gets the
mean of ``scale * value``; results are clamped to [0, 1].
:meth:`NameMap.summary` says which column drives what.

Recordings
----------
:class:`Recorder` collects (time, weights) per input frame and writes
``OUT.csv`` (``frame,time,<one column per rig expression, or per ARKit shape>``)
as the frames come, then ``OUT.glb`` (the rig with a ``weights`` animation, see
:func:`add_weights_animation`)."""

from __future__ import annotations

import csv
import io
import json
import os
import re
import time
from pathlib import Path

import numpy as np

from ..core import InputError, write_bytes, write_text
from ..core import ARKIT_NAMES, arkit_sources, canonical_name

__all__ = ["NameMap", "Recorder", "add_weights_animation", "arkit_matrix", "load_mapping", "map_dict"]


# --------------------------------------------------------------------------------------
# Name mapping
# --------------------------------------------------------------------------------------

def load_mapping(path: str | Path) -> dict[str, dict[str, float] | None]:
    """Read a mapping file (JSON or CSV, see the module docstring) as ``{source: {target: scale} | None}``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "mapping file not found")
    text = path.read_text(encoding="utf-8-sig")
    out: dict[str, dict[str, float] | None] = {}
    if path.suffix.lower() == ".json" or text.lstrip()[:1] == "{":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(path, f"not valid JSON ({exc})") from None
        if not isinstance(data, dict):
            raise InputError(path, 'a mapping must be an object: {"sourceName": "rigExpression", ...}')
        for src, tgt in data.items():
            if tgt is None:
                out[src] = None
            elif isinstance(tgt, str):
                out[src] = {tgt: 1.0}
            elif isinstance(tgt, list) and all(isinstance(t, str) for t in tgt):
                out[src] = {t: 1.0 for t in tgt}
            elif isinstance(tgt, dict) and all(isinstance(v, (int, float)) for v in tgt.values()):
                out[src] = {str(t): float(v) for t, v in tgt.items()}
            else:
                raise InputError(path, f"mapping for {src!r}: expected a name, a list of names, "
                                 "{name: scale} or null")
        return out
    for lineno, row in enumerate(csv.reader(io.StringIO(text)), 1):
        if not row or not row[0].strip() or row[0].strip().lower() == "source":
            continue
        try:
            src, tgt = row[0].strip(), row[1].strip()
            scale = float(row[2]) if len(row) > 2 and row[2].strip() else 1.0
        except (IndexError, ValueError):
            raise InputError(path, f"line {lineno}: expected source,target[,scale]") from None
        if tgt:
            out.setdefault(src, {})[tgt] = scale
        else:
            out[src] = None
    return out


class NameMap:
    """Maps source weight names onto a rig's expressions (see the module docstring).

    Each source column is matched, first rule that applies:

    1. the ``mapping`` file's entry for it (its spelling or any ARKit spelling of it):
       exactly its targets, or nothing for ``null``;
    2. a rig expression of the same name, any ARKit spelling (``EyeBlinkLeft`` = ``eyeBlink_L``);
    3. an unsplit source name driving both halves of a split rig expression
       (``mouthSmile`` -> ``mouthSmile_L`` and ``mouthSmile_R``);
    4. a sided source driving an unsplit rig expression (``MouthSmileLeft`` -> ``mouthSmile``);

    then every rig expression that no rule above feeds takes the ARKit shapes it stands for
    (:func:`scanrig.core.arkit_sources`): ``blink`` <- ``EyeBlinkLeft``, ``EyeBlinkRight``;
    ``smile`` <- ``MouthSmileLeft``, ``MouthSmileRight``; ``browsUp`` <- ``BrowInnerUp``,
    ``BrowOuterUpLeft``, ``BrowOuterUpRight``; ``puff`` <- ``CheekPuff``; ``sneer`` <-
    ``NoseSneerLeft``, ``NoseSneerRight``; and for a split rig each half its own side
    (``blink_L`` <- ``EyeBlinkLeft``).  Left is the subject's left in both ARKit and
    scanrig's split (:mod:`scanrig.masks`: ``_L`` is the half on the subject's left), so
    the sides are never swapped.  A rig expression the mapping file names as a target is
    fed by the mapping file only.

    A rig expression fed by several sources gets the **mean** of ``scale * value``: an
    unsplit ``blink`` is ``(EyeBlinkLeft + EyeBlinkRight) / 2``, so closing one eye half
    closes both (a split rig, ``blink_L``/``blink_R``, follows each eye).  The mean keeps
    a symmetric expression exact (both sides at 0.8 give 0.8) and, unlike the max, does not
    let one noisy side drive the whole face.  Results are clamped to [0, 1].

    Parameters
    ----------
    source_names : list of str
        The source's columns (a file's header, a message's names).
    rig_names : list of str
        The rig's expressions, in rig order.
    mapping : dict, optional
        ``{source: {target: scale} | None}`` as :func:`load_mapping` reads it.

    Attributes
    ----------
    matrix : (K, S) float32
        ``rig_weights = clip(matrix @ source_values, 0, 1)``.
    unused : list of str
        Source names that drive nothing.
    unfed : list of str
        Rig expressions no source drives.

    Raises
    ------
    InputError
        The mapping names a rig expression the rig does not have.
    """

    def __init__(self, source_names: list[str], rig_names: list[str], mapping: dict | None = None):
        self.source_names = list(source_names)
        self.rig_names = list(rig_names)
        exact = {n: k for k, n in enumerate(rig_names)}
        canon: dict[str, int | None] = {}
        for k, n in enumerate(rig_names):
            c = canonical_name(n)
            canon[c] = None if c in canon else k

        def find(name: str) -> int | None:
            return exact[name] if name in exact else canon.get(canonical_name(name))

        m = np.zeros((len(rig_names), len(source_names)), np.float64)
        mapping = mapping or {}
        mapping_canon = {canonical_name(k): v for k, v in mapping.items()}
        bad = []
        targeted: set[int] = set()
        in_mapping: list[dict | None | bool] = []
        for src in source_names:
            entry = mapping[src] if src in mapping else mapping_canon.get(canonical_name(src), False)
            in_mapping.append(entry)
            for tgt in (entry or {}) if entry is not False else {}:
                k = find(tgt)
                if k is None:
                    bad.append(tgt)
                else:
                    targeted.add(k)
        if bad:
            raise InputError(None, f"mapping names rig expressions that do not exist: {', '.join(sorted(set(bad)))} "
                             f"(the rig has: {', '.join(rig_names)})")
        for j, src in enumerate(source_names):
            entry = in_mapping[j]
            if entry is not False:
                for tgt, scale in (entry or {}).items():
                    m[find(tgt), j] += scale
                continue
            k = find(src)
            if k is not None:
                if k not in targeted:
                    m[k, j] += 1.0
                continue
            c = canonical_name(src)
            halves = [canon.get(c + "left"), canon.get(c + "right")]
            if all(h is not None for h in halves):  # unsplit source, split rig
                for h in halves:
                    if h not in targeted:
                        m[h, j] += 1.0
                continue
            base = re.sub(r"(left|right)$", "", c)
            if base != c and canon.get(base) is not None:  # sided source, unsplit rig: mean of the sides
                if canon[base] not in targeted:
                    m[canon[base], j] += 1.0
        free = {canonical_name(s): j for j, s in enumerate(source_names) if in_mapping[j] is False}
        for k, name in enumerate(rig_names):
            if k in targeted or (m[k] != 0).any():
                continue
            for shape in arkit_sources(name):  # rig expression standing for ARKit shapes
                j = free.get(canonical_name(shape))
                if j is not None:
                    m[k, j] += 1.0
        counts = (m != 0).sum(axis=1, keepdims=True)
        self.matrix = (m / np.maximum(counts, 1)).astype(np.float32)
        self.unused = [s for j, s in enumerate(source_names) if not (m[:, j] != 0).any()]
        self.unfed = [n for k, n in enumerate(rig_names) if counts[k, 0] == 0]
        self.mapping_unmatched = sorted(set(mapping) - set(source_names)
                                        - {k for k in mapping if canonical_name(k) in
                                           {canonical_name(s) for s in source_names}})

    def sources_of(self, expression: str) -> list[tuple[str, float]]:
        """The source columns that drive rig expression ``expression``, with their scale
        (before the mean over them)."""
        k = self.rig_names.index(expression)
        n = max(int((self.matrix[k] != 0).sum()), 1)
        return [(s, float(self.matrix[k, j]) * n) for j, s in enumerate(self.source_names) if self.matrix[k, j] != 0]

    def summary(self) -> str:
        """Which columns drive which expressions, which columns are unused and which expressions
        are unfed: the lines ``scanrig puppet`` prints at the start of every run."""
        fed = len(self.rig_names) - len(self.unfed)
        lines = [f"mapping: {len(self.source_names) - len(self.unused)} of {len(self.source_names)} source "
                 f"columns drive {fed} of {len(self.rig_names)} rig expressions"]
        width = max((len(n) for n in self.rig_names), default=0)
        for name in self.rig_names:
            src = self.sources_of(name)
            if not src:
                continue
            terms = [s if abs(sc - 1) < 1e-6 else f"{sc:g} * {s}" for s, sc in src]
            lines.append(f"  {name:<{width}} <- " + (terms[0] if len(terms) == 1 else f"mean({', '.join(terms)})"))
        if self.unfed:
            lines.append(f"  unfed expressions ({len(self.unfed)}, held at 0): {', '.join(self.unfed)}")
        if self.unused:
            lines.append(f"  unused columns ({len(self.unused)}): {', '.join(self.unused)}")
        if self.mapping_unmatched:
            lines.append(f"  mapping entries for columns this source does not have: "
                         f"{', '.join(self.mapping_unmatched)}")
        return "\n".join(lines)

    def apply(self, values: np.ndarray) -> np.ndarray:
        """(S,) or (N, S) source values to (K,) or (N, K) rig weights in [0, 1]."""
        v = np.nan_to_num(np.asarray(values, np.float32), nan=0.0)
        out = v @ self.matrix.T
        return np.clip(out, 0.0, 1.0).astype(np.float32)

    def apply_dict(self, weights: dict[str, float]) -> np.ndarray:
        index = {n: j for j, n in enumerate(self.source_names)}
        v = np.zeros(len(self.source_names), np.float32)
        for n, x in weights.items():
            if n in index:
                v[index[n]] = float(x)
        return self.apply(v)


def arkit_matrix(rig_names: list[str]) -> np.ndarray:
    """(52, K) bool: which rig expressions stand for each ARKit shape (rows in :data:`ARKIT_NAMES`
    order), the reverse of :class:`NameMap`'s ARKit rule, for recordings in ARKit names.

    An ARKit shape's weight is the **max** of the rig expressions standing for it (an unsplit
    ``blink`` gives both ``eyeBlinkLeft`` and ``eyeBlinkRight`` its weight; ``browsUp`` and a
    ``browInnerUp`` of the same rig both drive ``browInnerUp``), so reading such a recording
    back into the same rig (the mean of equal sides) gives back its weights; 0 for a shape no
    expression stands for.
    """
    index = {canonical_name(a): i for i, a in enumerate(ARKIT_NAMES)}
    out = np.zeros((len(ARKIT_NAMES), len(rig_names)), bool)
    for k, name in enumerate(rig_names):
        for shape in arkit_sources(name):
            out[index[canonical_name(shape)], k] = True
    return out


def map_dict(weights: dict[str, float], rig_names: list[str], mapping: dict | None = None,
             cache: dict | None = None) -> np.ndarray:
    """Rig weights (K,) for one ``{name: value}`` message (the NameMap is cached per name set)."""
    key = tuple(weights)
    nm = cache.get(key) if cache is not None else None
    if nm is None:
        nm = NameMap(list(weights), rig_names, mapping)
        if cache is not None:
            cache[key] = nm
    return nm.apply(np.array(list(weights.values()), np.float32))


# --------------------------------------------------------------------------------------
# Recording
# --------------------------------------------------------------------------------------

class Recorder:
    """Collects one (time, weights) row per frame; with ``out``, writes ``OUT.csv`` as they come.

    ``OUT.csv`` (``frame,time,<one column per name>``) is the recording's log: opened at the
    start, it gets the frames as whole lines, written and flushed to disk (``fsync``) at
    least every ``flush_seconds`` (:meth:`add`, and :meth:`tick` while no frame comes), so a
    crash or a kill loses at most that much.  It is written in place, not atomically, on
    purpose: what is on disk is always a readable weights file of the frames so far (a
    crashed session can be replayed with ``scanrig puppet RIG --weights OUT.csv --record
    OUT2``).  :meth:`finish` writes the rest and ``OUT.glb`` (atomically).

    Parameters
    ----------
    names : list of str
        The rig's expressions, the order of the weights given to :meth:`add`.
    out : path-like, optional
        ``OUT`` (with or without ``.csv``/``.glb``); None: keep the frames in memory only
        (:meth:`write` writes them).
    arkit : bool
        Write the CSV's columns as Apple's 52 ARKit shapes (:func:`arkit_matrix`, Swift
        spelling, Apple's order) instead of the rig's expressions; ``OUT.glb`` keeps the
        rig's morph targets either way.
    flush_seconds : float
        Longest time a frame waits in memory before it is on disk.

    Raises
    ------
    InputError
        ``OUT.csv`` cannot be created (no such folder, no permission).
    """

    def __init__(self, names: list[str], out: str | Path | None = None, *, arkit: bool = False,
                 flush_seconds: float = 1.0):
        self.names = list(names)
        self.times: list[float] = []
        self.rows: list[np.ndarray] = []
        self.arkit = arkit
        self._to_arkit = arkit_matrix(self.names) if arkit else None
        self.columns = list(ARKIT_NAMES) if arkit else self.names
        #: Rig expressions an ARKit recording cannot hold (no ARKit shape stands for them).
        self.not_recorded = ([n for k, n in enumerate(self.names) if not self._to_arkit[:, k].any()]
                             if arkit else [])
        self.flush_seconds = float(flush_seconds)
        self.csv_path = self.glb_path = None
        self._file = None
        self._pending: list[str] = []
        self._last_flush = time.monotonic()
        if out is not None:
            self.csv_path, self.glb_path = _recording_paths(out)
            try:
                self._file = open(self.csv_path, "wb", buffering=0)  # noqa: SIM115 - closed by finish()/close()
                self._write_lines([self._header()])
            except OSError as exc:
                raise InputError(self.csv_path, f"cannot be written ({exc.strerror or exc})") from None

    def _header(self) -> str:
        return ",".join(["frame", "time", *self.columns])

    def _line(self, i: int, t: float, row: np.ndarray) -> str:
        if self._to_arkit is not None:
            row = (self._to_arkit * row[None, :]).max(axis=1)
        return ",".join([str(i), f"{t:.6f}", *(f"{v:.5f}" for v in row)])

    def _write_lines(self, lines: list[str]) -> None:
        # one write of whole lines, then to disk: the file never ends in half a frame
        self._file.write(("\n".join(lines) + "\n").encode("utf-8"))
        os.fsync(self._file.fileno())
        self._last_flush = time.monotonic()

    def add(self, t: float, weights: np.ndarray) -> None:
        """Record one frame: ``t`` seconds, (K,) weights in rig order (clamped to [0, 1])."""
        row = np.clip(np.asarray(weights, np.float32).reshape(len(self.names)), 0.0, 1.0)
        self.times.append(float(t))
        self.rows.append(row)
        if self._file is not None:
            self._pending.append(self._line(len(self.rows) - 1, float(t), row))
            self.tick()

    def tick(self) -> None:
        """Write the frames waiting in memory if the oldest has waited ``flush_seconds``."""
        if self._pending and time.monotonic() - self._last_flush >= self.flush_seconds:
            self.flush()

    def flush(self) -> None:
        """Write every frame received so far to ``OUT.csv`` (and to disk)."""
        if self._file is not None and self._pending:
            self._write_lines(self._pending)
            self._pending = []

    def close(self) -> None:
        """Flush and close ``OUT.csv`` without writing ``OUT.glb`` (an aborted run keeps its frames)."""
        if self._file is not None:
            try:
                self.flush()
            finally:
                self._file.close()
                self._file = None

    def finish(self, rig_glb: bytes) -> tuple[Path, Path]:
        """Flush and close ``OUT.csv``, write ``OUT.glb`` (atomically); returns (glb, csv) paths.

        Raises
        ------
        InputError
            No frame was recorded (``OUT.csv`` is removed: it would hold a header only).
        """
        self.close()
        if not self.rows:
            if self.csv_path is not None:
                self.csv_path.unlink(missing_ok=True)
            raise InputError(None, "nothing to record: no frames came in")
        write_bytes(self.glb_path, add_weights_animation(rig_glb, self.times, self.values, names=self.names))
        return self.glb_path, self.csv_path

    @property
    def values(self) -> np.ndarray:
        """(N, K) float32: the recorded weights, in rig order."""
        return np.stack(self.rows) if self.rows else np.zeros((0, len(self.names)), np.float32)

    def write_csv(self, path: str | Path) -> None:
        """Write all frames as one CSV (atomically), in the recorder's column names."""
        lines = [self._header()] + [self._line(i, t, row) for i, (t, row) in enumerate(zip(self.times, self.rows))]
        write_text(path, "\n".join(lines) + "\n")

    def write(self, out: str | Path, rig_glb: bytes) -> tuple[Path, Path]:
        """Write ``OUT.csv`` and ``OUT.glb`` at once from memory (``out`` with or without a suffix)."""
        csv_path, glb_path = _recording_paths(out)
        self.write_csv(csv_path)
        write_bytes(glb_path, add_weights_animation(rig_glb, self.times, self.values, names=self.names))
        return glb_path, csv_path


def _recording_paths(out: str | Path) -> tuple[Path, Path]:
    """``(OUT.csv, OUT.glb)`` for ``OUT``, ``OUT.csv`` or ``OUT.glb``."""
    out = Path(out)
    if out.suffix.lower() in (".glb", ".csv"):
        out = out.with_suffix("")
    return Path(f"{out}.csv"), Path(f"{out}.glb")


def add_weights_animation(glb: bytes, times, weights, *, names: list[str] | None = None,
                          name: str = "puppet") -> bytes:
    """A copy of a GLB with a morph-weights animation on its morph-target mesh's node.

    Parameters
    ----------
    glb : bytes
        The rig's GLB (one mesh with morph targets; ``mesh.extras.targetNames``).
    times : (N,) seconds
        Made strictly increasing if needed (glTF requires it).
    weights : (N, K)
        Per-frame weights; columns in ``names`` order (default: the GLB's target order).
    names : list of str, optional
        Column names, matched to ``targetNames``.

    Raises
    ------
    ValueError
        If the GLB has no morph-target mesh, or names do not match its targets.
    """
    from pygltflib import (
        GLTF2,
        Accessor,
        Animation,
        AnimationChannel,
        AnimationChannelTarget,
        AnimationSampler,
        BufferView,
    )  # heavy: pygltflib, only when writing glTF

    g = GLTF2.load_from_bytes(glb)
    node_idx = mesh_idx = None
    for i, node in enumerate(g.nodes):
        if node.mesh is not None and g.meshes[node.mesh].primitives[0].targets:
            node_idx, mesh_idx = i, node.mesh
            break
    if node_idx is None:
        raise ValueError("the GLB has no mesh with morph targets to animate")
    k = len(g.meshes[mesh_idx].primitives[0].targets)
    w = np.asarray(weights, np.float32).reshape(len(times), -1)
    if names is not None:
        target_names = list((g.meshes[mesh_idx].extras or {}).get("targetNames") or [])
        if len(target_names) != k:
            raise ValueError("the GLB's mesh.extras.targetNames does not name every morph target")
        col = {n: j for j, n in enumerate(names)}
        missing = [n for n in target_names if n not in col]
        if missing:
            raise ValueError(f"no weights for morph target(s) {', '.join(missing)}")
        w = w[:, [col[n] for n in target_names]]
    if w.shape[1] != k:
        raise ValueError(f"{w.shape[1]} weight columns for {k} morph targets")
    t = np.asarray(times, np.float64).reshape(-1)
    if len(t) == 0:
        raise ValueError("no frames to animate")
    t = t - t[0]
    for i in range(1, len(t)):  # strictly increasing
        if t[i] <= t[i - 1]:
            t[i] = t[i - 1] + 1e-4
    t32 = t.astype(np.float32)
    for i in range(1, len(t32)):
        if t32[i] <= t32[i - 1]:
            t32[i] = np.nextafter(t32[i - 1], np.float32(np.inf))
    blob = bytearray(g.binary_blob() or b"")
    blob += b"\0" * (-len(blob) % 4)

    def view(data: bytes) -> int:
        g.bufferViews.append(BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data)))
        blob.extend(data)
        blob.extend(b"\0" * (-len(blob) % 4))
        return len(g.bufferViews) - 1

    a_in = len(g.accessors)
    g.accessors.append(Accessor(bufferView=view(t32.tobytes()), componentType=5126, count=len(t32), type="SCALAR",
                                min=[float(t32[0])], max=[float(t32[-1])], name=f"{name}_time"))
    a_out = len(g.accessors)
    g.accessors.append(Accessor(bufferView=view(np.clip(w, 0, 1).astype("<f4").tobytes()), componentType=5126,
                                count=int(w.size), type="SCALAR", name=f"{name}_weights"))
    g.animations.append(Animation(
        name=name,
        samplers=[AnimationSampler(input=a_in, output=a_out, interpolation="LINEAR")],
        channels=[AnimationChannel(sampler=0, target=AnimationChannelTarget(node=node_idx, path="weights"))]))
    g.buffers[0].byteLength = len(blob)
    g.set_binary_blob(bytes(blob))
    return b"".join(g.save_to_bytes())
