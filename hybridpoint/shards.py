"""HDF5 shard sets (design.md "Shard format, version 1"): writer, driver, index, verify, readers.

A shard set is a folder ``<set>/shard-00000.h5 ...`` + ``DATACARD.md`` + ``index.json``
(written last; its presence marks a complete set). Every shard holds ``count`` samples
of one ``kind`` (``hybrid``, ``images``, ``shapes``) as datasets named by design.md,
chunked one sample per chunk, deflate level 1 (+ Fletcher-32 checksums on numeric data,
so a flipped bit is caught per chunk), with root attributes ``format``, ``version``,
``kind``, ``count`` and ``config`` (canonical JSON).

Determinism: shards are written with fixed ``libver`` bounds and without object
timestamps, so the same samples and config give the same bytes, whatever the number of
worker processes or job-array slices that produced them.

Writing (``generate_set``): one work unit per shard; shard ``i`` belongs to slice
``i % num_shards``; each shard is written under a temporary name and renamed, so a
final name always holds a complete file and a rerun skips it. A process that makes the
whole set writes ``index.json`` itself; the slices of a job array each write
``index.part-<I>-of-<N>.json`` and ``merge_index`` turns them into ``index.json``.

Reading (``ShardSet``, ``HybridDataset``, ``ImageDataset``, ``ShapesDataset``): the
index is validated on open (format, counts, file sizes) and every shard's sha256 is
checked against it (once per process and file, eagerly by default). h5py handles are
opened lazily in the process that reads, never inherited across ``fork``.
"""

from __future__ import annotations

import bisect
import json
import os
import re
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .io import InputError, atomic_path, sha256_file, write_bytes_atomic

FORMAT = "hybridpoint-shard"  # root attribute of every shard file
SET_FORMAT = "hybridpoint-shards"  # "format" of index.json
PART_FORMAT = "hybridpoint-shards-part"  # "format" of a slice's partial index
VERSION = 1
KINDS = ("hybrid", "images", "shapes")
INDEX = "index.json"
CARD = "DATACARD.md"
PARAM_NAMES = ("a", "sx", "sy", "kx", "ky", "hx", "hy", "tx", "ty")  # perspective/params order

# HDF5 settings fixed so that output bytes do not depend on the library's defaults:
# the v110 upper bound keeps files readable by HDF5 >= 1.10 tools (h5dump, other languages).
_LIBVER = ("earliest", "v110")
# Deflate level 1: about half the encoding time of level 4 for ~7 % larger files on
# the stored images (measured: 7 vs 16 ms per hybrid sample with K = 5 at 320x320,
# ratio 0.50 vs 0.46); compressing is the largest cost of writing a shard, and any
# level is the same deflate filter to readers. No shuffle filter: on uint8 images it
# is the identity, and the float64 matrices are a few hundred bytes per sample.
_GZIP_LEVEL = 1
_STR = None  # h5py string dtype, created on first use (h5py imported lazily)

# Schema per kind: dataset name -> (dtype kind, per-sample shape rank(s)); "str" = UTF-8.
# Per-sample ranks: images may be grayscale or colour (one more axis of size 3).
_SCHEMA: dict[str, dict[str, tuple[str, tuple[int, ...]]]] = {
    "hybrid": {
        "fisheye/image": ("uint8", (2, 3)),
        "fisheye/camera": ("str", (0,)),
        "perspective/image": ("uint8", (3, 4)),
        "perspective/K": ("float64", (3,)),
        "perspective/H": ("float64", (3,)),
        "perspective/params": ("float64", (2,)),
        "source/id": ("str", (0,)),
    },
    "images": {
        "image": ("uint8", (2, 3)),
        "source/id": ("str", (0,)),
    },
    "shapes": {
        "image": ("uint8", (2, 3)),
        "keypoints": ("float32", (2,)),
        "num_keypoints": ("int32", (0,)),
        "source/id": ("str", (0,)),
    },
}
_OPTIONAL = {"hybrid": {"source/group": ("str", (0,))}, "images": {}, "shapes": {}}


def schema(kind: str) -> dict[str, tuple[str, tuple[int, ...]]]:
    """Required datasets of ``kind``: name -> (dtype, allowed per-sample ranks)."""
    _check_kind(kind)
    return dict(_SCHEMA[kind])


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"unknown shard kind {kind!r} (known: {', '.join(KINDS)})")


def _h5():
    import h5py

    return h5py


def _str_dtype():
    global _STR
    if _STR is None:
        _STR = _h5().string_dtype("utf-8")
    return _STR


def config_to_json(config: Any) -> str:
    """Canonical JSON (sorted keys, no spaces) of a config dict or dataclass."""
    from .config import to_dict

    return json.dumps(to_dict(config), sort_keys=True, separators=(",", ":"))


