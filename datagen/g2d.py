"""G2D (GTA V) captures -> cube map locations.

G2D writes ``dataset/images/<idx>.jpg`` (full-screen captures) and
``dataset/6dpose_list.txt`` with one line per capture: ``<img> cx cy cz rx ry rz``
(game coordinates; rotation in degrees, GTA's order pitch, roll, yaw). A cube map is
six captures at one position with yaw psi, psi + 90, psi + 180, psi + 270 and pitch
+90 / -90, vertical FOV 90 degrees, so each face is the centre square crop of its
screenshot (the full height).

Frames and conventions used here (documented so they can be checked):

- Game frame: x east, y north, z up (right-handed). A GTA camera at zero rotation looks
  along +y with its image right along +x and image up along +z. Its rotation is
  ``R_game_from_gta = R_z(yaw) R_x(pitch) R_y(roll)`` (roll about the view axis first,
  then pitch, then yaw about the vertical), so yaw +90 turns the camera LEFT
  (+y towards -x) and pitch +90 makes it look up.
- Our camera frame (x right, y down, z forward) is ``M`` applied to the GTA camera
  frame: x -> x, y (down) -> -z, z (forward) -> +y.
- The cube frame of a location is the camera frame of the view with the yaw psi of the
  location's first horizontal capture (first in the pose list), pitch 0, roll 0:
  that capture is F. Then yaw psi + 90 is L (left), psi + 180 B, psi + 270 R,
  pitch +90 U and pitch -90 D. Each capture's ``R_cube_from_cam`` is snapped to the
  nearest of the 24 cube rotations (error if farther than the angle tolerance); its
  forward axis names the face and the rest gives the in-plane rotation that makes the
  crop an upright canonical face (e.g. the up view taken at yaw psi + 90 is turned).
- A location is a group of captures whose positions lie within ``position_tol`` of the
  group's first capture (game units). A location with a missing or duplicated face is
  refused with an InputError naming the location.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hybridpoint.io import InputError, read_image

from .faces import FACE_AXES, FACES, Location

POSE_FILE = "6dpose_list.txt"
IMAGES_DIR = "images"
#: Our camera frame in the GTA camera frame (columns: our x, y, z).
M_GTA_FROM_CAM = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])


@dataclass(frozen=True)
class G2DConfig:
    position_tol: float = 0.01  # captures within this distance (game units) of a location's first capture belong to it
    angle_tol_deg: float = 1.0  # largest deviation of a capture's rotation from a cube face direction


@dataclass(frozen=True)
class Capture:
    """One line of the pose list."""

    image: Path  # resolved image path
    line: int  # 1-based line number in the pose list
    position: tuple[float, float, float]
    pitch: float
    roll: float
    yaw: float


@dataclass(frozen=True)
class G2DLocation:
    name: str
    position: tuple[float, float, float]
    files: tuple[str, ...]  # canonical order F R B L U D
    transforms: tuple[tuple[int, int, int, int], ...]  # per face, see face_transform


def gta_rotation(pitch: float, roll: float, yaw: float) -> np.ndarray:
    """R_game_from_gta (3, 3) from GTA's (pitch, roll, yaw) in degrees."""
    p, r, y = (math.radians(v) for v in (pitch, roll, yaw))
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    ry = np.array([[math.cos(r), 0, math.sin(r)], [0, 1, 0], [-math.sin(r), 0, math.cos(r)]])
    return rz @ rx @ ry


def r_cube_from_capture(cap: Capture, psi: float) -> np.ndarray:
    """R_cube_from_cam of a capture, the cube frame being the camera at (yaw psi, pitch 0, roll 0)."""
    game_from_cube = gta_rotation(0.0, 0.0, psi) @ M_GTA_FROM_CAM
    game_from_cam = gta_rotation(cap.pitch, cap.roll, cap.yaw) @ M_GTA_FROM_CAM
    return game_from_cube.T @ game_from_cam


