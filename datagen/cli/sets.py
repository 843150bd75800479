"""`hybrid-datagen merge-index SET` and `hybrid-datagen verify SET`: whole-set commands."""

from __future__ import annotations

from pathlib import Path

import click

from datagen.cards import write_card
from hybridpoint.io import InputError
from hybridpoint.shards import merge_index, read_index, verify_set


@click.command("merge-index")
@click.argument("set_dir", metavar="SET", type=click.Path(path_type=Path))
@click.option(
    "--no-check-digests", is_flag=True, help="Trust the digests the slices recorded (skip re-hashing every shard)."
)
def merge_index_cmd(set_dir: Path, no_check_digests: bool):
    """Write SET/index.json (and DATACARD.md) after all slices of a job array are done.

    Each slice (`--shard-index I --num-shards N`) leaves index.part-I-of-N.json; this
    checks that all N are there and agree, that every shard is present with the size
    and sha256 recorded, and then writes the index last. Exits 2 naming what is missing.

    \b
    Example (a SLURM array of 8 slices, then the merge):
      sbatch --array=0-7 \\
          --wrap 'hybrid-datagen sample-perspectives fe out --k 5 --shard-index $SLURM_ARRAY_TASK_ID --num-shards 8'
      hybrid-datagen merge-index out
    """
    index = merge_index(set_dir, card_writer=write_card, check_digests=not no_check_digests)
    click.echo(f"{set_dir / 'index.json'}: {index['count']} {index['kind']} samples in {len(index['shards'])} shards")
    return 0


@click.command("verify")
@click.argument("set_dir", metavar="SET", type=click.Path(path_type=Path))
@click.option("--quick", is_flag=True, help="Skip decompressing images (digests still cover their bytes).")
def verify_cmd(set_dir: Path, quick: bool):
    """Check a shard set: schema, counts, sha256 digests and value sanity.

    Prints one line per problem, naming the shard (truncated, corrupt, bad values...).
    Exit status: 0 the set is sound; 1 it has problems (including a missing or
    incomplete index.json); 2 SET is not a folder.

    \b
    Example:
      hybrid-datagen verify runs/hybrid && echo ok
    """
    if not set_dir.is_dir():
        raise InputError(f"{set_dir}: not a folder")
    problems = verify_set(set_dir, quick=quick)
    for p in problems:
        click.echo(p)
    if problems:
        click.echo(f"{set_dir}: {len(problems)} problem(s)", err=True)
        return 1
    index = read_index(set_dir)
    click.echo(f"{set_dir}: ok ({index['count']} {index['kind']} samples, {len(index['shards'])} shards)")
    return 0
