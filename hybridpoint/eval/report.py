"""``report.md`` from ``results.json``: tables in the layout of the paper's Tables 1-3."""

from __future__ import annotations

from .matching import MATCHER_TEXT
from .metrics import format_eps


def _fmt(v, digits: int = 3) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def _matcher_text(m: str) -> str:
    return f"matcher `{m}`: {MATCHER_TEXT.get(m, m)}"


def paper_table(methods: dict, group: str, eps) -> list[str]:
    """Rows: method | MMS at both eps | average number of matches | repeatability at both eps."""
    e = [format_eps(x) for x in eps]
    head = (
        "| Method | "
        + " | ".join(f"MMS eps={x}" for x in e)
        + " | Avg. matches | "
        + " | ".join(f"Rep. eps={x}" for x in e)
        + " |"
    )
    lines = [head, "|" + " --- |" * (2 * len(e) + 2)]
    for name, groups in methods.items():
        g = groups.get(group)
        if g is None:
            continue
        cells = [_fmt(g[f"mms@{x}"]) for x in e] + [_fmt(g["matches"], 1)] + [_fmt(g[f"rep@{x}"]) for x in e]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def precision_table(methods: dict, group: str, eps) -> list[str]:
    e = [format_eps(x) for x in eps]
    lines = ["| Method | pairs | " + " | ".join(f"Precision eps={x}" for x in e) + " |", "|" + " --- |" * (len(e) + 2)]
    for name, groups in methods.items():
        g = groups.get(group)
        if g is None:
            continue
        lines.append(f"| {name} | {g['pairs']} | " + " | ".join(_fmt(g[f"precision@{x}"]) for x in e) + " |")
    return lines


def render_report(results: dict) -> str:
    cfg = results["config"]
    eps = cfg["eps"]
    methods = results["methods"]
    groups = []
    for per in methods.values():
        groups += [g for g in per if g != "all" and g not in groups]
    out = [
        "# Evaluation report",
        "",
        f"Set: `{cfg['set']}` ({cfg['set_kind']}, {cfg['samples']} fisheye images, "
        f"index sha256 `{cfg['set_index_sha256'][:16]}`).",
        *(
            [
                f"Images as stored in the set: fisheye {cfg['fisheye_size'][0]}x{cfg['fisheye_size'][1]}, perspective "
                f"{cfg['perspective_size'][0]}x{cfg['perspective_size'][1]} (width x height)."
            ]
            if cfg.get("fisheye_size")
            else []
        ),
        f"Keypoint budget: top {cfg['max_fisheye']} fisheye / {cfg['max_perspective']} perspective keypoints "
        "in the shared region; "
        f"{_matcher_text(cfg.get('matcher', 'mnn'))} (`--matcher`); "
        f"eps in perspective pixels: {', '.join(format_eps(x) for x in eps)}. "
        "Definitions: docs/evaluation.md.",
        "",
        "## All pairs",
        "",
        *paper_table(methods, "all", eps),
        "",
        *precision_table(methods, "all", eps),
    ]
    for g in groups:
        title = (
            f"Views whose axis lies {g[4:].strip()} degrees off the fisheye axis"
            if g.startswith("view")
            else f"Set group `{g}` (source/group)"
        )
        out += ["", f"## {title}", "", *paper_table(methods, g, eps), "", *precision_table(methods, g, eps)]
    return "\n".join(out) + "\n"
