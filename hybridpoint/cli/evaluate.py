"""`hybrid-eval`: evaluate ours and the baselines on a hybrid shard set. Only parses and calls.

The config is ``EvalConfig`` by ``hybridpoint.config.resolve``: its defaults, then
``--config``, then the options given.
"""

from __future__ import annotations

import click

from ..eval.methods import methods_help
from .common import config_option, given_flags, run_cli

EVAL = "hybridpoint.eval.evaluate:EvalConfig"  # the one home of the defaults (imported for --help only)


def _floats(text: str | None, name: str):
    from ..io import InputError

    if text is None:
        return None
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise InputError(f"{name}: expected comma-separated numbers, got {text!r}") from None


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("set_dir", metavar="SET", type=click.Path(file_okay=False))
@click.option(
    "--methods",
    default=None,
    help=methods_help() + " [ours,sift,orb,akaze,brisk]",
)
@config_option(
    "--checkpoint",
    config=EVAL,
    key="checkpoint",
    help="Checkpoint of 'ours' (default: the shipped model).",
)
@click.option(
    "--out",
    "out_dir",
    required=True,
    type=click.Path(file_okay=False),
    help="Output folder (results.json, report.md, figures/, features/).",
)
@click.option(
    "--config",
    "config_file",
    default=None,
    type=click.Path(dir_okay=False),
    help="TOML/JSON overrides of EvalConfig; the options given override it.",
)
@config_option(
    "--eps",
    config=EVAL,
    key="eps",
    to_config=lambda text: {"eps": _floats(text, "--eps")},
    help="Correct distances in perspective pixels, e.g. 3,5 (default: 3,5 synthetic sets, 5,10 real pairs).",
)
@config_option(
    "--max-fisheye", config=EVAL, key="max_fisheye", type=int, help="Fisheye keypoint budget in the shared region."
)
@config_option(
    "--max-perspective",
    config=EVAL,
    key="max_perspective",
    type=int,
    help="Perspective keypoint budget in the shared region.",
)
@config_option("--figures", config=EVAL, key="figures", type=int, help="Number of pairs drawn as match figures.")
@config_option("--limit", config=EVAL, key="limit", type=int, help="Evaluate only the first N samples (0 = all).")
@config_option(
    "--device",
    config=EVAL,
    key="method.device",
    help="Torch device for learned methods: auto (cuda if available), cpu, cuda, cuda:1 ...",
)
@config_option(
    "--batch-size",
    config=EVAL,
    key="method.batch_size",
    type=int,
    help="Images per forward pass of learned methods.",
)
@click.option(
    "--threads",
    type=int,
    default=0,
    show_default=True,
    help="Torch CPU threads for learned methods; 0 = auto (idle CPUs by load average, or OMP_NUM_THREADS).",
)
def evaluate_cmd(set_dir, out_dir, config_file, threads, **_):
    """Evaluate keypoints and descriptors of several methods on the fisheye/perspective
    pairs of a hybrid shard set (repeatability, matching score, precision, matches).

    Features are cached under OUT/features, so a rerun only recomputes the metrics.

    \b
    Example:
      hybrid-eval runs/hybrid-test --methods ours,sift,aliked-n16,disk --out runs/eval      # ours = the shipped model
      hybrid-eval runs/hybrid-test --methods ours,sift,orb,akaze,brisk --checkpoint runs/demo/finetune/checkpoint.pt \\
          --out runs/eval
      hybrid-eval runs/pairs --methods ours=runs/a.pt,superpoint-persp=runs/sp.pt,sift --out runs/eval-real
    """
    from ..config import resolve
    from ..eval.evaluate import EvalConfig, evaluate_set

    cfg = resolve(EvalConfig(), config_file, given_flags(methods="methods"))
    from ..eval.methods import OPENCV_METHODS, configure_torch_threads

    if any(
        t.strip() and t.strip() not in OPENCV_METHODS for t in cfg.methods.split(",")
    ):  # OpenCV-only runs never import torch
        configure_torch_threads(threads)
    path = evaluate_set(set_dir, out_dir, cfg)
    click.echo(f"wrote {path} and {path.parent / 'report.md'}")


def main(argv=None):
    run_cli(evaluate_cmd, "hybrid-eval", argv)


if __name__ == "__main__":
    main()
