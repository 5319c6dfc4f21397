"""The HTML quality report: what a person checks before trusting a rig.

One self-contained page (images embedded as JPEG data URIs).  At the top, the
expressions that failed a stage and are not in the rig, with the stage and why; then a
table with one row per expression and a status (ok / check / bad) from its
quality figures, so a wrong expression stands out at a glance, and a key: what
each figure measures, the limits behind the status and what to do when an
expression is flagged.  Below, per expression: the neutral and the expression
texture side by side in the rig's UV layout (misregistration shows as features
that do not line up), their difference, a heatmap of displacement magnitude
(with its colour bar), and the frontal renders with the detected landmarks.
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..core import as_unit_float, to_uint8, write_text


@dataclass(frozen=True)
class Check:
    """One quality figure of ``rig.json`` and the limits of the report's verdict on it.

    An expression whose figure is past ``check`` is marked "check", past ``bad`` "bad".
    """

    label: str
    key: str  # in rig.json's quality.<expression>
    unit: str
    check: float
    bad: float
    larger_is_worse: bool
    means: str  # what the figure measures
    next_step: str  # what to do about an expression flagged on it

    def level(self, value: float) -> int:
        """0 (ok), 1 (check) or 2 (bad) for ``value``."""
        sign = 1.0 if self.larger_is_worse else -1.0
        return 2 if sign * (value - self.bad) > 0 else 1 if sign * (value - self.check) > 0 else 0

    def limit_text(self, level: int) -> str:
        limit = self.bad if level == 2 else self.check
        return f"{'>' if self.larger_is_worse else '<'} {limit:g}{self.unit}"


#: The verdict's figures and limits, calibrated on the population benchmark's tuning subjects
#: (``scanrig bench --population 8``, seeds 100-107, 1024x1024 maps, nine expressions each; the
#: sealed seeds were not used): of the 54 (subject, expression) pairs of the six subjects that
#: built, the 34 within 1 mm mean and 3 mm p95 of the truth get 33 "ok" and 1 "check"; the 14
#: clearly off (mean > 1.5 mm or p95 > 5 mm) get 5 "bad", 6 "check" and 3 "ok".  The landmark
#: residual is shown but takes no part: it does not predict the error (ROC area 0.44 on those
#: pairs; 1.9-21 mm among the accurate ones, since landmarks on lids and lips are not the same
#: skin points in every expression).
CHECKS = (
    Check("alignment residual", "alignment_residual_mm", " mm", 0.75, 0.9, True,
          "distance between this scan's forehead and nose bridge and the neutral's after the rigid "
          "alignment (scan noise included)",
          "the scan moved or deformed where the face should be rigid: check that the forehead is uncovered "
          "(hair, glasses off) and the frown relaxed in both scans, and that the landmarks (below) sit on the "
          "eye corners; drag them in scanrig edit SCANS_DIR (or write <name>.landmarks.json) if not, or rescan"),
    Check("flow confidence", "flow_confidence", "", 0.62, 0.5, False,
          "mean agreement (0-1) of the forward and backward optical flow between the two textures",
          "the textures differ beyond what flow can follow (shadows, lighting, hair, an open mouth): compare "
          "the two textures in scanrig edit SCANS_DIR, paint out what is not the same skin (occlusion) and "
          "pin a few features that do not line up (saved as <name>.edits.json)"),
    Check("filled vertices", "filled_fraction", "", 0.3, 0.45, True,
          "share of the rig's vertices that the expression scan does not cover (or where its correspondence "
          "is not trusted), filled from the surrounding motion",
          "the scan misses part of the face: rescan covering forehead to chin and ear to ear"),
    Check("texture PSNR vs neutral", "texture_psnr_db", " dB", 26.0, 22.0, False,
          "similarity of the warped expression texture to the neutral's (high: the same skin in the same "
          "place)",
          "lighting or exposure changed between the scans, or the texture drifted: look at the difference "
          "image; rescan under the same light, or pin the features that drift"),
)
#: One sentence for the report's key: how the limits were set and what they catch.
CALIBRATION_SUMMARY = ("of 34 expressions within 1 mm mean and 3 mm p95 of the truth, 33 were ok; of 14 "
                       "clearly off (mean above 1.5 mm or p95 above 5 mm), 11 were flagged (5 bad, 6 check).")


def status(quality: dict) -> tuple[str, list[str]]:
    """``("ok" | "check" | "bad", reasons)`` for one expression's quality figures.

    Each reason names the figure, its value and the limit it passed, e.g.
    ``"alignment residual 1.2 mm > 0.8 mm"``.
    """
    level, reasons = 0, []
    for c in CHECKS:
        value = quality.get(c.key)
        if value is None:
            continue
        this = c.level(value)
        if this:
            reasons.append(f"{c.label} {value:.3g}{c.unit} {c.limit_text(this)}")
        level = max(level, this)
    return ("ok", "check", "bad")[level], reasons


def flagged_checks(quality: dict) -> list[Check]:
    """The :data:`CHECKS` an expression's ``quality`` figures fail (check or bad)."""
    return [c for c in CHECKS if quality.get(c.key) is not None and c.level(quality[c.key])]


