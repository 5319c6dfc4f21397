"""The HTML quality report: what a person checks before trusting a rig.

One self-contained page (images embedded as JPEG data URIs).  At the top, the
expressions that failed a stage and are not in the rig, with the stage and why; then a
table with one row per expression and a status (ok / check / bad) from its
quality figures, so a wrong expression stands out at a glance; below, per
expression: the neutral and the expression texture side by side in the rig's
UV layout (misregistration shows as features that do not line up), their
difference, a heatmap of displacement magnitude, and the frontal renders with
the detected landmarks.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

import cv2
import numpy as np

from ..core import to_uint8, write_text

#: (name, key in quality, "check" limit, "bad" limit, True when larger is worse).  The limits
#: were set on the virtual subject, whose rigs are within 0.3-0.6 mm of the truth: an
#: expression past a "bad" limit is one to look at before trusting.
CHECKS = (
    ("alignment residual (mm)", "alignment_residual_mm", 0.8, 1.5, True),
    # Landmarks on moving features (eyelids, lip contours) are not the same skin
    # points in every expression, so some disagreement with the flow is normal.
    ("landmark residual (mm)", "landmark_residual_mm", 6.0, 12.0, True),
    ("flow confidence", "flow_confidence", 0.5, 0.3, False),
    # Includes the vertices outside the expression scan's coverage.
    ("filled vertices (fraction)", "filled_fraction", 0.3, 0.5, True),
    ("texture PSNR vs neutral (dB)", "texture_psnr_db", 28.0, 24.0, False),
)


def status(quality: dict) -> tuple[str, list[str]]:
    """``("ok" | "check" | "bad", reasons)`` for one expression's quality figures."""
    level, reasons = 0, []
    for label, key, check, bad, larger_is_worse in CHECKS:
        value = quality.get(key)
        if value is None:
            continue
        sign = 1.0 if larger_is_worse else -1.0
        this = 2 if sign * (value - bad) > 0 else 1 if sign * (value - check) > 0 else 0
        if this:
            reasons.append(f"{label} {value:.3g}")
        level = max(level, this)
    return ("ok", "check", "bad")[level], reasons


def _img(image: np.ndarray, *, width: int = 360, title: str = "") -> str:
    image = np.asarray(image)
    if image.dtype != np.uint8:
        image = to_uint8(image)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, 2)
    h, w = image.shape[:2]
    if w > width:
        image = cv2.resize(image, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 88])
    data = base64.b64encode(buf.tobytes()).decode() if ok else ""
    cap = f"<figcaption>{html.escape(title)}</figcaption>" if title else ""
    return f'<figure><img src="data:image/jpeg;base64,{data}" alt="{html.escape(title)}">{cap}</figure>'