def snap_to_cube(R: np.ndarray) -> tuple[np.ndarray, float]:
    """Nearest cube rotation (signed permutation, det +1) to R, and the angle (degrees) between them."""
    P = np.zeros((3, 3))
    idx = np.argmax(np.abs(R), axis=0)
    P[idx, np.arange(3)] = np.sign(R[idx, np.arange(3)])
    if len(set(idx.tolist())) != 3 or np.linalg.det(P) < 0.5:
        return P, 180.0
    c = (np.trace(P.T @ R) - 1) / 2
    return P, math.degrees(math.acos(float(np.clip(c, -1, 1))))


def face_transform(P: np.ndarray) -> tuple[str, tuple[int, int, int, int]]:
    """Face name and in-plane map of a capture with R_cube_from_cam = P (a cube rotation).

    Canonical face texel coordinates (u, v) (right, down, centred) are seen in the
    capture at (a, b) = (a00 u + a01 v, a10 u + a11 v).
    """
    f = next(i for i in range(6) if np.allclose(FACE_AXES[i][0], P[:, 2]))
    right, down = FACE_AXES[f][1], FACE_AXES[f][2]
    a = (P[:, 0] @ right, P[:, 0] @ down, P[:, 1] @ right, P[:, 1] @ down)
    return FACES[f], tuple(int(round(x)) for x in a)


def _resolve_image(root: Path, name: str) -> Path:
    for p in (root / name, root / IMAGES_DIR / name):
        if p.is_file():
            return p
    if not Path(name).suffix:
        for ext in (".jpg", ".png", ".jpeg"):
            p = root / IMAGES_DIR / (name + ext)
            if p.is_file():
                return p
    return root / IMAGES_DIR / (name if Path(name).suffix else name + ".jpg")


