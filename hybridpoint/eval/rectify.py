"""Rectified views: any perspective extractor on a fisheye image, through virtual pinhole views.

The geometric control a practitioner tries first, before any fisheye-aware training:
rectify the fisheye image into a few virtual pinhole views (the five cube-map faces
that a fisheye up to about 270 degrees sees, or a front view and four tilted,
overlapping "tangent" views), run the perspective extractor on each, map the keypoints
back into the fisheye image through the camera model and merge. Each direction of the
sphere belongs to exactly one view (the one whose axis is nearest), so overlaps give
no duplicates; keypoints near the black area a view sees beyond the fisheye's field of
view are dropped. Perspective images go to the base method unchanged.

Geometry: a view has rotation ``R`` (camera frame -> view frame, x right, y down, z
forward), focal length ``f = scale * f0`` where ``f0`` is the fisheye's angular
resolution at its optical axis (pixels per radian, measured numerically from
``camera.project``, so any camera model works), size ``2 f tan(fov / 2)`` rounded up
(so that the cube's faces leave no gaps at their seams) and principal point at its
centre ``(size - 1) / 2``; view pixel ``p`` sees the camera ray ``R^T K^-1 [p, 1]``.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np

from ..io import InputError
from .base import Features, Method, _check_image, sort_by_score

LAYOUTS = ("cube", "tangent")
ERODE_PX = 3  # keypoints within this many view pixels of the view's invalid (black) area are dropped
MIN_VALID = 0.05  # a view whose pixels map less than this share into the fisheye's valid image is skipped
_CACHE_SIZE = 8  # cameras (x scale) whose view tables are kept


def layout_views(layout: str) -> list[dict]:
    """The views of ``layout``: dicts of name, yaw_deg (about +y, toward +x), pitch_deg
    (about +x, toward -y = up) and fov_deg (full, square view). The same for every camera."""
    if layout == "cube":
        tilt, fov = 90.0, 90.0
    elif layout == "tangent":
        tilt, fov = 50.0, 100.0
    else:
        raise InputError(f"rectified views: unknown layout {layout!r} (known: {', '.join(LAYOUTS)})")
    dirs = [("front", 0.0, 0.0), ("right", tilt, 0.0), ("left", -tilt, 0.0), ("up", 0.0, tilt), ("down", 0.0, -tilt)]
    return [{"name": n, "yaw_deg": y, "pitch_deg": p, "fov_deg": fov} for n, y, p in dirs]


def view_rotation(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """R (3, 3), camera frame -> view frame: R^T = Ry(yaw) Rx(pitch), so the view axis
    R^T e_z turns toward +x with yaw and toward -y (up) with pitch."""
    a, b = math.radians(yaw_deg), math.radians(pitch_deg)
    ry = np.array([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(b), -math.sin(b)], [0.0, math.sin(b), math.cos(b)]])
    return (ry @ rx).T


def axis_resolution(camera, eps: float = 1e-4) -> float:
    """The camera's angular resolution at its optical axis, pixels per radian.

    Measured by central differences of ``camera.project`` for rays ``eps`` rad off +z
    toward +-x and +-y (the mean of the x and y resolutions), so it assumes no formula.
    """
    s, c = math.sin(eps), math.cos(eps)
    rays = np.array([[s, 0, c], [-s, 0, c], [0, s, c], [0, -s, c]], dtype=np.float64)
    px, ok = camera.project(rays)
    if not ok.all() or not np.isfinite(px).all():
        raise ValueError("rectified views: the camera does not project rays near its optical axis")
    fx = np.linalg.norm(px[0] - px[1]) / (2 * eps)
    fy = np.linalg.norm(px[2] - px[3]) / (2 * eps)
    return float((fx + fy) / 2)


@dataclass
class View:
    """One virtual pinhole view of a fisheye camera.

    ``rotation``: camera frame -> view frame; ``focal`` and ``size`` in view pixels
    (principal point ``(size - 1) / 2``); ``map_x``/``map_y`` (size, size) float32: the
    fisheye pixel each view pixel samples; ``valid``: view pixels whose ray projects
    validly into the fisheye image; ``keep``: ``valid`` eroded by :data:`ERODE_PX`.
    """

    name: str
    yaw_deg: float
    pitch_deg: float
    fov_deg: float
    rotation: np.ndarray
    focal: float
    size: int
    map_x: np.ndarray
    map_y: np.ndarray
    valid: np.ndarray
    keep: np.ndarray

    @property
    def axis(self) -> np.ndarray:
        """The view's optical axis in the camera frame (unit)."""
        return self.rotation[2]

    @property
    def centre(self) -> float:
        return (self.size - 1) / 2

    def rays(self, points) -> np.ndarray:
        """View pixels (..., 2) -> unit rays (..., 3) in the camera frame: R^T K^-1 [p, 1]."""
        p = np.asarray(points, dtype=np.float64)
        v = np.stack([(p[..., 0] - self.centre) / self.focal, (p[..., 1] - self.centre) / self.focal], axis=-1)
        v = np.concatenate([v, np.ones(v.shape[:-1] + (1,))], axis=-1)
        r = v @ self.rotation  # row vectors: (R^T v)^T = v^T R
        return r / np.linalg.norm(r, axis=-1, keepdims=True)

    def render(self, image: np.ndarray) -> np.ndarray:
        """The view image: bilinear samples of the fisheye image, 0 where not ``valid``."""
        out = cv2.remap(image, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        out[~self.valid] = 0
        return out


def build_views(camera, layout: str = "cube", scale: float = 1.0) -> list[View]:
    """The views of ``layout`` for ``camera`` (see the module docstring), without those
    whose pixels map less than :data:`MIN_VALID` into the fisheye's valid image (if that
    leaves none, the best-covered view, if it sees anything)."""
    f = scale * axis_resolution(camera)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * ERODE_PX + 1, 2 * ERODE_PX + 1))
    views, shares = [], []
    for spec in layout_views(layout):
        size = max(math.ceil(2 * f * math.tan(math.radians(spec["fov_deg"]) / 2) - 1e-9), 1)  # covers the fov
        rot = view_rotation(spec["yaw_deg"], spec["pitch_deg"])
        view = View(**spec, rotation=rot, focal=f, size=size, map_x=None, map_y=None, valid=None, keep=None)
        grid = np.stack(np.meshgrid(np.arange(size, dtype=np.float64), np.arange(size, dtype=np.float64)), axis=-1)
        px, ok = camera.project(view.rays(grid))
        ok &= np.isfinite(px).all(axis=-1)
        px = np.where(ok[..., None], px, -1.0e4)  # far outside: remap's constant border
        view.map_x = np.ascontiguousarray(px[..., 0], dtype=np.float32)
        view.map_y = np.ascontiguousarray(px[..., 1], dtype=np.float32)
        view.valid = ok
        # erosion's default border value leaves the view's own image border alone
        view.keep = cv2.erode(ok.astype(np.uint8), kernel).astype(bool)
        views.append(view)
        shares.append(float(ok.mean()))
    used = [v for v, s in zip(views, shares) if s >= MIN_VALID]
    if not used and max(shares) > 0:
        used = [views[int(np.argmax(shares))]]
    if not used:
        raise ValueError(f"rectified views ({layout}): no view sees the camera's valid image")
    return used


