"""`hybrid-datagen synthetic-shapes`: parse options, call datagen.shapes.make_shapes_set.

The config is ``ShapesConfig`` by ``hybridpoint.config.resolve``: its defaults, then
``--config``, then the options given.
"""

from __future__ import annotations

import click

from datagen.shapes import ShapesConfig, make_shapes_set
from hybridpoint.clikit import config_option, format_size, given_flags, parse_size
from hybridpoint.config import resolve
from hybridpoint.io import InputError

from .common import command_line, set_options


def _size(value: str) -> dict:
    w, h = parse_size(value)
    return {"width": w, "height": h}


def _primitives(value: str) -> dict:
    return {"primitives": [p.strip() for p in value.split(",") if p.strip()]}


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("out", type=click.Path(path_type=str))
@click.option("--count", type=int, required=True, help="Images in the whole set (paper: 2.4M).")
@config_option(
    "--size",
    config=ShapesConfig,
    key="width",
    to_config=_size,
    show=lambda w: format_size((ShapesConfig.width, ShapesConfig.height)),
    help="Image size, N or WxH (paper: 320).",
)
@config_option(
    "--seed", config=ShapesConfig, key="seed", type=int, help="Seed (per sample: default_rng([seed, index]))."
)
@config_option(
    "--primitives",
    config=ShapesConfig,
    key="primitives",
    to_config=_primitives,
    help="Comma-separated subset, drawn in turn.",
)
@config_option(
    "--clean",
    config=ShapesConfig,
    key="clean",
    is_flag=True,
    help="Uniform backgrounds, no blur (for inspection and tests).",
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(dir_okay=False, path_type=str),
    default=None,
    help="TOML/JSON overrides of ShapesConfig (e.g. min_contrast = 45); the options given override it.",
)
@set_options(samples_per_shard=1024, slice_help="run merge-index when all slices are done")
def synthetic_shapes(out, count, config_file, samples_per_shard, workers, shard_index, num_shards, **_):
    """Draw the synthetic-shapes detector pre-training set into a shapes shard set.

    Lines, polygons, ellipses, stars, checkerboards, stripes, cubes and Gaussian
    noise over blurred textured backgrounds, labelled with their unambiguous
    corners and junctions (SuperPoint's synthetic shapes; paper 3.3). OUT gets
    shard-*.h5, DATACARD.md and index.json (last; a rerun resumes).

    \b
    Examples:
      hybrid-datagen synthetic-shapes runs/shapes --count 100000 --workers 8
      # the paper's 2.4M images as a job array of 32 (SLURM_ARRAY_TASK_ID = 0..31):
      hybrid-datagen synthetic-shapes runs/shapes --count 2400000 \\
          --shard-index $SLURM_ARRAY_TASK_ID --num-shards 32 --workers 4
      hybrid-datagen merge-index runs/shapes
      hybrid-datagen inspect runs/shapes
    """
    if count < 1:
        raise InputError(f"--count: must be >= 1, got {count}")
    cfg = resolve(ShapesConfig(), config_file, given_flags())
    index = make_shapes_set(
        out, cfg, count, samples_per_shard, workers, shard_index, num_shards, facts={"generator": command_line()}
    )
    made = sum(e["count"] for e in index["shards"])
    more = "" if num_shards == 1 else f" (slice {shard_index} of {num_shards}; run merge-index when all are done)"
    click.echo(f"{out}: {made} images in {len(index['shards'])} shards{more}", err=True)