def read_pose_list(root: str | Path) -> list[Capture]:
    """Parse ``root/6dpose_list.txt`` (``root`` is the dataset folder or the file itself)."""
    root = Path(root)
    pose_file = root if root.is_file() else root / POSE_FILE
    root = pose_file.parent
    if not pose_file.is_file():
        raise InputError(f"{pose_file}: G2D pose list not found")
    caps = []
    for n, line in enumerate(pose_file.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        try:
            if len(parts) != 7:
                raise ValueError
            vals = [float(x) for x in parts[1:]]
            if not all(math.isfinite(v) for v in vals):
                raise ValueError
        except ValueError:
            raise InputError(
                f"{pose_file}:{n}: expected '<img> cx cy cz rx ry rz', got {line.strip()[:80]!r}"
            ) from None
        img = _resolve_image(root, parts[0])
        if not img.is_file():
            raise InputError(f"{img}: capture listed in {pose_file.name}:{n} not found")
        caps.append(Capture(img.resolve(), n, tuple(vals[:3]), vals[3], vals[4], vals[5]))
    if not caps:
        raise InputError(f"{pose_file}: no captures listed")
    return caps


def group_by_position(caps: list[Capture], tol: float) -> list[list[Capture]]:
    """Captures within ``tol`` of a group's first capture join it (groups in order of first appearance)."""
    cell = max(tol, 1e-9)
    grid: dict[tuple[int, int, int], list[int]] = {}
    groups: list[list[Capture]] = []
    for cap in caps:
        p = np.array(cap.position)
        key = tuple(int(math.floor(x / cell)) for x in p)
        found = None
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dz in (-1, 0, 1):
                    for g in grid.get((key[0] + dx, key[1] + dy, key[2] + dz), ()):
                        if np.linalg.norm(np.array(groups[g][0].position) - p) <= tol and (found is None or g < found):
                            found = g
        if found is None:
            grid.setdefault(key, []).append(len(groups))
            groups.append([cap])
        else:
            groups[found].append(cap)
    return groups


def _location(group: list[Capture], pose_file: Path, cfg: G2DConfig) -> G2DLocation:
    name = f"loc_{group[0].image.stem}"
    pos = group[0].position
    where = f"{pose_file}: location {name} at ({pos[0]:g}, {pos[1]:g}, {pos[2]:g})"
    horizontal = [c for c in group if abs(c.pitch) <= cfg.angle_tol_deg]
    if not horizontal:
        raise InputError(f"{where}: no horizontal capture (pitch 0) to define the front face")
    psi = horizontal[0].yaw
    faces: dict[str, tuple[Capture, tuple]] = {}
    for cap in group:
        P, err = snap_to_cube(r_cube_from_capture(cap, psi))
        if err > cfg.angle_tol_deg:
            raise InputError(
                f"{where}: {cap.image.name} (line {cap.line}, pitch {cap.pitch:g}, roll {cap.roll:g}, yaw {cap.yaw:g}) "
                f"is {err:.2f} degrees off every cube face direction (tolerance {cfg.angle_tol_deg:g})"
            )
        face, tr = face_transform(P)
        if face in faces:
            raise InputError(f"{where}: face {face} appears twice ({faces[face][0].image.name}, {cap.image.name})")
        faces[face] = (cap, tr)
    missing = [f for f in FACES if f not in faces]
    if missing:
        have = ", ".join(f"{f}={faces[f][0].image.name}" for f in FACES if f in faces)
        raise InputError(f"{where}: face {', '.join(missing)} missing (have {have})")
    return G2DLocation(name, pos, tuple(str(faces[f][0].image) for f in FACES), tuple(faces[f][1] for f in FACES))


def g2d_locations(root: str | Path, cfg: G2DConfig = G2DConfig()) -> list[Location]:
    """The cube map locations of a G2D dataset folder, as ``datagen.faces.Location``s."""
    caps = read_pose_list(root)
    pose_file = Path(root) if Path(root).is_file() else Path(root) / POSE_FILE
    locs = [_location(g, pose_file, cfg) for g in group_by_position(caps, cfg.position_tol)]
    names = [l.name for l in locs]
    if len(set(names)) != len(names):
        raise InputError(f"{pose_file}: two locations start with the same image name")
    return [Location(l.name, "g2d", l.files, l.transforms, l.position) for l in locs]


def centre_square(img: np.ndarray, path: str = "capture") -> np.ndarray:
    """The centre H x H crop of a W x H (W >= H) screenshot; for odd W - H the two
    neighbouring crops are averaged (the exact half-pixel centre)."""
    h, w = img.shape[:2]
    if w < h:
        raise InputError(f"{path}: G2D capture is {w}x{h}; expected wider than tall (vertical FOV 90 degrees)")
    x0 = (w - h) // 2
    if (w - h) % 2 == 0:
        return img[:, x0 : x0 + h]
    pair = img[:, x0 : x0 + h].astype(np.uint16) + img[:, x0 + 1 : x0 + 1 + h]
    return ((pair + 1) // 2).astype(img.dtype)


def apply_face_transform(face: np.ndarray, tr: tuple[int, int, int, int]) -> np.ndarray:
    """Canonical face from a capture's square crop (see ``face_transform``)."""
    if tuple(tr) == (1, 0, 0, 1):
        return face
    n = face.shape[0]
    jj, ii = np.meshgrid(np.arange(n), np.arange(n))
    u, v = 2 * jj - (n - 1), 2 * ii - (n - 1)  # doubled centred coordinates: integer
    a = tr[0] * u + tr[1] * v
    b = tr[2] * u + tr[3] * v
    return np.ascontiguousarray(face[(b + n - 1) // 2, (a + n - 1) // 2])


def read_g2d_face(path: str, tr: tuple[int, int, int, int], grayscale: bool = False) -> np.ndarray:
    """The canonical face of one capture file (its centre square, turned by ``tr``)."""
    return apply_face_transform(centre_square(read_image(path, grayscale), path), tr)
