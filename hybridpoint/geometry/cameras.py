"""Camera models: project / unproject over any leading shape, JSON round trip, resizing.

Conventions (docs/design, binding): camera frame x right, y down, z forward;
pixel (x, y) = (column, row) with the centre of pixel (0, 0) at (0.0, 0.0), so an
image of width W spans x in [-0.5, W - 0.5]. Rays are unit 3-vectors.

Validity (the same rule for every model):
- ``project(rays) -> (pixels, valid)``: valid where the ray lies inside the model's
  field of view (``fov_deg`` where the model has one, its mathematical domain
  otherwise) AND the pixel falls inside the image ``[-0.5, W-0.5] x [-0.5, H-0.5]``.
  Pixels are returned (finite where computable) even where invalid.
- ``unproject(pixels) -> (rays, valid)``: unit rays; valid where the pixel lies inside
  the image and its ray inside the field of view.
- ``valid_mask()``: (H, W) bool, the pixel centres whose ``unproject`` is valid.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from ..io import InputError


class CameraError(InputError):
    """Bad camera parameters or an unreadable calibration file."""


def _as_points(a, last: int, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != last:
        raise ValueError(f"{name}: expected shape (..., {last}), got {a.shape}")
    return a


def normalize(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _require(cond: bool, model: str, msg: str) -> None:
    if not cond:
        raise CameraError(f"{model} camera: {msg}")


@dataclass(frozen=True)
class CameraModel:
    """Base class. Subclasses are frozen dataclasses whose fields are the JSON keys."""

    model: ClassVar[str] = ""
    width: int
    height: int

    # -- to implement ---------------------------------------------------------
    def _project(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """rays (..., 3) unit -> (pixels (..., 2), in_domain (...,)); no image-bounds check."""
        raise NotImplementedError

    def _unproject(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """pixels (..., 2) -> (unit rays (..., 3), in_domain (...,)); no image-bounds check."""
        raise NotImplementedError

    def _resized_params(self, sx: float, sy: float) -> dict:
        """Parameters (without width/height) for the image resized by (sx, sy)."""
        raise NotImplementedError

    def _validate(self) -> None:
        pass

    # -- public API -------------------------------------------------------------
    def __post_init__(self):
        _require(isinstance(self.width, int) and self.width > 0, self.model, f"width must be a positive integer, got {self.width!r}")
        _require(isinstance(self.height, int) and self.height > 0, self.model, f"height must be a positive integer, got {self.height!r}")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float):
                _require(math.isfinite(v), self.model, f"{f.name} must be finite, got {v!r}")
        self._validate()

    def project(self, rays) -> tuple[np.ndarray, np.ndarray]:
        """Rays (..., 3) (any non-zero length) -> pixels (..., 2) float64, valid (...,) bool."""
        rays = normalize(_as_points(rays, 3, "rays"))
        with np.errstate(all="ignore"):
            px, ok = self._project(rays)
        ok = ok & np.all(np.isfinite(px), axis=-1) & self.in_image(px)
        return px, ok

    def unproject(self, pixels) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (..., 2) (x, y) -> unit rays (..., 3) float64, valid (...,) bool."""
        pixels = _as_points(pixels, 2, "pixels")
        with np.errstate(all="ignore"):
            rays, ok = self._unproject(pixels)
        fin = np.all(np.isfinite(rays), axis=-1)
        rays = np.where(fin[..., None], rays, 0.0)
        return rays, ok & fin & self.in_image(pixels)

    def in_image(self, pixels) -> np.ndarray:
        p = np.asarray(pixels, dtype=np.float64)
        x, y = p[..., 0], p[..., 1]
        return (x >= -0.5) & (x <= self.width - 0.5) & (y >= -0.5) & (y <= self.height - 0.5)

    def pixel_grid(self) -> np.ndarray:
        """(H, W, 2) pixel centres (x, y)."""
        xs, ys = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        return np.stack([xs, ys], axis=-1)

    def valid_mask(self, width: int | None = None, height: int | None = None) -> np.ndarray:
        """(H, W) bool mask of pixels that see a valid ray.

        ``width``/``height`` default to the camera's; other values give the mask of
        this camera resized to that image size.
        """
        cam = self if width is None and height is None else self.resized(width or self.width, height or self.height)
        return cam.unproject(cam.pixel_grid())[1]

    def resized(self, width: int, height: int) -> "CameraModel":
        """The camera of this image resized to (width, height).

        A pixel coordinate x maps to (x + 0.5) * s - 0.5 with s = width / W (and
        likewise for y), so the same ray lands on the same image content.
        """
        sx, sy = width / self.width, height / self.height
        params = self._resized_params(sx, sy)
        return type(self)(width=int(width), height=int(height), **params)

    def to_dict(self) -> dict:
        d = {"model": self.model}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple):
                v = list(v)
            d[f.name] = v
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "CameraModel":
        d = dict(d)
        model = d.pop("model", cls.model)
        if cls is CameraModel:
            return camera_from_dict({"model": model, **d})
        _require(model == cls.model, cls.model, f"'model' is {model!r}")
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(names))
        _require(not unknown, cls.model, f"unknown keys {unknown} (known: {sorted(names)})")
        missing = sorted(n for n, f in names.items() if n not in d and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
        _require(not missing, cls.model, f"missing keys {missing}")
        kw = {}
        for n, v in d.items():
            f = names[n]
            if n in ("width", "height"):
                _require(isinstance(v, int) and not isinstance(v, bool), cls.model, f"{n} must be an integer, got {v!r}")
                kw[n] = v
            elif isinstance(v, list):
                kw[n] = tuple(float(x) for x in v)
            elif v is None:
                kw[n] = None
            else:
                _require(isinstance(v, (int, float)) and not isinstance(v, bool), cls.model, f"{n} must be a number, got {v!r}")
                kw[n] = float(v)
        return cls(**kw)


def _check_fov(model: str, fov_deg: float, limit: float) -> None:
    _require(0 < fov_deg <= limit, model, f"fov_deg must be in (0, {limit:g}], got {fov_deg:g}")


def _check_focal(model: str, fx: float, fy: float) -> None:
    _require(fx > 0 and fy > 0, model, f"focal lengths must be positive, got fx={fx:g}, fy={fy:g}")


@dataclass(frozen=True)
class Pinhole(CameraModel):
    """x = fx X/Z + cx, y = fy Y/Z + cy; valid for Z > 0."""

    model: ClassVar[str] = "pinhole"
    fx: float = 0.0
    fy: float = 0.0
    cx: float = 0.0
    cy: float = 0.0

    def _validate(self):
        _check_focal(self.model, self.fx, self.fy)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @classmethod
    def from_K(cls, K, width: int, height: int) -> "Pinhole":
        K = np.asarray(K, dtype=np.float64)
        return cls(width=width, height=height, fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]))

    def _project(self, rays):
        z = rays[..., 2]
        ok = z > 1e-12
        zs = np.where(ok, z, 1.0)
        px = np.stack([self.fx * rays[..., 0] / zs + self.cx, self.fy * rays[..., 1] / zs + self.cy], axis=-1)
        return px, ok

    def _unproject(self, pixels):
        x = (pixels[..., 0] - self.cx) / self.fx
        y = (pixels[..., 1] - self.cy) / self.fy
        rays = normalize(np.stack([x, y, np.ones_like(x)], axis=-1))
        return rays, np.ones(x.shape, dtype=bool)

    def _resized_params(self, sx, sy):
        return dict(fx=self.fx * sx, fy=self.fy * sy, cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5)


