"""The benchmark's ``bench.md`` (:func:`markdown`); the JSON form is :func:`scanrig.core.jsonable`."""

from __future__ import annotations

import numpy as np

from .runners import EXPRESSION_STAGES

#: The closing section of bench.md: how the figures are made.
METHOD = (
    "Ground truth from `scanrig synth`: each rig vertex is projected onto the neutral subject mesh "
    "(through the neutral scan's exact pose); the same skin point (triangle + barycentric) on each "
    "expression of the subject is its true position.  Error = distance from the rig's vertex, in mm, "
    "over the vertices on face skin.  Texture drift: PSNR/MAD of each expression texture against "
    "the neutral texture over the face texels.  Template fitting: the rig's own neutral mesh deformed "
    "onto each rigidly aligned expression scan by landmark-constrained non-rigid ICP (Amberg et al. "
    "2007, as `trimesh.registration.nricp_amberg`), texture by closest point.  See benchmarks/README.md."
)

#: What the accuracy table's columns mean, printed under it.
ACCURACY_LEGEND = (
    "`surface`: mean distance of the shape's vertices to the true expression surface.  "
    "`rigid part`: the rigid transform that best takes the rig's static skin (true motion "
    "< 0.2 mm) onto its true position, i.e. the rigid-alignment error (rotation, and the mean "
    "displacement it makes over the face); `after rigid`: the mean error once it is removed.  "
    "`ICP alignment vs truth`: `align.align_to_neutral` (stage 3, as the template-fitting peer "
    "uses it, on the neutral scan's mesh) against the exact alignment from the synth poses: "
    "rotation error and mean displacement over the face; the build refines this alignment "
    "from its texture correspondence (`align_refine`), the peer does not."
)


def _f(x, nd=2) -> str:
    """``x`` to ``nd`` decimals; ``-`` for None and non-finite values."""
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "-"
    return f"{x:.{nd}f}"


def markdown(report: dict) -> str:
    """bench.md: verdict, per-subject accuracy and texture tables, ablations, timings, machine.

    ``report`` is what :func:`scanrig.bench.run_bench` writes to bench.json: ``quick``,
    ``machine``, ``verdict``, ``passed``, ``total_s`` and ``subjects`` (subject -> its results).
    """
    lines = _header(report)
    for sub, res in report["subjects"].items():
        lines += ["", f"## Subject `{sub}`", ""]
        if "error" in res:
            lines += [f"Not run: {res['error']}", ""]
            continue
        lines += _accuracy_section(res)
        lines += _texture_section(res)
        lines += _ablation_section(res)
        lines += _speed_section(res)
    lines += ["", "## Method", "", METHOD, ""]
    return "\n".join(lines)


def _header(report: dict) -> list[str]:
    """The title, the machine and the verdict table."""
    m = report["machine"]
    lines = [f"# scanrig benchmark ({'quick' if report['quick'] else 'full'})", "",
             f"Machine: {m['cpu']}, {m['cores']} cores, {m['memory_gb']} GB; {m['platform']}; Python {m['python']}; "
             f"scanrig {m['scanrig']}.  Total bench time {report['total_s']:.0f} s.", "",
             "## Verdict", "", "| target | value | threshold | pass |", "|---|---|---|---|"]
    for k, v in report["verdict"].items():
        lines.append(f"| {k} | {v['value']} | {v['threshold']} | {'yes' if v['pass'] else '**NO**'} |")
    lines.append("")
    lines.append(f"**{'PASSED' if report['passed'] else 'FAILED'}**")
    return lines


