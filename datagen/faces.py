"""The cube's faces and the layouts of cube-map files: the leaf of the cube-map code.

Imports nothing from ``datagen`` (``g2d``, ``locations``, ``atlas``, ``remap`` and
``cubemap`` all import it). It holds the facts every part shares, once:

- Cube frame = camera frame: x right, y down, z forward. Canonical faces ``FACES`` =
  F R B L U D, each a 90-degree pinhole view from inside the cube, upright, not mirrored
  (py360convert's convention). Face f has axes (forward, right, down) = ``FACE_AXES[f]``;
  texel (row i, column j) of an N x N face looks along
  ``forward + u right + v down`` with ``u = (2j + 1)/N - 1``, ``v = (2i + 1)/N - 1``:
  F (+z), R (+x, right = -z), B (-z), L (-x), U (-y, down = +z), D (+y, down = -z).
  ``cube_face_coords`` maps rays to (face, u, v).
- Layouts (``LAYOUTS``, never guessed): folder layouts with one file per face (faces,
  opengl, omniscv: ``DEFAULT_FACE_NAMES``, ``LAYOUT_FACE_ORDER``), single-image layouts
  (dice, horizon: ``split_dice``, ``split_horizon``; equirect) and g2d.
- ``Location`` (what to render from: files and how to read them) and ``Environment``
  (the faces or the panorama in memory).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hybridpoint.io import InputError

FACES = "FRBLUD"
#: (forward, right, down) unit axes of each canonical face in the cube frame.
FACE_AXES = np.array(
    [
        [[0, 0, 1], [1, 0, 0], [0, 1, 0]],  # F
        [[1, 0, 0], [0, 0, -1], [0, 1, 0]],  # R
        [[0, 0, -1], [-1, 0, 0], [0, 1, 0]],  # B
        [[-1, 0, 0], [0, 0, 1], [0, 1, 0]],  # L
        [[0, -1, 0], [1, 0, 0], [0, 0, 1]],  # U
        [[0, 1, 0], [1, 0, 0], [0, 0, -1]],  # D
    ],
    dtype=np.float64,
)
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


# ---------------------------------------------------------------------------
# Face coordinates
# ---------------------------------------------------------------------------


def _components_face_coords(x, y, z):
    # Element-wise on contiguous components (no BLAS, no gathers): FACE_AXES written out
    # per major axis, u = right.r / forward.r and v = down.r / forward.r, which become
    # z major (F, B): u = x / z, v = y / |z|; x major (R, L): u = -z / x, v = y / |x|;
    # y major (U, D): u = x / |y|, v = -z / y. Tests check them against FACE_AXES.
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    zmaj = (az >= ax) & (az >= ay)
    xmaj = ~zmaj & (ax >= ay)
    ymaj = ~(zmaj | xmaj)
    i8 = np.int8
    face = np.where(
        zmaj,
        np.where(z > 0, i8(0), i8(2)),
        np.where(xmaj, np.where(x > 0, i8(1), i8(3)), np.where(y < 0, i8(4), i8(5))),
    )
    m = np.where(zmaj, z, np.where(xmaj, x, y))  # the dominant component, signed
    s = np.abs(m)
    m = np.where(s > 0, m, 1)
    s = np.where(s > 0, s, 1)
    u = np.where(xmaj, -z, x) / np.where(ymaj, s, m)
    v = np.where(ymaj, -z, y) / np.where(ymaj, m, s)
    return face, np.clip(u, -1, 1, out=u), np.clip(v, -1, 1, out=v)


def cube_face_coords(rays: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dominant-axis face and face coordinates of rays (n, 3) (any non-zero length).

    Returns (face (n,) int64 index into FACES, u (n,), v (n,)) with u, v in [-1, 1]:
    the ray is parallel to ``forward + u right + v down`` of that face.
    """
    rays = np.asarray(rays)
    face, u, v = _components_face_coords(rays[:, 0], rays[:, 1], rays[:, 2])
    return face.astype(np.int64), u, v


# ---------------------------------------------------------------------------
# Layouts: files -> canonical faces
# ---------------------------------------------------------------------------

