"""Perspective synthesis by inverse warping (paper sec. 4.3): one cv2.remap per view.

For each perspective pixel x2 the table holds x1 = camera.project(H^-1 K^-1 [x2, 1]),
the fisheye pixel it sees; cv2.remap then samples the fisheye image bilinearly there.
"""

from __future__ import annotations

import cv2
import numpy as np

from .cameras import CameraModel
from .mapping import perspective_to_fisheye
from .validity import support_mask, taps_valid


def view_grid(size) -> np.ndarray:
    """(h, w, 2) pixel centres (x, y) of a (w, h) = size image."""
    w, h = size
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.stack([xs, ys], axis=-1)


def perspective_maps(
    camera: CameraModel, K, H, size, margin_px: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Remap tables of view (K, H) of size (w, h): (map_x, map_y) (h, w) float32, valid (h, w) bool.

    valid: the pixel's ray projects inside the fisheye image and field of view and its
    four bilinear taps lie in the fisheye valid region (eroded by ``margin_px``).
    Invalid entries are set to -1 (outside the image, so remap yields the border value).
    """
    x1, ok = perspective_to_fisheye(view_grid(size), camera, K, H)
    valid = taps_valid(x1, ok, support_mask(camera, margin_px))
    x1 = np.where(valid[..., None], x1, -1.0)
    return x1[..., 0].astype(np.float32), x1[..., 1].astype(np.float32), valid


def remap(image: np.ndarray, map_x: np.ndarray, map_y: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Bilinear inverse warp of ``image`` (H, W) or (H, W, C) uint8 by the tables; 0 where not valid."""
    out = cv2.remap(image, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if valid is not None and not valid.all():
        out[~valid] = 0
    return out


def render_perspective(
    fisheye_image: np.ndarray, camera: CameraModel, K, H, size, margin_px: float = 0.0
) -> np.ndarray:
    """The perspective view (h, w[, C]) uint8 of the fisheye image under (K, H); 0 where invalid.

    ``camera`` must describe ``fisheye_image`` at its own resolution.
    """
    if fisheye_image.shape[:2] != (camera.height, camera.width):
        raise ValueError(
            f"fisheye image is {fisheye_image.shape[1]}x{fisheye_image.shape[0]}, "
            f"camera is {camera.width}x{camera.height}"
        )
    mx, my, valid = perspective_maps(camera, K, H, size, margin_px)
    return remap(fisheye_image, mx, my, valid)


def upsample(img: np.ndarray, s: float) -> np.ndarray:
    """``img`` resized by ``s`` (bilinear; the same array when s = 1); pixel centres map by ``up_coords``."""
    if s == 1.0:
        return img
    h, w = img.shape[:2]
    return cv2.resize(img, (int(round(w * s)), int(round(h * s))), interpolation=cv2.INTER_LINEAR)


def up_coords(x, s):
    """Pixel coordinates (design.md: centres at integers) in an image -> the same points in it
    resized by ``s`` (a number, or per-axis (sx, sy)): x -> (x + 0.5) s - 0.5."""
    return (x + 0.5) * s - 0.5


def down_coords(x, s):
    """The inverse of ``up_coords``."""
    return (x + 0.5) / s - 0.5
