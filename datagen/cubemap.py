"""Cube maps and equirectangular panoramas -> fisheye images with exactly known calibration.

The OmniSCV approach (Berenguel-Baeta et al. 2020), vectorised: for every output pixel
``r = camera.unproject(pixel)``, optionally rotated by the virtual camera's orientation
``R_cube_from_cam``; the face is the one whose axis dominates ``r``; the face coordinates
become a texel of a *padded atlas* of the six faces, and one ``cv2.remap`` (bilinear)
samples the whole image. Tables depend only on (camera, rotation, face size) and are
cached, so converting many locations costs one remap per image.

Conventions (design.md "Coordinates", "Cube maps"; binding):

- Cube frame = camera frame: x right, y down, z forward. Canonical faces F R B L U D,
  each a 90-degree pinhole view from inside the cube, upright, not mirrored
  (py360convert's convention). Face f has axes (forward, right, down) = ``FACE_AXES[f]``;
  texel (row i, column j) of an N x N face looks along
  ``forward + u right + v down`` with ``u = (2j + 1)/N - 1``, ``v = (2i + 1)/N - 1``:
  F (+z), R (+x, right = -z), B (-z), L (-x), U (-y, down = +z), D (+y, down = -z).
- Equirectangular panoramas (W x H, W = 2H): longitude ``atan2(x, z)`` and latitude
  ``asin(-y)`` (up positive); the centre column looks along +z (F), longitude grows to
  the right (towards R), row 0 is the zenith side. Pixel centres:
  ``col = (lon / 2pi + 0.5) W - 0.5``, ``row = (0.5 - lat / pi) H - 0.5`` (the
  py360convert ``uv2coor`` convention); the panorama wraps around horizontally.
- Virtual camera orientation (yaw, pitch, roll) in degrees:
  ``R_cube_from_cam = R_y(yaw) @ R_x(pitch) @ R_z(roll)`` where positive yaw turns the
  camera right (its axis from +z towards +x), positive pitch turns it up (towards -y)
  and positive roll turns it clockwise about its optical axis as seen from behind
  (the camera's x axis towards +y; the scene then appears turned counter-clockwise).

Seams: each face is padded in the atlas by ``PAD`` texels whose values are bilinear
samples of the neighbouring faces at the padded texels' own directions (at the tile
corners, where three faces meet, a linear extrapolation), so bilinear interpolation
across a seam blends the two faces' boundary texels the same way from both sides
(continuous up to interpolation error). The equirect atlas wraps columns and
pads the top/bottom row with the row itself turned by 180 degrees of longitude (the
texels just across the pole).
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hybridpoint.geometry.cameras import CameraModel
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
#: Texels of padding around each face in the atlas (bilinear needs 1).
PAD = 1
#: Atlas grid: faces F R B in the top row of tiles, L U D in the bottom row.
ATLAS_COLS = 3
#: Map coordinate used for pixels outside the camera's valid region: far enough
#: outside the atlas that both bilinear taps read the (black) border.
_OUTSIDE = -4.0
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


# ---------------------------------------------------------------------------
# Rotations
# ---------------------------------------------------------------------------


def rotation_from_ypr(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """R_cube_from_cam (3, 3) for a virtual camera turned by yaw, pitch, roll (degrees).

    ``R = R_y(yaw) R_x(pitch) R_z(roll)``: yaw > 0 turns right (+z towards +x), pitch > 0
    turns up (+z towards -y), roll > 0 turns the camera clockwise about its axis as
    seen from behind (x towards +y).
    """
    a, b, c = (math.radians(float(v)) for v in (yaw_deg, pitch_deg, roll_deg))
    ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    rz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
    return ry @ rx @ rz


def random_orientation(
    rng: np.random.Generator, max_tilt_deg: float, max_roll_deg: float
) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in degrees: the optical axis uniform over the directions of the
    sphere whose elevation is within +-max_tilt_deg (yaw uniform, sin(pitch) uniform),
    roll uniform in [-max_roll_deg, max_roll_deg]. max_tilt_deg = 90: uniform over the sphere.
    """
    yaw = rng.uniform(-180.0, 180.0)
    s = math.sin(math.radians(max_tilt_deg))
    pitch = math.degrees(math.asin(rng.uniform(-s, s)))
    roll = rng.uniform(-max_roll_deg, max_roll_deg) if max_roll_deg > 0 else 0.0
    return float(yaw), float(pitch), float(roll)


