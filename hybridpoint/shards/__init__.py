"""HDF5 shard sets (docs/design.md "Shard format, version 1"): format, writer, driver, verify, readers.

A shard set is a folder ``<set>/shard-00000.h5 ...`` + ``DATACARD.md`` + ``index.json``
(written last; its presence marks a complete set). Every shard holds ``count`` samples
of one ``kind`` (``hybrid``, ``images``, ``shapes``) as datasets named by design.md,
chunked one sample per chunk, deflate level 1 (+ Fletcher-32 checksums on numeric data,
so a flipped bit is caught per chunk), with root attributes ``format``, ``version``,
``kind``, ``count`` and ``config`` (canonical JSON). Same samples and config, same bytes,
whatever the number of worker processes or job-array slices that produced them.

Modules: ``format`` (constants, names, ``SHARD_KINDS``: the one description of each kind),
``writer`` (``write_shard``, ``stack_samples``), ``generate`` (``generate_set``,
``merge_index``), ``verify`` (``verify_set``), ``reader`` (``read_index``, ``ShardSet``,
``split_shards``) and ``datasets`` (the torch Datasets, ``open_dataset``). Every public
name is re-exported here. Importing this package does not import torch: the names of
``datasets`` are loaded on first access (PEP 562), so generators and their worker
processes stay light.
"""

from .format import (
    CARD,
    FORMAT,
    INDEX,
    KINDS,
    PARAM_NAMES,
    PART_FORMAT,
    SET_FORMAT,
    SHARD_KINDS,
    VERSION,
    Column,
    Ragged,
    ShardKind,
    config_to_json,
    index_bytes,
    kind_spec,
    part_name,
    schema,
    shard_name,
)
from .generate import CardWriter, generate_set, merge_index, plan_shards, slice_shards
from .reader import ShardSet, read_index, split_shards
from .verify import verify_set
from .writer import stack_samples, write_shard

# Names of the torch module ``datasets``, imported when first asked for.
_LAZY = frozenset(
    {"ShardDataset", "DATASETS", "open_dataset", "dist_rank_world", *(k.dataset for k in SHARD_KINDS.values())}
)


def __getattr__(name: str):
    if name in _LAZY:
        from . import datasets  # off the start-up path: torch (import hybridpoint.shards stays torch-free)

        return getattr(datasets, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | _LAZY)


__all__ = [
    "CARD",
    "FORMAT",
    "INDEX",
    "KINDS",
    "PARAM_NAMES",
    "PART_FORMAT",
    "SET_FORMAT",
    "SHARD_KINDS",
    "VERSION",
    "CardWriter",
    "Column",
    "Ragged",
    "ShardKind",
    "ShardSet",
    "config_to_json",
    "generate_set",
    "index_bytes",
    "kind_spec",
    "merge_index",
    "part_name",
    "plan_shards",
    "read_index",
    "schema",
    "shard_name",
    "slice_shards",
    "split_shards",
    "stack_samples",
    "verify_set",
    "write_shard",
    *sorted(_LAZY),
]
