"""`hybrid-datagen sample-perspectives | pack-images | pack-pairs`: parse options, call datagen.perspectives.

Each builds its config (``PerspectivesConfig``, ``ImagesConfig``, ``PairsConfig``) by
``hybridpoint.config.resolve``: the dataclass defaults, then ``--config`` (sample-perspectives),
then the options given.
"""

from __future__ import annotations

import click

from datagen.perspectives import (
    ImagesConfig,
    PairsConfig,
    PerspectivesConfig,
    make_hybrid_set,
    make_images_set,
    make_pairs_set,
)
from hybridpoint.clikit import config_option, format_size, given_flags, parse_size
from hybridpoint.config import resolve
from hybridpoint.geometry.homography import homography_preset

from .common import command_line, report, set_options


def _color_option(config):
    return config_option(
        "--color/--gray", config=config, key="color", help="Store RGB instead of grayscale (paper: grayscale)."
    )


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("input_dir", metavar="INPUT", type=click.Path(file_okay=False, path_type=str))
@click.argument("out", type=click.Path(path_type=str))
@config_option(
    "--k", "k", config=PerspectivesConfig, key="k", type=int, help="Perspective views per fisheye image (paper: 5)."
)
@config_option(
    "--seed",
    config=PerspectivesConfig,
    key="seed",
    type=int,
    help="Seed of every draw (per sample: default_rng([seed, index])).",
)
@config_option(
    "--split",
    config=PerspectivesConfig,
    key="split",
    type=click.Choice(["all", "train", "test"]),
    help="Which part of the split by source location to make.",
)
@config_option(
    "--test-fraction",
    config=PerspectivesConfig,
    key="test_fraction",
    type=float,
    help="Fraction of source locations in the test split.",
)
@config_option(
    "--max-images",
    config=PerspectivesConfig,
    key="max_images",
    type=int,
    help="Keep this many images of the split (seeded choice; 0 = all).",
)
@click.option(
    "--preset",
    type=click.Choice(["default", "extreme"]),
    default="default",
    show_default=True,
    help="Homography ranges (extreme: the paper's extreme homographies); --config and the options refine them.",
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(dir_okay=False, path_type=str),
    default=None,
    help="TOML/JSON overrides of the config (e.g. [homography] trans_x = [-1, 1]); the options given override it.",
)
@config_option(
    "--size",
    config=PerspectivesConfig,
    key="size",
    to_config=lambda v: {"size": list(parse_size(v)), "homography.size": list(parse_size(v))},
    show=format_size,
    help="Stored size of the fisheye image and of each view, N or WxH (paper: 320).",
)
@_color_option(PerspectivesConfig)
@set_options(samples_per_shard=256)
def sample_perspectives(input_dir, out, preset, config_file, samples_per_shard, workers, shard_index, num_shards, **_):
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
    base = PerspectivesConfig(homography=homography_preset(preset))
    cfg = resolve(base, config_file, given_flags())
    index = make_hybrid_set(
        input_dir, out, cfg, samples_per_shard, workers, shard_index, num_shards, facts={"generator": command_line()}
    )
    report(out, index, f"fisheye images x {cfg.k} views")


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("input_dir", metavar="DIR", type=click.Path(file_okay=False, path_type=str))
@click.argument("out", type=click.Path(path_type=str))
@config_option(
    "--crop/--stretch",
    config=ImagesConfig,
    key="crop",
    help="Centre-crop to the stored aspect before resizing, or stretch.",
)
@config_option(
    "--size",
    config=ImagesConfig,
    key="size",
    to_config=lambda v: {"size": list(parse_size(v))},
    show=format_size,
    help="Stored image size, N or WxH (paper: 320).",
)
@_color_option(ImagesConfig)
@set_options(samples_per_shard=256)
def pack_images(input_dir, out, samples_per_shard, workers, shard_index, num_shards, **_):
    """Pack the perspective photos under DIR (recursive) into an images shard set.

    For Homographic Adaptation (pseudo-labels on real perspective images).

    \b
    Example:
      hybrid-datagen pack-images data/coco/val2017 runs/coco-images --size 320
    """
    cfg = resolve(ImagesConfig(), None, given_flags())
    index = make_images_set(
        input_dir, out, cfg, samples_per_shard, workers, shard_index, num_shards, facts={"generator": command_line()}
    )
    report(out, index, "images")


def _native_or_size(value: str, option: str) -> list[int]:
    return [] if value in ("", "native") else list(parse_size(value, option=option))


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("pairs", metavar="PAIRS.jsonl", type=click.Path(dir_okay=False, path_type=str))
@click.argument("out", type=click.Path(path_type=str))
@config_option(
    "--fisheye-size",
    config=PairsConfig,
    key="fisheye_size",
    to_config=lambda v: {"fisheye_size": _native_or_size(v, "--fisheye-size")},
    show=format_size,
    help="Stored fisheye size: native, N or WxH.",
)
@config_option(
    "--perspective-size",
    config=PairsConfig,
    key="perspective_size",
    to_config=lambda v: {"perspective_size": _native_or_size(v, "--perspective-size")},
    show=format_size,
    help="Stored perspective size: native, N or WxH.",
)
@config_option(  # after the two above: --size wins over them
    "--size",
    config=PairsConfig,
    key="fisheye_size",
    to_config=lambda v: {
        "fisheye_size": _native_or_size(v, "--size"),
        "perspective_size": _native_or_size(v, "--size"),
    },
    show=lambda v: None,
    help="Both sizes at once, N or WxH (the paper's protocol: 320).",
)
@_color_option(PairsConfig)
@set_options(samples_per_shard=256)
def pack_pairs(pairs, out, samples_per_shard, workers, shard_index, num_shards, **_):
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
    cfg = resolve(PairsConfig(), None, given_flags())
    index = make_pairs_set(
        pairs, out, cfg, samples_per_shard, workers, shard_index, num_shards, facts={"generator": command_line()}
    )
    report(out, index, "pairs")
