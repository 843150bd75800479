"""`hybrid-datagen`: build hybrid fisheye/perspective training data. Only parses and dispatches.

One module per command family beside this one (``cubemap``, ``perspectives``, ``shapes``,
``kitti360``, ``sets``, ``sheets`` for ``inspect``), each only parsing options and calling the library
function of ``datagen``; they are imported when their command runs (``COMMANDS``), so
``hybrid-datagen --help`` stays fast. Entry points: ``hybrid-datagen`` (``main``) and
``python -m datagen.cli`` (``__main__.py``).
"""

from __future__ import annotations

import click

from hybridpoint.clikit import LazyGroup, run_cli

COMMANDS = {
    "cubemap2fisheye": "datagen.cli.cubemap:cubemap2fisheye",
    "sample-perspectives": "datagen.cli.perspectives:sample_perspectives",
    "pack-images": "datagen.cli.perspectives:pack_images",
    "pack-pairs": "datagen.cli.perspectives:pack_pairs",
    "merge-index": "datagen.cli.sets:merge_index_cmd",
    "verify": "datagen.cli.sets:verify_cmd",
    "inspect": "datagen.cli.sheets:inspect_cmd",
    "kitti360": "datagen.cli.kitti360:kitti360",
    "synthetic-shapes": "datagen.cli.shapes:synthetic_shapes",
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
