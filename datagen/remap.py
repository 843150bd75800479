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
import threading
from dataclasses import dataclass

import cv2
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


# ---------------------------------------------------------------------------
# The table loops. Every value is computed by the same float32 operations as the plain
# formula (``_rotate`` and ``faces._components_face_coords``, the reference;
# tests/datagen/test_remap_speed_paths.py checks the maps bit for bit): cv2.remap rounds
# the coordinates to 1/32 texel, so one ulp can change a pixel. What makes them fast is
# only how the work is laid out: chunks of pixels that stay in a core's cache, in-place
# operations on buffers reused from table to table, and the per-face choices made with
# comparisons, masked copies (cv2.copyTo) and one lookup table (cv2.LUT) instead of
# nested np.where, whose branches mispredict at every face boundary. Threads do not pay:
# numpy holds the GIL between its operations of a few microseconds each.
# ---------------------------------------------------------------------------

#: Pixels per chunk: the chunk's float32 buffers stay in a core's L2 cache, and the
#: Python cost of its ~50 numpy calls stays small (32K was fastest from 8K to 128K).
_CHUNK = 1 << 15
#: Bits of the per-pixel face code: z dominant, x dominant (else y); the u denominator
#: (z, -x or |y|) > 0; the v denominator (-y or the dominant |component|) > 0; outside
#: the camera's valid region.
_ZMAJ, _XMAJ, _DU_POS, _DV_POS, _OUT = 1, 2, 4, 8, 16


@dataclass(frozen=True, eq=False)
class _TableRays:
    """What every table of one camera shares.

    ``rays`` (3, H*W) float32: ``camera_rays`` with the rays outside the valid region
    replaced by +z, so that every pixel's dominant |component| is > 0 (a unit ray's is
    >= 1/sqrt(3)): the plain formula's guards against 0 and its clip of u, v to [-1, 1]
    (|numerator| <= the dominant |component|, and correctly rounded division is
    monotonic) change nothing there. ``code`` (H*W,) uint8: ``_OUT`` outside, else 0;
    ``outside`` (1, H*W) uint8: 1 outside (a cv2 mask). ``plain``: some valid ray is not
    a unit ray (no camera model makes one): then the plain formula is used.
    """

    rays: np.ndarray
    code: np.ndarray
    outside: np.ndarray
    valid: np.ndarray
    plain: bool


@functools.lru_cache(maxsize=4)
def _table_rays(camera: CameraModel) -> _TableRays:
    return _table_rays_of(*camera_rays(camera))


def _table_rays_of(rays: np.ndarray, valid: np.ndarray) -> _TableRays:
    plain = bool(np.any(valid & ~(np.abs(rays).max(axis=0) >= 0.5)))
    safe = rays.copy()
    safe[:, ~valid] = np.array([[0.0], [0.0], [1.0]], dtype=np.float32)
    code = np.where(valid, np.uint8(0), np.uint8(_OUT))
    return _TableRays(safe, code, (~valid).view(np.uint8).reshape(1, -1), valid, plain)


class _Workspace(threading.local):
    """Per-thread chunk buffers, reused from table to table (no allocation per chunk)."""

    def __init__(self) -> None:
        self.xyz = np.empty((3, _CHUNK), np.float32)  # the rotated components, then numerators
        self.tmp = np.empty((3, _CHUNK), np.float32)  # products, then |x| |y| |z|, then offsets
        self.s = np.empty(_CHUNK, np.float32)  # the dominant |component|
        self.zeros = np.zeros((1, _CHUNK), np.float32)
        self.masks = np.empty((5, _CHUNK), bool)
        self.code, self.bit = np.empty(_CHUNK, np.uint8), np.empty(_CHUNK, np.uint8)


_WS = _Workspace()


def _chunks(n: int) -> range:
    return range(0, n, _CHUNK)


def _float32_rotation(R_cube_from_cam) -> list[list[np.float32]]:
    R = np.asarray(R_cube_from_cam, dtype=np.float64)
    return [[np.float32(R[i, j]) for j in range(3)] for i in range(3)]


def _rotation_columns(R_cube_from_cam) -> list[np.ndarray]:
    """Column j of R as (3, 1) float32: column j times ray component j gives the three
    products of that component in one call."""
    r = _float32_rotation(R_cube_from_cam)
    return [np.array([[r[i][j]] for i in range(3)], dtype=np.float32) for j in range(3)]


