"""Hybrid and image shard sets from fisheye folders, photo folders and real pairs (paper sec. 4).

Three generators, each a picklable per-sample function for ``hybridpoint.shards.generate_set``:

- ``HybridSampler``: one fisheye image of a fisheye folder (images + ``camera.json`` +
  ``manifest.jsonl``) resized to the stored size, with K perspective views drawn by
  ``sample_view`` (every view pixel inside the fisheye valid region) and rendered by
  one ``cv2.remap`` each.
- ``ImageSampler``: one perspective photo, centre-cropped to the stored aspect and
  resized (an ``images`` set for Homographic Adaptation).
- ``PairSampler``: one real calibrated fisheye/perspective pair (K = 1, H = R).

Every random draw comes from ``np.random.default_rng([seed, index])``, so a sample's
bytes do not depend on the number of workers, the order, or the job-array slice.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from hybridpoint.config import to_dict, validate
from hybridpoint.geometry.cameras import CameraModel, camera_from_dict, camera_from_json, load_camera
from hybridpoint.geometry.homography import HomographyConfig, sample_view, sample_view_table
from hybridpoint.geometry.mapping import difficulty_group, view_axis_angle_deg
from hybridpoint.io import InputError, check_file, image_size, read_image, sha256_file
from hybridpoint.shards import generate_set

from .cards import write_card
from .provenance import card_facts

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


@dataclass(frozen=True)
class PerspectivesConfig:
    """``sample-perspectives``: what is drawn and stored per fisheye image."""

    seed: int = 0  # per-sample draws come from default_rng([seed, index])
    k: int = 5  # perspective views per fisheye image (paper: K = 5)
    size: tuple[int, int] = (320, 320)  # stored (width, height) of the fisheye image (paper: 320x320)
    color: bool = False  # store RGB instead of grayscale (paper: grayscale)
    split: str = "all"  # "all", "train" or "test": which part of the location split to make
    test_fraction: float = 0.0  # fraction of source locations that form the test split
    max_images: int = 0  # > 0: keep this many images of the split (a seeded choice; paper test: 600)
    # "source": render views from the full-resolution input (sharper, same geometry);
    # "stored": from the resized fisheye image that the shard holds.
    render_from: str = "source"
    # views: ranges of H = H_R H_s H_k H_h H_T, K's FOV and the view size (paper: 320x320)
    homography: HomographyConfig = field(default_factory=HomographyConfig)

    def validate(self) -> PerspectivesConfig:
        """InputError naming the option of the first value out of range; else self."""
        if self.k < 1:
            raise InputError(f"--k: must be >= 1, got {self.k}")
        if self.split not in ("all", "train", "test"):
            raise InputError(f"--split: must be all, train or test, got {self.split!r}")
        if not 0.0 <= self.test_fraction <= 1.0:
            raise InputError(f"--test-fraction: must be in [0, 1], got {self.test_fraction}")
        if self.render_from not in ("source", "stored"):
            raise InputError(f"render_from: must be 'source' or 'stored', got {self.render_from!r}")
        if min(self.size) < 2:
            raise InputError(f"--size: must be at least 2x2, got {self.size}")
        if self.max_images < 0:
            raise InputError(f"--max-images: must be >= 0, got {self.max_images}")
        return self


# -- input folders --------------------------------------------------------------------


@dataclass(frozen=True)
class FisheyeEntry:
    image: str  # file name relative to the folder
    source: str  # location id: the split never puts one location in both parts
    id: str  # stored as source/id


def _manifest_entries(folder: Path) -> list[FisheyeEntry]:
    path = folder / "manifest.jsonl"
    entries = []
    if path.is_file():
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if not line.strip():
                continue
            try:
                d = json.loads(line)
            except json.JSONDecodeError as e:
                raise InputError(f"{path}:{n}: not valid JSON ({e.msg})") from None
            # be liberal in the names of the fields (cubemap2fisheye, kitti360 subsample)
            image = d.get("image") or d.get("file") or d.get("path") or d.get("fisheye")
            if not isinstance(image, str):
                raise InputError(f"{path}:{n}: no 'image' file name")
            source = d.get("source") or d.get("location") or d.get("sequence") or Path(image).stem
            sid = d.get("id") or Path(image).stem
            entries.append(FisheyeEntry(image, str(source), str(sid)))
    else:  # no manifest: every image is its own location
        for p in sorted(folder.iterdir()):
            if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."):
                entries.append(FisheyeEntry(p.name, p.stem, p.stem))
    return entries


def read_fisheye_folder(folder: str | Path, check_sizes: bool = True) -> tuple[CameraModel, list[FisheyeEntry]]:
    """The camera and the images of a fisheye folder; InputError on anything wrong.

    ``check_sizes``: every image's size must equal the camera's (PNG headers are read,
    not decoded, so this is cheap).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder")
    cam_path = folder / "camera.json"
    if not cam_path.is_file():
        raise InputError(f"{cam_path}: missing (a fisheye folder needs camera.json)")
    camera = load_camera(cam_path)
    entries = _manifest_entries(folder)
    if not entries:
        raise InputError(f"{folder}: no fisheye images (empty manifest.jsonl or no image files)")
    ids = [e.id for e in entries]
    if len(set(ids)) != len(ids):
        raise InputError(f"{folder / 'manifest.jsonl'}: duplicate image ids")
    if check_sizes:
        for e in entries:
            w, h = image_size(folder / e.image)
            if (w, h) != (camera.width, camera.height):
                raise InputError(
                    f"{folder / e.image}: image is {w}x{h}, camera.json says {camera.width}x{camera.height}"
                )
    return camera, entries


