"""Pseudo-label files of Homographic Adaptation (design.md, "Pseudo-labels").

A labels folder holds one HDF5 file per shard, with the shard's name::

    <set>/labels/<name>/shard-00000.h5

Datasets (float32, NaN-padded to a fixed M keypoints per image, rows sorted by
decreasing score):

- ``hybrid`` sets: ``fisheye/keypoints`` (N, M, 3) and ``perspective/keypoints``
  (N, K, M, 3), each row (x, y, score) in the pixel convention of design.md;
- ``images`` sets: ``keypoints`` (N, M, 3).

Root attributes: ``format = "hybridpoint-labels"``, ``version = 1``, ``kind``,
``count``, ``source_sha256`` (sha256 of the shard file they label, as its
``index.json`` entry records it), ``detector`` (sha256 of the checkpoint that made
them) and ``config`` (the adaptation config, JSON). A label file whose
``source_sha256`` does not match the shard it is read for is refused, so labels
can never silently pair with the wrong images.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from ..io import InputError, atomic_path

FORMAT = "hybridpoint-labels"
VERSION = 1

# Which datasets a label file of each shard kind holds, and their rank (N, [K,] M, 3).
LABEL_DATASETS = {
    "hybrid": ("fisheye/keypoints", "perspective/keypoints"),
    "images": ("keypoints",),
}


@dataclass(frozen=True)
class LabelInfo:
    """The root attributes of one label file."""

    kind: str
    count: int
    source_sha256: str
    detector: str
    config: dict


def label_path(labels_dir: str | Path, shard_name: str) -> Path:
    """The label file of shard ``shard_name`` (e.g. ``shard-00000.h5``) in ``labels_dir``."""
    return Path(labels_dir) / shard_name


def pad_keypoints(keypoints: np.ndarray, scores: np.ndarray, max_keypoints: int) -> np.ndarray:
    """(n, 2) keypoints and (n,) scores -> (M, 3) float32 (x, y, score), NaN-padded.

    Rows are sorted by decreasing score; beyond ``max_keypoints`` the weakest are dropped.
    """
    keypoints = np.asarray(keypoints, dtype=np.float32).reshape(-1, 2)
    scores = np.asarray(scores, dtype=np.float32).reshape(-1)
    if len(keypoints) != len(scores):
        raise ValueError(f"{len(keypoints)} keypoints but {len(scores)} scores")
    order = np.argsort(-scores, kind="stable")[:max_keypoints]
    out = np.full((max_keypoints, 3), np.nan, dtype=np.float32)
    out[: len(order), :2] = keypoints[order]
    out[: len(order), 2] = scores[order]
    return out


def write_labels(
    path: str | Path, kind: str, arrays: dict[str, np.ndarray], source_sha256: str, detector: str, config: dict
) -> Path:
    """Write one label file atomically (temporary name, renamed when complete).

    Args:
        kind: the shard kind, ``hybrid`` or ``images``.
        arrays: dataset name -> float32 array, the names of ``LABEL_DATASETS[kind]``:
            ``(N, M, 3)``, or ``(N, K, M, 3)`` for ``perspective/keypoints``.
        source_sha256: sha256 of the labelled shard file.
        detector: digest of the detector checkpoint.
        config: the adaptation config (stored as JSON).
    """

    if kind not in LABEL_DATASETS:
        raise InputError(f"{path}: cannot label a '{kind}' set (labels exist for {', '.join(LABEL_DATASETS)})")
    names = LABEL_DATASETS[kind]
    if sorted(arrays) != sorted(names):
        raise ValueError(f"{path}: expected datasets {names}, got {sorted(arrays)}")
    counts = {len(a) for a in arrays.values()}
    if len(counts) != 1:
        raise ValueError(f"{path}: datasets disagree on the sample count {sorted(counts)}")
    count = counts.pop()
    path = Path(path)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["format"] = FORMAT
        f.attrs["version"] = VERSION
        f.attrs["kind"] = kind
        f.attrs["count"] = count
        f.attrs["source_sha256"] = source_sha256
        f.attrs["detector"] = detector
        f.attrs["config"] = json.dumps(config, sort_keys=True)
        for name in names:
            a = np.asarray(arrays[name], dtype=np.float32)
            want = 4 if name == "perspective/keypoints" else 3
            if a.ndim != want or a.shape[-1] != 3:
                raise ValueError(f"{path}: {name} must have {want} dimensions ending in 3, got {a.shape}")
            chunks = (1,) + a.shape[1:] if count else None
            f.create_dataset(name, data=a, chunks=chunks, compression="gzip" if count else None)
    return path


def read_label_info(path: str | Path) -> LabelInfo:
    """The root attributes of a label file; InputError if it is not one."""

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: label file not found")
    try:
        with h5py.File(path, "r") as f:
            a = dict(f.attrs)
    except OSError as e:
        raise InputError(f"{path}: not a readable HDF5 file ({e})") from None
    if a.get("format") != FORMAT or int(a.get("version", -1)) != VERSION:
        raise InputError(f"{path}: not a {FORMAT} version {VERSION} file")
    return LabelInfo(
        kind=str(a["kind"]),
        count=int(a["count"]),
        source_sha256=str(a["source_sha256"]),
        detector=str(a["detector"]),
        config=json.loads(a["config"]),
    )


def check_labels(path: str | Path, source_sha256: str, kind: str | None = None, count: int | None = None) -> LabelInfo:
    """Refuse a label file that does not belong to the shard with digest ``source_sha256``."""
    info = read_label_info(path)
    if info.source_sha256 != source_sha256:
        raise InputError(
            f"{path}: labels were made for a shard with sha256 {info.source_sha256[:12]}..., "
            f"this shard has {source_sha256[:12]}... (relabel it)"
        )
    if kind is not None and info.kind != kind:
        raise InputError(f"{path}: labels a '{info.kind}' shard, expected '{kind}'")
    if count is not None and info.count != count:
        raise InputError(f"{path}: labels {info.count} samples, the shard has {count}")
    return info


class LabelReader:
    """Read the labels of one shard, sample by sample, after checking they belong to it.

    The HDF5 handle opens lazily, so a reader can be pickled into DataLoader workers
    before first use (each worker then opens its own handle).
    """

    def __init__(self, path: str | Path, source_sha256: str, kind: str, count: int | None = None):
        self.path = Path(path)
        self.info = check_labels(self.path, source_sha256, kind, count)
        self._file = None

    def __getstate__(self):
        return {**self.__dict__, "_file": None}

    def _open(self):
        if self._file is None:
            self._file = h5py.File(self.path, "r")
        return self._file

    def sample(self, i: int) -> dict[str, np.ndarray]:
        """Dataset name -> (M, 3) or (K, M, 3) float32 rows (x, y, score), NaN-padded."""
        f = self._open()
        if not 0 <= i < self.info.count:
            raise IndexError(f"{self.path}: sample {i} out of range 0..{self.info.count - 1}")
        return {name: f[name][i] for name in LABEL_DATASETS[self.info.kind]}

    def close(self):
        if self._file is not None:
            self._file.close()
            self._file = None