def heatmap(values: np.ndarray, vmax: float) -> np.ndarray:
    """(H, W) float with NaN for "no data" to an RGB uint8 image (turbo colour map, grey for NaN)."""
    finite = np.isfinite(values)
    scaled = np.zeros(values.shape, np.uint8)
    scaled[finite] = np.clip(values[finite] / max(vmax, 1e-9) * 255, 0, 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[~finite] = 64
    return rgb


def difference_image(a: np.ndarray, b: np.ndarray, mask: np.ndarray, *, gain: float = 4.0) -> np.ndarray:
    """Absolute colour difference of two textures, amplified, as a heatmap (grey outside ``mask``)."""
    diff = np.abs(a - b).mean(axis=2) * gain
    diff[~mask] = np.nan
    return heatmap(diff, 1.0)


def write_report(path: Path, rig, neutral, results, *, failed=()) -> None:
    """Write ``report.html`` for a rig (see module docstring); ``failed`` (``ExpressionFailure``
    records) are listed first, as the expressions the rig is missing."""
    meta = rig.metadata
    vmax = max([float(np.nanmax(r.displacement)) for r in results if np.isfinite(r.displacement).any()] or [1.0])
    rows, sections = [], []
    for r in results:
        level, reasons = status(r.quality)
        q = r.quality
        rows.append(
            f'<tr class="{level}"><td><a href="#{html.escape(r.name)}">{html.escape(r.name)}</a></td>'
            f'<td class="st">{level}</td><td>{q["alignment_residual_mm"]:.2f}</td>'
            f'<td>{q["landmark_residual_mm"]:.2f}</td><td>{q["flow_confidence"]:.2f}</td>'
            f'<td>{q["filled_vertices"]}</td><td>{q["texture_psnr_db"]:.1f}</td>'
            f'<td>{q["max_displacement_mm"]:.1f}</td><td>{html.escape("; ".join(reasons))}</td></tr>')
        figures = "".join([
            _img(neutral.texture, title="neutral texture"),
            _img(r.texture, title=f"{r.name} texture, warped to the neutral UV"),
            _img(difference_image(r.texture, neutral.texture, neutral.texture_region),
                 title="difference (x4): bright = texture drift or a real change"),
            _img(heatmap(r.displacement, vmax), title=f"displacement magnitude, 0 to {vmax:.1f} mm"),
            _img(neutral.frontal, width=240, title="neutral: landmarks"),
            _img(r.frontal, width=240, title=f"{r.name}: landmarks"),
        ])
        figs = "".join(f"<li><b>{html.escape(k)}</b>: {_fmt(v)}</li>" for k, v in q.items())
        sections.append(f'<section id="{html.escape(r.name)}" class="{level}"><h2>{html.escape(r.name)} '
                        f'<span class="st">{level}</span></h2><div class="figs">{figures}</div>'
                        f'<ul class="q">{figs}</ul></section>')
    timings = meta.get("timings", {})
    missing = ""
    if failed:
        items = "".join(f'<tr class="bad"><td>{html.escape(f.name)}</td><td class="st">failed</td>'
                        f'<td>{html.escape(f.stage)}</td><td>{html.escape(f.error)}</td></tr>' for f in failed)
        missing = (f'<h2 id="failed">Not in the rig: {len(failed)} expression{"s" if len(failed) > 1 else ""}</h2>'
                   '<p>Each failed a stage; the rig was built from the others.  Fix the input (or give '
                   'landmarks by hand, see the README) and build again: the other expressions come from the '
                   'cache.</p><table><tr><th>expression</th><th>status</th><th>stage</th><th>why</th></tr>'
                   f'{items}</table>')
    page = f"""<!doctype html><html lang="en"><head><meta charset="utf-8">
<title>scanrig report: {html.escape(neutral.scan_name)} + {len(results)} expressions</title>
<style>
body{{font-family:system-ui,sans-serif;margin:1.5em;background:#fafafa;color:#222}}
table{{border-collapse:collapse}} td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}}
td:first-child,td:last-child{{text-align:left}}
tr.ok .st,section.ok .st{{background:#cfc}} tr.check .st,section.check .st{{background:#ffd27a}}
tr.bad .st,section.bad .st{{background:#f88}}
.figs{{display:flex;flex-wrap:wrap;gap:8px}} figure{{margin:0}} figcaption{{font-size:12px;max-width:360px}}
section{{border-top:2px solid #ddd;margin-top:1em}} .st{{padding:0 6px;border-radius:4px}}
</style></head><body>
<h1>scanrig rig report</h1>
<p>{len(rig.neutral)} vertices, {len(rig.faces)} triangles, {len(results)} expressions; unit {html.escape(rig.unit)}
({rig.mm_per_unit:g} mm per unit); maps {meta.get("resolution")}&times;{meta.get("resolution")};
{_timing_text(timings)}</p>
{missing}
<table><tr><th>expression</th><th>status</th><th>alignment residual (mm)</th><th>landmark residual (mm)</th>
<th>flow confidence</th><th>filled vertices</th><th>texture PSNR (dB)</th><th>max displacement (mm)</th><th>why</th></tr>
{''.join(rows)}</table>
{''.join(sections)}
</body></html>
"""
    write_text(path, page)


def _timing_text(timings: dict) -> str:
    medians = timings.get("median_per_expression_s") or {}
    if not medians:
        return "every expression was served from the cache (unchanged scans and parameters)."
    stages = ", ".join(f"{html.escape(k.removesuffix('_s'))} {v:.3f}" for k, v in medians.items())
    return f"loading {timings.get('load_s', 0):.2f} s; median seconds per expression: {stages}."


def _fmt(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else html.escape(str(v))
