"""Markdown from a ``summary.json`` of the calibrated protocol (eval/protocol.py): the headline
with its intervals, every method at its calibrated point and at fixed keypoint counts, and the
per-location, per-set and per-view-angle tables. Pure: the same summary gives the same text."""

from __future__ import annotations

import math

from .matching import MATCHER_TEXT

POINT_TITLES = {
    "cal": "at its calibrated point (scale and threshold chosen on validation locations; top 1000/300)",
    "k1000": "at a fixed count: the top 1000 fisheye / 300 perspective keypoints, no threshold",
    "k500": "at a fixed count: the top 500 fisheye / 150 perspective keypoints, no threshold",
}


def _f(v, nd: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{nd}f}"


def _ci(iv: dict, key: str = "diff", nd: int = 3) -> str:
    lo, hi = iv[f"{key}_ci95"]
    return f"{_f(iv[key], nd)} [{_f(lo, nd)}, {_f(hi, nd)}]"


def _method_cell(summary: dict, m: str, point: str) -> str:
    cal = summary.get("calibration", {}).get("chosen", {}).get(m)
    a = summary["all"][m][point]
    if cal and point == "cal":
        th = "none" if cal["threshold"] is None else f"{cal['threshold']:g}"
        return f"{m} | {a['variant']} | {th}"
    if point == "cal":  # an extra point: VARIANT tT
        return f"{m} | {a['variant']} | {m.rsplit(' t', 1)[-1] if ' t' in m else '-'}"
    return f"{m} | {a['variant']} | none"


def point_table(summary: dict, point: str) -> list[str]:
    head = (
        "| method | variant | threshold | MMS@3 | MMS@5 | Rep@3 | Precision@3 | matches | correct@3 | kept N1/N2 "
        "| rot. median (deg) | AUC@0.25 | AUC@0.5 | AUC@1 |"
    )
    lines = [head, "|" + " --- |" * 14]
    for m in summary["methods"]:
        a = summary["all"].get(m, {}).get(point)
        if a is None:
            continue
        cells = [
            _f(a.get("mms@3")),
            _f(a.get("mms@5")),
            _f(a.get("rep@3")),
            _f(a.get("precision@3")),
            _f(a.get("matches"), 1),
            _f(a.get("correct@3"), 1),
            f"{_f(a.get('n1'), 0)}/{_f(a.get('n2'), 0)}",
            _f(a.get("rot_median_deg"), 3),
            _f(a.get("rot_auc@0.25")),
            _f(a.get("rot_auc@0.5")),
            _f(a.get("rot_auc@1")),
        ]
        lines.append(f"| {_method_cell(summary, m, point)} | " + " | ".join(cells) + " |")
    return lines


def breakdown_table(summary: dict, key: str) -> list[str]:
    """MMS@3 (correct@3 per pair) at the calibrated point, one column per location / set / group."""
    groups = summary.get(f"by_{key}", {})
    names = list(groups)
    if not names:
        return []
    counts = {n: max((a["pairs"] for a in groups[n].values()), default=0) for n in names}
    lines = [
        "| MMS@3 (correct) | " + " | ".join(f"{n} ({counts[n]})" for n in names) + " |",
        "|" + " --- |" * (len(names) + 1),
    ]
    for m in summary["methods"]:
        if not any(m in groups[n] for n in names):
            continue
        cells = [
            f"{_f(groups[n][m]['mms@3'])} ({_f(groups[n][m]['correct@3'], 1)})" if m in groups[n] else "-"
            for n in names
        ]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return lines


def _matching(summary: dict) -> str:
    """The matcher sentence: which matcher ran (``--matcher``), and the calibration's where it differs."""
    m = summary.get("matcher", "mnn")
    text = f"Matcher: `{m}`, {MATCHER_TEXT.get(m, m)}"
    c = summary.get("calibration", {}).get("matcher", m)
    return text + (f" (the calibration was made with `{c}`)" if c != m else "")


