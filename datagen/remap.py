"""Remap tables and the conversion: environment + camera + rotation -> fisheye image.

The OmniSCV approach (Berenguel-Baeta et al. 2020), vectorised: for every output pixel
``r = camera.unproject(pixel)``, rotated by the virtual camera's orientation
``R_cube_from_cam`` (``datagen.rotations``); the face is the one whose axis dominates
``r`` (``datagen.faces``); the face coordinates become a texel of the padded atlas
(``datagen.atlas``), and one ``cv2.remap`` (bilinear) samples the whole image. Tables
depend only on (camera, rotation, environment shape) and are cached, so converting
many locations costs one remap per image.

Equirectangular panoramas (W x H, W = 2H): longitude ``atan2(x, z)`` and latitude
``asin(-y)`` (up positive); the centre column looks along +z (F), longitude grows to
the right (towards R), row 0 is the zenith side. Pixel centres:
``col = (lon / 2pi + 0.5) W - 0.5``, ``row = (0.5 - lat / pi) H - 0.5`` (the
py360convert ``uv2coor`` convention); the panorama wraps around horizontally.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from hybridpoint.geometry.cameras import CameraModel

from .atlas import atlas_origin, environment_atlas
from .faces import Environment, _components_face_coords

#: Map coordinate used for pixels outside the camera's valid region: far enough
#: outside the atlas that both bilinear taps read the (black) border.
_OUTSIDE = -4.0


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


def _rotate(rays: np.ndarray, R_cube_from_cam) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Components of R @ r for rays (3, n) float32 (nine contiguous multiply-adds)."""
    R = np.asarray(R_cube_from_cam, dtype=np.float64)
    x, y, z = rays
    return tuple(np.float32(R[i, 0]) * x + np.float32(R[i, 1]) * y + np.float32(R[i, 2]) * z for i in range(3))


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


def render(atlas: np.ndarray, table: RemapTable) -> np.ndarray:
    """One bilinear ``cv2.remap`` of an atlas through a table; outside the valid region: 0."""
    import cv2

    return cv2.remap(atlas, table.map1, table.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def convert(env: Environment, camera: CameraModel, R_cube_from_cam=None, fixed_point: bool = False) -> np.ndarray:
    """The fisheye image (H, W[, C]) of ``camera`` turned by R_cube_from_cam (default
    identity) inside the environment; same dtype as the environment (uint8 or float32)."""
    R = np.eye(3) if R_cube_from_cam is None else R_cube_from_cam
    return render(environment_atlas(env), remap_table(camera, R, env, fixed_point))
