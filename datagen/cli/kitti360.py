"""`hybrid-datagen kitti360`: parse options, call datagen.kitti360.subsample_kitti360."""

from __future__ import annotations

import click

from datagen.kitti360 import Kitti360Config, report_lines, subsample_kitti360
from hybridpoint.config import from_file


def _names(value: str | None) -> tuple[str, ...]:
    return tuple(v.strip() for v in value.split(",") if v.strip()) if value else ()


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("root", type=click.Path(file_okay=False, path_type=str))
@click.argument("out", type=click.Path(file_okay=False, path_type=str))
@click.option(
    "--sequences",
    default=None,
    help="Comma-separated sequences (names or drive numbers like 0000); default: all in data_2d_raw.",
)
@click.option(
    "--cameras", default="image_02,image_03", show_default=True, help="Fisheye cameras, one output folder each."
)
@click.option(
    "--perspective",
    default="image_00",
    show_default=True,
    help="Perspective camera of the images-ready folder ('' = none).",
)
@click.option(
    "--sampling",
    type=click.Choice(["distance", "stride"]),
    default="distance",
    show_default=True,
    help="Keep frames every --min-distance metres along the poses, or every --stride frames.",
)
@click.option(
    "--min-distance",
    type=float,
    default=8.0,
    show_default=True,
    help="Metres travelled between kept frames (distance sampling).",
)
@click.option(
    "--stride",
    type=int,
    default=10,
    show_default=True,
    help="Keep frame numbers that are multiples of this (stride sampling).",
)
@click.option(
    "--split",
    type=click.Choice(["fraction", "sequence"]),
    default="fraction",
    show_default=True,
    help="Hold out blocks of road (a fraction) or whole sequences.",
)
@click.option(
    "--held-out-fraction",
    type=float,
    default=0.25,
    show_default=True,
    help="Fraction of location blocks held out (paper: 4000 of 16000).",
)
@click.option(
    "--split-block",
    type=int,
    default=50,
    show_default=True,
    help="Consecutive locations per block of road in the fraction split.",
)
@click.option("--held-out-sequences", default=None, help="Comma-separated held-out sequences (with --split sequence).")
@click.option(
    "--test-count",
    type=int,
    default=600,
    show_default=True,
    help="Distinct test images kept from the held-out part, over all cameras (paper: 600).",
)
@click.option(
    "--content-weight",
    type=float,
    default=0.0,
    show_default=True,
    help="Add image content (16x16 thumbnails) to the farthest-point test selection.",
)
@click.option("--copy", "copy", is_flag=True, help="Copy images instead of hard-linking them.")
@click.option(
    "--config",
    "config_file",
    type=click.Path(dir_okay=False, path_type=str),
    default=None,
    help="TOML/JSON overrides of the config (keys of Kitti360Config).",
)
def kitti360(
    root,
    out,
    sequences,
    cameras,
    perspective,
    sampling,
    min_distance,
    stride,
    split,
    held_out_fraction,
    split_block,
    held_out_sequences,
    test_count,
    content_weight,
    copy,
    config_file,
):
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
    cfg = Kitti360Config(
        sequences=_names(sequences),
        cameras=_names(cameras),
        perspective=perspective,
        sampling=sampling,
        min_distance=min_distance,
        stride=stride,
        split=split,
        held_out_fraction=held_out_fraction,
        split_block=split_block,
        held_out_sequences=_names(held_out_sequences),
        test_count=test_count,
        content_weight=content_weight,
        link=not copy,
    )
    if config_file:
        cfg = from_file(cfg, config_file)
    result = subsample_kitti360(root, out, cfg)
    for line in report_lines(result):
        click.echo(f"kitti360: {line}", err=True)