def owning_view(rays, views: list[View]) -> np.ndarray:
    """Index into ``views`` of the view owning each unit ray (..., 3): the one whose axis
    is at the smallest angle (ties: the first), so every direction has exactly one owner."""
    axes = np.stack([v.axis for v in views])
    return np.argmax(np.asarray(rays, dtype=np.float64) @ axes.T, axis=-1)


class RectifiedViews(Method):
    """``base`` run on rectified pinhole views of each fisheye image (see the module docstring).

    ``extract_batch(images, fisheye, cameras)``: ``cameras`` holds a CameraModel (or
    None) per image; each fisheye image needs one. Perspective images and ``extract``
    go to the base method unchanged. Keypoints, scores and descriptors are the base
    method's, merged over the views and sorted by score (capped at the base method's
    ``cfg.max_keypoints`` if it has one).
    """

    def __init__(self, base: Method, name: str, scale: float = 1.0, layout: str = "cube"):
        if not (0.1 <= float(scale) <= 8):
            raise InputError(f"method {name}: rectified-view scale must be in [0.1, 8], got {scale}")
        if layout not in LAYOUTS:
            raise InputError(f"method {name}: unknown rectified-view layout {layout!r} (known: {', '.join(LAYOUTS)})")
        self.base, self.name, self.scale, self.layout = base, name, float(scale), layout
        self.binary = base.binary
        # the base method's score, so its threshold grid applies (eval/protocol.py)
        self.threshold_grid, self.floor = base.threshold_grid, base.floor
        self._cache: OrderedDict[tuple[str, float], list[View]] = OrderedDict()

    def views(self, camera) -> list[View]:
        """The views used for ``camera`` (cached per camera JSON and scale)."""
        key = (camera.to_json(), self.scale)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        views = build_views(camera, self.layout, self.scale)
        self._cache[key] = views
        while len(self._cache) > _CACHE_SIZE:
            self._cache.popitem(last=False)
        return views

    def extract(self, image: np.ndarray) -> Features:
        return self.base.extract_batch([image])[0]

    def extract_batch(
        self, images: list[np.ndarray], fisheye: list[bool] | None = None, cameras=None
    ) -> list[Features]:
        flags = list(fisheye or [False] * len(images))
        cams = list(cameras) if cameras is not None else [None] * len(images)
        if len(flags) != len(images) or len(cams) != len(images):
            raise ValueError(
                f"method {self.name}: {len(images)} images, {len(flags)} fisheye flags, {len(cams)} cameras"
            )
        out = []
        for i, (im, fl, cam) in enumerate(zip(images, flags, cams)):
            if not fl:
                out.append(self.base.extract_batch([im])[0])
                continue
            if cam is None:
                raise ValueError(f"method {self.name}: fisheye image {i} needs its camera (rectified views)")
            out.append(self._extract_fisheye(_check_image(im), cam))
        return out

    def _extract_fisheye(self, image: np.ndarray, camera) -> Features:
        if image.shape != (camera.height, camera.width):
            raise ValueError(
                f"method {self.name}: fisheye image is {image.shape[1]}x{image.shape[0]}, "
                f"its camera {camera.width}x{camera.height}"
            )
        views = self.views(camera)
        kps, scores, descs = [], [], []
        for vi, view in enumerate(views):
            f = self.base.extract_batch([view.render(image)])[0]
            px, keep = self.to_fisheye(views, vi, camera, f.keypoints)
            kps.append(px[keep])
            scores.append(np.asarray(f.scores)[keep])
            descs.append(np.asarray(f.descriptors)[keep])
        cap = getattr(getattr(self.base, "cfg", None), "max_keypoints", None)
        kp, sc, de = np.concatenate(kps), np.concatenate(scores), np.concatenate(descs)
        return sort_by_score(kp, sc, de, int(cap) if cap is not None else len(kp))

    @staticmethod
    def to_fisheye(views: list[View], index: int, camera, points) -> tuple[np.ndarray, np.ndarray]:
        """View ``index``'s pixels (N, 2) -> (fisheye pixels (N, 2) float64, keep (N,) bool).

        keep: the point lies on a ``keep`` pixel of the view (valid, at least
        :data:`ERODE_PX` from the invalid area), its ray projects validly into the
        fisheye image, and the view owns the ray among ``views``.
        """
        view = views[index]
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        rays = view.rays(p)
        px, ok = camera.project(rays)
        ij = np.rint(p).astype(np.int64)
        inside = (ij >= 0).all(axis=1) & (ij < view.size).all(axis=1)
        ij = np.clip(ij, 0, view.size - 1)
        ok &= inside & view.keep[ij[:, 1], ij[:, 0]]
        ok &= owning_view(rays, views) == index
        return px, ok

    def describe(self) -> dict:
        return {
            **self.base.describe(),
            "rectified": self.layout,
            "scale": self.scale,
            "views": layout_views(self.layout),
            "erode_px": ERODE_PX,
            "min_valid": MIN_VALID,
        }