@dataclass(frozen=True)
class _RadialFisheye(CameraModel):
    """Central fisheye with r = f * g(theta) in normalised units, theta the angle off +z.

    Subclasses give ``_r(theta)`` (radius on the unit-focal image plane),
    ``_theta(r)`` (its inverse) and ``max_fov_deg`` (the largest full FOV for which
    g is invertible).
    """

    max_fov_deg: ClassVar[float] = 360.0
    fx: float = 0.0
    fy: float = 0.0
    cx: float = 0.0
    cy: float = 0.0
    fov_deg: float = 180.0

    def _validate(self):
        _check_focal(self.model, self.fx, self.fy)
        _check_fov(self.model, self.fov_deg, self.max_fov_deg)

    def _r(self, theta):
        raise NotImplementedError

    def _theta(self, r):
        raise NotImplementedError

    def _project(self, rays):
        x, y, z = rays[..., 0], rays[..., 1], rays[..., 2]
        rxy = np.hypot(x, y)
        theta = np.arctan2(rxy, z)
        r = self._r(theta)
        # direction in the image plane; at the axis (rxy = 0) any direction works
        safe = np.where(rxy > 0, rxy, 1.0)
        ux, uy = np.where(rxy > 0, x / safe, 0.0), np.where(rxy > 0, y / safe, 0.0)
        px = np.stack([self.fx * r * ux + self.cx, self.fy * r * uy + self.cy], axis=-1)
        ok = theta <= math.radians(self.fov_deg) / 2 + 1e-12
        return px, ok

    def _unproject(self, pixels):
        mx = (pixels[..., 0] - self.cx) / self.fx
        my = (pixels[..., 1] - self.cy) / self.fy
        r = np.hypot(mx, my)
        theta, ok = self._theta(r)
        safe = np.where(r > 0, r, 1.0)
        s = np.sin(theta)
        rays = np.stack([np.where(r > 0, mx / safe, 0.0) * s, np.where(r > 0, my / safe, 0.0) * s, np.cos(theta)], axis=-1)
        ok = ok & (theta <= math.radians(self.fov_deg) / 2 + 1e-12)
        return rays, ok

    def _resized_params(self, sx, sy):
        return dict(fx=self.fx * sx, fy=self.fy * sy, cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5, fov_deg=self.fov_deg)


@dataclass(frozen=True)
class Equidistant(_RadialFisheye):
    """r = f theta (the ideal f-theta lens)."""

    model: ClassVar[str] = "equidistant"
    max_fov_deg: ClassVar[float] = 360.0

    def _r(self, theta):
        return theta

    def _theta(self, r):
        return r, r <= math.pi


MODELS: dict[str, type[CameraModel]] = {c.model: c for c in (Pinhole, Equidistant)}


def register(cls: type[CameraModel]) -> type[CameraModel]:
    MODELS[cls.model] = cls
    return cls


def camera_from_dict(d: dict) -> CameraModel:
    if not isinstance(d, dict) or "model" not in d:
        raise CameraError("camera JSON: expected an object with a 'model' key")
    cls = MODELS.get(d["model"])
    if cls is None:
        raise CameraError(f"camera JSON: unknown model {d['model']!r} (known: {', '.join(sorted(MODELS))})")
    return cls.from_dict(d)


def camera_from_json(text: str) -> CameraModel:
    return camera_from_dict(json.loads(text))


def save_camera(camera: CameraModel, path: str | Path) -> None:
    from ..io import write_json_atomic

    write_json_atomic(path, camera.to_dict())


def load_camera(path: str | Path) -> CameraModel:
    """Load a camera JSON file (other formats: see the readers below)."""
    path = Path(path)
    from ..io import read_json

    try:
        return camera_from_dict(read_json(path))
    except CameraError as e:
        raise CameraError(f"{path}: {e}") from None