def _plain_config(config: Any) -> dict:
    return json.loads(config_to_json(config))


# -- naming and planning ---------------------------------------------------------------


def shard_name(i: int) -> str:
    """``shard_name(3) -> "shard-00003.h5"``."""
    return f"shard-{int(i):05d}.h5"


def part_name(shard_index: int, num_shards: int) -> str:
    """Partial index of one job-array slice: ``index.part-<I>-of-<N>.json``."""
    return f"index.part-{int(shard_index)}-of-{int(num_shards)}.json"


def plan_shards(count: int, samples_per_shard: int) -> list[tuple[int, int]]:
    """Sample ranges ``[(start, stop), ...]`` of the shards of a set of ``count`` samples.

    Every shard holds ``samples_per_shard`` samples except the last, which holds the rest.
    """
    if not isinstance(count, (int, np.integer)) or count < 1:
        raise InputError(f"count: must be a positive integer, got {count!r}")
    if not isinstance(samples_per_shard, (int, np.integer)) or samples_per_shard < 1:
        raise InputError(f"--samples-per-shard: must be a positive integer, got {samples_per_shard!r}")
    return [(s, min(s + samples_per_shard, count)) for s in range(0, count, samples_per_shard)]


def slice_shards(num_planned: int, shard_index: int, num_shards: int) -> list[int]:
    """The shard numbers of slice ``shard_index`` of ``num_shards`` (shard i -> slice i % N)."""
    if num_shards < 1:
        raise InputError(f"--num-shards: must be >= 1, got {num_shards}")
    if not 0 <= shard_index < num_shards:
        raise InputError(f"--shard-index: must be in [0, {num_shards - 1}], got {shard_index}")
    return list(range(shard_index, num_planned, num_shards))


# -- writing one shard -------------------------------------------------------------------


def stack_samples(kind: str, samples: Sequence[dict]) -> dict[str, np.ndarray | list[str]]:
    """Per-sample dicts (what ``make_sample`` returns) -> the columns ``write_shard`` takes.

    Arrays are stacked along a new first axis; strings become lists. For ``shapes``,
    ``keypoints`` may differ in length per sample ((n_i, 2)); they are NaN-padded to the
    longest in the shard and ``num_keypoints`` is filled in when missing.
    """
    _check_kind(kind)
    if not samples:
        raise ValueError("stack_samples: no samples")
    names = list(samples[0])
    for j, s in enumerate(samples):
        if list(s) != names and set(s) != set(names):
            raise ValueError(f"sample {j}: keys {sorted(s)} differ from the first sample's {sorted(names)}")
    spec = {**_SCHEMA[kind], **_OPTIONAL[kind]}
    cols: dict[str, Any] = {}
    for name in names:
        if name not in spec:
            raise ValueError(f"{kind} sample: unknown key {name!r} (known: {', '.join(spec)})")
        vals = [s[name] for s in samples]
        if spec[name][0] == "str":
            cols[name] = [str(v) for v in vals]
        elif kind == "shapes" and name == "keypoints":
            cols[name] = [np.asarray(v, dtype=np.float32).reshape(-1, 2) for v in vals]
        else:
            cols[name] = np.stack([np.asarray(v) for v in vals])
    return cols


def _pad_keypoints(cols: dict) -> None:
    """shapes: a list of (n_i, 2) -> (N, M, 2) NaN-padded + num_keypoints, in place."""
    kp = cols["keypoints"]
    if isinstance(kp, np.ndarray) and kp.ndim == 3:
        kp = kp.astype(np.float32)
        if "num_keypoints" not in cols:
            cols["num_keypoints"] = np.isfinite(kp).all(-1).sum(-1).astype(np.int32)
        cols["keypoints"] = kp
        return
    kp = [np.asarray(k, dtype=np.float32).reshape(-1, 2) for k in kp]
    n = np.array([len(k) for k in kp], dtype=np.int32)
    m = max(1, int(n.max()))  # at least one column so every sample has a chunk shape
    out = np.full((len(kp), m, 2), np.nan, dtype=np.float32)
    for j, k in enumerate(kp):
        out[j, : len(k)] = k
    if "num_keypoints" in cols and not np.array_equal(np.asarray(cols["num_keypoints"]), n):
        raise ValueError("shapes: num_keypoints disagrees with the lengths of keypoints")
    cols["keypoints"], cols["num_keypoints"] = out, n