#: Width of the report's figures, pixels.
_WIDTH = 360


def _shown(image: np.ndarray, width: int, *, nearest: bool = False) -> np.ndarray:
    """``image`` at most ``width`` pixels wide (area-averaged; ``nearest`` for data with NaN or labels)."""
    h, w = image.shape[:2]
    if w <= width:
        return image
    size = (width, max(1, round(h * width / w)))
    return cv2.resize(image, size, interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)


def _img(image: np.ndarray, *, width: int = _WIDTH, title: str = "") -> str:
    image = to_uint8(image)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, 2)
    image = _shown(image, width)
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


def colour_bar(vmax: float, unit: str, *, width: int = 360, height: int = 14) -> str:
    """An HTML colour bar for :func:`heatmap`: the turbo ramp from 0 to ``vmax`` ``unit``, grey = no data."""
    ramp = heatmap(np.tile(np.linspace(0.0, vmax, width, dtype=np.float32), (height, 1)), vmax)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(ramp, cv2.COLOR_RGB2BGR))
    data = base64.b64encode(buf.tobytes()).decode() if ok else ""
    return (f'<div class="bar"><img src="data:image/png;base64,{data}" alt="colour bar, 0 to {vmax:.3g} {unit}">'
            f'<span>0</span><span>{vmax / 2:.3g}</span><span>{vmax:.3g} {html.escape(unit)}</span>'
            '<span class="nodata">grey: no data</span></div>')


def _key() -> str:
    """The report's key: the figures, what each measures, the limits and the next step."""
    rows = "".join(
        f"<tr><td>{html.escape(c.label)}</td><td>{html.escape(c.means)}</td>"
        f"<td>{c.limit_text(1)}</td><td>{c.limit_text(2)}</td><td>{html.escape(c.next_step)}</td></tr>"
        for c in CHECKS)
    return f"""<details open id="key"><summary><b>How to read this report</b></summary>
<p><b>ok</b>: every figure within the limits below; <b>check</b>: one figure past its first limit, look at
that expression's images before trusting it; <b>bad</b>: past the second limit, the expression is likely
wrong somewhere. The limits were set on the population benchmark's tuning subjects (many faces, sensors
and poses with exact ground truth), where {html.escape(CALIBRATION_SUMMARY)}</p>
<table class="key"><tr><th>figure</th><th>what it measures</th><th>check if</th><th>bad if</th><th>what to do</th></tr>
{rows}</table>
<p>The <b>landmark residual</b> (how far the detected landmarks lie from where the flow puts the same
points) and the <b>max displacement</b> are shown for information only: landmarks on lids and lips are not
the same skin points in every expression, and on the benchmark the residual did not predict the error.</p>
<p>Per expression, below: <b>neutral texture</b> and <b>expression texture warped to the neutral UV</b>
(features must line up: eyes, nostrils, lip corners, moles); <b>difference</b> (x4; bright where the skin
really changed colour, e.g. inside an open mouth, or where the correspondence drifted); <b>displacement
magnitude</b> (how far each point of the skin moved from the neutral, colour bar beside it: motion where
the face does not move is an alignment error); <b>landmarks</b> on the frontal renders of both scans
(misplaced points there mislead the pre-warp).
<code>scanrig edit SCANS_DIR</code> opens the correspondence editor: move landmarks, pin points, paint
occlusion masks, see each re-solve at once, and save them as <code>&lt;name&gt;.landmarks.json</code> and
<code>&lt;name&gt;.edits.json</code> (their formats are in the README); then run the same
<code>scanrig build</code> again: the other expressions come from the cache.</p></details>"""