def _unit_hash(*parts) -> float:
    h = hashlib.sha256(":".join(str(p) for p in parts).encode("utf-8")).digest()
    return int.from_bytes(h[:8], "big") / 2.0**64


def split_entries(
    entries: list[FisheyeEntry], seed: int, test_fraction: float, split: str, max_images: int = 0
) -> list[FisheyeEntry]:
    """The entries of one split, in manifest order.

    A location is in the test split when the first 8 bytes of sha256("<seed>:<source>"),
    read as a fraction of 2^64, are below test_fraction,
    so the split depends only on the location id and the seed, never on the order or on
    the other locations. ``max_images`` > 0 keeps the images with the smallest
    sha256("<seed>:image:<id>"): a seeded, order-independent choice.
    """
    if split == "all":
        out = list(entries)
    else:
        test = {e.source for e in entries if _unit_hash(seed, e.source) < test_fraction}
        out = [e for e in entries if (e.source in test) == (split == "test")]
    if max_images and len(out) > max_images:
        keep = set(sorted(range(len(out)), key=lambda i: _unit_hash(seed, "image", out[i].id))[:max_images])
        out = [e for i, e in enumerate(out) if i in keep]
    return out


def to_gray_or_rgb(img: np.ndarray, color: bool) -> np.ndarray:
    if color:
        return img if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def resize_area(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize to (w, h) with INTER_AREA (anti-aliased downsampling); unchanged if already that size."""
    if (img.shape[1], img.shape[0]) == tuple(size):
        return img
    return cv2.resize(img, tuple(int(s) for s in size), interpolation=cv2.INTER_AREA)


# -- hybrid samples from a fisheye folder ---------------------------------------------------


@dataclass(frozen=True)
class HybridSampler:
    """``make_sample`` of a hybrid set: index -> the design.md sample dict (picklable, pure)."""

    folder: str
    entries: tuple[FisheyeEntry, ...]
    camera_json: str  # the input folder's camera (full resolution)
    config: PerspectivesConfig

    def __call__(self, index: int) -> dict:
        cfg = self.config
        entry = self.entries[index]
        path = Path(self.folder) / entry.image
        src_cam = camera_from_json(self.camera_json)
        src = to_gray_or_rgb(read_image(path, grayscale=not cfg.color), cfg.color)
        if (src.shape[1], src.shape[0]) != (src_cam.width, src_cam.height):
            raise InputError(
                f"{path}: image is {src.shape[1]}x{src.shape[0]}, camera.json says {src_cam.width}x{src_cam.height}"
            )
        w, h = cfg.size
        cam = src_cam.resized(w, h)
        stored = resize_area(src, (w, h))
        rng = np.random.default_rng([cfg.seed, index])
        Ks, Hs, params = [], [], []
        vw, vh = cfg.homography.size
        views = np.empty((cfg.k, vh, vw) + stored.shape[2:], np.uint8)
        # the same rays in the full-resolution image: resizing maps x -> (x + 0.5) s - 0.5
        sx, sy = src_cam.width / w, src_cam.height / h
        to_source = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5]])
        for i in range(cfg.k):
            K, H, p, x1 = sample_view_table(rng, cam, cfg.homography)
            if cfg.render_from == "source":
                # one cv2.transform pass (a float32 affine of the (x, y) channels)
                x1, image = cv2.transform(x1, to_source), src
            else:
                image = stored
            cv2.remap(image, x1, None, dst=views[i], interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            Ks.append(K), Hs.append(H), params.append(p)
        Ks, Hs = np.stack(Ks), np.stack(Hs)
        angle = float(view_axis_angle_deg(Ks, Hs).max())
        return {
            "fisheye/image": stored,
            "fisheye/camera": cam.to_json(),
            "perspective/image": views,
            "perspective/K": Ks,
            "perspective/H": Hs,
            "perspective/params": np.stack(params),
            "source/id": entry.id,
            # difficulty: the largest angle between a view's principal ray and the fisheye axis
            "source/group": difficulty_group(angle, cfg.homography.group_edges_deg),
        }


# -- image sets ---------------------------------------------------------------------------


def list_images(folder: str | Path) -> list[str]:
    """Image files under ``folder`` (recursive, symlinked folders followed), as sorted relative
    POSIX paths. InputError for a symlink loop (a link back to a folder above it) or an image
    name whose symlink reaches no file."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder")
    files: list[str] = []

    def walk(d: Path, rel: str, above: tuple[tuple[int, int], ...]) -> None:
        for entry in sorted(os.scandir(d), key=lambda e: e.name):
            p, name = Path(entry.path), f"{rel}{entry.name}"
            if entry.is_dir():  # follows symlinks
                st = p.stat()
                if (st.st_dev, st.st_ino) in above:
                    raise InputError(f"{p}: symlink loop (it leads back to {p.resolve()}, a folder above it)")
                walk(p, name + "/", (*above, (st.st_dev, st.st_ino)))
            elif Path(entry.name).suffix.lower() in IMAGE_SUFFIXES and not entry.name.startswith("."):
                if not entry.is_file():
                    check_file(p, "image")  # a symlink loop or a dangling link: named
                files.append(name)

    st = folder.stat()
    walk(folder, "", ((st.st_dev, st.st_ino),))
    if not files:
        raise InputError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return sorted(files)


