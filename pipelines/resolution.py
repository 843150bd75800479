"""The shipped evaluation at another fisheye resolution: the validation and test sets of
``pipelines.shipped`` made again with the fisheye images stored at ``--size`` px instead of
320 (the same 640 px renders, orientations and view seeds: each set's own recorded
``sample-perspectives`` config with only the fisheye's stored size changed; the views stay
320 px), every method calibrated again on those validation pairs by the same rule, then
tested once on those test pairs. Run it after ``pipelines.shipped`` with the same ``--out``;
it chooses nothing that ships (the shipped file's scale by size comes from
``pipelines.size_rule``, on the same validation sets), it reports whether the ranking holds at
another resolution.

    python -m pipelines.resolution --out runs/shipped --size 480 \\
        --checkpoint ours-s0=A.pt --checkpoint ours-s1=B.pt --checkpoint ours-s2=C.pt
    python -m pipelines.resolution --out runs/smoke --size 480 --quick    # after pipelines.shipped --quick

Writes ``OUT/r<SIZE>/`` (the sets ``h-val-*``, ``h-test-*``, ``cal/``, ``test/`` and
``results.md``); ``--write-docs`` also writes that page and its summary as
``docs/results-r<SIZE>.{md,json}`` (checkpoint paths relative to the repository). A view
draw whose footprint touches the fisheye's border may be redrawn at the other size (the
valid region is checked in stored pixels), so a few views differ.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import click

from hybridpoint.eval.protocol_report import render_summary
from hybridpoint.io import write_json_atomic, write_text_atomic

from . import steps
from .shipped import SHIPPED, parse_checkpoints
from .shipped_report import REPO, trim

PEERS = "start,sift,aliked-t16,sift@rect"  # the untrained start, the classical and the learned peer, the control


def resized_set(src: Path, out: Path, size: int, log) -> Path:
    """``src`` (a sample-perspectives set of OUT) again from its own fisheye folder and config,
    the fisheye stored at ``size`` px; the views keep their size."""
    if steps.done(out / "index.json", "sample-perspectives set"):
        return out
    try:
        cfg = json.loads((src / "index.json").read_text())["config"]
        folder = src.parent / cfg["input"]["folder"]
        persp = dict(cfg["perspectives"])
    except (OSError, ValueError, KeyError) as e:
        print(f"pipeline: {src / 'index.json'}: not a sample-perspectives set ({e})", file=sys.stderr)
        sys.exit(2)
    persp["size"] = [size, size]
    conf = out.parent / f"{out.name}.config.json"
    write_json_atomic(conf, persp)
    steps.run("hybrid-datagen", "sample-perspectives", folder, out, "--config", conf, log=log)
    return out


def page(summary: dict, size: int) -> str:
    """The results page of a summary of this pipeline (a pure function of it)."""
    title = f"Results at {size} px fisheye images (views 320 px): calibrated and tested again"
    first, _, rest = render_summary(summary, title=title).partition("\n\n")
    note = (
        f"Made by `python -m pipelines.resolution --size {size}` after `pipelines.shipped`: the validation "
        f"and test sets of that run made again with the fisheye images stored at {size} px (the same renders "
        "and view draws), every method calibrated again on the validation pairs and tested once. It chooses "
        "nothing that ships: the shipped file's fisheye scale at each size comes from `pipelines.size_rule`, "
        "the same rule on these validation pairs (only the shipped model and SIFT, at the file's threshold)."
    )
    return f"{first}\n\n{note}\n\n{rest}"


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    default=Path("runs/shipped"),
    show_default=True,
    help="The pipelines.shipped output folder (its h-val-* and h-test-* sets are made again).",
)
@click.option("--size", type=click.IntRange(16, 4096), default=480, show_default=True, help="Stored fisheye size (px).")
@click.option(
    "--checkpoint",
    "checkpoints",
    multiple=True,
    metavar="[LABEL=]PATH",
    help="A model of ours to evaluate (repeat; labels NAME-sN form a seed group). Default: the shipped file.",
)
@click.option("--peers", default=PEERS, show_default=True, help="The other methods (hybrid-eval --methods names).")
@click.option("--scales", default="1,1.5,2", show_default=True, help="Fisheye scales the calibration tries.")
@click.option("--write-docs", is_flag=True, help="Also write docs/results-r<SIZE>.md and .json.")
@click.option("--quick", is_flag=True, help="Smoke-test sizes (after pipelines.shipped --quick): SIFT as the peer.")
def main(out, size, checkpoints, peers, scales, write_docs, quick) -> None:
    """Calibrate and test every method again with the fisheye images at another resolution.

    \b
    Example:
      python -m pipelines.resolution --out runs/shipped --size 480 --checkpoint ours=runs/shipped/ft-main/checkpoint.pt
    """
    t0 = time.perf_counter()
    sets = {
        role: sorted(p for p in out.glob(f"h-{role}-*") if (p / "index.json").is_file()) for role in ("val", "test")
    }
    if not sets["val"] or not sets["test"]:
        print(f"pipeline: {out}: no h-val-* / h-test-* sets (run pipelines.shipped --out {out} first)", file=sys.stderr)
        sys.exit(2)
    models = parse_checkpoints(checkpoints) if checkpoints else {"ours": SHIPPED}
    for path in models.values():
        if not path.is_file():
            print(f"pipeline: {path}: checkpoint not found", file=sys.stderr)
            sys.exit(2)
    if quick:
        peers, scales = "start,sift", "1,2"
    base = out / f"r{size}"
    base.mkdir(parents=True, exist_ok=True)
    log = base / "commands.jsonl"
    val = [resized_set(s, base / s.name, size, log) for s in sets["val"]]
    test = [resized_set(s, base / s.name, size, log) for s in sets["test"]]

    methods = ",".join([*(f"{k}={v}" for k, v in models.items()), peers])
    grid = ("--scales", scales, "--rect-scales", scales)
    cal = base / "cal" / "calibration.json"
    if not steps.done(cal, "calibration"):
        steps.run("hybrid-eval", *val, "--calibrate", "--methods", methods, *grid, "--out", cal.parent, log=log)
    chosen = json.loads(cal.read_text())["methods"]
    ours = max(models, key=lambda k: chosen[k]["mms@3"] or 0.0)  # the one reported: best on these validation pairs
    summary = base / "test" / "summary.json"
    if not steps.done(summary, "test evaluation"):
        steps.run(
            "hybrid-eval",
            *test,
            *("--calibration", cal, "--methods", methods, *grid, "--ours", ours, "--out", summary.parent),
            log=log,
        )
    result = trim(json.loads(summary.read_text()))
    text = page(result, size)
    write_text_atomic(base / "results.md", text)
    if write_docs:
        write_json_atomic(REPO / "docs" / f"results-r{size}.json", result)
        write_text_atomic(REPO / "docs" / f"results-r{size}.md", text)
    print(f"\nwrote {base / 'results.md'} ({(time.perf_counter() - t0) / 60:.1f} min)")


if __name__ == "__main__":
    steps.cli(main)
