"""``hybrid-datagen cubemap2fisheye``: a folder of cube-map locations -> a fisheye folder.

The job, built on the conversion parts beside it (each imports only downward, with
``datagen.faces`` the leaf):

- ``faces``: the canonical faces F R B L U D, the file layouts, ``Location``, ``Environment``;
- ``rotations``: virtual camera orientations (yaw, pitch, roll) -> ``R_cube_from_cam``;
- ``atlas``: the padded atlas of six faces or a panorama (seams);
- ``remap``: remap tables (cached per camera, rotation and shape) and ``convert``;
- ``locations`` (and ``g2d``): the locations of an input on disk, read into environments.

This module holds ``CubemapConfig`` (with its ``validate``), the per-location
orientations and seeds, the output folder (images, camera.json, cubemap2fisheye.json,
manifest.jsonl; resumable, the same bytes for any number of workers) and the worker
pool. The names of the parts above are re-exported here, so ``datagen.cubemap`` stays
the one import for converting cube maps in code.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from hybridpoint import interrupt
from hybridpoint.config import to_dict
from hybridpoint.geometry.cameras import CameraModel, camera_from_dict
from hybridpoint.io import (
    PNG_MODES,
    InputError,
    is_temp,
    read_json,
    remove_temps,
    write_json_atomic,
    write_png_atomic,
    write_text_atomic,
)

from .atlas import ATLAS_COLS, PAD, atlas_origin, cube_atlas, environment_atlas, equirect_atlas
from .faces import (
    DEFAULT_FACE_NAMES,
    DICE_CELLS,
    FACE_AXES,
    FACES,
    FOLDER_LAYOUTS,
    IMAGE_EXTS,
    IMAGE_LAYOUTS,
    LAYOUT_FACE_ORDER,
    LAYOUTS,
    Environment,
    Location,
    cube_environment,
    cube_face_coords,
    split_dice,
    split_horizon,
)
from .g2d import G2DConfig
from .locations import discover_locations, load_environment
from .provenance import read_sources, write_sources
from .remap import RemapTable, camera_rays, convert, cube_table, equirect_table, remap_table, render
from .rotations import random_orientation, rotation_from_ypr

__all__ = [
    # the parts, re-exported
    "ATLAS_COLS",
    "DEFAULT_FACE_NAMES",
    "DICE_CELLS",
    "FACES",
    "FACE_AXES",
    "FOLDER_LAYOUTS",
    "IMAGE_EXTS",
    "IMAGE_LAYOUTS",
    "LAYOUTS",
    "LAYOUT_FACE_ORDER",
    "PAD",
    "Environment",
    "Location",
    "RemapTable",
    "atlas_origin",
    "camera_rays",
    "convert",
    "cube_atlas",
    "cube_environment",
    "cube_face_coords",
    "cube_table",
    "discover_locations",
    "environment_atlas",
    "equirect_atlas",
    "equirect_table",
    "load_environment",
    "random_orientation",
    "remap_table",
    "render",
    "rotation_from_ypr",
    "split_dice",
    "split_horizon",
    # the command
    "SETTINGS_FILE",
    "CubemapConfig",
    "cubemap2fisheye",
    "image_name",
    "location_key",
    "manifest_entry",
    "render_location",
    "view_orientations",
]


@dataclass
class CubemapConfig:
    """Options of ``hybrid-datagen cubemap2fisheye`` (the camera is given separately)."""

    layout: str = "faces"  # faces | dice | horizon | opengl | omniscv | equirect | g2d (never guessed)
    face_names: tuple[str, ...] = ()  # face file names in the layout's order; () = DEFAULT_FACE_NAMES
    grayscale: bool = False  # write 8-bit gray instead of RGB PNGs
    rotations: int = 0  # N > 0: N random orientations per location (then `orientations` is unused)
    # fixed (yaw, pitch, roll) degrees, one image each
    orientations: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.0),)
    # random: optical axis uniform over directions within this elevation of the horizon (90 = sphere)
    max_tilt_deg: float = 90.0
    max_roll_deg: float = 0.0  # random: roll uniform in [-max, max] degrees
    seed: int = 0  # random orientations: rng = default_rng([seed, location key, index])
    fixed_point: bool = False  # cv2.convertMaps fixed-point tables (1/32 texel); float maps were as fast in bench/
    png_compression: int = 3  # zlib level 0..9 of png_mode "level" (3: about 10 % larger than 9); "fast": 0 stores
    # "fast": zlib's run-length strategy with the fast PNG filters (about 2.5x faster to write than level 3, about
    # its size); "level": png_compression with libpng's adaptive filters (the bytes before issue 13). Same pixels.
    png_mode: str = "fast"
    g2d_position_tol: float = 0.01  # g2d: captures closer than this (game units) are one location
    g2d_angle_tol_deg: float = 1.0  # g2d: largest deviation of a capture's rotation from a cube face direction

    def validate(self) -> CubemapConfig:
        """InputError naming the option of the first value out of range; else self."""
        if self.layout not in LAYOUTS:
            raise InputError(f"--layout: unknown layout {self.layout!r} (known: {', '.join(LAYOUTS)})")
        if self.rotations < 0:
            raise InputError(f"--rotations: must be >= 0, got {self.rotations}")
        if self.rotations == 0 and not self.orientations:
            raise InputError("--orientation: at least one orientation is needed")
        if not 0 <= self.max_tilt_deg <= 90:
            raise InputError(f"--max-tilt: must be in [0, 90] degrees, got {self.max_tilt_deg:g}")
        if not 0 <= self.max_roll_deg <= 180:
            raise InputError(f"--max-roll: must be in [0, 180] degrees, got {self.max_roll_deg:g}")
        if not 0 <= self.png_compression <= 9:
            raise InputError(f"png_compression: must be in 0..9, got {self.png_compression}")
        if self.png_mode not in PNG_MODES:
            raise InputError(f"png_mode: must be one of {', '.join(PNG_MODES)}, got {self.png_mode!r}")
        return self

    def g2d(self) -> G2DConfig:
        """The G2D grouping options."""
        return G2DConfig(position_tol=self.g2d_position_tol, angle_tol_deg=self.g2d_angle_tol_deg)


def location_key(name: str) -> int:
    """A stable 64-bit integer of a location name (per-location seeds survive reordering)."""
    return int.from_bytes(hashlib.sha256(name.encode("utf-8")).digest()[:8], "little")


def view_orientations(loc: Location, cfg: CubemapConfig) -> list[tuple[float, float, float]]:
    """The (yaw, pitch, roll) of each image made from a location."""
    if cfg.rotations > 0:
        key = location_key(loc.name)
        return [
            random_orientation(np.random.default_rng([cfg.seed, key, k]), cfg.max_tilt_deg, cfg.max_roll_deg)
            for k in range(cfg.rotations)
        ]
    return [tuple(float(x) for x in o) for o in cfg.orientations]


def image_name(loc: Location, k: int) -> str:
    return f"{loc.name}_{k:03d}.png"


def manifest_entry(loc: Location, k: int, ypr, root: Path) -> dict:
    R = rotation_from_ypr(*ypr)
    entry = {
        "image": f"images/{image_name(loc, k)}",
        "source": loc.name,
        "index": k,
        "layout": loc.layout,
        "inputs": loc.inputs(root),
        "rotation": {"yaw_deg": ypr[0], "pitch_deg": ypr[1], "roll_deg": ypr[2], "R_cube_from_cam": R.tolist()},
    }
    if loc.position is not None:
        entry["position"] = list(loc.position)
    return entry


_WORKER: dict = {}  # per worker process: what _init_worker unpacked (worker processes only)


def _init_worker(camera_dict: dict, cfg: CubemapConfig, root: str, out_dir: str) -> None:
    interrupt.worker_signals()  # Ctrl-C is the parent's; SIGTERM ends the worker
    # one process per core already; OpenCV's own threads would only oversubscribe
    cv2.setNumThreads(1)
    _WORKER.update(camera=camera_from_dict(camera_dict), cfg=cfg, root=Path(root), out=Path(out_dir))


def _worker_location(loc: Location) -> list[dict]:
    return render_location(loc, **_WORKER)


def render_location(loc: Location, camera: CameraModel, cfg: CubemapConfig, root: Path, out: Path) -> list[dict]:
    """Render (if not done yet) every image of one location; returns its manifest entries.

    Each image is encoded and written in a background thread while the next one is
    computed (``cv2.imencode`` and the file write release the GIL; one write in flight at
    a time); every write has finished, or raised here, when this returns.
    """
    views = view_orientations(loc, cfg)
    atlas = env = None
    # leaving the block waits for the write in flight, also when an error leaves it
    with ThreadPoolExecutor(1, thread_name_prefix="png") as writer:
        pending = None
        for k, ypr in enumerate(views):
            path = out / "images" / image_name(loc, k)
            if path.exists():
                continue
            if env is None:
                env = load_environment(loc, cfg.grayscale)
                atlas = environment_atlas(env)
            R = rotation_from_ypr(*ypr)
            if cfg.rotations > 0:  # one table per image: caching would only hold memory
                table = (
                    cube_table(camera, R, env.shape[0], cfg.fixed_point)
                    if env.kind == "cube"
                    else equirect_table(camera, R, env.shape[1], env.shape[0], cfg.fixed_point)
                )
            else:
                table = remap_table(camera, R, env, cfg.fixed_point)
            image = render(atlas, table)
            if pending is not None:
                pending.result()  # the previous image's write: raises its error here
            pending = writer.submit(write_png_atomic, path, image, cfg.png_compression, cfg.png_mode)
        if pending is not None:
            pending.result()
    return [manifest_entry(loc, k, ypr, root) for k, ypr in enumerate(views)]


def _settings(cfg: CubemapConfig, root: Path) -> dict:
    return {"command": "cubemap2fisheye", "input": str(root.resolve()), "config": to_dict(cfg)}


SETTINGS_FILE = "cubemap2fisheye.json"


def _prepare_output(out: Path, camera: CameraModel, cfg: CubemapConfig, root: Path) -> None:
    """Make (or check, on a rerun) the output folder; remove temporaries of an interrupted run."""
    settings = json.loads(json.dumps(_settings(cfg, root)))  # tuples -> lists, as read back
    cam = camera.to_dict()
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    # a run killed before its settings file was written leaves at most an empty images/, this camera's
    # camera.json and temporaries: started afresh (images are only made once both files exist); a
    # camera.json of another camera is not ours to overwrite
    left = {p.name for p in out.iterdir() if not is_temp(p)} if out.is_dir() else set()
    fresh = (
        left <= {"images", "camera.json"}
        and all(is_temp(p) for p in (out / "images").glob("*"))
        and ("camera.json" not in left or read_json(out / "camera.json") == cam)
    )
    if not fresh:
        cam_file, set_file = out / "camera.json", out / SETTINGS_FILE
        if not cam_file.is_file() or not set_file.is_file():
            raise InputError(
                f"{out}: folder is not empty and is not a cubemap2fisheye output (no camera.json / {SETTINGS_FILE})"
            )
        if read_json(cam_file) != cam:
            raise InputError(f"{cam_file}: the folder was made with another camera; use an empty output folder")
        old = read_json(set_file)
        if old != settings:
            diff = sorted(
                k
                for k in set(old.get("config", {})) | set(settings["config"])
                if old.get("config", {}).get(k) != settings["config"].get(k)
            )
            if old.get("input") != settings["input"]:
                diff.append("input")
            raise InputError(
                f"{set_file}: the folder was made with other options ({', '.join(diff) or 'format'}); "
                "use an empty output folder"
            )
    (out / "images").mkdir(parents=True, exist_ok=True)
    for d in (out, out / "images"):  # what an interrupted run left
        remove_temps(d)
    if not (out / "camera.json").is_file():
        write_json_atomic(out / "camera.json", cam)
    if not (out / SETTINGS_FILE).is_file():
        write_json_atomic(out / SETTINGS_FILE, settings)


def cubemap2fisheye(
    root: str | Path, out_dir: str | Path, camera: CameraModel, cfg: CubemapConfig, workers: int = 1
) -> Path:
    """Convert every location under ``root`` into fisheye images of ``camera``.

    Writes ``out_dir/images/<location>_<k>.png`` (k-th orientation), ``camera.json``
    (design.md camera JSON; the valid mask is ``camera.valid_mask()``, outside it pixels
    are black), ``cubemap2fisheye.json`` (the options) and, last, ``manifest.jsonl``
    (one JSON object per image, see docs/architecture.md). Images are written
    atomically; a rerun skips those present, so an interrupted run resumes, and the
    bytes do not depend on ``workers``. Returns ``out_dir``.
    """
    cfg.validate()
    root, out = Path(root), Path(out_dir)
    locs = discover_locations(root, cfg.layout, cfg.face_names, cfg.g2d())
    _prepare_output(out, camera, cfg, root)
    total = sum(len(view_orientations(loc, cfg)) for loc in locs)
    entries: list[dict] = []
    # a SIGTERM / SIGINT is taken between locations, or while waiting on the pool (never inside
    # its locks, nor while an image is being written)
    try:
        with interrupt.deferred(), tqdm(total=total, desc="cubemap2fisheye", unit="img", disable=None) as bar:
            if workers <= 1:
                for loc in locs:
                    interrupt.check()
                    e = render_location(loc, camera, cfg, root, out)
                    entries += e
                    bar.update(len(e))
            else:
                # spawn: no fork of a process that may hold OpenCV / BLAS thread pools; the workers
                # start with SIGINT ignored; a stop kills them (interrupt.pool_map)
                ctx = mp.get_context("spawn")
                args = (camera.to_dict(), cfg, str(root), str(out))
                for _, e in interrupt.pool_map(ctx, workers, _worker_location, locs, _init_worker, args):
                    entries += e
                    bar.update(len(e))
    except interrupt.Interrupted as e:  # the workers are gone; the temporaries of their images in progress are not
        for d in (out, out / "images"):
            remove_temps(d)
        done = sum(1 for _ in (out / "images").glob("*.png"))
        raise e.annotate(where=f"with {done} of {total} images written") from None
    write_sources(out, read_sources(root if root.is_dir() else root.parent))
    write_text_atomic(out / "manifest.jsonl", "".join(json.dumps(e, sort_keys=True) + "\n" for e in entries))
    return out
