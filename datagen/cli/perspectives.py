"""`hybrid-datagen sample-perspectives | pack-images | pack-pairs`: parse options, call datagen.perspectives."""

from __future__ import annotations

import functools
import shlex
import sys

import click

from datagen.perspectives import (
    ImagesConfig,
    PairsConfig,
    PerspectivesConfig,
    make_hybrid_set,
    make_images_set,
    make_pairs_set,
)
from hybridpoint.cli.common import parse_size
from hybridpoint.config import from_file, merge
from hybridpoint.io import InputError


def _report(out: str, index: dict, what: str) -> None:
    if "shard_index" in index:  # one slice of a job array: a partial index
        click.echo(
            f"{out}: slice {index['shard_index']} of {index['num_shards']}: {len(index['shards'])} shards done; "
            "run merge-index when every slice is",
            err=True,
        )
    else:
        click.echo(f"{out}: {index['count']} {what} in {len(index['shards'])} shards", err=True)


def _command_line() -> str:
    return "hybrid-datagen " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def _slicing(f, size: bool = True):
    f = click.option(
        "--num-shards",
        type=int,
        default=1,
        show_default=True,
        help="Job-array size: the set is made by this many independent jobs.",
    )(f)
    f = click.option(
        "--shard-index",
        type=int,
        default=0,
        show_default=True,
        help="This job's slice (0-based): it makes shards i with i % N == I; run merge-index when all are done.",
    )(f)
    f = click.option(
        "--workers", type=int, default=1, show_default=True, help="Worker processes (same bytes for any number)."
    )(f)
    f = click.option("--samples-per-shard", type=int, default=256, show_default=True, help="Samples per HDF5 shard.")(f)
    if size:
        f = click.option("--size", default="320", show_default=True, help="Stored image size, N or WxH (paper: 320).")(
            f
        )
    f = click.option(
        "--color/--gray", default=False, show_default=True, help="Store RGB instead of grayscale (paper: grayscale)."
    )(f)
    return f


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("input_dir", metavar="INPUT", type=click.Path(file_okay=False, path_type=str))
@click.argument("out", type=click.Path(path_type=str))
@click.option(
    "--k", "k", type=int, default=5, show_default=True, help="Perspective views per fisheye image (paper: 5)."
)
@click.option(
    "--seed",
    type=int,
    default=0,
    show_default=True,
    help="Seed of every draw (per sample: default_rng([seed, index])).",
)
@click.option(
    "--split",
    type=click.Choice(["all", "train", "test"]),
    default="all",
    show_default=True,
    help="Which part of the split by source location to make.",
)
@click.option(
    "--test-fraction",
    type=float,
    default=0.0,
    show_default=True,
    help="Fraction of source locations in the test split.",
)
@click.option(
    "--max-images",
    type=int,
    default=0,
    show_default=True,
    help="Keep this many images of the split (seeded choice; 0 = all).",
)
@click.option(
    "--preset",
    type=click.Choice(["default", "extreme"]),
    default="default",
    show_default=True,
    help="Homography ranges (extreme: the paper's extreme homographies).",
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(dir_okay=False, path_type=str),
    default=None,
    help="TOML/JSON overrides of the config (e.g. [homography] trans_x = [-1, 1]).",
)
@_slicing
def sample_perspectives(
    input_dir,
    out,
    k,
    seed,
    split,
    test_fraction,
    max_images,
    preset,
    config_file,
    size,
    color,
    samples_per_shard,
    workers,
    shard_index,
    num_shards,
):
    """Sample K perspective views per fisheye image into a hybrid shard set.

    INPUT is a fisheye folder (images + camera.json + manifest.jsonl, as made by
    cubemap2fisheye); OUT the shard set (index.json written last; a rerun resumes).
    Every view lies entirely inside the fisheye's valid region.

    \b
    Examples:
      hybrid-datagen sample-perspectives runs/fe runs/hybrid-train --k 5 --size 320 \\
          --split train --test-fraction 0.02 --workers 8
      hybrid-datagen sample-perspectives runs/fe runs/hybrid-test --split test --test-fraction 0.02 --max-images 600
      # job array of 16 (SLURM_ARRAY_TASK_ID = 0..15), then merge:
      hybrid-datagen sample-perspectives runs/fe runs/h --shard-index $SLURM_ARRAY_TASK_ID --num-shards 16
      hybrid-datagen merge-index runs/h
    """
    from hybridpoint.geometry.homography import homography_preset

    w, h = parse_size(size)
    if k < 1:
        raise InputError(f"--k: must be >= 1, got {k}")
    hcfg = merge(homography_preset(preset), {"size": [w, h]}, "--size")
    cfg = PerspectivesConfig(
        seed=seed,
        k=k,
        size=(w, h),
        color=color,
        split=split,
        test_fraction=test_fraction,
        max_images=max_images,
        homography=hcfg,
    )
    if config_file:
        cfg = from_file(cfg, config_file)
    index = make_hybrid_set(
        input_dir, out, cfg, samples_per_shard, workers, shard_index, num_shards, facts={"generator": _command_line()}
    )
    _report(out, index, f"fisheye images x {cfg.k} views")


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("input_dir", metavar="DIR", type=click.Path(file_okay=False, path_type=str))
@click.argument("out", type=click.Path(path_type=str))
@click.option(
    "--crop/--stretch",
    default=True,
    show_default=True,
    help="Centre-crop to the stored aspect before resizing, or stretch.",
)
@_slicing
def pack_images(input_dir, out, crop, size, color, samples_per_shard, workers, shard_index, num_shards):
    """Pack the perspective photos under DIR (recursive) into an images shard set.

    For Homographic Adaptation (pseudo-labels on real perspective images).

    \b
    Example:
      hybrid-datagen pack-images data/coco/val2017 runs/coco-images --size 320
    """
    cfg = ImagesConfig(size=parse_size(size), color=color, crop=crop)
    index = make_images_set(
        input_dir, out, cfg, samples_per_shard, workers, shard_index, num_shards, facts={"generator": _command_line()}
    )
    _report(out, index, "images")