def _rotate_into(ws: _Workspace, rays: np.ndarray, a: int, b: int, cols) -> np.ndarray:
    """Rotated components of rays[:, a:b] in ws.xyz (3, n): ``R[i,0] x + R[i,1] y + R[i,2] z``
    in float32, left to right, as ``_rotate`` (products rounded, then summed in order)."""
    n = b - a
    out, t = ws.xyz[:, :n], ws.tmp[:, :n]
    np.multiply(cols[0], rays[0:1, a:b], out=out)
    np.multiply(cols[1], rays[1:2, a:b], out=t)
    out += t
    np.multiply(cols[2], rays[2:3, a:b], out=t)
    out += t
    return out


def _rotate(rays: np.ndarray, R_cube_from_cam) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Components of R @ r for rays (3, n) float32 (nine contiguous multiply-adds): the plain formula."""
    R = np.asarray(R_cube_from_cam, dtype=np.float64)
    x, y, z = rays
    return tuple(np.float32(R[i, 0]) * x + np.float32(R[i, 1]) * y + np.float32(R[i, 2]) * z for i in range(3))


@functools.lru_cache(maxsize=16)
def _cube_offsets(face_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Per face code (256,) float32: the atlas offset of x and of y (``atlas_origin`` +
    N/2 - 0.5, the plain formula's per-face constants); ``_OUTSIDE`` outside."""
    ox, oy = atlas_origin(np.arange(6), face_size)
    half = face_size / 2
    off_x = (ox + half - 0.5).astype(np.float32)
    off_y = (oy + half - 0.5).astype(np.float32)
    tx, ty = np.full(256, _OUTSIDE, np.float32), np.full(256, _OUTSIDE, np.float32)
    for code in range(2 * _OUT):
        if code & _OUT or (code & _ZMAJ and code & _XMAJ):
            continue  # outside (or a code that never occurs)
        if code & _ZMAJ:  # F (z > 0), B
            face = 0 if code & _DU_POS else 2
        elif code & _XMAJ:  # L (-x > 0), R
            face = 3 if code & _DU_POS else 1
        else:  # U (-y > 0), D
            face = 4 if code & _DV_POS else 5
        tx[code], ty[code] = off_x[face], off_y[face]
    return tx, ty


def _cube_chunk(ws: _Workspace, tr: _TableRays, a: int, b: int, cols, offsets, half, mx, my) -> None:
    """mx[a:b], my[a:b] of a cube table: the plain formula, value for value.

    The plain formula: u = (x major ? -z : x) / (y major ? s : m), v = (y major ? -z : y)
    / (y major ? m : s) with m the dominant component and s = |m|, then u N/2 + the
    face's offset. Here the signs move from the numerators to the denominators, which
    changes no bit (correctly rounded division is odd in each operand): u = x / z,
    z / -x, x / s; v = y / s, y / s, z / -y (z, x, y major).
    """
    n = b - a
    x, y, z = xyz = _rotate_into(ws, tr.rays, a, b, cols)
    ax, ay, az = tmp = ws.tmp[:, :n]
    s = ws.s[:n]
    np.absolute(xyz, out=tmp)
    zmaj, c3, xmaj, ymaj, flag = ws.masks[:, :n]
    np.maximum(ax, ay, out=s)
    np.greater_equal(az, s, out=zmaj)  # |z| >= |x| and |z| >= |y|
    np.maximum(s, az, out=s)  # the dominant |component| (> 0 here)
    np.greater_equal(ax, ay, out=c3)
    np.greater(c3, zmaj, out=xmaj)  # not z major and |x| >= |y|
    np.logical_or(zmaj, c3, out=ymaj)
    np.logical_not(ymaj, out=ymaj)

    def m2(v):  # a (1, n) view: what cv2 takes as an image
        return v.reshape(1, -1)

    xm8, ym8, zm8 = m2(xmaj.view(np.uint8)), m2(ymaj.view(np.uint8)), m2(zmaj.view(np.uint8))
    du = az  # |z| is no longer needed: du = s, z where z major, -x where x major
    np.copyto(du, s)
    cv2.copyTo(m2(z), zm8, m2(du))
    np.negative(x, out=ax)
    cv2.copyTo(m2(ax), xm8, m2(du))
    np.negative(y, out=ay)
    cv2.copyTo(m2(ay), ym8, m2(s))  # dv = s, -y where y major
    cv2.copyTo(m2(z), xm8, m2(x))  # the numerators: z where x major (u) or y major (v)
    cv2.copyTo(m2(z), ym8, m2(y))
    out = m2(tr.outside[0, a:b])
    zeros = ws.zeros[:, :n]
    cv2.copyTo(zeros, out, m2(x))  # outside: u = v = 0, so the offset (_OUTSIDE) is the map
    cv2.copyTo(zeros, out, m2(y))
    code, bit = ws.code[:n], ws.bit[:n]
    np.multiply(xmaj.view(np.uint8), np.uint8(_XMAJ), out=code)
    code += zmaj.view(np.uint8)
    for den, value in ((du, _DU_POS), (s, _DV_POS)):
        np.greater(den, 0, out=flag)
        np.multiply(flag.view(np.uint8), np.uint8(value), out=bit)
        code += bit
    code |= tr.code[a:b]
    np.divide(x, du, out=x)
    np.divide(y, s, out=y)
    x *= half
    y *= half
    code2 = m2(code)
    cv2.LUT(code2, offsets[0], dst=m2(ax))
    np.add(x, ax, out=mx[a:b])
    cv2.LUT(code2, offsets[1], dst=m2(ay))
    np.add(y, ay, out=my[a:b])