def _check_columns(kind: str, cols: dict) -> int:
    spec = _SCHEMA[kind]
    missing = [n for n in spec if n not in cols]
    if missing:
        raise ValueError(f"{kind} shard: missing datasets {missing}")
    unknown = [n for n in cols if n not in spec and n not in _OPTIONAL[kind]]
    if unknown:
        raise ValueError(f"{kind} shard: unknown datasets {unknown}")
    counts = {n: len(v) for n, v in cols.items()}
    if len(set(counts.values())) != 1:
        raise ValueError(f"{kind} shard: datasets disagree on the sample count: {counts}")
    n = next(iter(counts.values()))
    if n < 1:
        raise ValueError(f"{kind} shard: no samples")
    for name, v in cols.items():
        want, ranks = {**spec, **_OPTIONAL[kind]}[name]
        if want == "str":
            continue
        if want == "uint8" and v.dtype != np.uint8:
            raise ValueError(f"{name}: images must be uint8, got {v.dtype}")
        if v.ndim - 1 not in ranks:
            raise ValueError(f"{name}: expected per-sample rank {ranks}, got shape {v.shape}")
    if kind == "hybrid":
        k = cols["perspective/image"].shape[1]
        for name, tail in (("perspective/K", (k, 3, 3)), ("perspective/H", (k, 3, 3)), ("perspective/params", (k, 9))):
            if cols[name].shape[1:] != tail:
                raise ValueError(f"{name}: expected (N, {', '.join(map(str, tail))}), got {cols[name].shape}")
    return n


def write_shard(path: str | os.PathLike, kind: str, samples: dict, config: Any) -> dict:
    """Write one shard atomically; return its index entry ``{"name", "count", "bytes", "sha256"}``.

    Args:
        path: final file name (``<set>/shard-00000.h5``); written as a temporary file in
            the same folder and renamed when complete.
        kind: ``hybrid``, ``images`` or ``shapes``.
        samples: columns by design.md dataset name, each with the sample count N first:
            uint8 images (N, H, W) / (N, H, W, 3) (hybrid: ``perspective/image`` (N, K, h, w));
            float matrices (stored float64: ``perspective/K``, ``perspective/H``
            (N, K, 3, 3), ``perspective/params`` (N, K, 9)); strings as lists of str;
            shapes ``keypoints`` as (N, M, 2) NaN-padded or a list of (n_i, 2).
        config: the generating config (dict or dataclass), stored as canonical JSON.
    """
    _check_kind(kind)
    h5py = _h5()
    cols = dict(samples)
    if kind == "shapes":
        _pad_keypoints(cols)
    for name in list(cols):
        want = {**_SCHEMA[kind], **_OPTIONAL[kind]}.get(name, ("", ()))[0]
        if want in ("float64", "float32", "int32"):
            cols[name] = np.ascontiguousarray(cols[name], dtype=want)
        elif want == "uint8":
            cols[name] = np.ascontiguousarray(cols[name])
        elif want == "str":
            cols[name] = [str(s) for s in cols[name]]
    n = _check_columns(kind, cols)
    path = Path(path)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w", libver=_LIBVER, track_order=False) as f:
            f.attrs["format"] = FORMAT
            f.attrs["version"] = np.int64(VERSION)
            f.attrs["kind"] = kind
            f.attrs["count"] = np.int64(n)
            f.attrs["config"] = config_to_json(config)
            for name in sorted(cols):  # fixed order -> fixed layout
                _write_dataset(f, name, cols[name])
        entry = {"name": path.name, "count": int(n), "bytes": tmp.stat().st_size, "sha256": sha256_file(tmp)}
    return entry


def _write_dataset(f, name: str, value) -> None:
    if isinstance(value, list):
        data = np.array(value, dtype=object)
        f.create_dataset(
            name,
            data=data,
            dtype=_str_dtype(),
            chunks=(1,),
            compression="gzip",
            compression_opts=_GZIP_LEVEL,
            track_times=False,
        )
        return
    f.create_dataset(
        name,
        data=value,
        chunks=(1,) + value.shape[1:],
        compression="gzip",
        compression_opts=_GZIP_LEVEL,
        fletcher32=True,
        track_times=False,
    )


# -- the shared generator driver -------------------------------------------------------


def index_bytes(index: dict) -> bytes:
    """The exact bytes of ``index.json`` for ``index`` (data cards digest these)."""
    return (json.dumps(index, indent=2) + "\n").encode("utf-8")


def _new_index(kind: str, entries: list[dict], config: dict) -> dict:
    return {
        "format": SET_FORMAT,
        "version": VERSION,
        "kind": kind,
        "count": int(sum(e["count"] for e in entries)),
        "shards": entries,
        "config": config,
        "created_by": f"hybridpoint {__version__}",
    }


CardWriter = Callable[[Path, dict, dict], None]


def _finish_set(out_dir: Path, index: dict, card_writer: CardWriter | None, card_facts: dict | None) -> None:
    # The card goes first and index.json last: index.json marks a complete set.
    if card_writer is not None:
        card_writer(out_dir, index, dict(card_facts or {}))
    write_bytes_atomic(out_dir / INDEX, index_bytes(index))
    for p in out_dir.glob("index.part-*-of-*.json"):
        p.unlink(missing_ok=True)


