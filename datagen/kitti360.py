"""KITTI-360 skip sampling: fisheye folders (train / test) and perspective frames from the raw tree.

Reads (KITTI-360 layout, paths relative to ROOT; never written to):

- ``data_2d_raw/<seq>/<cam>/data_rgb/%010d.png``: fisheye frames of ``image_02`` /
  ``image_03`` (1400x1400); ``data_2d_raw/<seq>/image_00/data_rect/%010d.png``:
  rectified perspective frames (1408x376).
- ``data_2d_raw/<seq>/<cam>/timestamps.txt``: line i (0-based) is the time of frame i,
  e.g. ``2013-05-28 08:46:02.903180595`` (kept as text: nanoseconds).
- ``data_poses/<seq>/poses.txt``: one line per posed frame, ``frame r11 r12 r13 t1 r21
  ... t3``: the 3x4 row-major rigid transform from the GPS/IMU frame to the world frame
  (KITTI-360 devkit). Not every frame has a pose (the start of a drive, some stretches).
  The translation (metres) is the vehicle position used for sampling and the test
  selection; the cameras are fixed on the car, so their positions differ by a constant
  lever arm, which changes neither travelled distances nor which frames are far apart.
- ``calibration/image_02.yaml``, ``image_03.yaml``: MEI model (``%YAML:1.0``), converted
  to ``camera.json`` by :func:`hybridpoint.geometry.cameras.load_camera`.

Selection, per sequence, over *locations* (frames; a location holds the images of every
chosen camera at that frame, so both fisheye images of one place share a split):

1. Sampling. ``stride``: frames whose number is a multiple of ``stride``. ``distance``
   (default; a car waiting at a light adds frames but no distance): walking the frames
   in order, keep the first frame that has a pose and an image, then every next such
   frame whose travelled distance since the last kept one (path length along the posed
   frames, straight across pose gaps) is at least ``min_distance``. Frames without a
   pose cannot be placed and are skipped (reported); in stride mode they are kept with
   ``pose: null``. A frame none of whose chosen cameras has an image is skipped.
2. Split into train / held out. ``fraction``: the locations of each sequence, in frame
   order, are cut into consecutive blocks of ``split_block``; blocks are numbered over
   all sequences (sorted) and block g is held out when floor((g+1) f) > floor(g f), f =
   ``held_out_fraction``: an even spread with exactly that fraction of blocks, and
   contiguous stretches of road, so a test image's neighbours are not in train.
   ``sequence``: the locations of ``held_out_sequences`` are held out.
3. Test reduction (paper: 4000 held out -> 600 distinct test images): per fisheye
   camera (``test_count`` shared evenly, the first cameras taking the remainder), a
   farthest-point selection over the held-out images of that camera in the feature
   space ``[position (m), heading_weight * forward unit vector, content_weight *
   thumbnail]``: start with the image farthest from the centroid, then repeatedly add
   the image farthest from those chosen (ties: the first in (sequence, frame) order).
   So no two test images are taken close together, or, with the heading term, close
   and facing the same way. ``content_weight`` > 0 adds a 16x16 zero-mean unit-norm
   grayscale thumbnail (reads the held-out images). Held-out images not chosen are not
   written (they would overlap the chosen ones). Held-out images without a pose cannot
   be placed and are left out (reported).

Output (OUT, which must not lie inside ROOT):

- ``<cam>/train/``, ``<cam>/test/``: fisheye folders (docs/architecture.md) for
  ``sample-perspectives``: ``images/<seq>_<frame:010d>.png``, ``camera.json``,
  ``manifest.jsonl`` (written last) with one line per image ``{"image", "id", "source", "split",
  "sequence", "frame", "timestamp", "pose", "camera"}``; ``source`` = ``<seq>/<frame:010d>`` is the
  location id.
- ``perspective/train/``, ``perspective/test/``: the ``image_00/data_rect`` frames of the
  same locations (``images/`` + ``manifest.jsonl``), ready for ``pack-images`` (Homographic Adaptation).
- ``config.json`` (first: a rerun with another config is refused), ``report.json`` (last:
  marks a complete run): counts per sequence and camera and everything skipped, with why.

Images are hard-linked (same file system) or copied, each under a temporary name then
renamed, so a rerun resumes and ends with the same files. Hard links share the source's
bytes: do not edit the output images in place.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from hybridpoint.config import to_dict
from hybridpoint.geometry.cameras import load_camera
from hybridpoint.interrupt import Interrupted, check, deferred
from hybridpoint.io import (
    InputError,
    atomic_path,
    png_size,
    read_json,
    remove_temps,
    write_json_atomic,
    write_text_atomic,
)

from .provenance import write_sources

# recorded in every output folder's sources.json, so the shards' data cards carry the licence
KITTI360_SOURCE = {
    "name": "KITTI-360 (Liao, Xie, Geiger 2021)",
    "licence": "CC BY-NC-SA 3.0",
    "url": "https://www.cvlibs.net/datasets/kitti-360/",
}

FISHEYE_CAMERAS = ("image_02", "image_03")
_IMAGE_RE = re.compile(r"^(\d{10})\.png$")


@dataclass(frozen=True)
class Kitti360Config:
    """What to take from KITTI-360 and how to split it (defaults: the paper's set)."""

    sequences: tuple[str, ...] = ()  # names or drive numbers ("0000"); empty = every sequence in data_2d_raw
    cameras: tuple[str, ...] = FISHEYE_CAMERAS  # fisheye cameras, one output folder each
    perspective: str = "image_00"  # perspective camera for the images-ready folder; "" = none
    sampling: str = "distance"  # "distance" (min_distance along the poses) or "stride"
    min_distance: float = 8.0  # metres between kept frames (~73 km of drives / 8 m ~ 9000 locations x 2 cameras)
    stride: int = 10  # keep frames whose number is a multiple of this (paper: ~16000 images over 2 cameras)
    split: str = "fraction"  # "fraction" (blocks of road) or "sequence" (held_out_sequences)
    held_out_fraction: float = 0.25  # paper: 4000 of 16000 held out
    split_block: int = 50  # consecutive locations per block in the fraction split
    held_out_sequences: tuple[str, ...] = ()  # for split = "sequence"
    test_count: int = 600  # test images kept from the held-out part, over all cameras (paper: 600)
    heading_weight: float = 10.0  # metres per unit of heading chord: same spot seen driving the other way ~ 20 m
    content_weight: float = 0.0  # weight of the thumbnail distance (0..2); > 0 reads the held-out images
    link: bool = True  # hard-link images when possible (else copy)

    def validate(self) -> Kitti360Config:
        if self.sampling not in ("distance", "stride"):
            raise InputError(f"--sampling: expected distance or stride, got {self.sampling!r}")
        if self.split not in ("fraction", "sequence"):
            raise InputError(f"--split: expected fraction or sequence, got {self.split!r}")
        if not self.cameras:
            raise InputError("--cameras: at least one fisheye camera is needed")
        if self.sampling == "distance" and not self.min_distance > 0:
            raise InputError(f"--min-distance: must be > 0, got {self.min_distance}")
        if self.stride < 1 or self.split_block < 1 or self.test_count < 0:
            raise InputError("--stride and split_block must be >= 1, --test-count >= 0")
        if not 0.0 <= self.held_out_fraction < 1.0:
            raise InputError(f"--held-out-fraction: must be in [0, 1), got {self.held_out_fraction}")
        if self.split == "sequence" and not self.held_out_sequences:
            raise InputError("--held-out-sequences: needed with --split sequence")
        if self.heading_weight < 0 or self.content_weight < 0:
            raise InputError("heading_weight and content_weight must be >= 0")
        return self


@dataclass(frozen=True)
class Location:
    """One selected frame of one sequence."""

    sequence: str
    frame: int
    pose: tuple[float, ...] | None  # 12 numbers, 3x4 row-major, GPS/IMU -> world
    images: dict  # camera -> source path (only the cameras whose image exists)
    timestamps: dict  # camera -> timestamp text (None where timestamps.txt lacks it)
    held_out: bool = False

    @property
    def source(self) -> str:
        return f"{self.sequence}/{self.frame:010d}"

    @property
    def name(self) -> str:
        return f"{self.sequence}_{self.frame:010d}"


class Report:
    """What was skipped and why, grouped by (sequence, camera, reason)."""

    def __init__(self):
        self.skipped: dict[tuple, list[int]] = {}
        self.notes: list[str] = []

    def skip(self, sequence: str, camera: str | None, reason: str, frames) -> None:
        frames = [int(f) for f in frames]
        if frames:
            self.skipped.setdefault((sequence, camera or "", reason), []).extend(frames)

    def entries(self) -> list[dict]:
        out = []
        for (seq, cam, reason), frames in sorted(self.skipped.items()):
            out.append(
                {
                    "sequence": seq,
                    "camera": cam or None,
                    "reason": reason,
                    "count": len(frames),
                    "frames": sorted(frames)[:50],
                }
            )
        return out

    def lines(self) -> list[str]:
        return _skip_lines(self.entries()) + self.notes


def _skip_lines(entries: list[dict]) -> list[str]:
    lines = []
    for e in entries:
        cam = f" {e['camera']}" if e["camera"] else ""
        ex = ", ".join(str(f) for f in e["frames"][:5]) + (", ..." if e["count"] > 5 else "")
        lines.append(f"{e['sequence']}{cam}: skipped {e['count']} frame(s) ({ex}): {e['reason']}")
    return lines


# -- reading the raw tree ----------------------------------------------------------------


def resolve_sequences(root: Path, names: tuple[str, ...]) -> list[str]:
    """Sequence folder names under data_2d_raw; "0000" means 2013_05_28_drive_0000_sync."""
    raw = root / "data_2d_raw"
    if not raw.is_dir():
        raise InputError(f"{raw}: missing (not a KITTI-360 root?)")
    found = sorted(p.name for p in raw.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not names:
        if not found:
            raise InputError(f"{raw}: no sequences")
        return found
    out = []
    for n in names:
        full = f"2013_05_28_drive_{n}_sync" if re.fullmatch(r"\d{4}", n) else n
        if full not in found:
            raise InputError(f"--sequences: {full} not found in {raw} (found: {', '.join(found) or 'none'})")
        out.append(full)
    return sorted(set(out))


def list_frames(folder: Path) -> dict[int, Path]:
    """Frame number -> image path of the ``%010d.png`` files in ``folder`` (empty if missing)."""
    if not folder.is_dir():
        return {}
    out = {}
    with os.scandir(folder) as it:
        for e in it:
            m = _IMAGE_RE.match(e.name)
            if m:
                out[int(m.group(1))] = Path(e.path)
    return out


def read_timestamps(path: Path) -> list[str] | None:
    """Lines of timestamps.txt (line i = frame i); None if the file is missing."""
    if not path.is_file():
        return None
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    for n, line in enumerate(lines, 1):
        if not re.fullmatch(r"\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2}(\.\d+)?", line.strip()):
            raise InputError(f"{path}:{n}: not a timestamp like '2013-05-28 08:46:02.903180595': {line[:40]!r}")
    return [line.strip() for line in lines]


def read_poses(path: Path) -> dict[int, np.ndarray]:
    """poses.txt -> {frame: (12,) float64}; InputError naming the line on a malformed one."""
    poses = {}
    for n, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 13:
            raise InputError(f"{path}:{n}: expected a frame number and 12 numbers (3x4 pose), got {len(parts)} fields")
        try:
            frame = int(parts[0])
            values = np.array([float(v) for v in parts[1:]])
        except ValueError:
            raise InputError(f"{path}:{n}: not numbers: {line[:60]!r}") from None
        if frame < 0 or not np.all(np.isfinite(values)):
            raise InputError(f"{path}:{n}: negative frame or non-finite pose")
        if frame in poses:
            raise InputError(f"{path}:{n}: frame {frame} appears twice")
        poses[frame] = values
    return poses


def load_calibrations(root: Path, cameras: tuple[str, ...]) -> dict:
    """camera -> CameraModel from ``calibration/<cam>.yaml``; InputError if missing or malformed."""
    out = {}
    for cam in cameras:
        path = root / "calibration" / f"{cam}.yaml"
        if not path.is_file():
            raise InputError(f"{path}: missing calibration of fisheye camera {cam}")
        out[cam] = load_camera(path)  # CameraError (an InputError) names the file and the problem
    return out


# -- selection (pure functions of the tables above) -------------------------------------


def travelled(frames: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Path length (m) at each posed frame: cumulative distance between consecutive poses."""
    if len(frames) == 0:
        return np.zeros(0)
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def select_by_distance(candidates: np.ndarray, posed: np.ndarray, arc: np.ndarray, min_distance: float) -> list[int]:
    """Greedy distance sampling: ``candidates`` (sorted frames, each posed) -> kept frames.

    ``posed`` (sorted frames with a pose) and ``arc`` (their path length) place each
    candidate; keep the first, then each next one at least ``min_distance`` further.
    """
    if len(candidates) == 0:
        return []
    s = arc[np.searchsorted(posed, candidates)]
    kept = [0]
    while True:
        # first candidate whose path length reaches the last kept one + min_distance
        j = int(np.searchsorted(s, s[kept[-1]] + min_distance, side="left"))
        j = max(j, kept[-1] + 1)
        if j >= len(candidates):
            break
        kept.append(j)
    return [int(candidates[j]) for j in kept]


def held_out_blocks(counts: list[int], block: int, fraction: float) -> list[np.ndarray]:
    """Per sequence (with ``counts[i]`` locations), a bool array: is location j held out.

    Blocks of ``block`` consecutive locations are numbered over all sequences; block g is
    held out when floor((g + 1) f) > floor(g f).
    """
    out, g = [], 0
    for n in counts:
        nb = (n + block - 1) // block
        gs = g + np.arange(nb)
        held = np.floor((gs + 1) * fraction + 1e-9) > np.floor(gs * fraction + 1e-9)
        out.append(np.repeat(held, block)[:n])
        g += nb
    return out


def farthest_points(features: np.ndarray, k: int) -> list[int]:
    """Indices of ``k`` rows of ``features`` (N, D) chosen by farthest-point selection.

    Start: the row farthest from the centroid; then repeatedly the row farthest from the
    rows chosen so far (ties: the lowest index). All rows when k >= N.
    """
    n = len(features)
    if k <= 0 or n == 0:
        return []
    if k >= n:
        return list(range(n))
    f = np.asarray(features, np.float64)
    first = int(np.argmax(np.linalg.norm(f - f.mean(axis=0), axis=1)))
    chosen = [first]
    dmin = np.linalg.norm(f - f[first], axis=1)
    for _ in range(k - 1):
        nxt = int(np.argmax(dmin))
        chosen.append(nxt)
        dmin = np.minimum(dmin, np.linalg.norm(f - f[nxt], axis=1))
    return chosen


def _thumbnail(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise InputError(f"{path}: cannot decode image")
    t = cv2.resize(img, (16, 16), interpolation=cv2.INTER_AREA).astype(np.float64).ravel()
    t -= t.mean()
    n = np.linalg.norm(t)
    return t / n if n > 0 else t


def test_features(locs: list[Location], camera: str, cfg: Kitti360Config) -> np.ndarray:
    """(N, D) farthest-point features of the held-out images of one camera (all posed)."""
    rows = []
    for loc in locs:
        p = np.asarray(loc.pose).reshape(3, 4)
        row = [p[:, 3], cfg.heading_weight * p[:, 0]]  # column 0: the vehicle's forward axis in the world
        if cfg.content_weight > 0:
            row.append(cfg.content_weight * _thumbnail(loc.images[camera]))
        rows.append(np.concatenate(row))
    return np.array(rows).reshape(len(locs), -1)


def _share(total: int, parts: int) -> list[int]:
    return [total // parts + (1 if i < total % parts else 0) for i in range(parts)]


# -- the whole selection -----------------------------------------------------------------


def select_locations(root: Path, cfg: Kitti360Config, report: Report) -> tuple[list[Location], dict]:
    """Sample every chosen sequence and split it; (locations, per-sequence counts)."""
    root = Path(root)
    seqs = resolve_sequences(root, cfg.sequences)
    held_seqs = set(resolve_sequences(root, cfg.held_out_sequences)) if cfg.split == "sequence" else set()
    per_seq, stats = [], {}
    for seq in seqs:
        locs, stats[seq] = sample_sequence(root, seq, cfg, report)
        per_seq.append(locs)
    if cfg.split == "fraction":
        held = held_out_blocks([len(l) for l in per_seq], cfg.split_block, cfg.held_out_fraction)
    else:
        held = [np.full(len(l), seq in held_seqs) for seq, l in zip(seqs, per_seq)]
    out = []
    for seq, locs, h in zip(seqs, per_seq, held):
        stats[seq]["held_out"] = int(np.sum(h))
        out += [dataclasses.replace(l, held_out=bool(x)) for l, x in zip(locs, h)]
    return out, stats


def sample_sequence(root: Path, seq: str, cfg: Kitti360Config, report: Report) -> tuple[list[Location], dict]:
    """The sampled locations of one sequence (not yet split) and its counts."""
    base = root / "data_2d_raw" / seq
    images = {cam: list_frames(base / cam / "data_rgb") for cam in cfg.cameras}
    stamps = {cam: read_timestamps(base / cam / "timestamps.txt") for cam in cfg.cameras}
    for cam in cfg.cameras:
        if stamps[cam] is None:
            report.notes.append(f"{seq}: {cam}/timestamps.txt missing: its timestamps are null")
    pose_path = root / "data_poses" / seq / "poses.txt"
    poses = read_poses(pose_path) if pose_path.is_file() else {}
    if not pose_path.is_file():
        why = "sequence skipped (distance sampling needs poses)" if cfg.sampling == "distance" else "poses are null"
        report.notes.append(f"{seq}: {pose_path.relative_to(root)} missing: {why}")
    n_frames = max([len(t or []) for t in stamps.values()] + [max(f, default=-1) + 1 for f in images.values()])
    any_image = np.zeros(n_frames, bool)
    for have in images.values():
        any_image[[f for f in have if f < n_frames]] = True
    if cfg.sampling == "stride":
        grid = range(0, n_frames, cfg.stride)
        frames = [f for f in grid if any_image[f]]
        report.skip(seq, None, "no image of any chosen camera", [f for f in grid if not any_image[f]])
    else:
        posed = np.array(sorted(poses), dtype=np.int64)
        arc = travelled(posed, np.array([poses[f][[3, 7, 11]] for f in posed]).reshape(-1, 3))
        cand = np.array([f for f in posed if f < n_frames and any_image[f]], dtype=np.int64)
        report.skip(
            seq,
            None,
            "no pose (distance sampling needs one)",
            [f for f in range(n_frames) if any_image[f] and f not in poses],
        )
        report.skip(
            seq,
            None,
            "has a pose but no image of any chosen camera",
            [f for f in posed if f < n_frames and not any_image[f]],
        )
        frames = select_by_distance(cand, posed, arc, cfg.min_distance)
    locs = []
    for f in frames:
        for cam in cfg.cameras:
            if f not in images[cam]:
                report.skip(seq, cam, "image missing at a selected frame (the other cameras' images are kept)", [f])
        pose = poses.get(f)
        locs.append(
            Location(
                seq,
                f,
                None if pose is None else tuple(float(v) for v in pose),
                {cam: images[cam][f] for cam in cfg.cameras if f in images[cam]},
                {cam: stamps[cam][f] if stamps[cam] and f < len(stamps[cam]) else None for cam in cfg.cameras},
            )
        )
    stats = {"frames": n_frames, "with_pose": sum(1 for f in poses if f < n_frames), "selected": len(locs)}
    return locs, stats


def choose_test(locs: list[Location], cfg: Kitti360Config, report: Report) -> dict[str, list[Location]]:
    """camera -> the held-out locations whose image of that camera goes to the test split."""
    out = {}
    for cam, k in zip(cfg.cameras, _share(cfg.test_count, len(cfg.cameras))):
        pool = [l for l in locs if l.held_out and cam in l.images]
        unposed = [l for l in pool if l.pose is None]
        for l in unposed:
            report.skip(
                l.sequence, cam, "held out but no pose: cannot enter the farthest-point test selection", [l.frame]
            )
        pool = [l for l in pool if l.pose is not None]
        if len(pool) < k:
            report.notes.append(f"{cam}: only {len(pool)} held-out images for {k} test images: all kept")
        idx = farthest_points(test_features(pool, cam, cfg), k) if pool else []
        out[cam] = sorted((pool[i] for i in idx), key=lambda l: (l.sequence, l.frame))
    return out


# -- writing ---------------------------------------------------------------------------


def place_file(src: Path, dst: Path, link: bool) -> bool:
    """Hard-link (or copy) ``src`` to ``dst`` atomically; skip if ``dst`` exists.

    True if ``dst`` is a link of ``src``."""
    if not dst.exists():
        with atomic_path(dst) as tmp:
            linked = False
            if link:
                tmp.unlink()
                try:
                    os.link(src, tmp)
                    linked = True
                except OSError:  # another file system, or links not allowed: copy instead
                    pass
            if not linked:
                shutil.copyfile(src, tmp)
    return os.path.samefile(src, dst)


def _manifest_line(loc: Location, camera: str, split: str) -> dict:
    return {
        "image": f"images/{loc.name}.png",
        "id": f"{loc.source}/{camera}",
        "source": loc.source,
        "split": split,
        "sequence": loc.sequence,
        "frame": loc.frame,
        "timestamp": loc.timestamps.get(camera),
        "pose": None if loc.pose is None else list(loc.pose),
        "camera": camera,
    }


def _write_folder(
    folder: Path, items: list[tuple[Location, str]], camera_json: dict | None, split: str, link: bool, bar
) -> int:
    """Images + manifest.jsonl (+ camera.json) of one output folder; number of hard links."""
    (folder / "images").mkdir(parents=True, exist_ok=True)
    for d in (folder, folder / "images"):  # what an interrupted run left
        remove_temps(d)
    linked = 0
    lines = []
    for loc, cam in items:
        check()  # a SIGTERM / SIGINT is taken between images (hybridpoint.interrupt)
        linked += place_file(loc.images[cam], folder / "images" / f"{loc.name}.png", link)
        bar.update(1)
        lines.append(json.dumps(_manifest_line(loc, cam, split), sort_keys=True))
    if camera_json is not None:
        write_json_atomic(folder / "camera.json", camera_json)
    write_sources(folder, [KITTI360_SOURCE])
    write_text_atomic(folder / "manifest.jsonl", "".join(l + "\n" for l in lines))
    return linked


def _check_sizes(
    items: list[tuple[Location, str]], size: tuple[int, int], report: Report
) -> list[tuple[Location, str]]:
    keep = []
    for loc, cam in items:
        got = png_size(loc.images[cam])
        if got is None or tuple(got) != tuple(size):
            why = "not a PNG" if got is None else f"image is {got[0]}x{got[1]}, calibration says {size[0]}x{size[1]}"
            report.skip(loc.sequence, cam, why, [loc.frame])
        else:
            keep.append((loc, cam))
    return keep


def plan_folders(root: Path, cfg: Kitti360Config, cameras: dict, report: Report) -> tuple[list[Location], dict, dict]:
    """(locations, per-sequence counts, output folder name -> [(location, camera)]).

    InputError when no fisheye image remains (the report lines go to stderr first).
    """
    locs, stats = select_locations(root, cfg, report)
    test = choose_test(locs, cfg, report)
    folders: dict[str, list[tuple[Location, str]]] = {}
    for cam in cfg.cameras:
        size = (cameras[cam].width, cameras[cam].height)
        folders[f"{cam}/train"] = _check_sizes(
            [(l, cam) for l in locs if not l.held_out and cam in l.images], size, report
        )
        folders[f"{cam}/test"] = _check_sizes([(l, cam) for l in test[cam]], size, report)
    if not any(folders.values()):
        for line in report.lines():
            print(f"kitti360: {line}", file=sys.stderr)
        raise InputError(
            f"{root}: nothing usable remains ({len(locs)} locations selected, no fisheye image left; "
            "see the lines above)"
        )
    if cfg.perspective:
        folders.update(_perspective_folders(root, locs, test, cfg.perspective, report))
    return locs, stats, folders


def subsample_kitti360(root: str | Path, out: str | Path, cfg: Kitti360Config, progress: bool = True) -> dict:
    """The whole command: select, split, reduce the test part, write OUT; returns the report dict.

    InputError (exit 2) for a missing/malformed calibration, pose or timestamp file, an
    OUT inside ROOT or holding another configuration, and when nothing usable remains.
    """
    cfg = cfg.validate()
    root, out = Path(root).resolve(), Path(out).resolve()
    if out == root or root in out.parents:
        raise InputError(f"{out}: the output must not lie inside the KITTI-360 tree {root} (it is never modified)")
    config = {"generator": "kitti360", "root": str(root), "kitti360": to_dict(cfg)}
    if (out / "config.json").is_file() and read_json(out / "config.json") != config:
        raise InputError(f"{out / 'config.json'}: OUT holds a selection made with another config; use a new folder")
    if (out / "report.json").is_file():
        return read_json(out / "report.json")

    cameras = load_calibrations(root, cfg.cameras)
    report = Report()
    locs, stats, folders = plan_folders(root, cfg, cameras, report)
    out.mkdir(parents=True, exist_ok=True)
    remove_temps(out)  # of a killed run: config.json's, report.json's (each image folder clears its own)
    write_json_atomic(out / "config.json", config)
    linked = 0
    bar = tqdm(
        total=sum(len(v) for v in folders.values()),
        desc="kitti360 images",
        unit="img",
        disable=None if progress else True,
    )
    try:
        with deferred():
            for name, items in folders.items():
                cam, split = name.split("/")
                cam_json = cameras[cam].to_dict() if cam in cameras else None  # no camera.json for perspective/
                linked += _write_folder(out / cam / split, items, cam_json, split, cfg.link, bar)
    except Interrupted as e:
        placed = sum(1 for name in folders for _ in (out / name / "images").glob("*.png"))
        raise e.annotate(where=f"with {placed} of {sum(len(v) for v in folders.values())} images placed") from None
    finally:
        bar.close()
    result = {
        "config": config,
        "sequences": stats,
        "folders": {name: len(items) for name, items in folders.items()},
        "locations": {"selected": len(locs), "held_out": sum(l.held_out for l in locs)},
        "hard_linked": linked,
        "skipped": report.entries(),
        "notes": report.notes,
    }
    write_json_atomic(out / "report.json", result)
    return result


def _perspective_folders(root: Path, locs: list[Location], test: dict, cam: str, report: Report) -> dict:
    """perspective/train and perspective/test: the ``cam`` frames of the train and test locations."""
    test_sources = {l.source for v in test.values() for l in v}
    out = {"perspective/train": [], "perspective/test": []}
    for seq in sorted({l.sequence for l in locs}):
        base = root / "data_2d_raw" / seq / cam
        frames = list_frames(base / "data_rect")
        stamps = read_timestamps(base / "timestamps.txt") or []
        for l in locs:
            if l.sequence != seq or (l.held_out and l.source not in test_sources):
                continue
            if l.frame not in frames:
                report.skip(seq, cam, "perspective image missing", [l.frame])
                continue
            stamp = stamps[l.frame] if l.frame < len(stamps) else None
            item = dataclasses.replace(l, images={cam: frames[l.frame]}, timestamps={cam: stamp})
            out["perspective/test" if l.held_out else "perspective/train"].append((item, cam))
    return out


def report_lines(result: dict) -> list[str]:
    """The human summary of a report dict (the CLI prints it on stderr)."""
    lines = []
    for seq, st in result["sequences"].items():
        lines.append(
            f"{seq}: {st['frames']} frames, {st['with_pose']} with pose, {st['selected']} locations selected, "
            f"{st['held_out']} held out"
        )
    lines += _skip_lines(result["skipped"]) + result["notes"]
    lines.append("written: " + ", ".join(f"{k} {v}" for k, v in result["folders"].items()))
    return lines
