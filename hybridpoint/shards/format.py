"""Shard format version 1 (docs/design.md "Shard format, version 1"): names, constants, one entry per kind.

Contract: ``SHARD_KINDS`` is the only place a shard kind is described. Its entry lists the
kind's datasets (dtype, allowed per-sample ranks, shape rules, the value rule ``verify``
applies), the optional datasets, the image whose size the other datasets refer to, and
the torch Dataset class that reads the kind (its name and its torch-free mixin). The
writer, ``verify_set``, ``ShardSet`` and the Dataset classes all work from this table, so
a new kind is one entry here (plus a mixin if its Dataset needs methods of its own).

Also here: the file and index names, canonical config JSON and the exact bytes of
``index.json``. Imports neither torch nor h5py (``h5()`` imports h5py on first use).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

from .. import __version__
from ..config import to_dict
from ..geometry.cameras import camera_from_json
from ..geometry.homography import PARAM_NAMES  # order of perspective/params (its one home)

FORMAT = "hybridpoint-shard"  # root attribute of every shard file
SET_FORMAT = "hybridpoint-shards"  # "format" of index.json
PART_FORMAT = "hybridpoint-shards-part"  # "format" of a slice's partial index
VERSION = 1
INDEX = "index.json"
CARD = "DATACARD.md"

# HDF5 settings fixed so that output bytes do not depend on the library's defaults:
# the v110 upper bound keeps files readable by HDF5 >= 1.10 tools (h5dump, other languages).
LIBVER = ("earliest", "v110")
# Deflate level 1: about half the encoding time of level 4 for ~7 % larger files on
# the stored images (measured: 7 vs 16 ms per hybrid sample with K = 5 at 320x320,
# ratio 0.50 vs 0.46); compressing is the largest cost of writing a shard, and any
# level is the same deflate filter to readers. No shuffle filter: on uint8 images it
# is the identity, and the float64 matrices are a few hundred bytes per sample.
GZIP_LEVEL = 1


# -- the kinds ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Ragged:
    """A dataset whose samples differ in length: stored NaN-padded to the longest of its shard.

    ``count`` names the int32 dataset holding each sample's length; ``item`` is the shape
    of one element (``(2,)`` for (x, y) points). Readers return the first ``count`` rows.
    """

    count: str
    item: tuple[int, ...]


@dataclass(frozen=True)
class Column:
    """One dataset of a kind.

    dtype: ``uint8`` (images), ``float64``, ``float32``, ``int32`` or ``str`` (UTF-8).
    ranks: allowed per-sample ranks (images: grayscale or colour, one more axis of 3).
    per_view: the per-sample shape is (K, *per_view), K being axis 1 of the kind's ``views``.
    ragged: see ``Ragged``.
    check: the value rule ``verify_set`` applies (a name in ``verify.VALUE_CHECKS``).
    """

    dtype: str
    ranks: tuple[int, ...]
    per_view: tuple[int, ...] | None = None
    ragged: Ragged | None = None
    check: str | None = None


class HybridSamples:
    """Methods of the Dataset of ``hybrid`` sets (torch-free; mixed into ``HybridDataset``)."""

    @staticmethod
    def camera(sample: dict):
        """The fisheye ``CameraModel`` of a sample (parsed from ``fisheye/camera``)."""
        return camera_from_json(sample["fisheye/camera"])


@dataclass(frozen=True)
class ShardKind:
    """Everything about one kind of shard; see ``SHARD_KINDS``.

    columns: the required datasets (name -> ``Column``), in the order samples list them.
    optional: datasets a set may have (all its shards then have them).
    image: the dataset whose (H, W) is the sample's image size (cameras and points refer to it).
    views: the dataset whose axis 1 is the number K of views (for ``Column.per_view``).
    dataset: name of the torch Dataset class of the kind (built in ``datasets``).
    mixin: torch-free class whose methods that Dataset class adds, or None.
    doc: first paragraph of that class's docstring.
    """

    name: str
    columns: dict[str, Column]
    image: str
    dataset: str
    doc: str
    optional: dict[str, Column] = field(default_factory=dict)
    views: str | None = None
    mixin: type | None = None

    @property
    def all_columns(self) -> dict[str, Column]:
        """Required then optional datasets."""
        return {**self.columns, **self.optional}

    @property
    def ragged(self) -> dict[str, Ragged]:
        """The ragged datasets (name -> ``Ragged``)."""
        return {n: c.ragged for n, c in self.all_columns.items() if c.ragged is not None}


_IMAGE = Column("uint8", (2, 3))
_ID = Column("str", (0,), check="nonempty")

SHARD_KINDS: dict[str, ShardKind] = {
    "hybrid": ShardKind(
        name="hybrid",
        columns={
            "fisheye/image": _IMAGE,
            "fisheye/camera": Column("str", (0,), check="camera"),
            "perspective/image": Column("uint8", (3, 4)),
            "perspective/K": Column("float64", (3,), per_view=(3, 3), check="invertible"),
            "perspective/H": Column("float64", (3,), per_view=(3, 3), check="invertible"),
            "perspective/params": Column("float64", (2,), per_view=(len(PARAM_NAMES),), check="finite_or_nan_rows"),
            "source/id": _ID,
        },
        optional={"source/group": Column("str", (0,))},
        image="fisheye/image",
        views="perspective/image",
        dataset="HybridDataset",
        mixin=HybridSamples,
        doc="``hybrid`` sets: fisheye image + K perspective views with their K and H (see ``ShardSet``).",
    ),
    "images": ShardKind(
        name="images",
        columns={"image": _IMAGE, "source/id": _ID},
        image="image",
        dataset="ImageDataset",
        doc="``images`` sets: perspective photos for Homographic Adaptation (see ``ShardSet``).",
    ),
    "shapes": ShardKind(
        name="shapes",
        columns={
            "image": _IMAGE,
            "keypoints": Column("float32", (2,), ragged=Ragged(count="num_keypoints", item=(2,)), check="points"),
            "num_keypoints": Column("int32", (0,)),
            "source/id": _ID,
        },
        image="image",
        dataset="ShapesDataset",
        doc="``shapes`` sets: synthetic primitives with their keypoints (see ``ShardSet``).",
    ),
}
KINDS = tuple(SHARD_KINDS)


def kind_spec(kind: str) -> ShardKind:
    """The entry of ``kind``; ValueError for an unknown kind."""
    spec = SHARD_KINDS.get(kind)
    if spec is None:
        raise ValueError(f"unknown shard kind {kind!r} (known: {', '.join(SHARD_KINDS)})")
    return spec


def schema(kind: str) -> dict[str, tuple[str, tuple[int, ...]]]:
    """Required datasets of ``kind``: name -> (dtype, allowed per-sample ranks)."""
    return {n: (c.dtype, c.ranks) for n, c in kind_spec(kind).columns.items()}


# -- names, config, index ----------------------------------------------------------------------


def shard_name(i: int) -> str:
    """``shard_name(3) -> "shard-00003.h5"``."""
    return f"shard-{int(i):05d}.h5"


def part_name(shard_index: int, num_shards: int) -> str:
    """Partial index of one job-array slice: ``index.part-<I>-of-<N>.json``."""
    return f"index.part-{int(shard_index)}-of-{int(num_shards)}.json"


PART_GLOB = "index.part-*-of-*.json"


def config_to_json(config: Any) -> str:
    """Canonical JSON (sorted keys, no spaces) of a config dict or dataclass."""
    return json.dumps(to_dict(config), sort_keys=True, separators=(",", ":"))


def plain_config(config: Any) -> dict:
    """The config as the plain dict that the index stores."""
    return json.loads(config_to_json(config))


def index_bytes(index: dict) -> bytes:
    """The exact bytes of ``index.json`` for ``index`` (data cards digest these)."""
    return (json.dumps(index, indent=2) + "\n").encode("utf-8")


def new_index(kind: str, entries: list[dict], config: dict) -> dict:
    """The content of ``index.json`` for shard ``entries`` (``{"name", "count", "bytes", "sha256"}``)."""
    return {
        "format": SET_FORMAT,
        "version": VERSION,
        "kind": kind,
        "count": int(sum(e["count"] for e in entries)),
        "shards": entries,
        "config": config,
        "created_by": f"hybridpoint {__version__}",
    }


def h5():
    """The h5py module, imported on first use (importing the package stays cheap)."""
    import h5py  # off the start-up path: h5py (hybrid-datagen --help imports shards)

    return h5py


def open_for_reading(path):
    """An HDF5 file (a shard or a label file) opened read-only with the chunk cache off.

    Readers here read whole samples, and a sample is one chunk per dataset, so HDF5's
    chunk cache never saves a decompression; it only holds memory: HDF5 2.0's default
    (8 MiB and 8191 slots per open dataset) kept about 19 MB per open 320x320 hybrid
    shard, and ``ShardSet`` keeps up to 64 shards open in each reading process
    (tests/robustness/test_soak.py checks it).
    """
    return h5().File(path, "r", rdcc_nbytes=0, rdcc_nslots=1)
