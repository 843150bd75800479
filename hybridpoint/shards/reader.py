"""Reading shard sets: the validated index, ``ShardSet`` (samples as numpy), the rank split.

Contract: ``read_index(set_dir)`` returns ``index.json`` after checking its structure
(format, version, kind, entries, counts) without touching shards. ``ShardSet`` refuses
(InputError) a set whose shards are missing, truncated, of another digest or whose root
attributes disagree with the index, and reads samples as the dicts its docstring lists;
h5py handles are opened lazily in the process that reads, never inherited across fork.
``split_shards`` gives rank r of a world the shards i with ``i % world_size == r``.
Imports neither torch nor (until a shard is opened) h5py.
"""

from __future__ import annotations

import bisect
import json
import os
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from ..io import InputError, read_json, sha256_file
from .format import (
    FORMAT,
    INDEX,
    PART_GLOB,
    SET_FORMAT,
    SHARD_KINDS,
    VERSION,
    h5,
    kind_spec,
    open_for_reading,
    shard_name,
)


def _first_line(e: BaseException) -> str:
    lines = str(e).strip().splitlines()
    return lines[0] if lines else type(e).__name__


def read_index(set_dir: str | os.PathLike) -> dict:
    """Read and structurally validate ``<set>/index.json``; InputError naming the problem.

    Checks format/version/kind, the entry fields, that ``count`` is the sum of the shard
    counts and that shard names are ``shard_name(0..)`` in order. Does not touch shards.
    """
    set_dir = Path(set_dir)
    path = set_dir / INDEX
    if not set_dir.is_dir():
        raise InputError(f"{set_dir}: not a folder")
    if not path.is_file():
        parts = sorted(p.name for p in set_dir.glob(PART_GLOB))
        hint = (
            f" (found {len(parts)} partial indexes: run `hybrid-datagen merge-index {set_dir}`)"
            if parts
            else " (incomplete or not a shard set)"
        )
        raise InputError(f"{path}: missing{hint}")
    idx = read_json(path)
    if not isinstance(idx, dict) or idx.get("format") != SET_FORMAT:
        raise InputError(f"{path}: not a hybridpoint shard index (format must be {SET_FORMAT!r})")
    if idx.get("version") != VERSION:
        raise InputError(f"{path}: version {idx.get('version')!r} is not supported (this reader: {VERSION})")
    if idx.get("kind") not in SHARD_KINDS:
        raise InputError(f"{path}: unknown kind {idx.get('kind')!r}")
    shards = idx.get("shards")
    if not isinstance(shards, list) or not shards:
        raise InputError(f"{path}: 'shards' must be a non-empty list")
    for i, e in enumerate(shards):
        if not isinstance(e, dict) or set(e) != {"name", "count", "bytes", "sha256"}:
            raise InputError(f"{path}: shards[{i}] must have exactly name, count, bytes, sha256")
        if e["name"] != shard_name(i):
            raise InputError(f"{path}: shards[{i}] is {e['name']!r}, expected {shard_name(i)!r}")
        if not (
            isinstance(e["count"], int)
            and e["count"] > 0
            and isinstance(e["bytes"], int)
            and isinstance(e["sha256"], str)
            and re.fullmatch(r"[0-9a-f]{64}", e["sha256"])
        ):
            raise InputError(f"{path}: shards[{i}] has a bad count, bytes or sha256")
    if idx.get("count") != sum(e["count"] for e in shards):
        raise InputError(
            f"{path}: count {idx.get('count')!r} is not the sum of the shard counts ({sum(e['count'] for e in shards)})"
        )
    if not isinstance(idx.get("config"), dict):
        raise InputError(f"{path}: 'config' must be an object")
    return idx


# sha256 already checked in this process: (realpath, size, mtime_ns) -> digest.
_DIGEST_CACHE: dict[tuple[str, int, int], str] = {}


def _digest(path: Path) -> str:
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _DIGEST_CACHE:
        _DIGEST_CACHE[key] = sha256_file(path)
    return _DIGEST_CACHE[key]