def _accuracy_section(res: dict) -> list[str]:
    """Per expression: true motion, our correspondence error and its rigid part, the peer's error."""
    sc, pe = res.get("score", {}), res.get("peer_score", {})
    lines = [f"{len(sc.get('expressions', {}))} expressions, maps {res['resolution']}x{res['resolution']}, "
             f"{sc.get('vertices', 0)} rig vertices of which {sc.get('scored', 0)} scored (face skin); "
             f"synthesised in {res.get('synth_s', 0):.1f} s.", "",
             "### Correspondence error (mm) over the face skin: ours vs template fitting", "",
             "| expression | motion mean | motion p95 | ours mean | median | p95 | max | surface | "
             "rigid part (deg / mm) | after rigid | ICP alignment vs truth (deg / mm) | template mean | p95 | max | "
             "surface |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for n, e in sc.get("expressions", {}).items():
        p = pe.get("expressions", {}).get(n)
        row = [n, _f(e["motion_mm"]["mean"]), _f(e["motion_mm"]["p95"]), _f(e["error_mm"]["mean"]),
               _f(e["error_mm"]["median"]), _f(e["error_mm"]["p95"]), _f(e["error_mm"]["max"]),
               _f(e["surface_mm"]["mean"])]
        rg = e.get("rigid")
        row += [f"{rg['rotation_deg']:.2f} / {rg['displacement_mm']:.2f}" if rg else "-",
                _f(e.get("error_after_rigid_mm", {}).get("mean"))]
        al = res.get("alignment", {}).get(n)
        row += [f"{al['rotation_deg']:.2f} / {al['displacement_mm']:.2f}" if al else "-"]
        row += ([_f(p["error_mm"]["mean"]), _f(p["error_mm"]["p95"]), _f(p["error_mm"]["max"]),
                 _f(p["surface_mm"]["mean"])] if p else ["-"] * 4)
        lines.append("| " + " | ".join(row) + " |")
    return lines + ["", ACCURACY_LEGEND]


def _texture_section(res: dict) -> list[str]:
    """Per expression: PSNR and MAD of our texture and the peer's against the neutral texture."""
    sc, pe = res.get("score", {}), res.get("peer_score", {})
    lines = ["", "### Texture drift vs the neutral texture over the face", "",
             "| expression | ours PSNR (dB) | ours MAD (1/255) | template PSNR (dB) | template MAD (1/255) |",
             "|---|---|---|---|---|"]
    for n, e in sc.get("expressions", {}).items():
        p = pe.get("expressions", {}).get(n, {})
        t, pt = e.get("texture", {}), p.get("texture", {})
        lines.append(f"| {n} | {_f(t.get('psnr_db'), 1)} | {_f(t.get('mad', np.nan) * 255, 2)} | "
                     f"{_f(pt.get('psnr_db'), 1)} | {_f(pt.get('mad', np.nan) * 255, 2)} |")
    return lines


def _ablation_section(res: dict) -> list[str]:
    """The rig, each correspondence ablation and the peer: summary errors, worst PSNR, time."""
    sc, pe = res.get("score", {}), res.get("peer_score", {})
    lines = ["", "### Ablations", "",
             "| correspondence | mean error (mm) | worst mean | worst p95 | worst PSNR (dB) | build (s) |",
             "|---|---|---|---|---|---|"]
    rows = [("both (the rig)", sc.get("summary", {}), res.get("cold", {}).get("process_s"))]
    rows += [(k, a.get("score", {}).get("summary", {}), a.get("build", {}).get("process_s"))
             for k, a in res.get("ablations", {}).items() if "score" in a]
    rows += [("template fitting", pe.get("summary", {}), res.get("peer_timing", {}).get("wall_s"))]
    for label, s, t in rows:
        lines.append(f"| {label} | {_f(s.get('error_mean_mm'))} | {_f(s.get('error_mean_worst_mm'))} | "
                     f"{_f(s.get('error_p95_worst_mm'))} | {_f(s.get('psnr_min_db'), 1)} | {_f(t, 1)} |")
    for k, a in res.get("ablations", {}).items():
        if "score" not in a:
            lines.append(f"| {k} | not run: {a.get('error', '?')} | | | | |")
    return lines


def _speed_section(res: dict) -> list[str]:
    """Per-stage medians, build and peer wall times, peak memory, the bench's own phases."""
    tim = res.get("timing", {})
    nr, nj = tim.get("runs", 0), tim.get("jobs", 1)
    lines = ["", f"### Speed ({f'median of {nr} runs' if nr > 1 else 'one run'}, {nj} job{'s' if nj != 1 else ''}"
             f"{', no cache' if res.get('timed_runs') else ', the cold build'})", "",
             "| stage | median (s) | max (s) |", "|---|---|---|"]
    for k, v in tim.get("neutral_median_s", {}).items():
        lines.append(f"| neutral: {k[:-2]} | {_f(v, 3)} | |")
    for k in EXPRESSION_STAGES:
        if k in tim.get("stage_median_s", {}):
            lines.append(f"| per expression: {k[:-2]} | {_f(tim['stage_median_s'][k], 3)} | "
                         f"{_f(tim['stage_max_s'][k], 3)} |")
    cold = res.get("cold", {})
    peak_mb = max(tim.get("peak_rss_mb", 0), cold.get("peak_rss_mb", 0))
    lines += ["", "| figure | value |", "|---|---|",
              f"| stages 2-7 per expression, median over expressions | {_f(tim.get('per_expression_median_s'), 3)} s |",
              f"| rig build, {tim.get('expressions', 0)} expressions, 1 job (in-process / whole process) | "
              f"{_f(tim.get('build_median_s'), 1)} s / {_f(tim.get('process_median_s'), 1)} s |",
              f"| first (cold) build, {len(cold.get('expressions', []))} expressions, 2 jobs (in-process / "
              f"whole process) | {_f(cold.get('build_s'), 1)} s / {_f(cold.get('process_s'), 1)} s |",
              f"| peak memory of a build (VmHWM) | {_f(peak_mb, 0)} MB |"]
    pt = res.get("peer_timing", {})
    if pt:
        md = pt.get("median_s", {})
        lines += [f"| template fitting per expression, median (landmarks / align / non-rigid ICP / texture) | "
                  f"{_f(md.get('total_s'), 2)} s ({_f(md.get('landmarks_s'), 2)} / {_f(md.get('align_s'), 2)} / "
                  f"{_f(md.get('nricp_s'), 2)} / {_f(md.get('texture_s'), 2)}) |",
                  f"| template fitting, all expressions ({pt.get('workers', 1)} worker processes) | "
                  f"{_f(pt.get('wall_s'), 1)} s |"]
    ph = res.get("phase_s", {})
    lines += ["", "Bench time by phase: " + ", ".join(f"{k.replace('_', ' ')} {v:.0f} s" for k, v in ph.items())
              + "."]
    return lines
