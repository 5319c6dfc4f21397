"""The product's targets, the relaxed ``--quick`` floor, and the pass/fail verdict against them."""

from __future__ import annotations

import numpy as np

from ..synth import resolve_expression_name

#: Expressions that must meet the accuracy target, per subject (any spelling scanrig.synth accepts).
REQUIRED = ("jawOpen", "smile", "blink", "puff", "pucker")

#: The product's targets (full mode).
TARGETS = {
    "error_mean_mm": 1.0,        # per expression, mean correspondence error over the face skin
    "error_p95_mm": 3.0,         # per expression, 95th percentile
    "min_expressions": 8,        # expressions within both, including REQUIRED
    "psnr_db": 30.0,             # every expression texture vs the neutral texture, over the face
    "peer_ratio": 0.5,           # ours: mean error at most this fraction of template fitting's (on average)
    "per_expression_s": 1.0,     # median over expressions of stages 2-7, 1024x1024
    "rig_12_s": 30.0,            # a 12-expression rig, end to end
    "peak_rss_mb": 2048.0,       # peak resident memory of a build
}

#: The relaxed floor asserted by ``--quick`` (builtin subject, 5 expressions, 512x512 maps, one run):
#: half the map resolution doubles the pixel size (about 0.5 mm on the face), which the correspondence
#: error and texture resampling feel; speed is not asserted there (CI machines vary), memory is.
QUICK_FLOOR = {
    "error_mean_mm": 1.5,
    "error_p95_mm": 4.5,
    "min_expressions": 5,
    "psnr_db": 27.0,
    "peer_ratio": 0.8,
    "peer_every_expression": False,  # both methods share the rigid alignment, whose error can dominate one
    "peak_rss_mb": 2048.0,
}

#: The end-to-end wall-time target (``rig_12_s``) is for a rig of this many expressions.
WALL_EXPRESSIONS = 12


def _resolve(name: str, available) -> str | None:
    """``name`` among ``available`` by scanrig.synth's spelling rules; None when absent."""
    try:
        return resolve_expression_name(name, available)
    except KeyError:
        return None


def accuracy_check(score: dict, *, mean_mm: float, p95_mm: float, min_expressions: int,
                   required=REQUIRED) -> dict:
    """Which expressions meet the accuracy target.

    Parameters
    ----------
    score : dict
        :func:`scanrig.bench.score.score_rig`'s result.
    mean_mm, p95_mm : float
        An expression is *within* when its mean and 95th-percentile correspondence errors are at most these.
    min_expressions : int
        Expressions that must be within.
    required : sequence of str
        Expressions that must be within (any spelling :func:`scanrig.synth.resolve_expression_name` accepts).

    Returns
    -------
    dict
        ``within`` (names), ``expressions`` (how many were scored), ``required_missing`` (required ones
        not scored), ``required_failing`` (required ones not within) and ``pass``: enough within,
        every required one among them.
    """
    ex = score.get("expressions", {})
    within = [n for n, e in ex.items() if e["error_mm"]["mean"] <= mean_mm and e["error_mm"]["p95"] <= p95_mm]
    req = {r: _resolve(r, list(ex)) for r in required}
    missing = [r for r, n in req.items() if n is None]
    failing_req = [n for n in req.values() if n is not None and n not in within]
    return {"within": within, "expressions": len(ex), "required_missing": missing, "required_failing": failing_req,
            "pass": bool(len(within) >= min_expressions and not failing_req and not missing)}


def verdict(subjects: dict, *, quick: bool) -> dict:
    """Each target against one subject's results: its value, threshold and whether it passes.

    Parameters
    ----------
    subjects : dict
        subject -> :func:`scanrig.bench.subject.bench_subject`'s result (or one with ``error``).
    quick : bool
        Judge against :data:`QUICK_FLOOR` (no speed targets) instead of :data:`TARGETS`.

    Returns
    -------
    dict
        ``"<subject>: <target>"`` -> ``value``, ``threshold`` (both for reading) and ``pass``.
    """
    th = QUICK_FLOOR if quick else TARGETS
    out: dict = {}
    for sub, res in subjects.items():
        if "error" in res:
            out[f"{sub}: benchmark ran"] = {"value": res["error"], "threshold": "no error", "pass": False}
            continue
        out.update(_accuracy_verdict(sub, res, th))
        out.update(_texture_verdict(sub, res, th))
        out.update(_peer_verdict(sub, res, th))
        out.update(_memory_verdict(sub, res, th))
        if not quick:
            out.update(_speed_verdicts(sub, res, th))
    return out


