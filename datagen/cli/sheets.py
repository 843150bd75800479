"""`hybrid-datagen inspect SET --out sheet.png`: parse options, call datagen.sheets."""

from __future__ import annotations

from pathlib import Path

import click

from datagen.sheets import inspect_set


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("set_dir", metavar="SET", type=click.Path(file_okay=False, path_type=str))
@click.option(
    "--out",
    default=None,
    type=click.Path(dir_okay=False, path_type=str),
    help="The contact sheet (PNG; default: <SET>-sheet.png beside the set).",
)
@click.option(
    "--n",
    "n",
    type=click.IntRange(min=1),
    default=None,
    help="Samples to show (default: 4 hybrid rows, 16 image tiles).",
)
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the correspondences drawn.")
def inspect_cmd(set_dir, out, n, seed):
    """Draw a contact sheet of a shard set, to check its geometry by eye.

    hybrid: each fisheye image with the outlines of its perspective views, the views
    beside it in the same colours, and correspondences drawn as lines; images: a grid;
    shapes: a grid with the keypoints drawn.

    \b
    Example:
      hybrid-datagen inspect runs/hybrid --out runs/hybrid-sheet.png --n 6
    """
    if out is None:
        set_path = Path(set_dir).resolve()
        out = set_path.with_name(set_path.name + "-sheet.png")
    path = inspect_set(set_dir, out, n, seed)
    click.echo(f"{path}", err=True)
