"""Benchmark: Rig.evaluate for 50 expressions x 15k vertices, and Rig.texture at 1024x1024.

Run: .venv/bin/python benchmarks/bench_runtime.py  (prints one JSON object)
"""

from __future__ import annotations

import json
import time

import numpy as np

from scanrig.masks import MaskSet
from scanrig.rig import Rig


def main(k: int = 50, v: int = 15000, size: int = 1024, repeats: int = 2000) -> dict:
    rng = np.random.default_rng(0)
    neutral = rng.normal(size=(v, 3)).astype(np.float32)
    shapes = (neutral + 0.01 * rng.normal(size=(k, v, 3))).astype(np.float32)
    vm = rng.uniform(size=(k, v)).astype(np.float32)
    masks = MaskSet(regions=["all"], images=np.ones((1, 8, 8), np.float32), assignment=np.ones((k, 1), np.float32),
                    vertex=vm)
    rig = Rig(names=[f"e{i}" for i in range(k)], neutral=neutral, shapes=shapes, faces=np.zeros((0, 3), np.int32),
              uv=rng.uniform(size=(v, 2)).astype(np.float32), neutral_texture=np.zeros((1, 1, 3), np.float32),
              textures=np.zeros((k, 1, 1, 3), np.float32), masks=masks)
    w = rng.uniform(size=k).astype(np.float32)
    out = np.empty((v, 3), np.float32)
    rig.evaluate(w, out=out)
    res = {}
    for label, kw in (("evaluate_masked", {}), ("evaluate_unmasked", {"masks": False})):
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            rig.evaluate(w, out=out, **kw)
            ts.append(time.perf_counter() - t)
        res[f"{label}_ms_median"] = round(float(np.median(ts)) * 1e3, 4)
        res[f"{label}_ms_p10"] = round(float(np.percentile(ts, 10)) * 1e3, 4)
    ts = []
    named = {f"e{i}": float(x) for i, x in enumerate(w)}
    for _ in range(repeats // 4):
        t = time.perf_counter()
        rig.evaluate(named, out=out)
        ts.append(time.perf_counter() - t)
    res["evaluate_by_name_ms_median"] = round(float(np.median(ts)) * 1e3, 4)
    # texture blending (CPU reference; the viewer does this on the GPU)
    small_k = 10
    tex_rig = Rig(names=[f"e{i}" for i in range(small_k)], neutral=neutral, shapes=shapes[:small_k],
                  faces=np.zeros((0, 3), np.int32), uv=rig.uv,
                  neutral_texture=rng.uniform(size=(size, size, 3)).astype(np.float32),
                  textures=rng.uniform(size=(small_k, size, size, 3)).astype(np.float32))
    t = time.perf_counter()
    tex_rig.texture(np.full(small_k, 0.5))
    res[f"texture_{small_k}_active_{size}px_ms"] = round((time.perf_counter() - t) * 1e3, 1)
    res.update(expressions=k, vertices=v)
    return res


if __name__ == "__main__":
    print(json.dumps(main(), indent=2))
