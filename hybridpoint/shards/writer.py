"""Writing one shard file: per-sample dicts -> columns -> a checked, deterministic, atomic HDF5 file.

Contract: ``stack_samples(kind, samples)`` turns what a generator's ``make_sample`` returns
into columns; ``write_shard(path, kind, columns, config)`` checks them against the kind's
entry in ``format.SHARD_KINDS`` (names, dtypes, ranks, per-view shapes; ragged datasets are
NaN-padded here), writes the file under a temporary name and renames it, and returns its
index entry (the file is built in memory, then written in one write). The same columns
and config give the same bytes: fixed ``libver`` bounds,
datasets in sorted order, no object timestamps, one sample per chunk, deflate level 1,
Fletcher-32 on numeric data.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..io import write_bytes_atomic
from .format import FORMAT, GZIP_LEVEL, LIBVER, VERSION, Ragged, config_to_json, h5, kind_spec

_STR = None  # h5py string dtype, created on first use (h5py imported lazily)


def _str_dtype():
    global _STR
    if _STR is None:
        _STR = h5().string_dtype("utf-8")
    return _STR


def stack_samples(kind: str, samples: Sequence[dict]) -> dict[str, np.ndarray | list[str]]:
    """Per-sample dicts (what ``make_sample`` returns) -> the columns ``write_shard`` takes.

    Arrays are stacked along a new first axis; strings become lists. Ragged datasets
    (``shapes``' ``keypoints``) may differ in length per sample ((n_i, 2)); they are
    NaN-padded to the longest in the shard and their count (``num_keypoints``) is filled
    in when missing.
    """
    spec = kind_spec(kind).all_columns
    if not samples:
        raise ValueError("stack_samples: no samples")
    names = list(samples[0])
    for j, s in enumerate(samples):
        if list(s) != names and set(s) != set(names):
            raise ValueError(f"sample {j}: keys {sorted(s)} differ from the first sample's {sorted(names)}")
    cols: dict[str, Any] = {}
    for name in names:
        if name not in spec:
            raise ValueError(f"{kind} sample: unknown key {name!r} (known: {', '.join(spec)})")
        col = spec[name]
        vals = [s[name] for s in samples]
        if col.dtype == "str":
            cols[name] = [str(v) for v in vals]
        elif col.ragged is not None:
            cols[name] = [np.asarray(v, dtype=col.dtype).reshape(-1, *col.ragged.item) for v in vals]
        else:
            cols[name] = np.stack([np.asarray(v) for v in vals])
    return cols


def _pad(kind: str, cols: dict, name: str, dtype: str, ragged: Ragged) -> None:
    """A list of (n_i, *item) -> (N, M, *item) NaN-padded + its count column, in place."""
    rows = cols[name]
    if isinstance(rows, np.ndarray) and rows.ndim == 2 + len(ragged.item):  # padded already
        rows = rows.astype(dtype)
        if ragged.count not in cols:
            finite = np.isfinite(rows).all(axis=tuple(range(2, rows.ndim)))
            cols[ragged.count] = finite.sum(-1).astype(np.int32)
        cols[name] = rows
        return
    rows = [np.asarray(k, dtype=dtype).reshape(-1, *ragged.item) for k in rows]
    n = np.array([len(k) for k in rows], dtype=np.int32)
    m = max(1, int(n.max()))  # at least one row so every sample has a chunk shape
    out = np.full((len(rows), m, *ragged.item), np.nan, dtype=dtype)
    for j, k in enumerate(rows):
        out[j, : len(k)] = k
    if ragged.count in cols and not np.array_equal(np.asarray(cols[ragged.count]), n):
        raise ValueError(f"{kind}: {ragged.count} disagrees with the lengths of {name}")
    cols[name], cols[ragged.count] = out, n


def _check_columns(kind: str, cols: dict) -> int:
    """The sample count of checked columns; ValueError naming the first problem."""
    kspec = kind_spec(kind)
    spec = kspec.all_columns
    missing = [n for n in kspec.columns if n not in cols]
    if missing:
        raise ValueError(f"{kind} shard: missing datasets {missing}")
    unknown = [n for n in cols if n not in spec]
    if unknown:
        raise ValueError(f"{kind} shard: unknown datasets {unknown}")
    counts = {n: len(v) for n, v in cols.items()}
    if len(set(counts.values())) != 1:
        raise ValueError(f"{kind} shard: datasets disagree on the sample count: {counts}")
    n = next(iter(counts.values()))
    if n < 1:
        raise ValueError(f"{kind} shard: no samples")
    for name, v in cols.items():
        col = spec[name]
        if col.dtype == "str":
            continue
        if col.dtype == "uint8" and v.dtype != np.uint8:
            raise ValueError(f"{name}: images must be uint8, got {v.dtype}")
        if v.ndim - 1 not in col.ranks:
            raise ValueError(f"{name}: expected per-sample rank {col.ranks}, got shape {v.shape}")
    if kspec.views is not None:
        k = cols[kspec.views].shape[1]
        for name, col in spec.items():
            if col.per_view is None or name not in cols:
                continue
            tail = (k, *col.per_view)
            if cols[name].shape[1:] != tail:
                raise ValueError(f"{name}: expected (N, {', '.join(map(str, tail))}), got {cols[name].shape}")
    return n


def write_shard(path: str | os.PathLike, kind: str, samples: dict, config: Any) -> dict:
    """Write one shard atomically; return its index entry ``{"name", "count", "bytes", "sha256"}``.

    Args:
        path: final file name (``<set>/shard-00000.h5``); written as a temporary file in
            the same folder and renamed when complete.
        kind: a key of ``format.SHARD_KINDS`` (``hybrid``, ``images`` or ``shapes``).
        samples: columns by design.md dataset name, each with the sample count N first:
            uint8 images (N, H, W) / (N, H, W, 3) (hybrid: ``perspective/image`` (N, K, h, w));
            float matrices (stored float64: ``perspective/K``, ``perspective/H``
            (N, K, 3, 3), ``perspective/params`` (N, K, 9)); strings as lists of str;
            shapes ``keypoints`` as (N, M, 2) NaN-padded or a list of (n_i, 2).
        config: the generating config (dict or dataclass), stored as canonical JSON.
    """
    kspec = kind_spec(kind)
    h5py = h5()
    spec = kspec.all_columns
    cols = dict(samples)
    for name, ragged in kspec.ragged.items():
        if name in cols:
            _pad(kind, cols, name, spec[name].dtype, ragged)
    for name in list(cols):
        want = spec[name].dtype if name in spec else ""
        if want in ("float64", "float32", "int32"):
            cols[name] = np.ascontiguousarray(cols[name], dtype=want)
        elif want == "uint8":
            cols[name] = np.ascontiguousarray(cols[name])
        elif want == "str":
            cols[name] = [str(s) for s in cols[name]]
    n = _check_columns(kind, cols)
    path = Path(path)
    # The file is built in memory (HDF5's core driver: the same bytes as on disk) and written
    # with one plain write, so a full disk or a write error is an OSError naming the shard;
    # inside HDF5 a failed flush can crash the process and leave its temporary file behind.
    f = h5py.File(f"{path}.in-memory", "w", libver=LIBVER, track_order=False, driver="core", backing_store=False)
    try:
        f.attrs["format"] = FORMAT
        f.attrs["version"] = np.int64(VERSION)
        f.attrs["kind"] = kind
        f.attrs["count"] = np.int64(n)
        f.attrs["config"] = config_to_json(config)
        for name in sorted(cols):  # fixed order -> fixed layout
            _write_dataset(f, name, cols[name])
        f.flush()
        data = f.id.get_file_image()
    finally:
        f.close()
    write_bytes_atomic(path, data)
    return {"name": path.name, "count": int(n), "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def _write_dataset(f, name: str, value) -> None:
    if isinstance(value, list):
        data = np.array(value, dtype=object)
        f.create_dataset(
            name,
            data=data,
            dtype=_str_dtype(),
            chunks=(1,),
            compression="gzip",
            compression_opts=GZIP_LEVEL,
            track_times=False,
        )
        return
    f.create_dataset(
        name,
        data=value,
        chunks=(1,) + value.shape[1:],
        compression="gzip",
        compression_opts=GZIP_LEVEL,
        fletcher32=True,
        track_times=False,
    )
