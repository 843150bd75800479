"""The shipped model's fisheye scale by image size, chosen on validation locations only.

For each of ``--sizes``, the validation sets of ``pipelines.shipped`` (OUT/h-val-*) at that
fisheye size: the sets themselves at the size they were made at, else made again from the
same renders and view draws with the fisheye stored at that size (``pipelines.resolution``'s
sets, OUT/r<SIZE>/h-val-*, shared with it). The checkpoint and SIFT are calibrated on each
(``hybrid-eval --calibrate`` over ``--scales``; SIFT at scale 1 sets the floor of the rule,
eval/protocol.py), and the checkpoint's scale at that size is the protocol's rule applied to
its rows at its own score threshold (``min_score``, else ``threshold``): the highest MMS@3
among the scales whose correct@3 per pair reaches the floor, else the most correct@3; ties:
the smaller scale. The jointly chosen (scale, threshold) point is recorded beside it.

    python -m pipelines.size_rule --out runs/shipped --sizes 320,480,640 --install
    python -m pipelines.size_rule --out runs/smoke --sizes 160,320 --checkpoint runs/smoke/ft.pt --quick

Writes ``OUT/size-rule.json`` and ``OUT/size-rule.md`` (per size: every scale's validation
MMS@3 and correct@3 at the threshold, the floor, the choice). ``--install`` writes the
(side, scale) points into the checkpoint as ``inference.fisheye_scales``
(``InferenceConfig.fisheye_scale_at``: an image takes the point nearest its longer side by
ratio) with this record as its ``size_rule`` entry, atomically; nothing else in the file
changes (``without_size_rule`` gives back the dict it had, whose bytes' sha256 the record keeps).
No test location is read.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from pathlib import Path

import click

from hybridpoint.io import InputError, write_json_atomic, write_text_atomic

from . import steps
from .resolution import resized_set
from .shipped import SHIPPED

SCALES = "1,1.5,2,2.5"  # pipelines.shipped's grid


def stored_side(set_dir: Path) -> int:
    """The longer side (px) of the fisheye images a sample-perspectives set stores."""
    from hybridpoint.shards import ShardSet  # off the start-up path: h5py

    h, w = ShardSet(set_dir).sample(0)["fisheye/image"].shape[:2]
    return max(h, w)


def checkpoint_threshold(inference: dict) -> float:
    """The score threshold a checkpoint applies: its calibrated ``min_score``, else ``threshold``."""
    return inference.get("min_score", 0.0) or inference.get("threshold", 0.2)


def choose_scale(calibration: dict, label: str, threshold: float) -> dict:
    """The protocol's rule (eval/protocol.py ``choose``) on ``label``'s rows at ``threshold``."""
    from hybridpoint.eval.protocol import choose  # off the start-up path: torch

    rows = [r for r in calibration["methods"][label]["table"] if r["threshold"] == threshold]
    if not rows:
        raise InputError(
            f"{label}: threshold {threshold:g} is not on the calibration's grid; "
            "a size rule keeps the checkpoint's threshold"
        )
    return {"rows": rows, "chosen": choose(rows, calibration["reference"]["floor"])}


def with_size_rule(base: dict, record: dict) -> dict:
    """The checkpoint dict ``base`` with the record's points as ``inference.fisheye_scales`` and
    the record (which keeps ``base``'s inference dict) as ``size_rule``."""
    out = dict(base)
    out["inference"] = {**base["inference"], "fisheye_scales": tuple(tuple(p) for p in record["rule"])}
    out["size_rule"] = {**record, "base_inference": base["inference"]}
    return out


def without_size_rule(ck: dict) -> dict:
    """The checkpoint dict as it was before ``with_size_rule`` (``ck`` itself if it has no rule)."""
    if "size_rule" not in ck:
        return ck
    out = {k: v for k, v in ck.items() if k != "size_rule"}
    out["inference"] = ck["size_rule"]["base_inference"]
    return out


def page(record: dict) -> str:
    """OUT/size-rule.md: a pure function of the record."""
    lines = [
        "# The fisheye scale by image size (validation locations only)",
        "",
        f"Checkpoint `{record['checkpoint']}` at its score threshold {record['threshold']:g}; "
        f"validation locations: {', '.join(record['locations'])}; made by `python -m pipelines.size_rule`.",
        "",
        "| fisheye side (px) | pairs | floor (1.2 x SIFT@1) | "
        + " | ".join(f"x{s:g} MMS@3 (correct@3)" for s in record["scales"])
        + " | chosen | joint choice (scale, threshold) |",
        "| --- " * (len(record["scales"]) + 5) + "|",
    ]
    for side, r in record["sizes"].items():
        cells = []
        for s in record["scales"]:
            row = next((x for x in r["rows"] if x["scale"] == s), None)
            cells.append("-" if row is None else f"{row['mms@3'] or 0.0:.3f} ({row['correct@3']:.1f})")
        j = r["joint"]
        lines.append(
            f"| {side} | {r['pairs']} | {r['floor']:.1f} | {' | '.join(cells)} | **x{r['scale']:g}** | "
            f"x{j['scale']:g}, {j['threshold']} |"
        )
    lines += ["", f"Rule: {json.dumps(record['rule'])} ((side px, scale): the point nearest an image's longer side)."]
    return "\n".join(lines) + "\n"


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    required=True,
    help="The pipelines.shipped output folder (its h-val-* sets).",
)
@click.option("--sizes", default="320,480,640", show_default=True, help="Fisheye sides (px), comma list.")
@click.option(
    "--checkpoint",
    type=click.Path(path_type=Path),
    default=SHIPPED,
    show_default="hybridpoint/weights/hybridpoint-aliked-n16.pt",
    help="The model the rule is for (--install writes into it).",
)
@click.option("--scales", default=SCALES, show_default=True, help="Fisheye scales the calibration tries.")
@click.option("--install", is_flag=True, help="Write the rule into the checkpoint (inference.fisheye_scales).")
@click.option("--quick", is_flag=True, help="Smoke-test grid (scales 1,2).")
def main(out, sizes, checkpoint, scales, install, quick) -> None:
    """Choose the checkpoint's fisheye scale at each image size on the validation locations.

    \b
    Example:
      python -m pipelines.size_rule --out runs/shipped --sizes 320,480,640 --install
    """
    from hybridpoint.models import read_checkpoint  # off the start-up path: torch
    from hybridpoint.models.checkpoint import checkpoint_bytes, save_checkpoint  # off the start-up path: torch

    t0 = time.perf_counter()
    try:
        sides = sorted({int(s) for s in sizes.split(",")})
        grid = sorted({float(s) for s in ("1,2" if quick else scales).split(",")})
    except ValueError:
        raise click.UsageError(f"--sizes {sizes} / --scales {scales}: expected comma lists of numbers") from None
    if not sides or min(sides) < 16 or min(grid) <= 0:
        raise click.UsageError("--sizes: sides of at least 16 px; --scales: positive")
    val = sorted(p for p in out.glob("h-val-*") if (p / "index.json").is_file())
    if not val:
        print(f"pipeline: {out}: no h-val-* sets (run pipelines.shipped --out {out} first)", file=sys.stderr)
        sys.exit(2)
    if not checkpoint.is_file():
        print(f"pipeline: {checkpoint}: checkpoint not found", file=sys.stderr)
        sys.exit(2)
    ck = read_checkpoint(checkpoint)
    if ck.get("model_config", {}).get("family") != "aliked":
        print(f"pipeline: {checkpoint}: a size rule is for aliked-family checkpoints", file=sys.stderr)
        sys.exit(2)
    base = without_size_rule(ck)
    threshold = checkpoint_threshold(base["inference"])
    base_sha = hashlib.sha256(checkpoint_bytes(base)).hexdigest()
    # the calibrations must be of this file or of the file it was before its rule (the same weights)
    same_weights = {hashlib.sha256(checkpoint.read_bytes()).hexdigest(), base_sha}
    log = out / "size-rule-commands.jsonl"
    made_at = stored_side(val[0])
    record = {
        "checkpoint": str(checkpoint),
        "base_sha256": base_sha,
        "threshold": threshold,
        "scales": grid,
        "sizes": {},
    }
    for side in sides:
        sets = val if side == made_at else [resized_set(s, out / f"r{side}" / s.name, side, log) for s in val]
        cal_path = out / f"r{side}" / "cal-size-rule" / "calibration.json"
        methods = f"ours={checkpoint},sift"
        if not steps.done(cal_path, "calibration"):
            steps.run(
                "hybrid-eval",
                *sets,
                *("--calibrate", "--methods", methods, "--scales", ",".join(f"{s:g}" for s in grid)),
                *("--out", cal_path.parent),
                log=log,
            )
        cal = json.loads(cal_path.read_text())
        used = {d.get("sha256") for k, d in cal.get("method_details", {}).items() if k.split("@")[0] == "ours"}
        if not used <= same_weights:  # a calibration kept from a run of another checkpoint
            raise InputError(
                f"{cal_path}: calibrated another checkpoint than {checkpoint}; "
                f"remove {cal_path.parent} to calibrate again"
            )
        pick = choose_scale(cal, "ours", threshold)
        joint = cal["methods"]["ours"]
        record["locations"] = cal["locations"]
        record["sizes"][str(side)] = {
            "pairs": cal["pairs"],
            "floor": cal["reference"]["floor"],
            "scale": pick["chosen"]["scale"],
            "rows": [{k: r[k] for k in ("scale", "mms@3", "correct@3", "n1", "n2")} for r in pick["rows"]],
            "joint": {"scale": joint["scale"], "threshold": joint["threshold"], "mms@3": joint["mms@3"]},
            "calibration_sha256": hashlib.sha256(cal_path.read_bytes()).hexdigest(),
        }
    record["rule"] = [[side, r["scale"]] for side, r in ((int(k), v) for k, v in record["sizes"].items())]
    write_json_atomic(out / "size-rule.json", record)
    write_text_atomic(out / "size-rule.md", page(record))
    print(page(record))
    if install:
        save_checkpoint(with_size_rule(base, {k: v for k, v in record.items() if k != "checkpoint"}), checkpoint)
        print(f"installed the rule into {checkpoint}")
    print(f"wrote {out / 'size-rule.md'} ({(time.perf_counter() - t0) / 60:.1f} min)")


if __name__ == "__main__":
    steps.cli(main)