# ---------------------------------------------------------------------------
# Remap tables
# ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RemapTable:
    """Maps of one (camera, rotation, environment shape) for ``cv2.remap``.

    ``map1``/``map2``: float32 (H, W) x and y atlas coordinates, or OpenCV's fixed-point
    pair ((H, W, 2) int16, (H, W) uint16) from ``cv2.convertMaps``; ``valid`` (H, W) bool:
    the camera's valid pixels (the others are sampled as black).
    """

    map1: np.ndarray
    map2: np.ndarray
    valid: np.ndarray


@functools.lru_cache(maxsize=4)
def camera_rays(camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """(rays (3, H*W) float32: the x, y, z components of the unit rays of the camera's
    pixel centres, each contiguous; valid (H*W,) bool)."""
    rays, valid = camera.unproject(camera.pixel_grid())
    return np.ascontiguousarray(rays.reshape(-1, 3).T, dtype=np.float32), valid.reshape(-1)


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


def _rotate(rays: np.ndarray, R_cube_from_cam) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Components of R @ r for rays (3, n) float32 (nine contiguous multiply-adds)."""
    R = np.asarray(R_cube_from_cam, dtype=np.float64)
    x, y, z = rays
    return tuple(np.float32(R[i, 0]) * x + np.float32(R[i, 1]) * y + np.float32(R[i, 2]) * z for i in range(3))


def atlas_origin(face: np.ndarray, face_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Atlas (x, y) of texel (0, 0) of each face."""
    tile = face_size + 2 * PAD
    return (face % ATLAS_COLS) * tile + PAD, (face // ATLAS_COLS) * tile + PAD


def _finish(mx: np.ndarray, my: np.ndarray, valid: np.ndarray, shape, fixed_point: bool) -> RemapTable:
    import cv2

    mx = np.where(valid, mx, _OUTSIDE).astype(np.float32).reshape(shape)
    my = np.where(valid, my, _OUTSIDE).astype(np.float32).reshape(shape)
    if fixed_point:
        # The same 1/32-texel fixed point that cv2.remap computes internally from float
        # maps; converting once saves that work on every image.
        m1, m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
        return RemapTable(m1, m2, valid.reshape(shape))
    return RemapTable(mx, my, valid.reshape(shape))


def cube_table(camera: CameraModel, R_cube_from_cam, face_size: int, fixed_point: bool = False) -> RemapTable:
    """Remap table from the padded cube atlas (see ``cube_atlas``) to the camera image."""
    rays, valid = camera_rays(camera)
    face, u, v = _components_face_coords(*_rotate(rays, R_cube_from_cam))
    ox, oy = atlas_origin(np.arange(6), face_size)
    half = face_size / 2
    # x = (u + 1) N/2 - 0.5 + origin: the per-face constant looked up once per pixel
    mx = u * np.float32(half) + (ox + half - 0.5).astype(np.float32)[face]
    my = v * np.float32(half) + (oy + half - 0.5).astype(np.float32)[face]
    return _finish(mx, my, valid, (camera.height, camera.width), fixed_point)


def equirect_table(
    camera: CameraModel, R_cube_from_cam, width: int, height: int, fixed_point: bool = False
) -> RemapTable:
    """Remap table from the padded equirect atlas (see ``equirect_atlas``) to the camera image."""
    rays, valid = camera_rays(camera)
    x, y, z = _rotate(rays, R_cube_from_cam)
    lon = np.arctan2(x, z)
    lat_down = np.arcsin(np.clip(y, -1.0, 1.0))
    mx = (lon / np.float32(2 * math.pi) + 0.5) * width - 0.5 + 1
    my = (lat_down / np.float32(math.pi) + 0.5) * height - 0.5 + 1
    return _finish(mx, my, valid, (camera.height, camera.width), fixed_point)


@functools.lru_cache(maxsize=16)  # a 1024^2 table is ~9 MB
def _cached_table(camera: CameraModel, R_key: tuple, kind: str, shape: tuple, fixed_point: bool) -> RemapTable:
    R = np.array(R_key, dtype=np.float64).reshape(3, 3)
    if kind == "cube":
        return cube_table(camera, R, shape[0], fixed_point)
    return equirect_table(camera, R, shape[1], shape[0], fixed_point)


def remap_table(camera: CameraModel, R_cube_from_cam, env: Environment, fixed_point: bool = False) -> RemapTable:
    """The (cached) table for this camera, rotation and environment shape."""
    R_key = tuple(float(x) for x in np.asarray(R_cube_from_cam, dtype=np.float64).reshape(-1))
    return _cached_table(camera, R_key, env.kind, env.shape, bool(fixed_point))


# ---------------------------------------------------------------------------
# Atlases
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


@functools.lru_cache(maxsize=8)
def _padding_table(face_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Where the padding texels of the atlas come from.

    Returns (dst (m,) flat atlas indices, src (m, 4) flat indices into the (6, N, N)
    faces, w (m, 4) float32 bilinear weights, corners (24, 4) flat atlas indices
    (corner, a, b, c)). A padding texel beside an edge of face f lies on the extension
    of f's plane; its direction falls on the neighbouring face, where it is sampled
    bilinearly. At the tile corners three faces meet and no face holds the extended
    plane's direction, so the corner is extrapolated linearly from its two edge
    neighbours and the face's corner texel (a + b - c), which keeps bilinear sampling
    there as accurate as along the edges.
    """
    assert PAD == 1, "the corner rule below assumes one texel of padding"
    n, tile = face_size, face_size + 2 * PAD
    last, width = tile - 1, ATLAS_COLS * tile
    jj, ii = np.meshgrid(np.arange(tile), np.arange(tile))
    edge = (ii < PAD) | (ii >= PAD + n) | (jj < PAD) | (jj >= PAD + n)
    edge &= ~(((ii == 0) | (ii == last)) & ((jj == 0) | (jj == last)))
    ii, jj = ii[edge], jj[edge]
    dst, src, wts, corners = [], [], [], []
    for f in range(6):
        u = (2 * (jj - PAD) + 1) / n - 1
        v = (2 * (ii - PAD) + 1) / n - 1
        fwd, right, down = FACE_AXES[f]
        d = fwd + u[:, None] * right + v[:, None] * down
        g, gu, gv = cube_face_coords(d)
        x = np.clip((gu + 1) * n / 2 - 0.5, 0, n - 1)
        y = np.clip((gv + 1) * n / 2 - 0.5, 0, n - 1)
        x0 = np.minimum(np.floor(x).astype(np.int64), max(n - 2, 0))
        y0 = np.minimum(np.floor(y).astype(np.int64), max(n - 2, 0))
        x1, y1 = np.minimum(x0 + 1, n - 1), np.minimum(y0 + 1, n - 1)
        ax, ay = x - x0, y - y0
        base = g * n * n
        src.append(np.stack([base + y0 * n + x0, base + y0 * n + x1, base + y1 * n + x0, base + y1 * n + x1], 1))
        wts.append(np.stack([(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay], 1))
        ox, oy = atlas_origin(np.array(f), n)
        dst.append((oy - PAD + ii) * width + (ox - PAD + jj))

        def at(i, j, ox=ox, oy=oy):
            return (oy - PAD + i) * width + (ox - PAD + j)

        for ci, cj in ((0, 0), (0, last), (last, 0), (last, last)):
            ni, nj = (1 if ci == 0 else last - 1), (1 if cj == 0 else last - 1)  # just inside
            corners.append([at(ci, cj), at(ci, nj), at(ni, cj), at(ni, nj)])
    return np.concatenate(dst), np.concatenate(src), np.concatenate(wts).astype(np.float32), np.array(corners)


def cube_atlas(faces: np.ndarray) -> np.ndarray:
    """Padded atlas (2 T, 3 T[, C]) of faces (6, N, N[, C]), T = N + 2 PAD (same dtype)."""
    n = faces.shape[1]
    tile = n + 2 * PAD
    rows = -(-6 // ATLAS_COLS)
    atlas = np.empty((rows * tile, ATLAS_COLS * tile) + faces.shape[3:], dtype=faces.dtype)
    for f in range(6):
        ox, oy = atlas_origin(np.array(f), n)
        atlas[oy : oy + n, ox : ox + n] = faces[f]
    dst, src, w, corners = _padding_table(n)
    flat_faces = faces.reshape((6 * n * n, -1))
    vals = sum(w[:, k, None] * flat_faces[src[:, k]] for k in range(4))
    flat = atlas.reshape((atlas.shape[0] * atlas.shape[1], -1))
    integer = np.issubdtype(faces.dtype, np.integer)
    flat[dst] = np.clip(np.rint(vals), 0, np.iinfo(faces.dtype).max) if integer else vals
    c = flat[corners[:, 1]].astype(np.float32) + flat[corners[:, 2]] - flat[corners[:, 3]]
    flat[corners[:, 0]] = np.clip(c, 0, np.iinfo(faces.dtype).max) if integer else c
    return atlas


def equirect_atlas(pano: np.ndarray) -> np.ndarray:
    """Panorama (H, W[, C]) padded by one texel: columns wrap around, the rows beyond the
    poles are the first/last row turned by half a revolution."""
    w = pano.shape[1]
    top = np.roll(pano[:1], w // 2, axis=1)
    bottom = np.roll(pano[-1:], w // 2, axis=1)
    rows = np.concatenate([top, pano, bottom], axis=0)
    return np.concatenate([rows[:, -1:], rows, rows[:, :1]], axis=1)


def environment_atlas(env: Environment) -> np.ndarray:
    return cube_atlas(env.data) if env.kind == "cube" else equirect_atlas(env.data)


def render(atlas: np.ndarray, table: RemapTable) -> np.ndarray:
    """One bilinear ``cv2.remap`` of an atlas through a table; outside the valid region: 0."""
    import cv2

    return cv2.remap(atlas, table.map1, table.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def convert(env: Environment, camera: CameraModel, R_cube_from_cam=None, fixed_point: bool = False) -> np.ndarray:
    """The fisheye image (H, W[, C]) of ``camera`` turned by R_cube_from_cam (default
    identity) inside the environment; same dtype as the environment (uint8 or float32)."""
    R = np.eye(3) if R_cube_from_cam is None else R_cube_from_cam
    return render(environment_atlas(env), remap_table(camera, R, env, fixed_point))


def cube_environment(faces) -> Environment:
    """Environment from canonical faces: a dict {F, R, B, L, U, D} or a sequence in that order."""
    if isinstance(faces, dict):
        faces = [faces[k] for k in FACES]
    return Environment("cube", np.ascontiguousarray(np.stack(list(faces), 0)))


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


def _find_face_file(folder: Path, name: str) -> Path | None:
    if Path(name).suffix:
        p = folder / name
        return p if p.is_file() else None
    found = [folder / (name + e) for e in IMAGE_EXTS if (folder / (name + e)).is_file()]
    if len(found) > 1:
        raise InputError(f"{folder / name}.*: several files for one face ({', '.join(p.name for p in found)})")
    return found[0] if found else None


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
    root = Path(root)
    if layout not in LAYOUTS:
        raise InputError(f"--layout: unknown layout {layout!r} (known: {', '.join(LAYOUTS)})")
    if not root.exists():
        raise InputError(f"{root}: not found")
    if layout == "g2d":
        from .g2d import G2DConfig, g2d_locations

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


def _check_square_faces(faces: list[np.ndarray], files: list[str]) -> None:
    h0, w0 = faces[0].shape[:2]
    for img, f in zip(faces, files):
        h, w = img.shape[:2]
        if h != w:
            raise InputError(f"{f}: face is {w}x{h}, faces must be square")
        if (h, w) != (h0, w0):
            raise InputError(
                f"{f}: face is {w}x{h} but {Path(files[0]).name} is {w0}x{h0}; all faces must have the same size"
            )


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


def load_environment(loc: Location, grayscale: bool = False) -> Environment:
    """Read a location's files into an Environment (uint8, RGB or gray); InputError
    naming the file for unreadable, non-square or mismatched faces."""
    from hybridpoint.io import read_image

    if loc.layout == "g2d":
        from .g2d import read_g2d_face

        faces = [read_g2d_face(f, t, grayscale) for f, t in zip(loc.files, loc.transforms)]
        _check_square_faces(faces, list(loc.files))
        return Environment("cube", np.stack(faces))
    if loc.layout in FOLDER_LAYOUTS:
        faces = [read_image(f, grayscale) for f in loc.files]
        _check_square_faces(faces, list(loc.files))
        return Environment("cube", np.stack(faces))
    img = read_image(loc.files[0], grayscale)
    if loc.layout == "equirect":
        h, w = img.shape[:2]
        if w != 2 * h:
            raise InputError(f"{loc.files[0]}: equirect layout needs a 2:1 panorama, got {w}x{h}")
        return Environment("equirect", img)
    faces = split_dice(img, loc.files[0]) if loc.layout == "dice" else split_horizon(img, loc.files[0])
    return Environment("cube", np.ascontiguousarray(np.stack(faces)))


# ---------------------------------------------------------------------------
# The command: a folder of locations -> a fisheye folder
# ---------------------------------------------------------------------------


@dataclass
class CubemapConfig:
    """Options of ``hybrid-datagen cubemap2fisheye`` (the camera is given separately)."""

    layout: str = "faces"  # faces | dice | horizon | opengl | omniscv | equirect | g2d (never guessed)
    face_names: tuple[str, ...] = ()  # face file names in the layout's order; () = DEFAULT_FACE_NAMES
    grayscale: bool = False  # write 8-bit gray instead of RGB PNGs
    rotations: int = 0  # N > 0: N random orientations per location (then `orientations` is unused)
    orientations: tuple[tuple[float, float, float], ...] = (
        (0.0, 0.0, 0.0),
    )  # fixed (yaw, pitch, roll) degrees, one image each
    max_tilt_deg: float = (
        90.0  # random: optical axis uniform over directions within this elevation of the horizon (90 = sphere)
    )
    max_roll_deg: float = 0.0  # random: roll uniform in [-max, max] degrees
    seed: int = 0  # random orientations: rng = default_rng([seed, location key, index])
    fixed_point: bool = False  # cv2.convertMaps fixed-point tables (1/32 texel); float maps were as fast in bench/
    png_compression: int = 3  # cv2 PNG compression level 0..9 (3: fast, about 10 % larger than 9)
    g2d_position_tol: float = 0.01  # g2d: captures closer than this (game units) are one location
    g2d_angle_tol_deg: float = 1.0  # g2d: largest deviation of a capture's rotation from a cube face direction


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


def _validate(cfg: CubemapConfig) -> None:
    if cfg.layout not in LAYOUTS:
        raise InputError(f"--layout: unknown layout {cfg.layout!r} (known: {', '.join(LAYOUTS)})")
    if cfg.rotations < 0:
        raise InputError(f"--rotations: must be >= 0, got {cfg.rotations}")
    if cfg.rotations == 0 and not cfg.orientations:
        raise InputError("--orientation: at least one orientation is needed")
    if not 0 <= cfg.max_tilt_deg <= 90:
        raise InputError(f"--max-tilt: must be in [0, 90] degrees, got {cfg.max_tilt_deg:g}")
    if not 0 <= cfg.max_roll_deg <= 180:
        raise InputError(f"--max-roll: must be in [0, 180] degrees, got {cfg.max_roll_deg:g}")
    if not 0 <= cfg.png_compression <= 9:
        raise InputError(f"png_compression: must be in 0..9, got {cfg.png_compression}")


_WORKER: dict = {}  # per worker process: what _init_worker unpacked (worker processes only)


def _init_worker(camera_dict: dict, cfg: CubemapConfig, root: str, out_dir: str) -> None:
    import cv2

    from hybridpoint.geometry.cameras import camera_from_dict

    # one process per core already; OpenCV's own threads would only oversubscribe
    cv2.setNumThreads(1)
    _WORKER.update(camera=camera_from_dict(camera_dict), cfg=cfg, root=Path(root), out=Path(out_dir))


def _worker_location(loc: Location) -> list[dict]:
    return render_location(loc, **_WORKER)


def render_location(loc: Location, camera: CameraModel, cfg: CubemapConfig, root: Path, out: Path) -> list[dict]:
    """Render (if not done yet) every image of one location; returns its manifest entries."""
    from hybridpoint.io import write_png_atomic

    views = view_orientations(loc, cfg)
    atlas = env = None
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
        write_png_atomic(path, render(atlas, table), compression=cfg.png_compression)
    return [manifest_entry(loc, k, ypr, root) for k, ypr in enumerate(views)]


def _settings(cfg: CubemapConfig, root: Path) -> dict:
    from hybridpoint.config import to_dict

    return {"command": "cubemap2fisheye", "input": str(root.resolve()), "config": to_dict(cfg)}


SETTINGS_FILE = "cubemap2fisheye.json"


def _prepare_output(out: Path, camera: CameraModel, cfg: CubemapConfig, root: Path) -> None:
    """Make (or check, on a rerun) the output folder; remove temporaries of an interrupted run."""
    from hybridpoint.io import read_json, write_json_atomic

    settings = json.loads(json.dumps(_settings(cfg, root)))  # tuples -> lists, as read back
    cam = camera.to_dict()
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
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
    for d in (out, out / "images"):
        for tmp in d.glob(".*.tmp*"):  # hybridpoint.io.atomic_path temporaries
            tmp.unlink(missing_ok=True)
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
    import multiprocessing as mp

    from tqdm import tqdm

    from hybridpoint.io import write_text_atomic

    _validate(cfg)
    root, out = Path(root), Path(out_dir)
    locs = discover_locations(root, cfg.layout, cfg.face_names, _g2d_config(cfg))
    _prepare_output(out, camera, cfg, root)
    total = sum(len(view_orientations(loc, cfg)) for loc in locs)
    entries: list[dict] = []
    with tqdm(total=total, desc="cubemap2fisheye", unit="img", disable=None) as bar:
        if workers <= 1:
            for loc in locs:
                e = render_location(loc, camera, cfg, root, out)
                entries += e
                bar.update(len(e))
        else:
            # spawn: no fork of a process that may hold OpenCV / BLAS thread pools
            ctx = mp.get_context("spawn")
            args = (camera.to_dict(), cfg, str(root), str(out))
            with ctx.Pool(workers, initializer=_init_worker, initargs=args) as pool:
                for e in pool.imap(_worker_location, locs, chunksize=1):
                    entries += e
                    bar.update(len(e))
    from .provenance import read_sources, write_sources

    write_sources(out, read_sources(root if root.is_dir() else root.parent))
    write_text_atomic(out / "manifest.jsonl", "".join(json.dumps(e, sort_keys=True) + "\n" for e in entries))
    return out


def _g2d_config(cfg: CubemapConfig):
    from .g2d import G2DConfig

    return G2DConfig(position_tol=cfg.g2d_position_tol, angle_tol_deg=cfg.g2d_angle_tol_deg)
