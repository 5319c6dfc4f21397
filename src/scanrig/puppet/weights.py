"""Expression weights in and out: files, live streams, name mapping, recordings.

Sources
-------
* :func:`read_weights`: a CSV or JSON of per-frame weights (an export of a phone
  face-tracking app such as Live Link Face's CSV, or scanrig's own recording).
* :class:`LiveListener`: a live stream on a local port, UDP and WebSocket on the
  same port number: Live Link Face packets (binary, see
  :func:`parse_live_link`) or JSON messages (:func:`parse_json_message`).

Both have their own modules, :mod:`scanrig.weight_files` and
:mod:`scanrig.livelink`; their public names are re-exported here.  This module
maps names and records.

Mapping
-------
:class:`NameMap` maps source names to the rig's expressions: by name, with
ARKit's spellings unified (:func:`scanrig.core.canonical_name`), an unsplit
source name driving both halves of a split rig expression (``mouthSmile`` ->
``mouthSmile_L`` and ``mouthSmile_R``) and the two sides of a source driving an
unsplit rig expression (their mean).  A mapping file overrides that (JSON
``{"source": "target"}``, ``{"source": ["t1", "t2"]}``,
``{"source": {"target": scale}}`` or ``{"source": null}`` to ignore it; or a CSV
``source,target[,scale]``).  A rig expression fed by several sources gets the
mean of ``scale * value``; results are clamped to [0, 1].

Recordings
----------
:class:`Recorder` collects (time, weights) per input frame and writes
``OUT.csv`` (``frame,time,<one column per rig expression>``) and ``OUT.glb``
(the rig with a ``weights`` animation, see :func:`add_weights_animation`).
"""

from __future__ import annotations

import csv
import io
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core import InputError, write_bytes, write_text
from ..core import canonical_name

__all__ = ["NameMap", "Recorder", "add_weights_animation", "load_mapping", "map_dict"]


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

    Attributes
    ----------
    matrix : (K, S) float32
        ``rig_weights = clip(matrix @ source_values, 0, 1)``.
    unused : list of str
        Source names that drive nothing.
    unfed : list of str
        Rig expressions no source drives.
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
        bad = []
        for j, src in enumerate(source_names):
            if src in mapping:
                targets = mapping[src] or {}
                for tgt, scale in targets.items():
                    k = find(tgt)
                    if k is None:
                        bad.append(tgt)
                    else:
                        m[k, j] += scale
                continue
            k = find(src)
            if k is not None:
                m[k, j] += 1.0
                continue
            c = canonical_name(src)
            halves = [canon.get(c + "left"), canon.get(c + "right")]
            if all(h is not None for h in halves):  # unsplit source, split rig
                for h in halves:
                    m[h, j] += 1.0
                continue
            base = re.sub(r"(left|right)$", "", c)
            if base != c and canon.get(base) is not None:  # sided source, unsplit rig: mean of the sides
                m[canon[base], j] += 1.0
        if bad:
            raise InputError(None, f"mapping names rig expressions that do not exist: {', '.join(sorted(set(bad)))} "
                             f"(the rig has: {', '.join(rig_names)})")
        counts = (m != 0).sum(axis=1, keepdims=True)
        self.matrix = (m / np.maximum(counts, 1)).astype(np.float32)
        self.unused = [s for j, s in enumerate(source_names) if not (m[:, j] != 0).any()]
        self.unfed = [n for k, n in enumerate(rig_names) if counts[k, 0] == 0]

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

@dataclass
class Recorder:
    """Collects one (time, weights) row per input frame."""

    names: list[str]
    times: list[float] = field(default_factory=list)
    rows: list[np.ndarray] = field(default_factory=list)

    def add(self, t: float, weights: np.ndarray) -> None:
        self.times.append(float(t))
        self.rows.append(np.clip(np.asarray(weights, np.float32).reshape(len(self.names)), 0.0, 1.0))

    @property
    def values(self) -> np.ndarray:
        return np.stack(self.rows) if self.rows else np.zeros((0, len(self.names)), np.float32)

    def write_csv(self, path: str | Path) -> None:

        lines = [",".join(["frame", "time", *self.names])]
        for i, (t, row) in enumerate(zip(self.times, self.rows)):
            lines.append(",".join([str(i), f"{t:.6f}", *(f"{v:.5f}" for v in row)]))
        write_text(path, "\n".join(lines) + "\n")

    def write(self, out: str | Path, rig_glb: bytes) -> tuple[Path, Path]:
        """Write ``OUT.csv`` and ``OUT.glb`` (``out`` with or without a suffix)."""

        out = Path(out)
        if out.suffix.lower() in (".glb", ".csv"):
            out = out.with_suffix("")
        csv_path, glb_path = Path(f"{out}.csv"), Path(f"{out}.glb")
        self.write_csv(csv_path)
        write_bytes(glb_path, add_weights_animation(rig_glb, self.times, self.values, names=self.names))
        return glb_path, csv_path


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
