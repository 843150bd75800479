"""What the shard-set commands of `hybrid-datagen` share: the job-array and worker options,
the command line recorded in each set's data card, and the one-line report."""

from __future__ import annotations

import shlex
import sys

import click


def command_line() -> str:
    """The command as the user typed it (recorded as the set's ``generator`` fact)."""
    return "hybrid-datagen " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def set_options(samples_per_shard: int, slice_help: str = "run merge-index when every slice is done"):
    """--num-shards, --shard-index, --workers and --samples-per-shard: how a set is made
    (never what it holds: the bytes are the same for any workers and slicing)."""

    def decorate(f):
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
            help=f"This job's slice (0-based): it makes shards i with i % N == I; {slice_help}.",
        )(f)
        f = click.option(
            "--workers", type=int, default=1, show_default=True, help="Worker processes (same bytes for any number)."
        )(f)
        return click.option(
            "--samples-per-shard",
            type=int,
            default=samples_per_shard,
            show_default=True,
            help="Samples per HDF5 shard.",
        )(f)

    return decorate


def report(out: str, index: dict, what: str) -> None:
    """One line on stderr: what the set holds, or which slice of a job array is done."""
    if "shard_index" in index:  # one slice of a job array: a partial index
        click.echo(
            f"{out}: slice {index['shard_index']} of {index['num_shards']}: {len(index['shards'])} shards done; "
            "run merge-index when every slice is",
            err=True,
        )
    else:
        click.echo(f"{out}: {index['count']} {what} in {len(index['shards'])} shards", err=True)
