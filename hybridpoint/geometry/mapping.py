"""The hybrid homography's mapping both ways between a fisheye image and a perspective view
(paper sec. 4): x2 ~ K H r for the fisheye ray r = camera.unproject(x1), and back,
x1 = project(H^-1 K^-1 [x2, 1]); the view's axis angle and its difficulty group.
``hybridpoint.geometry.homography`` has the conventions (the sign of H) and the sampling of
views; ``hybridpoint.geometry.validity`` the masks and tables of where a view is valid."""

from __future__ import annotations

import numpy as np

from .cameras import CameraModel
from .cameras.base import vector_norm


def _homogeneous(x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 0 or x.shape[-1] != 2:
        raise ValueError(f"pixels: expected shape (..., 2), got {x.shape}")
    return np.concatenate([x, np.ones(x.shape[:-1] + (1,))], axis=-1)


def _in_size(x, size) -> np.ndarray:
    w, h = size
    return (x[..., 0] >= -0.5) & (x[..., 0] <= w - 0.5) & (x[..., 1] >= -0.5) & (x[..., 1] <= h - 0.5)


def fisheye_to_perspective(pixels, camera: CameraModel, K, H, size) -> tuple[np.ndarray, np.ndarray]:
    """Fisheye pixels (..., 2) -> perspective pixels x2 (..., 2) ~ K H r, and valid (...,).

    valid = the fisheye pixel sees a valid ray AND the ray is in front of the view
    (third coordinate of H r > 0) AND x2 lies inside the (w, h) = size image.
    """
    rays, ok = camera.unproject(pixels)
    q = rays @ (np.asarray(K, dtype=np.float64) @ np.asarray(H, dtype=np.float64)).T
    front = q[..., 2] > 1e-12
    x2 = q[..., :2] / np.where(front, q[..., 2], 1.0)[..., None]
    return x2, ok & front & _in_size(x2, size)


hybrid_homography = fisheye_to_perspective  # the paper's name for the mapping x1 -> x2


def _inverse_KH(K, H) -> np.ndarray:
    """M = (K H)^-1: a view pixel [x2, 1] -> its ray (up to scale)."""
    return np.linalg.inv(np.asarray(K, dtype=np.float64) @ np.asarray(H, dtype=np.float64))


def _unit(r: np.ndarray) -> np.ndarray:
    return r / vector_norm(r)


def perspective_rays(x2, K, H) -> np.ndarray:
    """Perspective pixels (..., 2) -> unit rays (..., 3) r ~ H^-1 K^-1 [x2, 1] (sign as stored)."""
    return _unit(_homogeneous(x2) @ _inverse_KH(K, H).T)


def perspective_to_fisheye(x2, camera: CameraModel, K, H) -> tuple[np.ndarray, np.ndarray]:
    """Perspective pixels (..., 2) -> fisheye pixels x1 = project(H^-1 K^-1 [x2, 1]), valid (...,)."""
    return camera.project(perspective_rays(x2, K, H))


def view_axis_angle_deg(K, H) -> np.ndarray:
    """Angle (degrees) between the view's principal ray H^-1 K^-1 [cx, cy, 1] and the fisheye axis +z.

    K, H: (..., 3, 3) -> (...,).
    """
    K = np.asarray(K, dtype=np.float64)
    H = np.asarray(H, dtype=np.float64)
    c = np.stack([K[..., 0, 2], K[..., 1, 2], np.ones(K.shape[:-2])], axis=-1)
    r = np.linalg.solve(K @ H, c[..., None])[..., 0]
    return np.degrees(np.arctan2(np.linalg.norm(r[..., :2], axis=-1), r[..., 2]))


def difficulty_group(angle_deg: float, edges=(30.0, 60.0), prefix: str = "axis") -> str:
    """Group label of a view axis angle: edges (30, 60) -> "axis<30", "axis 30-60", "axis>60".

    Data generation labels a fisheye image by its views' largest angle (prefix "axis");
    evaluation labels each view (prefix "view").
    """
    edges = list(edges)
    if not edges:
        return "all"
    if angle_deg < edges[0]:
        return f"{prefix}<{edges[0]:g}"
    for lo, hi in zip(edges, edges[1:]):
        if angle_deg < hi:
            return f"{prefix} {lo:g}-{hi:g}"
    return f"{prefix}>{edges[-1]:g}"
