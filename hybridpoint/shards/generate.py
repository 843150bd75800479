"""Making a shard set: ``generate_set`` (a worker pool, job-array slices, resume) and ``merge_index``.

Contract: one work unit per shard; ``plan_shards`` fixes the shards' sample ranges and
shard i belongs to slice ``i % num_shards`` (``slice_shards``). Each shard is written by
``writer.write_shard`` under a temporary name and renamed, so a final name always holds a
complete file and a rerun keeps it (after checking its kind, count and config). A run that
makes the whole set writes the data card, then ``index.json`` last; each slice of a job
array writes ``index.part-<I>-of-<N>.json`` instead and ``merge_index`` turns those into
``index.json``. The bytes do not depend on the number of workers or slices.

Interruption (``hybridpoint.interrupt``): SIGTERM / SIGINT are taken between samples and
while waiting on the pool, and drop the shards in progress; the workers (which ignore
SIGINT, so Ctrl-C is the parent's alone) are killed and the temporaries of the unfinished
shards removed. A run that makes the whole set
removes every temporary an earlier, killed run left in the folder (index.json's and the
card's too); a slice removes its own shards' and partial index's.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from .. import interrupt
from ..io import InputError, read_json, remove_temps, sha256_file, write_bytes_atomic
from .format import (
    FORMAT,
    INDEX,
    PART_FORMAT,
    PART_GLOB,
    VERSION,
    config_to_json,
    h5,
    index_bytes,
    kind_spec,
    new_index,
    part_name,
    plain_config,
    shard_name,
)
from .reader import read_index
from .writer import stack_samples, write_shard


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


CardWriter = Callable[[Path, dict, dict], None]


def _finish_set(out_dir: Path, index: dict, card_writer: CardWriter | None, card_facts: dict | None) -> None:
    # The card goes first and index.json last: index.json marks a complete set.
    if card_writer is not None:
        card_writer(out_dir, index, dict(card_facts or {}))
    write_bytes_atomic(out_dir / INDEX, index_bytes(index))
    for p in out_dir.glob(PART_GLOB):
        p.unlink(missing_ok=True)


_counter = None  # per-worker shared sample counter (set by the pool initializer)


def _init_worker(counter) -> None:
    global _counter
    _counter = counter
    interrupt.worker_signals()  # Ctrl-C is the parent's; SIGTERM ends the worker
    # One thread per worker process: the pool is the parallelism; library thread pools
    # on top of it (BLAS, OpenMP, OpenCV) would oversubscribe the cores.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OPENCV_FOR_THREADS_NUM"):
        os.environ.setdefault(var, "1")
    try:
        import cv2  # optional: cv2 (after the thread variables above)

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
    h5py = h5()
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
    kind_spec(kind)  # ValueError for an unknown kind
    out_dir = Path(out_dir)
    plan = plan_shards(count, samples_per_shard)
    mine = slice_shards(len(plan), shard_index, num_shards)
    if not isinstance(workers, int) or workers < 1:
        raise InputError(f"--workers: must be a positive integer, got {workers!r}")
    cfg = plain_config(config)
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
    # temporaries of an interrupted run: the whole folder is this run's, or a slice's own files
    if num_shards == 1:
        remove_temps(out_dir)
    else:
        remove_temps(out_dir, [shard_name(i) for i in mine] + [part_name(shard_index, num_shards)])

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
    try:
        _run_jobs(todo, workers, start_method, entries, total, done, desc)
    except interrupt.Interrupted as e:
        written = sum((out_dir / shard_name(i)).exists() for i in mine)
        e.annotate(where=f"with {written} of {len(mine)} shards written")
        raise
    finally:  # a pool stopped mid-shard (its workers are gone by now) leaves their temporaries
        remove_temps(out_dir, [shard_name(j[2]) for j in todo if j[2] not in entries])

    part = [entries[i] for i in mine]
    if num_shards == 1:
        index = new_index(kind, part, cfg)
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
    bar = tqdm(total=total, initial=done, desc=desc, unit="sample", disable=None, dynamic_ncols=True)
    # a SIGTERM / SIGINT is taken between samples (here) or while waiting on the pool, never
    # inside the pool's locks
    try:
        with interrupt.deferred():
            if workers == 1 or len(todo) <= 1:
                for job in todo:
                    entries[job[2]] = _make_shard_local(job, bar)
                return
            ctx = mp.get_context(start_method)
            counter = ctx.Value("q", 0)
            seen = 0

            def progress():
                nonlocal seen
                now = counter.get_obj().value  # not under its lock: a worker killed holding it must not stop us
                bar.update(now - seen)
                seen = now

            # workers that start with SIGINT ignored; a stop kills them (interrupt.pool_map)
            work = interrupt.pool_map(
                ctx, min(workers, len(todo)), _make_shard, todo, _init_worker, (counter,), progress
            )
            for k, entry in work:  # a worker's exception is raised here
                entries[todo[k][2]] = entry
                progress()
    finally:
        bar.close()


def _make_shard_local(job: tuple, bar) -> dict:
    out_dir, kind, i, start, stop, make_sample, config = job
    samples = []
    for j in range(start, stop):
        interrupt.check()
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
    parts = sorted(set_dir.glob(PART_GLOB))
    if not parts:
        raise InputError(f"{set_dir}: no index.json and no partial indexes (index.part-<I>-of-<N>.json) to merge")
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
    remove_temps(set_dir)  # of an interrupted merge (index.json's, the card's); every slice is done
    index = new_index(first["kind"], entries, first["config"])
    _finish_set(set_dir, index, card_writer, first.get("card_facts"))
    return index