_counter = None  # per-worker shared sample counter (set by the pool initializer)


def _init_worker(counter) -> None:
    global _counter
    _counter = counter
    # One thread per worker process: the pool is the parallelism; library thread pools
    # on top of it (BLAS, OpenMP, OpenCV) would oversubscribe the cores.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OPENCV_FOR_THREADS_NUM"):
        os.environ.setdefault(var, "1")
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover - OpenCV is a dependency, but the driver does not need it
        pass


def _make_shard(job: tuple) -> dict:
    out_dir, kind, i, start, stop, make_sample, config = job
    samples = []
    for j in range(start, stop):
        samples.append(make_sample(j))
        if _counter is not None:
            with _counter.get_lock():
                _counter.value += 1
    return write_shard(Path(out_dir) / shard_name(i), kind, stack_samples(kind, samples), config)


def _existing_entry(path: Path, kind: str, count: int, config_json: str) -> dict:
    """Index entry of a shard already under its final name; InputError if it is not ours."""
    h5py = _h5()
    try:
        with h5py.File(path, "r") as f:
            attrs = {k: f.attrs.get(k) for k in ("format", "kind", "count", "config")}
    except OSError as e:
        raise InputError(f"{path}: exists but cannot be read as HDF5 ({e}); delete it and rerun") from None
    if attrs["format"] != FORMAT or attrs["kind"] != kind or int(attrs["count"]) != count:
        raise InputError(f"{path}: exists but is not a {kind} shard of {count} samples; use an empty folder")
    if attrs["config"] != config_json:
        raise InputError(f"{path}: exists but was made with a different config; use an empty folder")
    return {"name": path.name, "count": count, "bytes": path.stat().st_size, "sha256": sha256_file(path)}


def generate_set(
    out_dir: str | os.PathLike,
    kind: str,
    count: int,
    make_sample: Callable[[int], dict],
    config: Any,
    samples_per_shard: int,
    workers: int = 1,
    shard_index: int = 0,
    num_shards: int = 1,
    desc: str = "samples",
    card_writer: CardWriter | None = None,
    card_facts: dict | None = None,
    start_method: str = "spawn",
) -> dict:
    """Make the shards of one slice of a set; write ``index.json`` when the slice is the whole set.

    Args:
        out_dir: the set folder (created).
        kind: ``hybrid``, ``images`` or ``shapes``.
        count: total number of samples of the set.
        make_sample: picklable pure function ``index -> dict`` of one sample (keys: the
            design.md dataset names without the N axis, e.g. ``"fisheye/image"`` (H, W)
            uint8, ``"source/id"`` str). Randomness from ``np.random.default_rng([seed,
            index])`` so a sample does not depend on who makes it.
        config: the generating config (dict or dataclass); stored in every shard and the index.
        samples_per_shard: samples per shard (the last one holds the rest).
        workers: processes; each makes whole shards (``start_method``: ``spawn`` by
            default, safe with torch/OpenCV threads; ``fork`` is faster to start).
        shard_index, num_shards: job-array slice: this call makes shards i with
            ``i % num_shards == shard_index``. With ``num_shards > 1`` it writes
            ``index.part-<I>-of-<N>.json``; run ``merge_index`` when all slices are done.
        card_writer: ``(set_dir, index, card_facts) -> None`` called before ``index.json``
            is written (``datagen.cards.write_card`` writes ``DATACARD.md``); with a job
            array, ``card_facts`` travel in the partial index to ``merge_index``.

    Returns:
        the index (``index.json``'s content) or, for one slice of several, the partial index.

    Shards whose final name exists are complete (they only get that name by an atomic
    rename); they are checked (kind, count, config attributes) and kept, and their sha256
    is recomputed for the index (no sidecar files to go stale); leftover
    temporary files of this slice's shards are removed. A rerun therefore resumes and
    the result has the same bytes as an uninterrupted run.
    """
    _check_kind(kind)
    out_dir = Path(out_dir)
    plan = plan_shards(count, samples_per_shard)
    mine = slice_shards(len(plan), shard_index, num_shards)
    if not isinstance(workers, int) or workers < 1:
        raise InputError(f"--workers: must be a positive integer, got {workers!r}")
    cfg = _plain_config(config)
    created = not out_dir.exists()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{out_dir}: cannot create the output folder ({e.strerror})") from None
    try:
        if not os.access(out_dir, os.W_OK):
            raise InputError(f"{out_dir}: output folder is not writable")
        return _generate(
            out_dir,
            kind,
            count,
            make_sample,
            cfg,
            samples_per_shard,
            plan,
            mine,
            workers,
            shard_index,
            num_shards,
            desc,
            card_writer,
            card_facts,
            start_method,
        )
    except BaseException:
        if created and not any(out_dir.iterdir()):  # leave nothing behind a failed first run
            out_dir.rmdir()
        raise


