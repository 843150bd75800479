"""`hybrid-datagen kitti360`: parse options, call datagen.kitti360.subsample_kitti360.

The config is ``Kitti360Config`` by ``hybridpoint.config.resolve``: its defaults, then
``--config``, then the options given.
"""

from __future__ import annotations

import click

from datagen.kitti360 import Kitti360Config, report_lines, subsample_kitti360
from hybridpoint.clikit import config_option, given_flags
from hybridpoint.config import resolve

CFG = Kitti360Config


def _names(key: str):
    return lambda value: {key: [v.strip() for v in value.split(",") if v.strip()]}


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("root", type=click.Path(file_okay=False, path_type=str))
@click.argument("out", type=click.Path(file_okay=False, path_type=str))
@config_option(
    "--sequences",
    config=CFG,
    key="sequences",
    to_config=_names("sequences"),
    show=lambda v: None,
    help="Comma-separated sequences (names or drive numbers like 0000); default: all in data_2d_raw.",
)
@config_option(
    "--cameras", config=CFG, key="cameras", to_config=_names("cameras"), help="Fisheye cameras, one output folder each."
)
@config_option(
    "--perspective", config=CFG, key="perspective", help="Perspective camera of the images-ready folder ('' = none)."
)
@config_option(
    "--sampling",
    config=CFG,
    key="sampling",
    type=click.Choice(["distance", "stride"]),
    help="Keep frames every --min-distance metres along the poses, or every --stride frames.",
)
@config_option(
    "--min-distance",
    config=CFG,
    key="min_distance",
    type=float,
    help="Metres travelled between kept frames (distance sampling).",
)
@config_option(
    "--stride",
    config=CFG,
    key="stride",
    type=int,
    help="Keep frame numbers that are multiples of this (stride sampling).",
)
@config_option(
    "--split",
    config=CFG,
    key="split",
    type=click.Choice(["fraction", "sequence"]),
    help="Hold out blocks of road (a fraction) or whole sequences.",
)
@config_option(
    "--held-out-fraction",
    config=CFG,
    key="held_out_fraction",
    type=float,
    help="Fraction of location blocks held out (paper: 4000 of 16000).",
)
@config_option(
    "--split-block",
    config=CFG,
    key="split_block",
    type=int,
    help="Consecutive locations per block of road in the fraction split.",
)
@config_option(
    "--held-out-sequences",
    config=CFG,
    key="held_out_sequences",
    to_config=_names("held_out_sequences"),
    show=lambda v: None,
    help="Comma-separated held-out sequences (with --split sequence).",
)
@config_option(
    "--test-count",
    config=CFG,
    key="test_count",
    type=int,
    help="Distinct test images kept from the held-out part, over all cameras (paper: 600).",
)
@config_option(
    "--content-weight",
    config=CFG,
    key="content_weight",
    type=float,
    help="Add image content (16x16 thumbnails) to the farthest-point test selection.",
)
@config_option(
    "--copy",
    config=CFG,
    key="link",
    is_flag=True,
    to_config=lambda v: {"link": not v},
    show=lambda v: None,
    help="Copy images instead of hard-linking them.",
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(dir_okay=False, path_type=str),
    default=None,
    help="TOML/JSON overrides of the config (keys of Kitti360Config); the options given override it.",
)
def kitti360(root, out, config_file, **_):
    """Skip-sample KITTI-360 into fisheye folders (train/test) and perspective frames.

    ROOT is the KITTI-360 root (data_2d_raw/, data_poses/, calibration/); it is only
    read. OUT gets <cam>/train and <cam>/test fisheye folders (images, camera.json
    from the MEI yaml, manifest.jsonl) for sample-perspectives, perspective/train
    and perspective/test (image_00 frames) for pack-images, and report.json with
    everything skipped and why. Exit 2 when nothing usable remains or a calibration
    file is missing or malformed. A rerun resumes.

    \b
    Examples:
      # the paper's set: ~16000 images, 1/4 held out, 600 distinct test images
      hybrid-datagen kitti360 /data/KITTI-360 runs/k360 --sampling stride --stride 10 \\
          --sequences 0000,0002,0003,0004,0005,0006,0007,0009,0010
      hybrid-datagen sample-perspectives runs/k360/image_02/train runs/k360-hybrid-02 --k 5
      hybrid-datagen pack-images runs/k360/perspective/train runs/k360-images --size 320
    """
    cfg = resolve(Kitti360Config(), config_file, given_flags())
    result = subsample_kitti360(root, out, cfg)
    for line in report_lines(result):
        click.echo(f"kitti360: {line}", err=True)