def _native_or_size(value: str | None, option: str):
    return () if value in (None, "", "native") else parse_size(value, option=option)


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("pairs", metavar="PAIRS.jsonl", type=click.Path(dir_okay=False, path_type=str))
@click.argument("out", type=click.Path(path_type=str))
@click.option("--fisheye-size", default="native", show_default=True, help="Stored fisheye size: native, N or WxH.")
@click.option(
    "--perspective-size", default="native", show_default=True, help="Stored perspective size: native, N or WxH."
)
@click.option("--size", default=None, help="Both sizes at once, N or WxH (the paper's protocol: 320).")
@functools.partial(_slicing, size=False)
def pack_pairs(
    pairs, out, fisheye_size, perspective_size, size, color, samples_per_shard, workers, shard_index, num_shards
):
    """Pack real calibrated fisheye/perspective pairs into a hybrid set (K = 1, H = R).

    Each line of PAIRS.jsonl: {"id", "fisheye", "perspective" (paths relative to the
    file), "fisheye_camera" (camera JSON, or a path to camera.json / calib_results.txt /
    KITTI-360 yaml), "K" (3x3), "R_persp_from_fisheye" (3x3), optional "source",
    "difficulty" (stored as source/group)}. Each image keeps its native size by default
    (all fisheye images of a set must then share one size, and all perspective images
    another); --fisheye-size / --perspective-size (or --size for both) resize them, with
    the fisheye camera and K scaled to match.

    \b
    Example:
      hybrid-datagen pack-pairs data/evansdale/pairs.jsonl runs/evansdale               # native sizes
      hybrid-datagen pack-pairs data/evansdale/pairs.jsonl runs/evansdale-320 --size 320  # the paper's protocol
    """
    if size is not None:
        fisheye_size = perspective_size = size
    cfg = PairsConfig(
        fisheye_size=_native_or_size(fisheye_size, "--fisheye-size"),
        perspective_size=_native_or_size(perspective_size, "--perspective-size"),
        color=color,
    )
    index = make_pairs_set(
        pairs, out, cfg, samples_per_shard, workers, shard_index, num_shards, facts={"generator": _command_line()}
    )
    _report(out, index, "pairs")