def _generate(
    out_dir,
    kind,
    count,
    make_sample,
    cfg,
    samples_per_shard,
    plan,
    mine,
    workers,
    shard_index,
    num_shards,
    desc,
    card_writer,
    card_facts,
    start_method,
) -> dict:
    cfg_json = config_to_json(cfg)
    if (out_dir / INDEX).exists():
        index = read_index(out_dir)
        if index["kind"] != kind or index["count"] != count or config_to_json(index["config"]) != cfg_json:
            raise InputError(f"{out_dir / INDEX}: a different set is already complete here; use an empty folder")
        return index
    for i in mine:  # temporaries of an interrupted run of this slice
        for tmp in out_dir.glob(f".{Path(shard_name(i)).stem}.*.tmp.h5"):
            tmp.unlink(missing_ok=True)

    entries: dict[int, dict] = {}
    todo = []
    for i in mine:
        start, stop = plan[i]
        path = out_dir / shard_name(i)
        if path.exists():
            entries[i] = _existing_entry(path, kind, stop - start, cfg_json)
        else:
            todo.append((str(out_dir), kind, i, start, stop, make_sample, cfg))
    total = sum(plan[i][1] - plan[i][0] for i in mine)
    done = total - sum(j[4] - j[3] for j in todo)
    _run_jobs(todo, workers, start_method, entries, total, done, desc)

    part = [entries[i] for i in mine]
    if num_shards == 1:
        index = _new_index(kind, part, cfg)
        _finish_set(out_dir, index, card_writer, card_facts)
        return index
    partial = {
        "format": PART_FORMAT,
        "version": VERSION,
        "kind": kind,
        "count": int(count),
        "samples_per_shard": int(samples_per_shard),
        "shard_index": int(shard_index),
        "num_shards": int(num_shards),
        "shards": part,
        "config": cfg,
        "card_facts": dict(card_facts or {}),
    }
    write_bytes_atomic(out_dir / part_name(shard_index, num_shards), index_bytes(partial))
    return partial


def _run_jobs(todo: list, workers: int, start_method: str, entries: dict, total: int, done: int, desc: str) -> None:
    from tqdm import tqdm

    bar = tqdm(total=total, initial=done, desc=desc, unit="sample", disable=None, dynamic_ncols=True)
    try:
        if workers == 1 or len(todo) <= 1:
            for job in todo:
                entries[job[2]] = _make_shard_local(job, bar)
            return
        import multiprocessing as mp

        ctx = mp.get_context(start_method)
        counter = ctx.Value("q", 0)
        with ctx.Pool(min(workers, len(todo)), initializer=_init_worker, initargs=(counter,)) as pool:
            pending = {job[2]: pool.apply_async(_make_shard, (job,)) for job in todo}
            seen = 0
            while pending:
                for i in [i for i, r in pending.items() if r.ready()]:
                    entries[i] = pending.pop(i).get()  # re-raises a worker's exception
                now = counter.value
                bar.update(now - seen)
                seen = now
                if pending:
                    time.sleep(0.05)
    finally:
        bar.close()


def _make_shard_local(job: tuple, bar) -> dict:
    out_dir, kind, i, start, stop, make_sample, config = job
    samples = []
    for j in range(start, stop):
        samples.append(make_sample(j))
        bar.update(1)
    return write_shard(Path(out_dir) / shard_name(i), kind, stack_samples(kind, samples), config)