def center_crop_to_aspect(img: np.ndarray, aspect: float) -> np.ndarray:
    """The largest centred crop of width/height ratio ``aspect``."""
    h, w = img.shape[:2]
    if w / h > aspect:
        cw = max(1, int(round(h * aspect)))
        x0 = (w - cw) // 2
        return img[:, x0 : x0 + cw]
    ch = max(1, int(round(w / aspect)))
    y0 = (h - ch) // 2
    return img[y0 : y0 + ch]


@dataclass(frozen=True)
class ImagesConfig:
    """``pack-images``: perspective photos for Homographic Adaptation."""

    size: tuple[int, int] = (320, 320)  # stored (width, height) (paper: 320x320)
    color: bool = False  # store RGB instead of grayscale
    crop: bool = True  # centre-crop to the stored aspect before resizing (else stretch)


@dataclass(frozen=True)
class ImageSampler:
    folder: str
    files: tuple[str, ...]
    config: ImagesConfig

    def __call__(self, index: int) -> dict:
        cfg = self.config
        img = to_gray_or_rgb(read_image(Path(self.folder) / self.files[index], grayscale=not cfg.color), cfg.color)
        if cfg.crop:
            img = center_crop_to_aspect(img, cfg.size[0] / cfg.size[1])
        return {"image": np.ascontiguousarray(resize_area(img, cfg.size)), "source/id": self.files[index]}


