"""`hybrid-datagen synthetic-shapes`: parse options, call datagen.shapes.make_shapes_set."""

from __future__ import annotations

import click

from datagen.shapes import PRIMITIVES, ShapesConfig, make_shapes_set
from hybridpoint.cli.common import parse_size
from hybridpoint.config import from_file
from hybridpoint.io import InputError

from .perspectives import _command_line


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("out", type=click.Path(path_type=str))
@click.option("--count", type=int, required=True, help="Images in the whole set (paper: 2.4M).")
@click.option("--size", default="320", show_default=True, help="Image size, N or WxH (paper: 320).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed (per sample: default_rng([seed, index])).")
@click.option(
    "--primitives", default=",".join(PRIMITIVES), show_default=True, help="Comma-separated subset, drawn in turn."
)
@click.option("--clean", is_flag=True, help="Uniform backgrounds, no blur (for inspection and tests).")
@click.option(
    "--config",
    "config_file",
    type=click.Path(dir_okay=False, path_type=str),
    default=None,
    help="TOML/JSON overrides of ShapesConfig (e.g. min_contrast = 50).",
)
@click.option("--samples-per-shard", type=int, default=1024, show_default=True, help="Samples per HDF5 shard.")
@click.option("--workers", type=int, default=1, show_default=True, help="Worker processes (same bytes for any number).")
@click.option(
    "--shard-index",
    type=int,
    default=0,
    show_default=True,
    help="This job's slice (0-based): it makes shards i with i % N == I.",
)
@click.option(
    "--num-shards",
    type=int,
    default=1,
    show_default=True,
    help="Job-array size; run merge-index when all slices are done.",
)
def synthetic_shapes(
    out, count, size, seed, primitives, clean, config_file, samples_per_shard, workers, shard_index, num_shards
):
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
    w, h = parse_size(size)
    cfg = ShapesConfig(
        seed=seed,
        width=w,
        height=h,
        clean=clean,
        primitives=tuple(p.strip() for p in primitives.split(",") if p.strip()),
    )
    if config_file:
        cfg = from_file(cfg, config_file)
    index = make_shapes_set(
        out, cfg, count, samples_per_shard, workers, shard_index, num_shards, facts={"generator": _command_line()}
    )
    made = sum(e["count"] for e in index["shards"])
    more = "" if num_shards == 1 else f" (slice {shard_index} of {num_shards}; run merge-index when all are done)"
    click.echo(f"{out}: {made} images in {len(index['shards'])} shards{more}", err=True)