def choices_table(summary: dict) -> list[str]:
    cal = summary.get("calibration", {})
    ref = cal.get("reference", {})
    lines = [
        f"Floor of the rule: {_f(ref.get('floor'), 1)} correct matches per pair (1.2 x SIFT's "
        f"{_f(ref.get('correct@3'), 1)} at scale 1 on the validation pairs).",
        "",
        "| method | chosen variant | scale | threshold | validation MMS@3 | validation correct@3 | above the floor |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for m, c in cal.get("chosen", {}).items():
        th = "none" if c["threshold"] is None else f"{c['threshold']:g}"
        lines.append(
            f"| {m} | {c['variant']} | {c['scale']:g} | {th} | {_f(c.get('mms@3'))} | {_f(c.get('correct@3'), 1)} | "
            f"{'yes' if c['qualified'] else 'no'} |"
        )
    return lines


def headline(summary: dict) -> list[str]:
    h = summary.get("headline")
    if not h:
        return ["No headline: the run has no `ours` or no peer."]
    iv = h["intervals"]
    loc, img = iv["mms@3"]["location"], iv["mms@3"]["image"]
    lines = [
        f"**{h['ours']}: MMS@3 {_f(h['ours_mms@3'])} against the best calibrated peer, {h['best_peer']}, "
        f"{_f(h['best_peer_mms@3'])}: ratio {_ci(loc, 'ratio')} (95% bootstrap over {loc['units']} test "
        f"locations; over {img['units']} fisheye images: [{_f(img['ratio_ci95'][0])}, {_f(img['ratio_ci95'][1])}]).**",
        "",
        "| ours minus best peer | difference [95% interval, locations] | [95% interval, fisheye images] |",
        "| --- | --- | --- |",
    ]
    for name, per in iv.items():
        lines.append(
            f"| {name} | {_ci(per['location'], nd=3)} | [{_f(per['image']['diff_ci95'][0])}, "
            f"{_f(per['image']['diff_ci95'][1])}] |"
        )
    lo = loc["ratio_ci95"][0]
    verdict = (
        "The lower end of the interval is above 1: ours is ahead on these locations."
        if lo is not None and lo > 1.0
        else "The interval includes 1 (or lies below it): the difference is inside the noise, not a result."
    )
    return [*lines, "", verdict, *seeds_headline(h.get("seeds"))]


def seeds_headline(c: dict | None) -> list[str]:
    """The headline over every training seed of ours (``protocol.seed_headline``), or nothing."""
    if not c:
        return []
    a, b = c["a"], c["b"]
    loc = c["all"]["mms@3"]["location"]
    lines = [
        "",
        f"Over all {len(c['members'][a])} training seeds ({', '.join(c['members'][a])}; each pair's value averaged "
        f"over the seeds): MMS@3 {_f(c['all']['mms@3']['a'])} against {b}'s {_f(c['all']['mms@3']['b'])}, ratio "
        f"{_ci(loc, 'ratio')} (95% bootstrap over {loc['units']} test locations).",
        "",
        f"| metric | {a} (seeds averaged) | {b} | {a} - {b} [95% interval, locations] | "
        "[95% interval, fisheye images] |",
        "| --- | --- | --- | --- | --- |",
    ]
    for k, e in c["all"].items():
        img = e["image"]
        lines.append(
            f"| {k} | {_f(e['a'])} | {_f(e['b'])} | {_ci(e['location'], nd=3)} | "
            f"[{_f(img['diff_ci95'][0])}, {_f(img['diff_ci95'][1])}] |"
        )
    return lines


def comparison_table(c: dict) -> list[str]:
    """The ``--compare A,B`` section: each arm's mean (seeds averaged per pair) and A - B with its intervals."""
    a, b = c["a"], c["b"]
    lines = [
        f"## {a} against {b} (calibrated points; seeds averaged per pair)",
        "",
        f"{a}: {', '.join(c['members'][a])}; {b}: {', '.join(c['members'][b])}.",
        "",
        f"| pairs | n | metric | {a} | {b} | {a} - {b} [95%, locations] | [95%, fisheye images] |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for scope, entry in [("all", c["all"]), *c["by_group"].items()]:
        for k, e in entry.items():
            loc, img = e["location"], e["image"]
            lines.append(
                f"| {scope} | {loc['pairs']} | {k} | {_f(e['a'])} | {_f(e['b'])} | {_ci(loc, nd=3)} | "
                f"[{_f(img['diff_ci95'][0])}, {_f(img['diff_ci95'][1])}] |"
            )
    lo, hi = c["all"]["mms@3"]["location"]["diff_ci95"]
    verdict = (
        f"Over all pairs the MMS@3 interval lies above 0: {a} is ahead."
        if lo > 0
        else f"Over all pairs the MMS@3 interval lies below 0: {b} is ahead."
        if hi < 0
        else "Over all pairs the MMS@3 interval includes 0: the difference is inside the noise, not a result."
    )
    return [*lines, "", verdict]


def render_summary(summary: dict, title: str = "Evaluation: the calibrated protocol") -> str:
    cal = summary.get("calibration", {})
    L = [f"# {title}", ""]
    L += [
        f"{summary['pairs']} fisheye/perspective pairs from {summary['images']} fisheye images of "
        f"{len(summary['locations'])} test locations ({', '.join(summary['locations'])}). Every method's fisheye "
        f"scale and detection threshold were chosen on {cal.get('pairs', '?')} validation pairs of other locations "
        f"({', '.join(cal.get('locations') or [])}) by one rule: {cal.get('rule', '?')}. {_matching(summary)}; "
        "a match is correct within eps perspective pixels (docs/evaluation.md). Rotation: 2-point RANSAC "
        "on bearings from the matches and both calibrations, refit on the inliers; AUC of the rotation error up to "
        "0.25, 0.5 and 1 degree (a failed estimate counts as an error above every threshold).",
        "",
        "## Headline",
        "",
        *headline(summary),
    ]
    L += ["", "## The choices, made on the validation locations", "", *choices_table(summary)]
    for point in summary["points"]:
        L += ["", f"## Every method {POINT_TITLES.get(point, point)}", "", *point_table(summary, point)]
    for key, title in (
        ("location", "Per test location"),
        ("set", "Per set (fisheye camera)"),
        ("group", "Per view angle"),
    ):
        t = breakdown_table(summary, key)
        if t:
            L += ["", f"## {title} (calibrated point)", "", *t]
    if summary.get("seeds"):
        L += ["", "## Training seeds (calibrated point: mean and sample std)", ""]
        L += ["| recipe | seeds | MMS@3 | correct@3 | AUC@0.5 |", "| --- | --- | --- | --- | --- |"]
        for name, g in summary["seeds"].items():
            cells = [f"{_f(g[k]['mean'])} +- {_f(g[k]['std'])}" for k in ("mms@3", "correct@3", "rot_auc@0.5")]
            L.append(f"| {name} | {len(g['members'])} | " + " | ".join(cells) + " |")
    if summary.get("comparison"):
        L += ["", *comparison_table(summary["comparison"])]
    if summary.get("checkpoints"):
        L += ["", "## Checkpoints", ""]
        L += [f"- `{p}`: sha256 `{h}`" for p, h in summary["checkpoints"].items()]
    return "\n".join(L) + "\n"