# -- real pairs ---------------------------------------------------------------------------


@dataclass(frozen=True)
class PairsConfig:
    """``pack-pairs``: real calibrated fisheye/perspective pairs (K = 1, H = R)."""

    fisheye_size: tuple[int, ...] = ()  # stored (width, height) of the fisheye images; () = native
    perspective_size: tuple[int, ...] = ()  # stored (width, height) of the perspective images; () = native
    color: bool = False

    def validate(self) -> PairsConfig:
        """InputError for a size that is neither native nor at least 2x2; else self."""
        for name in ("fisheye_size", "perspective_size"):
            v = tuple(getattr(self, name))
            if v and (len(v) != 2 or min(v) < 2):
                raise InputError(f"pack-pairs: {name} must be () (native) or (width, height) >= 2, got {v}")
        return self


@dataclass(frozen=True)
class Pair:
    id: str
    fisheye: str  # the path (the file's folder / its relative name)
    perspective: str
    camera_json: str  # the fisheye camera at the input image's resolution
    K: tuple[tuple[float, ...], ...]
    R: tuple[tuple[float, ...], ...]
    source: str
    difficulty: str | None


def _matrix(v, where: str, name: str) -> np.ndarray:
    try:
        m = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        m = None
    if m is None or m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise InputError(f"{where}: '{name}' must be a 3x3 matrix of numbers")
    return m


def _inside(base: Path, rel, where: str, key: str) -> Path:
    """``base / rel`` for a relative path that stays inside ``base``; InputError otherwise (a pairs
    file from elsewhere must not make the command read files outside its folder)."""
    if not isinstance(rel, str) or not rel:
        raise InputError(f"{where}: '{key}' must be a file name, got {rel!r}")
    if Path(rel).is_absolute() or os.path.normpath(rel).split(os.sep)[0] == "..":
        raise InputError(
            f"{where}: '{key}' {rel!r} lies outside the folder of the pairs file ({base}); "
            "paths must be relative to it, without '..'"
        )
    return base / rel


def read_pairs(path: str | Path) -> list[Pair]:
    """Parse and check a pairs.jsonl file (design.md "Real fisheye/perspective pairs")."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    base = path.parent
    pairs, seen = [], set()
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        where = f"{path}:{n}"
        try:
            d = json.loads(line)
        except json.JSONDecodeError as e:
            raise InputError(f"{where}: not valid JSON ({e.msg})") from None
        if not isinstance(d, dict):
            raise InputError(f"{where}: expected a JSON object")
        for key in ("fisheye", "perspective", "fisheye_camera", "K", "R_persp_from_fisheye"):
            if key not in d:
                raise InputError(f"{where}: missing '{key}'")
        for key in ("fisheye", "perspective"):
            _inside(base, d[key], where, key)
            if not (base / d[key]).is_file():
                raise InputError(f"{where}: {key} image {base / str(d[key])} not found")
        pid = str(d.get("id") or Path(d["fisheye"]).stem)
        if pid in seen:
            raise InputError(f"{where}: duplicate id {pid!r}")
        seen.add(pid)
        w, h = image_size(base / d["fisheye"])
        fc = d["fisheye_camera"]
        if not isinstance(fc, dict):
            fc = _inside(base, fc, where, "fisheye_camera")
        try:
            # the image size is passed for calib_results.txt files that do not record it
            cam = camera_from_dict(fc) if isinstance(fc, dict) else load_camera(fc, w, h)
        except InputError as e:
            raise InputError(f"{where}: fisheye_camera: {e}") from None
        K = _matrix(d["K"], where, "K")
        R = _matrix(d["R_persp_from_fisheye"], where, "R_persp_from_fisheye")
        if not (np.allclose(R @ R.T, np.eye(3), atol=1e-5) and np.linalg.det(R) > 0):
            raise InputError(f"{where}: 'R_persp_from_fisheye' is not a rotation (R R^T != I or det <= 0)")
        if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
            raise InputError(f"{where}: 'K' must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
        if (w, h) != (cam.width, cam.height):
            raise InputError(f"{where}: fisheye image is {w}x{h}, its camera says {cam.width}x{cam.height}")
        group = d.get("difficulty")
        pairs.append(
            Pair(
                pid,
                str(base / d["fisheye"]),
                str(base / d["perspective"]),
                cam.to_json(),
                tuple(map(tuple, K.tolist())),
                tuple(map(tuple, R.tolist())),
                str(d.get("source") or pid),
                None if group is None else str(group),
            )
        )
    if not pairs:
        raise InputError(f"{path}: no pairs")
    return pairs


def scale_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of the image resized by (sx, sy): x -> (x + 0.5) s - 0.5."""
    S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
    return S @ K