class ShardSet:
    """A validated, complete shard set; ``sample(i)`` reads sample ``i`` as numpy arrays.

    Args:
        set_dir: the set folder.
        kind: if given, the set must be of this kind.
        digests: ``"eager"`` (default): every shard's sha256 is checked against
            index.json when the set is opened (once per process and file: a cache keyed
            by path, size and mtime); ``"lazy"``: on the first read of each shard in each
            process; ``"size"``: only file sizes (fast, for trusted local copies).
        shards: restrict to these shard numbers (``rank``/``world_size`` splitting).
        labels: a pseudo-label folder (``<set>/labels/<name>``, or a name under
            ``<set>/labels``) holding one file per shard; every dataset in it is joined
            to the samples as ``labels/<dataset>`` (as stored, NaN-padded). A label file
            whose ``source_sha256`` is not its shard's digest is refused.
        max_open: shard files kept open in each process (default ``MAX_OPEN``; the
            least recently opened is closed first). A reader that goes through the set in
            order needs 1: each open file costs about 1 MB (HDF5's own structures).

    Refuses (InputError) a set without index.json, with a malformed index, a missing
    or truncated shard, a digest that does not match, or root attributes (kind, count,
    config) that disagree with the index.

    Sample dicts (keys are the design.md dataset names, without the N axis):
      hybrid: ``fisheye/image`` (H, W) uint8, ``fisheye/camera`` str (camera JSON, at the
      stored size), ``perspective/image`` (K, h, w) uint8, ``perspective/K`` (K, 3, 3)
      float64, ``perspective/H`` (K, 3, 3) float64, ``perspective/params`` (K, 9) float64,
      ``source/id`` str, ``source/group`` str when the set has groups.
      images: ``image`` (H, W) uint8, ``source/id`` str.
      shapes: ``image`` (H, W) uint8, ``keypoints`` (n, 2) float32 (x, y) (the padding
      removed), ``num_keypoints`` int, ``source/id`` str.
      All kinds: ``index`` int (the sample's index in the whole set); colour sets have
      a trailing axis of 3 on the images.
    """

    MAX_OPEN = 64  # h5py files kept open per process (least recently opened closed first)

    def __init__(
        self,
        set_dir: str | os.PathLike,
        kind: str | None = None,
        digests: str = "eager",
        shards: Iterable[int] | None = None,
        labels: str | os.PathLike | None = None,
        max_open: int | None = None,
    ):
        self.set_dir = Path(set_dir)
        self.max_open = self.MAX_OPEN if max_open is None else int(max_open)
        if self.max_open < 1:
            raise ValueError(f"max_open must be at least 1, got {max_open!r}")
        self.index = read_index(self.set_dir)
        self.kind = self.index["kind"]
        self.config = self.index["config"]
        if kind is not None and self.kind != kind:
            raise InputError(f"{self.set_dir / INDEX}: a {self.kind!r} set, expected {kind!r}")
        if digests not in ("eager", "lazy", "size"):
            raise ValueError(f"digests must be 'eager', 'lazy' or 'size', got {digests!r}")
        self.digests = digests
        entries = self.index["shards"]
        self.shard_ids = list(range(len(entries))) if shards is None else sorted(set(int(i) for i in shards))
        for i in self.shard_ids:
            if not 0 <= i < len(entries):
                raise ValueError(f"shard {i} not in [0, {len(entries)})")
        starts = np.concatenate([[0], np.cumsum([e["count"] for e in entries])])
        self._global_start = {i: int(starts[i]) for i in self.shard_ids}
        counts = [entries[i]["count"] for i in self.shard_ids]
        self._offsets = [0] + list(np.cumsum(counts, dtype=np.int64).tolist())
        self._verified: set[int] = set()
        for i in self.shard_ids:
            path = self.shard_path(i)
            if not path.is_file():
                raise InputError(f"{path}: missing (listed in index.json)")
            if path.stat().st_size != entries[i]["bytes"]:
                raise InputError(
                    f"{path}: {path.stat().st_size} bytes, index.json says {entries[i]['bytes']} "
                    "(truncated or replaced)"
                )
            if digests == "eager":
                self._verify(i)
        self.labels_dir = self._find_labels(labels)
        self._pid = None
        self._files: dict[int, Any] = {}
        self._label_files: dict[int, Any] = {}

    # -- structure
    def __len__(self) -> int:
        return self._offsets[-1]

    @property
    def num_shards(self) -> int:
        """Shards of the whole set (not only those selected)."""
        return len(self.index["shards"])

    def shard_path(self, i: int) -> Path:
        return self.set_dir / self.index["shards"][i]["name"]

    def locate(self, i: int) -> tuple[int, int]:
        """Sample ``i`` of this (possibly restricted) set -> (shard number, row in the shard)."""
        if not 0 <= i < len(self):
            raise IndexError(f"sample {i} out of range [0, {len(self)})")
        s = bisect.bisect_right(self._offsets, i) - 1
        return self.shard_ids[s], i - self._offsets[s]

    # -- integrity
    def _verify(self, i: int) -> None:
        if i in self._verified:
            return
        path = self.shard_path(i)
        if _digest(path) != self.index["shards"][i]["sha256"]:
            raise InputError(f"{path}: sha256 differs from index.json (corrupt or replaced)")
        self._verified.add(i)

    def _find_labels(self, labels) -> Path | None:
        if labels is None:
            return None
        p = Path(labels)
        if not p.is_dir() and (self.set_dir / "labels" / p).is_dir():
            p = self.set_dir / "labels" / p
        if not p.is_dir():
            raise InputError(f"{labels}: label folder not found")
        for i in self.shard_ids:
            if not (p / self.index["shards"][i]["name"]).is_file():
                raise InputError(f"{p / self.index['shards'][i]['name']}: missing label file")
        self.labels_dir = p
        for i in self.shard_ids:  # refuse stale or corrupt labels now, not in the middle of an epoch
            f, _ = self._open_labels(i, read_all=True)
            f.close()
        return p

    # -- lazy per-process handles
    def _file(self, i: int):
        if self._pid != os.getpid():  # a forked child: never use the parent's handles
            self._files, self._label_files, self._pid = {}, {}, os.getpid()
        f = self._files.get(i)
        if f is None:
            if self.digests == "lazy":
                self._verify(i)
            try:
                f = open_for_reading(self.shard_path(i))
            except OSError as err:  # the digest may match a file that is no HDF5 at all
                raise InputError(f"{self.shard_path(i)}: not a readable HDF5 shard ({_first_line(err)})") from None
            e = self.index["shards"][i]
            a = f.attrs
            if (
                a.get("format") != FORMAT
                or a.get("kind") != self.kind
                or a.get("count") != e["count"]
                or json.loads(a.get("config", "null")) != self.config
            ):
                f.close()
                raise InputError(
                    f"{self.shard_path(i)}: root attributes (kind, count, config) disagree with index.json"
                )
            if len(self._files) >= self.max_open:  # bound open files on sets of thousands of shards
                old = next(iter(self._files))
                self._files.pop(old)[0].close()
                lf = self._label_files.pop(old, None)
                if lf is not None:
                    lf[0].close()
            if self.labels_dir is not None:
                self._label_files[i] = self._open_labels(i)
            # dataset objects looked up once per file: h5py name lookups cost more than small reads
            spec = kind_spec(self.kind).all_columns
            self._files[i] = (f, [(n, f[n], c.dtype == "str") for n, c in spec.items() if n in f])
        return self._files[i]

    def _open_labels(self, i: int, read_all: bool = False):
        """The label file of shard ``i`` and its dataset names, checked; ``read_all``: also
        decompress every dataset once (labels carry no digest: a flipped bit shows here)."""
        path = self.labels_dir / self.index["shards"][i]["name"]
        try:
            f = open_for_reading(path)
        except OSError as e:
            raise InputError(f"{path}: cannot be read as HDF5 ({_first_line(e)})") from None
        if f.attrs.get("source_sha256") != self.index["shards"][i]["sha256"]:
            f.close()
            raise InputError(
                f"{path}: source_sha256 does not match {self.index['shards'][i]['name']} (labels of another shard)"
            )
        names = []
        f.visititems(lambda n, o: names.append(n) if isinstance(o, h5().Dataset) else None)
        for n in names:
            if f[n].shape[:1] != (self.index["shards"][i]["count"],):
                f.close()
                raise InputError(
                    f"{path}: {n} has shape {f[n].shape}, expected {self.index['shards'][i]['count']} samples"
                )
            if read_all:
                try:
                    f[n][()]
                except OSError as e:
                    f.close()
                    raise InputError(f"{path}: corrupt, {n} cannot be read ({_first_line(e)})") from None
        return f, sorted(names)

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_files"], state["_label_files"], state["_pid"] = {}, {}, None
        return state

    def close(self) -> None:
        for f, _ in self._files.values():
            f.close()
        for f, _ in self._label_files.values():
            f.close()
        self._files, self._label_files = {}, {}

    # -- samples
    def sample(self, i: int) -> dict:
        """Sample ``i`` as a dict of numpy arrays and str (keys: see the class docstring)."""
        shard, row = self.locate(i)
        out: dict[str, Any] = {"index": self._global_start[shard] + row}
        for name, d, is_str in self._file(shard)[1]:
            v = d[row]
            out[name] = v.decode("utf-8") if is_str else v
        for name, ragged in kind_spec(self.kind).ragged.items():  # drop the padding
            if name in out:
                n = int(out[ragged.count])
                out[ragged.count] = n
                out[name] = out[name][:n]
        if self.labels_dir is not None:
            lf, names = self._label_files[shard]
            for n in names:
                out[f"labels/{n}"] = lf[n][row]
        return out


def split_shards(num_shards: int, rank: int, world_size: int) -> list[int]:
    """Shards of ``rank`` out of ``world_size``: i with ``i % world_size == rank``."""
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} not in [0, world_size={world_size})")
    if world_size > num_shards:
        raise InputError(f"the set has {num_shards} shards, too few for {world_size} ranks (make smaller shards)")
    return list(range(rank, num_shards, world_size))