def write_report(path: Path, rig, neutral, results, *, failed=()) -> None:
    """Write ``report.html`` for a rig (see module docstring); ``failed`` (``ExpressionFailure``
    records) are listed first, as the expressions the rig is missing."""
    meta = rig.metadata
    vmax = max([float(np.nanmax(r.displacement)) for r in results if np.isfinite(r.displacement).any()] or [1.0])
    rows, sections = [], []
    bar = colour_bar(vmax, "mm")
    # the figures are computed at the size they are shown (their full-size versions cost 5 s on 62 expressions)
    neutral_small = _shown(neutral.texture, _WIDTH)
    region_small = _shown(neutral.texture_region.astype(np.uint8), _WIDTH, nearest=True) > 0
    neutral_figures = (_img(neutral_small, title="neutral texture"),
                       _img(neutral.frontal, width=240, title="neutral: landmarks"))
    for r in results:
        level, reasons = status(r.quality)
        q = r.quality
        rows.append(
            f'<tr class="{level}"><td><a href="#{html.escape(r.name)}">{html.escape(r.name)}</a></td>'
            f'<td class="st">{level}</td><td>{q["alignment_residual_mm"]:.2f}</td>'
            f'<td>{q["landmark_residual_mm"]:.2f}</td><td>{q["flow_confidence"]:.2f}</td>'
            f'<td>{q["filled_fraction"]:.2f}</td><td>{q["texture_psnr_db"]:.1f}</td>'
            f'<td>{q["max_displacement_mm"]:.1f}</td><td>{html.escape("; ".join(reasons))}</td></tr>')
        texture_small = as_unit_float(_shown(r.texture, _WIDTH))
        displacement_small = _shown(np.asarray(r.displacement, np.float32), _WIDTH, nearest=True)
        figures = "".join([
            neutral_figures[0],
            _img(texture_small, title=f"{r.name} texture, warped to the neutral UV"),
            _img(difference_image(texture_small, neutral_small, region_small),
                 title="difference (x4): bright = texture drift or a real change"),
            _img(heatmap(displacement_small, vmax), title=f"displacement magnitude, 0 to {vmax:.1f} mm") + bar,
            neutral_figures[1],
            _img(r.frontal, width=240, title=f"{r.name}: landmarks"),
        ])
        figs = "".join(f"<li><b>{html.escape(k)}</b>: {_fmt(v)}</li>" for k, v in q.items())
        todo = "".join(f"<li><b>{html.escape(c.label)}</b>: {html.escape(c.next_step)}</li>"
                       for c in flagged_checks(q))
        todo = f'<div class="todo"><b>Next steps</b><ul>{todo}</ul></div>' if todo else ""
        sections.append(f'<section id="{html.escape(r.name)}" class="{level}"><h2>{html.escape(r.name)} '
                        f'<span class="st">{level}</span></h2>{todo}<div class="figs">{figures}</div>'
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
table.key td,table.key th{{text-align:left;vertical-align:top;font-size:13px}} .todo{{background:#fff4dd;padding:4px 10px}}
.bar{{display:flex;gap:6px;align-items:center;font-size:12px}} .bar img{{width:240px;height:12px}}
.nodata{{background:#404040;color:#fff;padding:0 4px}}
</style></head><body>
<h1>scanrig rig report</h1>
<p>{len(rig.neutral)} vertices, {len(rig.faces)} triangles, {len(results)} expressions; unit {html.escape(rig.unit)}
({rig.mm_per_unit:g} mm per unit); maps {meta.get("resolution")}&times;{meta.get("resolution")};
{_timing_text(timings)}</p>
{missing}
<table><tr><th>expression</th><th>status</th><th>alignment residual (mm)</th><th>landmark residual (mm)</th>
<th>flow confidence</th><th>filled vertices (share)</th><th>texture PSNR (dB)</th><th>max displacement (mm)</th><th>why</th></tr>
{''.join(rows)}</table>
{_key()}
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
