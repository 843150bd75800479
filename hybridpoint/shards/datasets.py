"""The torch Datasets over shard sets: one class per kind, built from ``format.SHARD_KINDS``.

Contract: ``HybridDataset``, ``ImageDataset``, ``ShapesDataset`` (one per kind, named by the
kind's entry, with its mixin's methods) read the shards of one rank of a set; items are
``ShardSet.sample`` dicts, optionally transformed. ``open_dataset(set_dir, **kw)`` picks
the class from the set's kind. This is the only module of the package that imports
torch; the package ``__init__`` imports it on first access to one of these names.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch.distributed as dist
from torch.utils.data import Dataset

from ..io import InputError
from .format import INDEX, SHARD_KINDS
from .reader import ShardSet, read_index, split_shards


def dist_rank_world(rank: int | None, world_size: int | None) -> tuple[int, int]:
    """``rank``, ``world_size``; each one not given comes from ``torch.distributed`` when initialised, else 0 / 1."""
    if rank is not None and world_size is not None:
        return int(rank), int(world_size)
    if dist.is_available() and dist.is_initialized():
        return (dist.get_rank() if rank is None else int(rank)), (
            dist.get_world_size() if world_size is None else int(world_size)
        )
    return (0 if rank is None else int(rank)), (1 if world_size is None else int(world_size))


class ShardDataset(Dataset):
    """A torch Dataset over the shards of one rank; items are ``ShardSet.sample`` dicts.

    Args:
        set_dir: the set folder.
        rank, world_size: default: ``torch.distributed``'s when initialised, else 0 and 1.
            Rank r reads shards i with ``i % world_size == r`` (disjoint, covering the set).
            Shards need not split evenly: rank lengths then differ by up to a shard
            (train by iterations, or pass ``equal_length=True`` to cut every rank to the
            shortest rank's length, so DDP ranks run the same number of steps).
        labels: pseudo-label folder (see ``ShardSet``).
        digests: ``"eager"``, ``"lazy"`` or ``"size"`` (see ``ShardSet``).
        transform: optional ``dict -> dict`` applied to every sample (e.g. photometric
            augmentation); collation is the trainer's business.

    h5py files are opened on first access inside the process that reads (a DataLoader
    worker), never inherited across fork.
    """

    kind = ""

    def __init__(
        self,
        set_dir,
        rank: int | None = None,
        world_size: int | None = None,
        labels=None,
        digests: str = "eager",
        transform: Callable[[dict], dict] | None = None,
        equal_length: bool = False,
    ):
        rank, world_size = dist_rank_world(rank, world_size)
        index = read_index(set_dir)
        if index["kind"] != self.kind:
            raise InputError(
                f"{Path(set_dir) / INDEX}: a {index['kind']!r} set, {type(self).__name__} reads {self.kind!r} sets"
            )
        mine = split_shards(len(index["shards"]), rank, world_size)
        self.shards = ShardSet(set_dir, kind=self.kind, digests=digests, shards=mine, labels=labels)
        self.rank, self.world_size, self.transform = rank, world_size, transform
        self._len = len(self.shards)
        if equal_length:
            per_rank = [
                sum(index["shards"][i]["count"] for i in split_shards(len(index["shards"]), r, world_size))
                for r in range(world_size)
            ]
            self._len = min(per_rank)

    @property
    def config(self) -> dict:
        return self.shards.config

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < self._len:
            raise IndexError(f"sample {i} out of range [0, {self._len})")
        s = self.shards.sample(int(i))
        return self.transform(s) if self.transform is not None else s


def _dataset_class(kind: str) -> type:
    spec = SHARD_KINDS[kind]
    bases = (ShardDataset,) if spec.mixin is None else (spec.mixin, ShardDataset)
    attrs = {"kind": kind, "__module__": __name__, "__qualname__": spec.dataset}
    return type(spec.dataset, bases, dict(attrs, __doc__=f"{spec.doc}\n\n{ShardDataset.__doc__}"))


DATASETS: dict[str, type] = {kind: _dataset_class(kind) for kind in SHARD_KINDS}  # kind -> class
globals().update({cls.__name__: cls for cls in DATASETS.values()})  # HybridDataset, ImageDataset, ShapesDataset
DATASET_NAMES = tuple(cls.__name__ for cls in DATASETS.values())


def open_dataset(set_dir, **kwargs) -> ShardDataset:
    """The Dataset of the set's kind (``HybridDataset``, ``ImageDataset``, ``ShapesDataset``)."""
    return DATASETS[read_index(set_dir)["kind"]](set_dir, **kwargs)


__all__ = ["DATASETS", "ShardDataset", "dist_rank_world", "open_dataset", *DATASET_NAMES]