#: Default face file names (stems) per layout, in the layout's own order.
DEFAULT_FACE_NAMES = {
    "faces": ("F", "R", "B", "L", "U", "D"),
    "opengl": ("posx", "negx", "posy", "negy", "posz", "negz"),
    "omniscv": ("1", "2", "3", "4", "5", "6"),
}
#: Canonical face (F R B L U D) of each file of the layout's order. OpenGL: +X -X +Y -Y
#: +Z -Z with the spec's addressing (no flips: +X = R, -X = L, +Y = U, -Y = D, +Z = F,
#: -Z = B, given this frame with y down; files written by Filament's cmgen with its
#: default mirroring, like Open3D's, are NOT in this addressing: see data_cards/sample-cubemaps.md);
#: OmniSCV: 1..6 = F B L R U D, each face in the canonical orientation.
LAYOUT_FACE_ORDER = {"faces": "FRBLUD", "opengl": "RLUDFB", "omniscv": "FBLRUD"}
FOLDER_LAYOUTS = ("faces", "opengl", "omniscv")
IMAGE_LAYOUTS = ("dice", "horizon", "equirect")
LAYOUTS = FOLDER_LAYOUTS + IMAGE_LAYOUTS + ("g2d",)
#: Dice (horizontal cross, 4 x 3 faces): (column, row) of each canonical face.
DICE_CELLS = {"F": (1, 1), "R": (2, 1), "B": (3, 1), "L": (0, 1), "U": (1, 0), "D": (1, 2)}


@dataclass(frozen=True)
class Location:
    """One place to render from: its files and how to read them.

    ``files``: absolute paths; for cube layouts with one file per face, in canonical
    order F R B L U D. ``transforms`` (g2d only): per face the in-plane 2x2 signed
    permutation (a00, a01, a10, a11) from canonical face coordinates to capture
    coordinates. ``position`` (g2d only): game coordinates.
    """

    name: str
    layout: str
    files: tuple[str, ...]
    transforms: tuple[tuple[int, int, int, int], ...] = ()
    position: tuple[float, float, float] | None = None

    def inputs(self, root: Path) -> dict[str, str]:
        """The files, relative to ``root`` where possible, keyed by face (or layout)."""

        root = Path(root).resolve()
        root = root.parent if root.is_file() else root

        def rel(p):
            try:
                return Path(p).relative_to(root).as_posix()
            except ValueError:
                return str(p)

        keys = FACES if len(self.files) == 6 else (self.layout,)
        return {k: rel(p) for k, p in zip(keys, self.files)}


def split_dice(img: np.ndarray, path: str = "dice") -> list[np.ndarray]:
    """Horizontal cross (4 x 3 faces: U above F; L F R B; D below F) -> faces F..D."""
    h, w = img.shape[:2]
    if h % 3 or w != 4 * (h // 3):
        raise InputError(f"{path}: dice layout needs a 4:3 image of 4 x 3 square faces, got {w}x{h}")
    n = h // 3
    return [img[r * n : (r + 1) * n, c * n : (c + 1) * n] for c, r in (DICE_CELLS[f] for f in FACES)]


def split_horizon(img: np.ndarray, path: str = "horizon") -> list[np.ndarray]:
    """6:1 strip F R B L U D -> faces."""
    h, w = img.shape[:2]
    if w != 6 * h:
        raise InputError(f"{path}: horizon layout needs a 6:1 strip of square faces, got {w}x{h}")
    return [img[:, i * h : (i + 1) * h] for i in range(6)]


# ---------------------------------------------------------------------------
# Environments: what views are sampled from
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Environment:
    """What a location's views are sampled from.

    ``kind`` "cube": ``data`` (6, N, N) or (6, N, N, C) canonical faces F R B L U D;
    ``kind`` "equirect": ``data`` (H, W) or (H, W, C) panorama. uint8 or float32.
    """

    kind: str
    data: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        """(N, N) for a cube, (H, W) for a panorama."""
        return tuple(self.data.shape[1:3]) if self.kind == "cube" else tuple(self.data.shape[:2])


def cube_environment(faces) -> Environment:
    """Environment from canonical faces: a dict {F, R, B, L, U, D} or a sequence in that order."""
    if isinstance(faces, dict):
        faces = [faces[k] for k in FACES]
    return Environment("cube", np.ascontiguousarray(np.stack(list(faces), 0)))
