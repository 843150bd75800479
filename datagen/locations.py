"""Finding the locations of an input on disk and reading them into environments.

``discover_locations(root, layout, ...)`` lists the locations of a folder (or one file)
in a deterministic order; ``load_environment(location)`` reads its files into an
``Environment``, with an ``InputError`` naming the file for unreadable, non-square or
mismatched faces. G2D datasets are delegated to ``datagen.g2d``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hybridpoint.io import InputError, check_file, image_size, read_image

from .faces import (
    DEFAULT_FACE_NAMES,
    FACES,
    FOLDER_LAYOUTS,
    IMAGE_EXTS,
    LAYOUT_FACE_ORDER,
    LAYOUTS,
    Environment,
    Location,
    split_dice,
    split_horizon,
)
from .g2d import G2DConfig, g2d_locations, read_g2d_face


def _find_face_file(folder: Path, name: str) -> Path | None:
    candidates = [folder / name] if Path(name).suffix else [folder / (name + e) for e in IMAGE_EXTS]
    # a symlink that reaches no file (a loop, a dangling link) is named, not taken for a missing face
    found = [p for p in candidates if p.is_file() or p.is_symlink()]
    if len(found) > 1:
        raise InputError(f"{folder / name}.*: several files for one face ({', '.join(p.name for p in found)})")
    return check_file(found[0]) if found else None


def _folder_location(folder: Path, layout: str, names: tuple[str, ...]) -> Location:
    files = {}
    for name, face in zip(names, LAYOUT_FACE_ORDER[layout]):
        p = _find_face_file(folder, name)
        if p is None:
            shown = name if Path(name).suffix else name + ".png"
            raise InputError(f"{folder / shown}: missing face {face} (layout {layout}, face names {','.join(names)})")
        files[face] = str(p.resolve())
    return Location(folder.name, layout, tuple(files[f] for f in FACES))


def discover_locations(root: str | Path, layout: str, face_names: tuple[str, ...] = (), g2d_cfg=None) -> list[Location]:
    """The locations of an input, in a deterministic order.

    - faces / opengl / omniscv: ``root`` is one location folder holding the six face
      files, or a folder of such location folders (sorted by name);
    - dice / horizon / equirect: ``root`` is one image, or a folder of images (one
      location each, named by the file stem, sorted);
    - g2d: ``root`` is a G2D ``dataset`` folder (``6dpose_list.txt`` + ``images/``).
    """
    locs = _discover(Path(root), layout, face_names, g2d_cfg)
    for loc in locs:  # every header before any output is written
        check_location_files(loc)
    return locs


def _discover(root: Path, layout: str, face_names: tuple[str, ...], g2d_cfg) -> list[Location]:
    if layout not in LAYOUTS:
        raise InputError(f"--layout: unknown layout {layout!r} (known: {', '.join(LAYOUTS)})")
    if not root.exists():
        raise InputError(f"{root}: not found")
    if layout == "g2d":
        return g2d_locations(root, g2d_cfg or G2DConfig())
    if layout in FOLDER_LAYOUTS:
        names = tuple(face_names) or DEFAULT_FACE_NAMES[layout]
        if len(names) != 6 or len(set(names)) != 6:
            raise InputError(f"--face-names: expected 6 distinct names, got {','.join(names)}")
        if not root.is_dir():
            raise InputError(f"{root}: layout {layout} needs a folder")
        if any(_find_face_file(root, n) is not None for n in names):
            return [_folder_location(root, layout, names)]
        dirs = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
        locs = [_folder_location(d, layout, names) for d in dirs]
    else:
        if face_names:
            raise InputError(f"--face-names: only for layouts {', '.join(FOLDER_LAYOUTS)}")
        files = (
            [root]
            if root.is_file()
            else sorted(
                p
                for p in root.iterdir()
                if p.is_file() and p.suffix.lower() in IMAGE_EXTS and not p.name.startswith(".")
            )
        )
        stems = {}
        for p in files:
            if p.stem in stems:
                raise InputError(f"{p}: same location name as {stems[p.stem].name}")
            stems[p.stem] = p
        locs = [Location(p.stem, layout, (str(p.resolve()),)) for p in files]
    if not locs:
        raise InputError(f"{root}: no locations found for layout {layout}")
    return locs


def check_location_files(loc: Location) -> None:
    """Check a location's files from their headers (PNG, JPEG; other formats are decoded):
    InputError naming the file for an unreadable, truncated, 16-bit, alpha, palette, CMYK or
    oversized image, and for faces that are not square or not all of one size. A bad file is
    so refused before the command writes anything."""
    sizes = [image_size(f) for f in loc.files]
    if loc.layout in FOLDER_LAYOUTS:
        _check_square_faces(sizes, list(loc.files))


def _check_square_faces(sizes: list[tuple[int, int]], files: list[str]) -> None:
    """``sizes``: (width, height) per face file."""
    w0, h0 = sizes[0]
    for (w, h), f in zip(sizes, files):
        if h != w:
            raise InputError(f"{f}: face is {w}x{h}, faces must be square")
        if (h, w) != (h0, w0):
            raise InputError(
                f"{f}: face is {w}x{h} but {Path(files[0]).name} is {w0}x{h0}; all faces must have the same size"
            )


def load_environment(loc: Location, grayscale: bool = False) -> Environment:
    """Read a location's files into an Environment (uint8, RGB or gray); InputError
    naming the file for unreadable, non-square or mismatched faces."""
    if loc.layout == "g2d":
        faces = [read_g2d_face(f, t, grayscale) for f, t in zip(loc.files, loc.transforms)]
        _check_square_faces([(f.shape[1], f.shape[0]) for f in faces], list(loc.files))
        return Environment("cube", np.stack(faces))
    if loc.layout in FOLDER_LAYOUTS:
        faces = [read_image(f, grayscale) for f in loc.files]
        _check_square_faces([(f.shape[1], f.shape[0]) for f in faces], list(loc.files))
        return Environment("cube", np.stack(faces))
    img = read_image(loc.files[0], grayscale)
    if loc.layout == "equirect":
        h, w = img.shape[:2]
        if w != 2 * h:
            raise InputError(f"{loc.files[0]}: equirect layout needs a 2:1 panorama, got {w}x{h}")
        return Environment("equirect", img)
    faces = split_dice(img, loc.files[0]) if loc.layout == "dice" else split_horizon(img, loc.files[0])
    return Environment("cube", np.ascontiguousarray(np.stack(faces)))