def _maps(mx: np.ndarray, my: np.ndarray, valid: np.ndarray, shape, fixed_point: bool) -> RemapTable:
    """The table of finished float maps (outside already ``_OUTSIDE``)."""
    mx, my = mx.reshape(shape), my.reshape(shape)
    if fixed_point:
        # The same 1/32-texel fixed point that cv2.remap computes internally from float
        # maps; converting once saves that work on every image.
        m1, m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
        return RemapTable(m1, m2, valid.reshape(shape))
    return RemapTable(mx, my, valid.reshape(shape))


def _finish(mx: np.ndarray, my: np.ndarray, valid: np.ndarray, shape, fixed_point: bool) -> RemapTable:
    mx = np.where(valid, mx, _OUTSIDE).astype(np.float32)
    my = np.where(valid, my, _OUTSIDE).astype(np.float32)
    return _maps(mx, my, valid, shape, fixed_point)


def _cube_table_plain(rays, valid, R_cube_from_cam, face_size: int, shape, fixed_point: bool) -> RemapTable:
    face, u, v = _components_face_coords(*_rotate(rays, R_cube_from_cam))
    ox, oy = atlas_origin(np.arange(6), face_size)
    half = face_size / 2
    # x = (u + 1) N/2 - 0.5 + origin: the per-face constant looked up once per pixel
    mx = u * np.float32(half) + (ox + half - 0.5).astype(np.float32)[face]
    my = v * np.float32(half) + (oy + half - 0.5).astype(np.float32)[face]
    return _finish(mx, my, valid, shape, fixed_point)


def cube_table(camera: CameraModel, R_cube_from_cam, face_size: int, fixed_point: bool = False) -> RemapTable:
    """Remap table from the padded cube atlas (see ``cube_atlas``) to the camera image."""
    shape = (camera.height, camera.width)
    tr = _table_rays(camera)
    if tr.plain:
        return _cube_table_plain(*camera_rays(camera), R_cube_from_cam, face_size, shape, fixed_point)
    return _maps(*_cube_maps(tr, R_cube_from_cam, face_size), tr.valid, shape, fixed_point)


def _cube_maps(tr: _TableRays, R_cube_from_cam, face_size: int) -> tuple[np.ndarray, np.ndarray]:
    """The flat float32 maps (x, y) of a cube table, chunk by chunk."""
    n = tr.rays.shape[1]
    mx, my = np.empty(n, np.float32), np.empty(n, np.float32)
    cols, offsets, half = _rotation_columns(R_cube_from_cam), _cube_offsets(face_size), np.float32(face_size / 2)
    ws = _WS
    for a in _chunks(n):
        _cube_chunk(ws, tr, a, min(n, a + _CHUNK), cols, offsets, half, mx, my)
    return mx, my


def equirect_table(
    camera: CameraModel, R_cube_from_cam, width: int, height: int, fixed_point: bool = False
) -> RemapTable:
    """Remap table from the padded equirect atlas (see ``equirect_atlas``) to the camera image."""
    rays, valid = camera_rays(camera)
    n = rays.shape[1]
    x, y, z = xyz = np.empty((3, n), np.float32)
    cols, ws = _rotation_columns(R_cube_from_cam), _WS
    for a in _chunks(n):
        xyz[:, a : min(n, a + _CHUNK)] = _rotate_into(ws, rays, a, min(n, a + _CHUNK), cols)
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
    return cv2.remap(atlas, table.map1, table.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def convert(env: Environment, camera: CameraModel, R_cube_from_cam=None, fixed_point: bool = False) -> np.ndarray:
    """The fisheye image (H, W[, C]) of ``camera`` turned by R_cube_from_cam (default
    identity) inside the environment; same dtype as the environment (uint8 or float32)."""
    R = np.eye(3) if R_cube_from_cam is None else R_cube_from_cam
    return render(environment_atlas(env), remap_table(camera, R, env, fixed_point))