def merge_index(set_dir: str | os.PathLike, card_writer: CardWriter | None = None, check_digests: bool = True) -> dict:
    """Write ``index.json`` from the partial indexes of a job array; return the index.

    Checks that every slice 0..N-1 reported, that they agree (kind, count, config,
    shard plan), that every planned shard is present with the recorded size (and sha256
    when ``check_digests``). InputError naming what is missing otherwise; nothing is
    written then. An already complete set is returned as is.
    """
    set_dir = Path(set_dir)
    if not set_dir.is_dir():
        raise InputError(f"{set_dir}: not a folder")
    if (set_dir / INDEX).exists():
        return read_index(set_dir)
    parts = sorted(set_dir.glob("index.part-*-of-*.json"))
    if not parts:
        raise InputError(f"{set_dir}: no index.json and no partial indexes (index.part-<I>-of-<N>.json) to merge")
    from .io import read_json

    loaded = [read_json(p) for p in parts]
    first = loaded[0]
    keys = ("kind", "count", "samples_per_shard", "num_shards", "config")
    for p, d in zip(parts, loaded):
        if d.get("format") != PART_FORMAT or d.get("version") != VERSION:
            raise InputError(f"{p}: not a version-{VERSION} partial index")
        for k in keys:
            if d.get(k) != first.get(k):
                raise InputError(f"{p}: '{k}' differs from {parts[0].name}; the slices belong to different jobs")
    n_slices = first["num_shards"]
    have = {d["shard_index"] for d in loaded}
    missing = sorted(set(range(n_slices)) - have)
    if missing:
        raise InputError(
            f"{set_dir}: slices {missing} of {n_slices} have not finished (no {part_name(missing[0], n_slices)})"
        )
    plan = plan_shards(first["count"], first["samples_per_shard"])
    by_name = {e["name"]: e for d in loaded for e in d["shards"]}
    entries = []
    for i, (start, stop) in enumerate(plan):
        name = shard_name(i)
        e = by_name.get(name)
        path = set_dir / name
        if e is None or not path.is_file():
            raise InputError(f"{path}: missing; rerun slice {i % n_slices} of {n_slices}")
        if e["count"] != stop - start or path.stat().st_size != e["bytes"]:
            raise InputError(
                f"{path}: size or count differs from its partial index (truncated?); "
                f"delete it and rerun slice {i % n_slices}"
            )
        if check_digests and sha256_file(path) != e["sha256"]:
            raise InputError(
                f"{path}: sha256 differs from its partial index (corrupt); delete it and rerun slice {i % n_slices}"
            )
        entries.append({"name": name, "count": e["count"], "bytes": e["bytes"], "sha256": e["sha256"]})
    index = _new_index(first["kind"], entries, first["config"])
    _finish_set(set_dir, index, card_writer, first.get("card_facts"))
    return index


# -- index and verification ----------------------------------------------------------------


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
        parts = sorted(p.name for p in set_dir.glob("index.part-*-of-*.json"))
        hint = (
            f" (found {len(parts)} partial indexes: run `hybrid-datagen merge-index {set_dir}`)"
            if parts
            else " (incomplete or not a shard set)"
        )
        raise InputError(f"{path}: missing{hint}")
    from .io import read_json

    idx = read_json(path)
    if not isinstance(idx, dict) or idx.get("format") != SET_FORMAT:
        raise InputError(f"{path}: not a hybridpoint shard index (format must be {SET_FORMAT!r})")
    if idx.get("version") != VERSION:
        raise InputError(f"{path}: version {idx.get('version')!r} is not supported (this reader: {VERSION})")
    if idx.get("kind") not in KINDS:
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


def verify_set(set_dir: str | os.PathLike, quick: bool = False) -> list[str]:
    """All problems of a shard set, one line each naming the file; an empty list if it is sound.

    Checks index.json (see ``read_index``), then for every shard: presence, size
    (truncation), sha256 (corruption), HDF5 root attributes and config, the schema of
    its kind (names, dtypes, shapes, chunking one sample per chunk, deflate), and values:
    images uint8 of consistent shape, K and H finite and invertible, params finite or
    NaN, camera JSON that parses (``camera_from_json``) at the stored image size,
    keypoints inside the image and NaN-padded after ``num_keypoints``, non-empty ids.
    ``quick`` skips decompressing the images (the digests still cover their bytes).
    """
    set_dir = Path(set_dir)
    try:
        idx = read_index(set_dir)
    except InputError as e:
        return [str(e)]
    problems = []
    first = None
    for e in idx["shards"]:
        path = set_dir / e["name"]
        if not path.is_file():
            problems.append(f"{path}: missing")
            continue
        size = path.stat().st_size
        if size != e["bytes"]:
            what = "truncated" if size < e["bytes"] else "has extra bytes"
            problems.append(f"{path}: {what} ({size} bytes, index.json says {e['bytes']})")
            continue
        if sha256_file(path) != e["sha256"]:
            problems.append(f"{path}: corrupt (sha256 differs from index.json)")
            continue
        found = _check_shard(path, idx["kind"], e["count"], idx["config"], quick)
        problems += [f"{path}: {p}" for p in found]
        if not found:
            layout = _layout(path)
            first = first or (path, layout)
            if layout != first[1]:  # one set, one layout: trainers batch across shards
                problems.append(f"{path}: dataset shapes {layout} differ from {first[0].name}'s {first[1]}")
    return problems


def _layout(path: Path) -> dict:
    """Per-sample shapes of the fixed-size datasets (and which optional ones exist) of a shard."""
    h5py = _h5()
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda n, o: out.__setitem__(n, o.shape[1:]) if isinstance(o, h5py.Dataset) else None)
    out.pop("keypoints", None)  # NaN-padded to the longest list of its own shard
    return out


def _check_shard(path: Path, kind: str, count: int, config: dict, quick: bool) -> list[str]:
    h5py = _h5()
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        return [f"cannot open as HDF5 ({e})"]
    try:
        return _check_open_shard(f, kind, count, config, quick)
    except OSError as e:  # a checksum or decompression failure inside a chunk
        return [f"unreadable data ({e})"]
    finally:
        f.close()