@dataclass(frozen=True)
class PairSampler:
    pairs: tuple[Pair, ...]
    config: PairsConfig
    with_groups: bool

    def __call__(self, index: int) -> dict:
        cfg, p = self.config, self.pairs[index]
        fe = to_gray_or_rgb(read_image(p.fisheye, grayscale=not cfg.color), cfg.color)
        pe = to_gray_or_rgb(read_image(p.perspective, grayscale=not cfg.color), cfg.color)
        cam = camera_from_json(p.camera_json)
        fw, fh = cfg.fisheye_size or (fe.shape[1], fe.shape[0])
        pw, ph = cfg.perspective_size or (pe.shape[1], pe.shape[0])
        K = scale_K(np.array(p.K), pw / pe.shape[1], ph / pe.shape[0])
        out = {
            "fisheye/image": resize_area(fe, (fw, fh)) if (fw, fh) != (fe.shape[1], fe.shape[0]) else fe,
            "fisheye/camera": (cam.resized(fw, fh) if (fw, fh) != (cam.width, cam.height) else cam).to_json(),
            "perspective/image": (resize_area(pe, (pw, ph)) if (pw, ph) != (pe.shape[1], pe.shape[0]) else pe)[None],
            "perspective/K": K[None],
            "perspective/H": np.array(p.R)[None],
            "perspective/params": np.full((1, 9), np.nan),
            "source/id": p.id,
        }
        if self.with_groups:
            out["source/group"] = p.difficulty if p.difficulty is not None else "unlabelled"
        return out


