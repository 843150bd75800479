"""The paper's procedure from scratch at CPU scale: real cube maps -> fisheye -> hybrid
shards -> MagicPoint -> Homographic Adaptation -> joint training -> evaluation.

This was ``make demo`` before a model shipped (``make demo`` now evaluates the shipped
model and fine-tunes it briefly: pipelines/demo.py). It runs on the cube maps shipped in
data/cubemaps, in about 20 minutes on 2 CPU cores, and shows the paper's pipeline working
end to end; minutes of CPU training from scratch make a weak model (README):

1. ``cubemap2fisheye``: each cube map becomes fisheye images (equidistant, 185 deg)
   seen from random virtual-camera orientations; train and test use different
   locations.
2. ``sample-perspectives --k 5``: K = 5 perspective views per fisheye image with their
   hybrid homographies, as `hybrid` shard sets (320x320 grayscale, as the paper).
3. ``synthetic-shapes``: the detector pre-training set.
4. ``hybrid-train`` detector stage on shapes (MagicPoint), then rounds of Homographic
   Adaptation (``hybrid-train label``) and detector training on the pseudo-labels, then
   the joint stage (L_det + gamma L_des) on the labelled hybrid set.
5. ``hybrid-eval``: ours against SIFT, ORB, AKAZE and BRISK on the held-out set.
6. ``hybrid-datagen inspect``: contact sheets to check the geometry by eye.

Everything lands in --out; an interrupted run resumes where it stopped.

    python -m pipelines.scratch --out runs/scratch
    python -m pipelines.scratch --out runs/proof --cubemaps data/cubemaps \\
        --train hall,konzerthaus,nightlights,park --test brightday,crossroads,park2,pillars,streetlamp \\
        --scale 4
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import click

from . import steps

REPO = Path(__file__).resolve().parents[1]


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option(
    "--out", type=click.Path(path_type=Path), default=Path("runs/scratch"), show_default=True, help="Output folder."
)
@click.option(
    "--cubemaps",
    type=click.Path(path_type=Path),
    default=REPO / "data" / "cubemaps",
    show_default=True,
    help="Cube-map tree (one folder of F,R,B,L,U,D faces per location).",
)
@click.option("--train", "train_locs", default="hall,konzerthaus,park", show_default=True, help="Training locations.")
@click.option("--test", "test_locs", default="nightlights", show_default=True, help="Held-out test locations.")
@click.option(
    "--scale",
    type=int,
    default=1,
    show_default=True,
    help="Multiplies data and training steps (1: about 15 minutes on 2 CPU cores).",
)
@click.option("--rounds", type=int, default=1, show_default=True, help="Homographic Adaptation rounds (paper: 2).")
@click.option("--model", default="tiny", show_default=True, help="Model preset (tiny trains on a CPU; paper on GPUs).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--workers", type=int, default=2, show_default=True, help="Processes for data generation and loading.")
@click.option(
    "--baseline/--no-baseline",
    default=False,
    show_default=True,
    help="Also train the perspective-only baseline (same recipe, pinhole images only) and evaluate it.",
)
@click.option(
    "--baseline-model", default="superpoint", show_default=True, help="Preset of the perspective-only baseline."
)
@click.option("--quick", is_flag=True, help="Smoke-test sizes (tiny images, a few steps): what the test suite runs.")
def main(
    out: Path,
    cubemaps: Path,
    train_locs: str,
    test_locs: str,
    scale: int,
    rounds: int,
    model: str,
    device: str,
    workers: int,
    baseline: bool,
    baseline_model: str,
    quick: bool,
) -> None:
    """Train the paper's model from scratch on the shipped cube maps (see the module docstring).

    \b
    Example:
      python -m pipelines.scratch --out runs/scratch
      python -m pipelines.scratch --out runs/big --scale 4 --rounds 2 --baseline
    """
    t0 = time.perf_counter()
    q = sizes(scale, quick)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "commands.jsonl"
    w = ["--workers", workers]
    train_names, test_names = train_locs.split(","), test_locs.split(",")
    if set(train_names) & set(test_names):
        raise click.UsageError("--train and --test share locations")

    # 1-2: fisheye images and hybrid shard sets; train and test from different locations.
    fisheye = {}
    for split, names, rotations in (("train", train_names, q["rotations"]), ("test", test_names, q["test_rotations"])):
        cubes = steps.link_locations(cubemaps, names, out / "cubemaps" / split)
        fisheye[split] = steps.cubemap2fisheye(
            cubes,
            out / f"fisheye-{split}",
            "--model",
            "equidistant",
            "--fov",
            185,
            "--size",
            q["fisheye_size"],
            "--rotations",
            rotations,
            "--max-tilt",
            30,
            "--seed",
            0 if split == "train" else 1,
            *w,
            log=log,
        )
    hybrid_train = steps.shard_set(
        "sample-perspectives",
        fisheye["train"],
        out / "hybrid-train",
        "--k",
        5,
        "--size",
        q["size"],
        "--seed",
        0,
        *w,
        log=log,
    )
    hybrid_test = steps.shard_set(
        "sample-perspectives",
        fisheye["test"],
        out / "hybrid-test",
        "--k",
        5,
        "--size",
        q["size"],
        "--seed",
        1,
        *w,
        log=log,
    )
    shapes = steps.shard_set(
        "synthetic-shapes",
        None,
        out / "shapes",
        "--count",
        q["shapes"],
        "--size",
        q["shapes_size"],
        "--seed",
        0,
        *w,
        log=log,
    )

    # 3-4: MagicPoint on shapes, Homographic Adaptation rounds, joint training.
    ckpt = train_model(out, "", model, shapes, hybrid_train, q, rounds, device, workers, log)
    methods = f"ours={ckpt},sift,orb,akaze,brisk"

    # The perspective-only stand-in for SuperPoint: the same recipe on pinhole images
    # only (the "fisheye" slot of its hybrid set holds a 120-degree pinhole image).
    if baseline:
        cubes = out / "cubemaps" / "train"
        persp_src = steps.cubemap2fisheye(
            cubes,
            out / "persp-train-src",
            "--model",
            "pinhole",
            "--fov",
            120,
            "--size",
            q["fisheye_size"],
            "--rotations",
            q["rotations"],
            "--max-tilt",
            30,
            "--seed",
            2,
            *w,
            log=log,
        )
        persp_train = steps.shard_set(
            "sample-perspectives",
            persp_src,
            out / "persp-train",
            "--k",
            5,
            "--size",
            q["size"],
            "--seed",
            2,
            "--config",
            REPO / "configs" / "perspective-only-views.toml",
            *w,
            log=log,
        )
        # MagicPoint sees shapes only, so with the same preset its run would repeat det0 bit for bit: reuse it
        det0 = out / "det0" / "checkpoint.pt" if baseline_model == model else None
        base = train_model(out, "persp-", baseline_model, shapes, persp_train, q, rounds, device, workers, log, det0)
        methods += f",{baseline_model}-persp={base}"

    # 5-6: evaluation against the OpenCV baselines, contact sheets.
    ev = steps.evaluate(hybrid_test, out / "eval", methods, "--device", device, *q["eval_args"], log=log)
    for s in (hybrid_train, shapes):
        sheet = out / f"{s.name}-sheet.png"
        if not steps.done(sheet, "contact sheet"):
            steps.run("hybrid-datagen", "inspect", s, "--out", sheet, log=log)

    summary = {
        "checkpoint": str(ckpt),
        "results": str(ev / "results.json"),
        "report": str(ev / "report.md"),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"\nDone in {summary['seconds']} s. Report: {ev / 'report.md'}")
    report = (ev / "report.md").read_text(encoding="utf-8")
    print(report[report.find("| Method") :].split("\n\n")[0])  # the first table: all pairs


def sizes(scale: int, quick: bool) -> dict:
    """Data sizes and steps: the demo's (times ``scale``), or a smoke test's."""
    if quick:
        return {
            "rotations": 2,
            "test_rotations": 1,
            "fisheye_size": 128,
            "size": 64,
            "shapes": 32,
            "shapes_size": 64,
            "steps": (2, 2, 2),
            "train_args": ["--batch-size", 2, "--workers", 0],
            "label_args": ["--num-homographies", 2],
            "eval_args": ["--figures", 1],
        }
    # MagicPoint needs about 1000 steps of batch 8 before it fires on real images at the
    # labelling threshold (0.015); fewer give empty pseudo-labels.
    return {
        "rotations": 16 * scale,
        "test_rotations": 8,
        "fisheye_size": 640,
        "size": 320,
        "shapes": 4000 * scale,
        "shapes_size": 160,
        "steps": (1200 * scale, 300 * scale, 400 * scale),
        "train_args": [],
        "label_args": [],
        "eval_args": [],
    }


def train_model(
    out: Path,
    prefix: str,
    model: str,
    shapes: Path,
    hybrid: Path,
    q: dict,
    rounds: int,
    device: str,
    workers: int,
    log: Path,
    det0: Path | None = None,
) -> Path:
    """MagicPoint on shapes (or the given ``det0``), `rounds` of Homographic Adaptation on
    `hybrid`, then the joint stage."""
    cfg = REPO / "configs"
    det_steps, round_steps, joint_steps = q["steps"]
    common = ["--model", model, "--device", device, "--workers", workers, *q["train_args"]]
    ckpt = det0 or steps.train(
        out / f"{prefix}det0",
        "--shards",
        shapes,
        "--config",
        cfg / "demo-detector.toml",
        "--steps",
        det_steps,
        *common,
        log=log,
    )
    labels = None
    for r in range(1, rounds + 1):
        labels = steps.label(
            hybrid,
            ckpt,
            f"round{r}",
            "--config",
            cfg / "demo-adaptation.toml",
            "--device",
            device,
            *q["label_args"],
            log=log,
        )
        if r < rounds:
            ckpt = steps.train(
                out / f"{prefix}det{r}",
                "--shards",
                hybrid,
                "--labels",
                labels,
                "--init",
                ckpt,
                "--config",
                cfg / "demo-detector.toml",
                "--steps",
                round_steps,
                *common,
                log=log,
            )
    return steps.train(
        out / f"{prefix}joint",
        "--shards",
        hybrid,
        "--labels",
        labels,
        "--init",
        ckpt,
        "--config",
        cfg / "demo-joint.toml",
        "--steps",
        joint_steps,
        *common,
        log=log,
    )


if __name__ == "__main__":
    steps.cli(main)
