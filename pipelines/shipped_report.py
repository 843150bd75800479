"""docs/results.md from docs/results.json: the test summary of ``pipelines.shipped`` (the
calibrated protocol of hybrid-eval, eval/protocol.py) as the project's results page.

    python -m pipelines.shipped_report                      # rewrite docs/results.md from docs/results.json
    python -m pipelines.shipped_report --check              # exit 1 if docs/results.md is not that page

The page is a pure function of the JSON, so a test can check that the committed page is the
committed summary's, and that the summary names the shipped weights' sha256.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hybridpoint.eval.protocol_report import comparison_table, render_summary
from hybridpoint.io import write_text_atomic

REPO = Path(__file__).resolve().parents[1]
DOCS_JSON = REPO / "docs" / "results.json"
DOCS_MD = REPO / "docs" / "results.md"


def trim(summary: dict) -> dict:
    """The summary as committed: file paths made relative to the repository where they lie in it
    (machine-specific run folders are kept as they were written)."""

    def rel(p: str) -> str:
        try:
            return str(Path(p).resolve().relative_to(REPO))
        except (ValueError, OSError):
            return p

    out = dict(summary)
    out["checkpoints"] = {rel(k): v for k, v in summary.get("checkpoints", {}).items()}
    return out


def _ablation_sets(abl: dict) -> str:
    """Which pairs the ablation was tested on, from its sets (a summary without them: both kinds)."""
    names = list(abl.get("sets") or ["h-test", "h-wide"])
    wide = any(n.startswith("h-wide") for n in names)
    test = any(n.startswith("h-test") for n in names)
    far = "the wide pairs (views sampled far off-axis, configs/wide-views.toml)"
    if test and wide:
        return f"the test pairs and {far}"
    return f"{far} only" if wide else "the test pairs only (the wide pairs were not evaluated)"


def render(summary: dict, minutes: float | None = None) -> str:
    head = [
        "Generated from `docs/results.json` by `python -m pipelines.shipped_report`; the JSON is the test summary "
        "of `python -m pipelines.shipped --out runs/shipped --write-docs` (the recipe: models/README.md; the splits "
        "and every choice: data_cards/shipped-model-data.md; the metrics: docs/evaluation.md)."
    ]
    if minutes is not None:
        head.append(f"That run took {minutes:.0f} minutes, skipping the steps already complete.")
    shipped = summary.get("shipped")
    if shipped:
        head.append(
            f"**What ships** (`{shipped['file']}`, sha256 `{shipped['sha256'][:16]}...`): "
            f"the row `{shipped['label']}`, "
            f"the best on the validation locations of the candidates and the untrained start; weights: "
            f"{shipped['weights_from']}; inference rule: its calibrated point."
        )
    text = render_summary(summary, title="Results: fisheye/perspective matching on locations never used for any choice")
    first, _, rest = text.partition("\n\n")
    page = f"{first}\n\n" + " ".join(head) + f"\n\n{rest}"
    abl = summary.get("ablation")
    if abl:
        c = abl["comparison"]
        seeds = abl.get("seeds", {})
        lines = [
            "# The paper's ablation: hybrid views against perspective-only views",
            "",
            f"The same recipe and budget, one run per seed, trained on the training locations' hybrid views "
            f"({c['a']}) or on perspective-only views of the same locations ({c['b']}); each run calibrated "
            f"on the validation locations at its training scale (x2), then tested on {abl['pairs']} pairs of "
            f"{abl['images']} fisheye images of the {len(abl['locations'])} test locations: {_ablation_sets(abl)}.",
        ]
        if seeds:
            lines += ["", "| recipe | seeds | MMS@3 | correct@3 | AUC@0.5 |", "| --- | --- | --- | --- | --- |"]
            for name, g in seeds.items():
                cells = [f"{g[k]['mean']:.3f} +- {g[k]['std']:.3f}" for k in ("mms@3", "correct@3", "rot_auc@0.5")]
                lines.append(f"| {name} | {len(g['members'])} | " + " | ".join(cells) + " |")
        page += "\n" + "\n".join([*lines, "", *comparison_table(c)]) + "\n"
    return page


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m pipelines.shipped_report",
        description="Write docs/results.md from docs/results.json (example: python -m pipelines.shipped_report).",
    )
    ap.add_argument("summary", nargs="?", type=Path, default=DOCS_JSON, help="summary JSON [docs/results.json]")
    ap.add_argument("--out", type=Path, default=DOCS_MD, help="page to write [docs/results.md]")
    ap.add_argument("--check", action="store_true", help="only check that --out is the page of the summary")
    a = ap.parse_args(argv)
    try:
        summary = json.loads(a.summary.read_text())
    except (OSError, ValueError) as e:
        print(f"pipelines.shipped_report: {a.summary}: {e}", file=sys.stderr)
        return 2
    page = render(summary)
    if a.check:
        same = a.out.is_file() and a.out.read_text() == page
        print(f"{a.out}: {'up to date' if same else 'differs from the page of ' + str(a.summary)}")
        return 0 if same else 1
    write_text_atomic(a.out, page)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