def check_output(out: str | Path) -> Path:
    """OUT must be creatable and writable, without creating it (nothing left behind on errors)."""
    out = Path(out)
    probe = out
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise InputError(f"{out}: {probe} is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise InputError(f"{out}: {probe} is not writable")
    return out


def _card_writer():
    """The DATACARD.md writer generate_set calls before index.json."""
    return write_card


def _input_facts(path: Path) -> dict:
    return {"name": path.name, "sha256": sha256_file(path)}


def make_hybrid_set(
    input_dir: str | Path,
    out_dir: str | Path,
    cfg: PerspectivesConfig,
    samples_per_shard: int = 256,
    workers: int = 1,
    shard_index: int = 0,
    num_shards: int = 1,
    facts: dict | None = None,
) -> dict:
    """sample-perspectives: the hybrid set (or one job-array slice of it) of a fisheye folder -> index."""
    cfg = validate(cfg)  # its own checks and its homography's
    input_dir = Path(input_dir)
    camera, entries = read_fisheye_folder(input_dir)
    entries = split_entries(entries, cfg.seed, cfg.test_fraction, cfg.split, cfg.max_images)
    if not entries:
        raise InputError(f"{input_dir}: the {cfg.split!r} split is empty (test fraction {cfg.test_fraction:g})")
    # a feasibility check before anything is written: one draw for the stored camera
    sample_view(np.random.default_rng([cfg.seed, 0]), camera.resized(*cfg.size), cfg.homography)
    out_dir = check_output(out_dir)
    manifest = input_dir / "manifest.jsonl"
    config = {
        "generator": "sample-perspectives",
        "perspectives": to_dict(cfg),
        "input": {
            "folder": input_dir.name,
            "camera": camera.to_dict(),
            "images": len(entries),
            "manifest_sha256": _input_facts(manifest)["sha256"] if manifest.is_file() else None,
        },
    }
    facts = {
        "name": f"{input_dir.name} hybrid set ({cfg.split})",
        "seeds": {"seed": cfg.seed},
        "splits": {
            "split": cfg.split,
            "by": "source location (sha256 of seed and location id)",
            "test_fraction": cfg.test_fraction,
            "locations": len({e.source for e in entries}),
        },
        "notes": "source/group: difficulty by the largest angle between a view's principal ray and the "
        f"fisheye axis (edges {list(cfg.homography.group_edges_deg)} degrees).",
        **card_facts(input_dir),
        **(facts or {}),
    }
    sampler = HybridSampler(str(input_dir), tuple(entries), camera.to_json(), cfg)
    return generate_set(
        out_dir,
        "hybrid",
        len(entries),
        sampler,
        config,
        samples_per_shard,
        workers,
        shard_index,
        num_shards,
        desc="fisheye images",
        card_writer=_card_writer(),
        card_facts=facts,
    )


def make_images_set(
    input_dir: str | Path,
    out_dir: str | Path,
    cfg: ImagesConfig,
    samples_per_shard: int = 256,
    workers: int = 1,
    shard_index: int = 0,
    num_shards: int = 1,
    facts: dict | None = None,
) -> dict:
    """pack-images: an images set of the photos under a folder -> index."""
    input_dir = Path(input_dir)
    files = list_images(input_dir)
    out_dir = check_output(out_dir)
    listing = hashlib.sha256("\n".join(files).encode("utf-8")).hexdigest()
    config = {
        "generator": "pack-images",
        "images": to_dict(cfg),
        "input": {"folder": input_dir.name, "files": len(files), "listing_sha256": listing},
    }
    return generate_set(
        out_dir,
        "images",
        len(files),
        ImageSampler(str(input_dir), tuple(files), cfg),
        config,
        samples_per_shard,
        workers,
        shard_index,
        num_shards,
        desc="images",
        card_writer=_card_writer(),
        card_facts={"name": f"{input_dir.name} images", **card_facts(input_dir), **(facts or {})},
    )


def make_pairs_set(
    pairs_file: str | Path,
    out_dir: str | Path,
    cfg: PairsConfig,
    samples_per_shard: int = 256,
    workers: int = 1,
    shard_index: int = 0,
    num_shards: int = 1,
    facts: dict | None = None,
) -> dict:
    """pack-pairs: a hybrid set with K = 1, H = R_persp_from_fisheye, params NaN -> index."""
    cfg = cfg.validate()
    pairs_file = Path(pairs_file)
    pairs = read_pairs(pairs_file)
    # a shard stores one image size per dataset: native sizes must agree across the pairs
    for kind, size, paths in (
        ("fisheye", cfg.fisheye_size, [p.fisheye for p in pairs]),
        ("perspective", cfg.perspective_size, [p.perspective for p in pairs]),
    ):
        if not size:
            sizes = {image_size(Path(x)) for x in paths}
            if len(sizes) > 1:
                raise InputError(
                    f"{pairs_file}: the {kind} images have different sizes {sorted(sizes)}; "
                    f"pass --{kind}-size WxH to store them at one size"
                )
    out_dir = check_output(out_dir)
    with_groups = any(p.difficulty is not None for p in pairs)
    config = {
        "generator": "pack-pairs",
        "pairs": to_dict(cfg),
        "input": {"file": pairs_file.name, "pairs": len(pairs), "sha256": _input_facts(pairs_file)["sha256"]},
    }
    return generate_set(
        out_dir,
        "hybrid",
        len(pairs),
        PairSampler(tuple(pairs), cfg, with_groups),
        config,
        samples_per_shard,
        workers,
        shard_index,
        num_shards,
        desc="pairs",
        card_writer=_card_writer(),
        card_facts={"name": f"{pairs_file.stem} real pairs", **(facts or {})},
    )
