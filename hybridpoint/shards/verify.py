"""Checking a shard set: ``verify_set`` lists every problem of a set, one line per problem.

Contract: ``verify_set(set_dir, quick=False) -> list[str]``, empty when the set is sound;
each line starts with the file it is about. It reads only, never repairs. What is checked
comes from the kind's entry in ``format.SHARD_KINDS``: the schema (names, dtypes, ranks,
one sample per chunk, deflate) and, per dataset, the value rule its ``Column.check`` names,
implemented once here in ``VALUE_CHECKS``. Imports neither torch nor (until it opens a
shard) h5py.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..geometry.cameras import camera_from_json
from ..io import InputError, sha256_file
from .format import FORMAT, VERSION, Column, ShardKind, h5, kind_spec
from .reader import read_index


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
            layout = _layout(path, idx["kind"])
            first = first or (path, layout)
            if layout != first[1]:  # one set, one layout: trainers batch across shards
                problems.append(f"{path}: dataset shapes {layout} differ from {first[0].name}'s {first[1]}")
    return problems


def _layout(path: Path, kind: str) -> dict:
    """Per-sample shapes of the fixed-size datasets (and which optional ones exist) of a shard."""
    h5py = h5()
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda n, o: out.__setitem__(n, o.shape[1:]) if isinstance(o, h5py.Dataset) else None)
    for name in kind_spec(kind).ragged:  # NaN-padded to the longest list of its own shard
        out.pop(name, None)
    return out


def _check_shard(path: Path, kind: str, count: int, config: dict, quick: bool) -> list[str]:
    h5py = h5()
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
    h5py = h5()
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
    kspec = kind_spec(kind)
    spec = kspec.all_columns
    names = []
    f.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) else None)
    for n in sorted(set(kspec.columns) - set(names)):
        out.append(f"missing dataset {n}")
    for n in sorted(set(names) - set(spec)):
        out.append(f"unexpected dataset {n}")
    for n in sorted(set(names) & set(spec)):
        d = f[n]
        want, ranks = spec[n].dtype, spec[n].ranks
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
    return _check_values(f, kspec, quick)


def _check_values(f, kind: ShardKind, quick: bool) -> list[str]:
    """Value problems of a well-formed shard: ids first, then the images, then each dataset's rule."""
    rules = [(n, c) for n, c in kind.all_columns.items() if c.check is not None and n in f]
    out = []
    for name, col in rules:
        if col.check == "nonempty":
            out += VALUE_CHECKS[col.check](f, name, col, (0, 0))
    image = f[kind.image]
    h, w = image.shape[1:3]
    if image.ndim == 4 and image.shape[3] != 3:
        out.append(f"{image.name[1:]}: colour images must have 3 channels, got {image.shape}")
    if not quick:
        images = [f[n] for n, c in kind.all_columns.items() if c.dtype == "uint8" and n in f]
        for j in range(image.shape[0]):
            for d in images:
                d[j]  # decompress every chunk: catches a bad chunk even under a good digest
    for name, col in rules:
        if col.check != "nonempty":
            out += VALUE_CHECKS[col.check](f, name, col, (w, h))
    return out


# -- the value rules (``Column.check``): (file, dataset name, column, image (w, h)) -> problems


def _nonempty(f, name: str, col: Column, size: tuple[int, int]) -> list[str]:
    """Strings, none of them empty."""
    if any(not s for s in f[name].asstr()[()]):
        return [f"{name}: empty id"]
    return []


def _camera(f, name: str, col: Column, size: tuple[int, int]) -> list[str]:
    """Camera JSON that ``camera_from_json`` parses, at the size of the kind's image."""
    out = []
    w, h = size
    for j, text in enumerate(f[name].asstr()[()]):
        try:
            cam = camera_from_json(text)
        except (InputError, ValueError, TypeError) as e:
            out.append(f"{name}[{j}]: does not parse ({e})")
            continue
        if (cam.width, cam.height) != (w, h):
            out.append(f"{name}[{j}]: camera is {cam.width}x{cam.height}, image is {w}x{h}")
    return out


def _invertible(f, name: str, col: Column, size: tuple[int, int]) -> list[str]:
    """3x3 matrices, finite and invertible (condition number below 1e12); names the first bad sample."""
    m = f[name][()]
    if not np.isfinite(m).all():
        return [f"{name}: non-finite values"]
    cond = np.linalg.cond(m.reshape(-1, 3, 3))
    bad = np.flatnonzero(~(cond < 1e12))
    if bad.size:
        j = bad[0] // int(np.prod(m.shape[1:-2]))
        return [f"{name}[{j}]: singular matrix"]
    return []


def _finite_or_nan_rows(f, name: str, col: Column, size: tuple[int, int]) -> list[str]:
    """Rows (the last axis) all finite, or all NaN (a real rig's view has no parameters)."""
    p = f[name][()]
    mixed = np.isnan(p).any(-1) & ~np.isnan(p).all(-1)
    if (np.isinf(p).any()) or mixed.any():
        return [f"{name}: values must be finite, or all NaN for a real rig's view"]
    return []


def _points(f, name: str, col: Column, size: tuple[int, int]) -> list[str]:
    """Ragged (x, y) points: counts in range, finite and inside the image, NaN padding after the count."""
    count = col.ragged.count
    w, h = size
    out = []
    kp = f[name][()]
    n = f[count][()]
    if (n < 0).any() or (n > kp.shape[1]).any():
        return [f"{count}: outside [0, {kp.shape[1]}]"]
    used = np.arange(kp.shape[1])[None, :] < n[:, None]
    pts = kp[used]
    if not np.isfinite(pts).all():
        out.append(f"{name}: non-finite values among the first {count}")
    elif pts.size and ((pts[:, 0] < -0.5) | (pts[:, 0] > w - 0.5) | (pts[:, 1] < -0.5) | (pts[:, 1] > h - 0.5)).any():
        out.append(f"{name}: points outside the {w}x{h} image")
    if not np.isnan(kp[~used]).all():
        out.append(f"{name}: padding after {count} must be NaN")
    return out


VALUE_CHECKS: dict[str, Callable[..., list[str]]] = {
    "nonempty": _nonempty,
    "camera": _camera,
    "invertible": _invertible,
    "finite_or_nan_rows": _finite_or_nan_rows,
    "points": _points,
}