def _check_open_shard(f, kind: str, count: int, config: dict, quick: bool) -> list[str]:
    h5py = _h5()
    out = []
    a = f.attrs
    if a.get("format") != FORMAT or a.get("version") != VERSION:
        out.append(f"root attributes format/version are {a.get('format')!r}/{a.get('version')!r}")
    if a.get("kind") != kind:
        out.append(f"kind attribute {a.get('kind')!r} differs from index.json ({kind!r})")
    if a.get("count") != count:
        out.append(f"count attribute {a.get('count')!r} differs from index.json ({count})")
    try:
        if json.loads(a.get("config", "")) != config:
            out.append("config attribute differs from index.json")
    except (TypeError, ValueError):
        out.append("config attribute is not JSON")
    spec = {**_SCHEMA[kind], **_OPTIONAL[kind]}
    names = []
    f.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) else None)
    for n in sorted(set(_SCHEMA[kind]) - set(names)):
        out.append(f"missing dataset {n}")
    for n in sorted(set(names) - set(spec)):
        out.append(f"unexpected dataset {n}")
    for n in sorted(set(names) & set(spec)):
        d = f[n]
        want, ranks = spec[n]
        if want == "str":
            if not (d.dtype.kind == "O" and h5py.check_string_dtype(d.dtype) is not None):
                out.append(f"{n}: expected UTF-8 strings, got {d.dtype}")
        elif d.dtype != np.dtype(want):
            out.append(f"{n}: dtype {d.dtype}, expected {want}")
        if d.shape[:1] != (count,) or d.ndim - 1 not in ranks:
            out.append(f"{n}: shape {d.shape}, expected ({count}, ...) with per-sample rank {ranks}")
        if d.chunks is None or d.chunks[0] != 1 or tuple(d.chunks[1:]) != d.shape[1:]:
            out.append(f"{n}: not chunked one sample per chunk (chunks {d.chunks})")
        if d.compression != "gzip":
            out.append(f"{n}: not deflate-compressed ({d.compression})")
    if out:
        return out  # values make sense only in a well-formed file
    return _check_values(f, kind, quick)


def _check_values(f, kind: str, quick: bool) -> list[str]:
    from .geometry.cameras import camera_from_json

    out = []
    ids = f["source/id"].asstr()[()]
    if any(not s for s in ids):
        out.append("source/id: empty id")
    image = f["fisheye/image" if kind == "hybrid" else "image"]
    h, w = image.shape[1:3]
    if image.ndim == 4 and image.shape[3] != 3:
        out.append(f"{image.name[1:]}: colour images must have 3 channels, got {image.shape}")
    if not quick:
        for j in range(image.shape[0]):
            image[j]  # decompress every chunk: catches a bad chunk even under a good digest
            if kind == "hybrid":
                f["perspective/image"][j]
    if kind == "hybrid":
        for j, text in enumerate(f["fisheye/camera"].asstr()[()]):
            try:
                cam = camera_from_json(text)
            except (InputError, ValueError, TypeError) as e:
                out.append(f"fisheye/camera[{j}]: does not parse ({e})")
                continue
            if (cam.width, cam.height) != (w, h):
                out.append(f"fisheye/camera[{j}]: camera is {cam.width}x{cam.height}, image is {w}x{h}")
        for name in ("perspective/K", "perspective/H"):
            m = f[name][()]
            if not np.isfinite(m).all():
                out.append(f"{name}: non-finite values")
                continue
            cond = np.linalg.cond(m.reshape(-1, 3, 3))
            bad = np.flatnonzero(~(cond < 1e12))
            if bad.size:
                j = bad[0] // m.shape[1]
                out.append(f"{name}[{j}]: singular matrix")
        p = f["perspective/params"][()]
        mixed = np.isnan(p).any(-1) & ~np.isnan(p).all(-1)
        if (np.isinf(p).any()) or mixed.any():
            out.append("perspective/params: values must be finite, or all NaN for a real rig's view")
    if kind == "shapes":
        kp = f["keypoints"][()]
        n = f["num_keypoints"][()]
        if (n < 0).any() or (n > kp.shape[1]).any():
            out.append(f"num_keypoints: outside [0, {kp.shape[1]}]")
            return out
        used = np.arange(kp.shape[1])[None, :] < n[:, None]
        pts = kp[used]
        if not np.isfinite(pts).all():
            out.append("keypoints: non-finite values among the first num_keypoints")
        elif (
            pts.size and ((pts[:, 0] < -0.5) | (pts[:, 0] > w - 0.5) | (pts[:, 1] < -0.5) | (pts[:, 1] > h - 0.5)).any()
        ):
            out.append(f"keypoints: points outside the {w}x{h} image")
        if not np.isnan(kp[~used]).all():
            out.append("keypoints: padding after num_keypoints must be NaN")
    return out


