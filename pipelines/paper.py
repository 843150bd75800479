"""The paper's recipe from raw captures: G2D (GTAV) and/or KITTI-360 -> evaluated model.

Sources (any combination):

- ``--g2d DIR`` (repeatable): a G2D capture folder (``dataset/images``, ``dataset/6dpose_list.txt``)
  with six 90-degree captures per location; becomes fisheye images (``cubemap2fisheye
  --layout g2d``), the GTAV-Hybrid sets (train / test split by location), and an
  ``images`` set of the captures themselves for Homographic Adaptation.
- ``--kitti360 ROOT``: the KITTI-360 raw layout; skip-sampled (``hybrid-datagen kitti360``)
  into fisheye folders per camera and an ``images`` set of the perspective frames.

Then the paper's training procedure (section 3.3 / 6.2): MagicPoint on synthetic shapes,
two rounds of Homographic Adaptation (100 homographies) on the perspective images, then
pseudo-labels of the hybrid sets and the joint stage, and finally ``hybrid-eval`` on every
test set against SIFT, ORB, AKAZE and BRISK. Hyper-parameters are ``configs/paper-*.toml``.

    python -m pipelines.paper --out runs/paper --g2d /data/g2d/run1 --g2d /data/g2d/run2 \\
        --kitti360 /data/KITTI-360 --device cuda --workers 16
    # on N GPUs: --nproc N runs every training stage under torchrun

``--quick`` shrinks every count and step to a smoke test (what the test suite runs).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import click

from . import steps

REPO = Path(__file__).resolve().parents[1]
CFG = REPO / "configs"


def prepare_g2d(out: Path, g2d: Path, q: dict, w: list, log: Path) -> tuple[list, list, list]:
    """G2D captures -> (hybrid train sets, hybrid test sets, images sets)."""
    g2d = g2d.resolve()
    name = g2d.parent.name if g2d.name == "dataset" else g2d.name
    fe = steps.cubemap2fisheye(
        g2d,
        out / f"fisheye-gtav-{name}",
        "--model",
        "equidistant",
        "--fov",
        185,
        "--size",
        q["fisheye_size"],
        "--rotations",
        q["rotations"],
        "--max-tilt",
        30,
        *w,
        layout="g2d",
        log=log,
    )
    tr = steps.shard_set(
        "sample-perspectives",
        fe,
        out / f"gtav-{name}-train",
        "--k",
        5,
        "--size",
        q["size"],
        "--split",
        "train",
        "--test-fraction",
        q["test_fraction"],
        *w,
        log=log,
    )
    te = steps.shard_set(
        "sample-perspectives",
        fe,
        out / f"gtav-{name}-test",
        "--k",
        5,
        "--size",
        q["size"],
        "--split",
        "test",
        "--test-fraction",
        q["test_fraction"],
        "--max-images",
        600,
        "--seed",
        1,
        *w,
        log=log,
    )
    im = steps.shard_set("pack-images", g2d / "images", out / f"gtav-{name}-images", "--size", q["size"], *w, log=log)
    return [tr], [te], [im]


def prepare_kitti360(out: Path, root: Path, q: dict, w: list, log: Path) -> tuple[list, list, list]:
    k = out / "kitti360"
    if not steps.done(k / "report.json", "kitti360 subsampling"):
        steps.run("hybrid-datagen", "kitti360", root, k, *q["kitti_args"], log=log)
    train, test = [], []
    for cam in ("image_02", "image_03"):
        if (k / cam / "train" / "manifest.jsonl").exists():
            train.append(
                steps.shard_set(
                    "sample-perspectives",
                    k / cam / "train",
                    out / f"kitti360-{cam}-train",
                    "--k",
                    5,
                    "--size",
                    q["size"],
                    *w,
                    log=log,
                )
            )
        if (k / cam / "test" / "manifest.jsonl").exists():
            test.append(
                steps.shard_set(
                    "sample-perspectives",
                    k / cam / "test",
                    out / f"kitti360-{cam}-test",
                    "--k",
                    5,
                    "--size",
                    q["size"],
                    "--seed",
                    1,
                    *w,
                    log=log,
                )
            )
    im = steps.shard_set(
        "pack-images", k / "perspective" / "train", out / "kitti360-images", "--size", q["size"], *w, log=log
    )
    return train, test, [im]


def label_all(sets: list[Path], ckpt: Path, name: str, q: dict, device: str, log: Path) -> list[Path]:
    return [
        steps.label(
            s, ckpt, name, "--config", CFG / "paper-adaptation.toml", "--device", device, *q["label_args"], log=log
        )
        for s in sets
    ]


def shards_args(sets: list[Path], labels: list[Path]) -> list:
    args = []
    for s, lab in zip(sets, labels):
        args += ["--shards", s, "--labels", lab]
    return args


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Output folder.")
@click.option(
    "--g2d",
    "g2d_dirs",
    multiple=True,
    type=click.Path(path_type=Path, exists=True),
    help="G2D capture folder (repeatable).",
)
@click.option(
    "--kitti360",
    "kitti_root",
    type=click.Path(path_type=Path, exists=True),
    default=None,
    help="KITTI-360 root (raw layout).",
)
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--nproc", type=int, default=1, show_default=True, help="Processes (GPUs) per training stage (torchrun).")
@click.option("--workers", type=int, default=8, show_default=True, help="Processes for data generation.")
@click.option("--quick", is_flag=True, help="Smoke-test sizes: tiny model, a few steps, tiny sets.")
def main(out, g2d_dirs, kitti_root, device, nproc, workers, quick):
    """Run the paper's recipe on your captures (see the module docstring).

    \b
    Example:
      python -m pipelines.paper --out runs/paper --g2d /data/g2d/run1 --kitti360 /data/KITTI-360 --device cuda
    """
    if not g2d_dirs and kitti_root is None:
        raise click.UsageError("give at least one source: --g2d DIR or --kitti360 ROOT")
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    log = out / "commands.jsonl"
    w = ["--workers", workers]
    q = quick_sizes() if quick else paper_sizes()
    train, test, images = [], [], []
    for g in g2d_dirs:
        for acc, new in zip((train, test, images), prepare_g2d(out, g, q, w, log)):
            acc += new
    if kitti_root is not None:
        for acc, new in zip((train, test, images), prepare_kitti360(out, kitti_root, q, w, log)):
            acc += new
    shapes = steps.shard_set(
        "synthetic-shapes", None, out / "shapes", "--count", q["shapes"], "--size", q["shapes_size"], *w, log=log
    )

    t = ["--device", device, *q["train_args"]]
    launch = {"nproc": nproc}
    ckpt = steps.train(out / "det0", "--shards", shapes, "--config", CFG / "paper-detector.toml", *t, log=log, **launch)
    for r in (1, 2):  # the paper's two rounds of Homographic Adaptation on perspective images
        labels = label_all(images, ckpt, f"round{r}", q, device, log)
        ckpt = steps.train(
            out / f"det{r}",
            *shards_args(images, labels),
            "--init",
            ckpt,
            "--config",
            CFG / "paper-detector-adapted.toml",
            *t,
            log=log,
            **launch,
        )
    labels = label_all(train, ckpt, "joint", q, device, log)
    ckpt = steps.train(
        out / "joint",
        *shards_args(train, labels),
        "--init",
        ckpt,
        "--stage",
        "joint",
        "--config",
        CFG / "paper-joint.toml",
        *t,
        log=log,
        **launch,
    )

    reports = {}
    for s in test:
        ev = steps.evaluate(
            s,
            out / f"eval-{s.name}",
            "ours,sift,orb,akaze,brisk",
            "--checkpoint",
            ckpt,
            "--device",
            device,
            *q["eval_args"],
            log=log,
        )
        reports[s.name] = str(ev / "report.md")
    summary = {"checkpoint": str(ckpt), "reports": reports, "seconds": round(time.perf_counter() - t0, 1)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"\nDone in {summary['seconds']} s: {json.dumps(reports, indent=2)}")


def paper_sizes() -> dict:
    """The paper's scale (section 6.1/6.2); steps and batch sizes come from configs/paper-*.toml."""
    return {
        "fisheye_size": 640,
        "size": 320,
        "rotations": 1,
        "test_fraction": 0.02,
        "shapes": 2_400_000,
        "shapes_size": 320,
        "kitti_args": ["--sampling", "stride", "--stride", 10, "--test-count", 600],
        "label_args": [],
        "train_args": [],
        "eval_args": [],
    }


def quick_sizes() -> dict:
    return {
        "fisheye_size": 128,
        "size": 64,
        "rotations": 2,
        "test_fraction": 0.5,
        "shapes": 32,
        "shapes_size": 64,
        "kitti_args": ["--sampling", "stride", "--stride", 10, "--test-count", 4, "--split-block", 2],
        "label_args": ["--num-homographies", 2],
        "train_args": ["--model", "tiny", "--steps", 2, "--batch-size", 2, "--workers", 0],
        "eval_args": ["--figures", 1],
    }


if __name__ == "__main__":
    steps.cli(main)
