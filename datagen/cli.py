"""`hybrid-datagen`: build hybrid fisheye/perspective training data. Only parses and dispatches."""

from __future__ import annotations

import click

from hybridpoint.cli.common import LazyGroup, run_cli

COMMANDS = {
    "cubemap2fisheye": "datagen.cubemap_cli:cubemap2fisheye",
    "sample-perspectives": "datagen.perspectives_cli:sample_perspectives",
    "pack-images": "datagen.perspectives_cli:pack_images",
    "pack-pairs": "datagen.perspectives_cli:pack_pairs",
    "merge-index": "datagen.sets_cli:merge_index_cmd",
    "verify": "datagen.sets_cli:verify_cmd",
    "inspect": "datagen.inspect_cli:inspect_cmd",
    "kitti360": "datagen.kitti360_cli:kitti360",
    "synthetic-shapes": "datagen.shapes_cli:synthetic_shapes",
}


@click.group(cls=LazyGroup, lazy_commands=COMMANDS, context_settings={"help_option_names": ["-h", "--help"]})
def cli():
    """Turn cube maps, panoramas, G2D captures and KITTI-360 into hybrid training data.

    \b
    Example (cube maps -> fisheye -> 5 perspective views per fisheye image):
      hybrid-datagen cubemap2fisheye data/cubemaps runs/fe --layout faces --model equidistant --fov 185 --size 640
      hybrid-datagen sample-perspectives runs/fe runs/hybrid --k 5 --size 320
      hybrid-datagen verify runs/hybrid
    """


def main(argv=None):
    run_cli(cli, "hybrid-datagen", argv)


if __name__ == "__main__":
    main()