# -- reading ---------------------------------------------------------------------------------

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
    ):
        self.set_dir = Path(set_dir)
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
        for i in self.shard_ids:  # refuse stale labels now, not in the middle of an epoch
            f, _ = self._open_labels(i)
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
            f = _h5().File(self.shard_path(i), "r")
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
            if len(self._files) >= self.MAX_OPEN:  # bound open files on sets of thousands of shards
                old = next(iter(self._files))
                self._files.pop(old)[0].close()
                lf = self._label_files.pop(old, None)
                if lf is not None:
                    lf[0].close()
            if self.labels_dir is not None:
                self._label_files[i] = self._open_labels(i)
            # dataset objects looked up once per file: h5py name lookups cost more than small reads
            spec = {**_SCHEMA[self.kind], **_OPTIONAL[self.kind]}
            self._files[i] = (f, [(n, f[n], t == "str") for n, (t, _) in spec.items() if n in f])
        return self._files[i]

    def _open_labels(self, i: int):
        path = self.labels_dir / self.index["shards"][i]["name"]
        try:
            f = _h5().File(path, "r")
        except OSError as e:
            raise InputError(f"{path}: cannot be read as HDF5 ({e})") from None
        if f.attrs.get("source_sha256") != self.index["shards"][i]["sha256"]:
            f.close()
            raise InputError(
                f"{path}: source_sha256 does not match {self.index['shards'][i]['name']} (labels of another shard)"
            )
        names = []
        f.visititems(lambda n, o: names.append(n) if isinstance(o, _h5().Dataset) else None)
        for n in names:
            if f[n].shape[:1] != (self.index["shards"][i]["count"],):
                f.close()
                raise InputError(
                    f"{path}: {n} has shape {f[n].shape}, expected {self.index['shards'][i]['count']} samples"
                )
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
        if self.kind == "shapes":
            n = int(out["num_keypoints"])
            out["num_keypoints"] = n
            out["keypoints"] = out["keypoints"][:n]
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


def _dist_rank_world(rank: int | None, world_size: int | None) -> tuple[int, int]:
    if rank is not None and world_size is not None:
        return int(rank), int(world_size)
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return (dist.get_rank() if rank is None else int(rank)), (
            dist.get_world_size() if world_size is None else int(world_size)
        )
    return (0 if rank is None else int(rank)), (1 if world_size is None else int(world_size))


class _ShardDatasetMixin:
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
        rank, world_size = _dist_rank_world(rank, world_size)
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


class _HybridMixin:
    """``hybrid`` sets: fisheye image + K perspective views with their K and H (see ``ShardSet``)."""

    kind = "hybrid"

    @staticmethod
    def camera(sample: dict):
        """The fisheye ``CameraModel`` of a sample (parsed from ``fisheye/camera``)."""
        from .geometry.cameras import camera_from_json

        return camera_from_json(sample["fisheye/camera"])


class _ImageMixin:
    """``images`` sets: perspective photos for Homographic Adaptation (see ``ShardSet``)."""

    kind = "images"


class _ShapesMixin:
    """``shapes`` sets: synthetic primitives with their keypoints (see ``ShardSet``)."""

    kind = "shapes"


def open_dataset(set_dir, **kwargs):
    """The Dataset class for the set's kind (``HybridDataset``, ``ImageDataset``, ``ShapesDataset``)."""
    kind = read_index(set_dir)["kind"]
    classes = _build_datasets()
    name = {"hybrid": "HybridDataset", "images": "ImageDataset", "shapes": "ShapesDataset"}[kind]
    return classes[name](set_dir, **kwargs)


# The torch Dataset classes are built on first access (PEP 562), so that importing this
# module (every generator and its worker processes do) does not import torch.
_DATASETS: dict[str, type] = {}


def _build_datasets() -> dict[str, type]:
    if not _DATASETS:
        from torch.utils.data import Dataset

        def make(name, bases, doc):
            _DATASETS[name] = type(name, bases, {"__module__": __name__, "__qualname__": name, "__doc__": doc})

        make("_ShardDataset", (_ShardDatasetMixin, Dataset), _ShardDatasetMixin.__doc__)
        base = _DATASETS["_ShardDataset"]
        for name, mixin in (
            ("HybridDataset", _HybridMixin),
            ("ImageDataset", _ImageMixin),
            ("ShapesDataset", _ShapesMixin),
        ):
            make(name, (mixin, base), f"{mixin.__doc__}\n\n{_ShardDatasetMixin.__doc__}")
    return _DATASETS


def __getattr__(name: str):
    if name in ("HybridDataset", "ImageDataset", "ShapesDataset", "_ShardDataset"):
        return _build_datasets()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