def _accuracy_verdict(sub: str, res: dict, th: dict) -> dict:
    """Enough expressions within the correspondence error targets, the required ones included."""
    acc = accuracy_check(res.get("score", {}), mean_mm=th["error_mean_mm"], p95_mm=th["error_p95_mm"],
                         min_expressions=th["min_expressions"])
    value = f"{len(acc['within'])}/{acc['expressions']} expressions"
    if acc["required_failing"]:
        value += f"; failing required: {', '.join(acc['required_failing'])}"
    if acc["required_missing"]:
        value += f"; required not in the set: {', '.join(acc['required_missing'])}"
    return {f"{sub}: accuracy (mean <= {th['error_mean_mm']} mm and p95 <= {th['error_p95_mm']} mm)": {
        "value": value, "threshold": f">= {th['min_expressions']} incl. {', '.join(REQUIRED)}", "pass": acc["pass"]}}


def _texture_verdict(sub: str, res: dict, th: dict) -> dict:
    """The worst expression texture's PSNR against the neutral texture."""
    psnr = res.get("score", {}).get("summary", {}).get("psnr_min_db")
    return {f"{sub}: texture PSNR vs neutral (worst expression)": {
        "value": None if psnr is None else round(psnr, 2), "threshold": f">= {th['psnr_db']} dB",
        "pass": bool(psnr is not None and psnr >= th["psnr_db"])}}


def _peer_verdict(sub: str, res: dict, th: dict) -> dict:
    """Our mean error against template fitting's, over the expressions both scored."""
    peer = res.get("peer_score", {})
    if not peer.get("expressions"):
        return {f"{sub}: better than template fitting": {"value": res.get("peer_error", "not run"),
                                                         "threshold": "peer scored", "pass": False}}
    ours_e, theirs_e = res["score"]["expressions"], peer["expressions"]
    common = [n for n in theirs_e if n in ours_e]
    ours = np.mean([ours_e[n]["error_mm"]["mean"] for n in common])
    theirs = np.mean([theirs_e[n]["error_mm"]["mean"] for n in common])
    wins = sum(ours_e[n]["error_mm"]["mean"] < theirs_e[n]["error_mm"]["mean"] for n in common)
    ratio = float(ours / theirs) if theirs > 0 else float("inf")
    every = th.get("peer_every_expression", True)
    return {f"{sub}: better than template fitting (mean error ratio, ours/theirs)": {
        "value": f"{ratio:.2f} ({ours:.2f} vs {theirs:.2f} mm; lower on {wins}/{len(common)})",
        "threshold": f"<= {th['peer_ratio']}" + (" and lower on every expression" if every else ""),
        "pass": bool(ratio <= th["peer_ratio"] and (wins == len(common) or not every))}}


def _memory_verdict(sub: str, res: dict, th: dict) -> dict:
    """The largest peak memory of the subject's builds (none without a timing summary)."""
    tim = res.get("timing", {})
    if tim.get("peak_rss_mb") is None:
        return {}
    peak = max(tim["peak_rss_mb"], res.get("cold", {}).get("peak_rss_mb", 0.0))
    return {f"{sub}: peak memory of a build": {"value": f"{peak:.0f} MB", "threshold": f"< {th['peak_rss_mb']:.0f} MB",
                                               "pass": bool(peak < th["peak_rss_mb"])}}


def _speed_verdicts(sub: str, res: dict, th: dict) -> dict:
    """Stages 2-7 per expression, and the cold build end to end when it had :data:`WALL_EXPRESSIONS` or more."""
    out = {}
    tim = res.get("timing", {})
    if tim.get("per_expression_median_s") is not None:
        v = tim["per_expression_median_s"]
        out[f"{sub}: stages 2-7 per expression (median, {res['resolution']}x{res['resolution']})"] = {
            "value": f"{v:.2f} s", "threshold": f"< {th['per_expression_s']} s", "pass": bool(v < th["per_expression_s"])}
    names = res.get("cold", {}).get("expressions")
    wall = res.get("cold", {}).get("process_s")
    if names and wall is not None and len(names) >= WALL_EXPRESSIONS:
        out[f"{sub}: {len(names)}-expression rig end to end (2 jobs)"] = {
            "value": f"{wall:.1f} s", "threshold": f"< {th['rig_12_s']} s (for {WALL_EXPRESSIONS})",
            "pass": bool(wall < th["rig_12_s"])}
    return out
