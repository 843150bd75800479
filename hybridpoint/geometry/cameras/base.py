"""The camera contract: the abstract :class:`CameraModel`, the model registry, and the helpers models share.

Conventions (docs/design, binding): camera frame x right, y down, z forward;
pixel (x, y) = (column, row) with the centre of pixel (0, 0) at (0.0, 0.0), so an
image of width W spans x in [-0.5, W - 0.5]. Rays are unit 3-vectors. theta is a
ray's angle off the optical axis +z; a "full FOV" is twice the largest theta.

Validity (the same rule for every model):
- ``project(rays) -> (pixels, valid)``: valid where the ray lies inside the model's
  field of view (``fov_deg`` where the model has one, its mathematical domain
  otherwise) AND the pixel falls inside the image ``[-0.5, W-0.5] x [-0.5, H-0.5]``.
  Pixels are returned (finite where computable) even where invalid.
- ``unproject(pixels) -> (rays, valid)``: unit rays; valid where the pixel lies inside
  the image and its ray inside the field of view.
- ``valid_mask()``: (H, W) bool, the pixel centres whose ``unproject`` is valid.

The registry: :data:`MODELS` maps each JSON ``model`` name to its class; a model module
decorates its class with :func:`register` (which also records its
``fisheye_defaults`` in :data:`FISHEYE_DEFAULTS`). :func:`camera_from_dict` builds a
camera of any registered model from its JSON object. A model implements the abstract
``_project`` / ``_unproject`` / ``_resized_params`` / ``_limit_deg``; for
:func:`~hybridpoint.geometry.cameras.fisheye_like` it may also implement ``_centred``
and ``_fov_open``.
"""

from __future__ import annotations

import abc
import dataclasses
import json
import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ...io import InputError


class CameraError(InputError):
    """Bad camera parameters or an unreadable calibration file."""


def _as_points(a, last: int, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != last:
        raise ValueError(f"{name}: expected shape (..., {last}), got {a.shape}")
    return a


def vector_norm(v: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(v, axis=-1, keepdims=True)``, bit for bit, for float64 vectors (..., 3).

    np.linalg.norm squares the array and sums the last axis with ``np.add.reduce``, which
    adds a short axis left to right: sqrt((x*x + y*y) + z*z). The same operations in the
    same order on the three components avoid the slow reduction over an axis of length 3
    (tests/hybridpoint/geometry/test_cameras_fast.py checks the bits). Other shapes and
    dtypes go to np.linalg.norm itself.
    """
    if v.ndim < 2 or v.shape[-1] != 3 or v.dtype != np.float64:
        return np.linalg.norm(v, axis=-1, keepdims=True)
    x, y, z = np.moveaxis(v, -1, 0)
    s = x * x
    s += y * y
    s += z * z
    return np.sqrt(s, out=s)[..., None]


def normalize(v: np.ndarray) -> np.ndarray:
    n = vector_norm(v)
    return v / np.where(n > 0, n, 1.0)


def _c_contiguous(a: np.ndarray) -> np.ndarray:
    """``np.ascontiguousarray(a)``; a planar (..., k) view is copied plane by plane (a bit copy, faster)."""
    if a.flags.c_contiguous or a.ndim < 2:
        return np.ascontiguousarray(a)
    out = np.empty(a.shape, a.dtype)
    for j in range(a.shape[-1]):
        out[..., j] = a[..., j]
    return out


def _unit_rays(v: np.ndarray) -> np.ndarray:
    """``normalize(v)`` of float64 rays (..., 3), bit for bit, stored planar.

    The result is a (..., 3) view of (3, ...) memory, so each component ``rays[..., j]``
    that a model's ``_project`` reads is a contiguous array (its element-wise formulas run
    several times faster than on every third element). The values are those of
    ``normalize``: the same norm, the same ``where`` and the same divisions.
    """
    if v.ndim < 2 or v.shape[-1] != 3 or v.dtype != np.float64:
        return normalize(v)
    c = np.empty((3,) + v.shape[:-1])
    for j in range(3):  # plane by plane: faster than numpy's transposing copy
        c[j] = v[..., j]
    x, y, z = c
    s = x * x
    s += y * y
    s += z * z
    n = np.sqrt(s, out=s)
    d = np.where(n > 0, n, 1.0)
    np.divide(c, d, out=c)
    return np.moveaxis(c, 0, -1)


def _require(cond: bool, model: str, msg: str) -> None:
    if not cond:
        raise CameraError(f"{model} camera: {msg}")


def _theta_of(rays: np.ndarray, rxy: np.ndarray | None = None) -> np.ndarray:
    """Angle (rad) of unit rays (..., 3) off +z, accurate near the axis too.

    ``rxy``: hypot(x, y) of the rays when the caller has it already.
    """
    if rxy is None:
        rxy = np.hypot(rays[..., 0], rays[..., 1])
    return np.arctan2(rxy, rays[..., 2])


def _radial_rays(mx: np.ndarray, my: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Unit rays at angle ``theta`` off +z in the azimuth of (mx, my); the axis at r = 0."""
    r = np.hypot(mx, my)
    safe = np.where(r > 0, r, 1.0)
    s = np.sin(theta)
    return np.stack([np.where(r > 0, mx / safe, 0.0) * s, np.where(r > 0, my / safe, 0.0) * s, np.cos(theta)], axis=-1)


def _radial_pixels(rays: np.ndarray, r: np.ndarray, fx, fy, cx, cy, rxy: np.ndarray | None = None) -> np.ndarray:
    """Pixels at normalised radius ``r`` in the azimuth of each ray; the centre on the axis.

    ``rxy``: hypot(x, y) of the rays when the caller has it already. The pixels come back
    as a (..., 2) view of planar (2, ...) memory (``CameraModel.project`` makes them
    contiguous after its bounds test, which reads the two planes).
    """
    if rxy is None:
        rxy = np.hypot(rays[..., 0], rays[..., 1])
    off_axis = rxy > 0
    everywhere = bool(off_axis.all())  # then np.where(off_axis, a, b) is a
    safe = rxy if everywhere else np.where(off_axis, rxy, 1.0)
    r = np.asarray(r)
    out = np.empty((2,) + np.broadcast_shapes(rxy.shape, r.shape))
    fr = None
    for j, (f, c) in enumerate(((fx, cx), (fy, cy))):
        u = rays[..., j] / safe
        if not everywhere:
            u = np.where(off_axis, u, 0.0)
        if fr is None or f != fx:  # f * r once when fy == fx: the same product
            fr = f * r
        np.add(fr * u, c, out=out[j, ...])
    return np.moveaxis(out, 0, -1)


def _first_nonpositive(values: np.ndarray, grid: np.ndarray, default: float) -> float:
    """The grid value just before ``values`` first drops to <= 0 (``default`` if never)."""
    bad = np.nonzero(values <= 0)[0]
    if bad.size == 0:
        return default
    return float(grid[max(bad[0] - 1, 0)])


def _check_fov(model: str, fov_deg: float, limit: float, strict: bool = False) -> None:
    ok = 0 < fov_deg < limit if strict else 0 < fov_deg <= limit
    bound = f"(0, {limit:.6g})" if strict else f"(0, {limit:.6g}]"
    _require(ok, model, f"fov_deg must be in {bound} (the widest FOV this model supports), got {fov_deg:g}")


def _check_focal(model: str, *focals: float, names: str = "fx, fy") -> None:
    _require(
        all(f > 0 for f in focals),
        model,
        f"focal lengths must be positive, got {names} = {', '.join(f'{f:g}' for f in focals)}",
    )


def _fx_resized(cam, sx, sy) -> dict:
    return dict(fx=cam.fx * sx, fy=cam.fy * sy, cx=(cam.cx + 0.5) * sx - 0.5, cy=(cam.cy + 0.5) * sy - 0.5)


def _centred_circle(width: int, height: int, fov_deg: float) -> tuple[float, float, float, float]:
    """(radius, half, cx, cy) of a centred camera: the image circle's radius min(W, H) / 2 in
    pixels, half the FOV in radians, and the principal point at the image centre."""
    return min(width, height) / 2, math.radians(fov_deg) / 2, (width - 1) / 2, (height - 1) / 2


@dataclass(frozen=True)
class CameraModel(abc.ABC):
    """Base class. Subclasses are frozen dataclasses whose fields are the JSON keys."""

    model: ClassVar[str] = ""
    # parameters fisheye_like uses unless given (collected in FISHEYE_DEFAULTS by register)
    fisheye_defaults: ClassVar[dict] = {}
    width: int
    height: int

    # -- to implement ---------------------------------------------------------
    @abc.abstractmethod
    def _project(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """rays (..., 3) unit -> (pixels (..., 2), in_domain (...,)); no image-bounds check."""

    @abc.abstractmethod
    def _unproject(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """pixels (..., 2) -> (unit rays (..., 3), in_domain (...,)); no image-bounds check."""

    @abc.abstractmethod
    def _resized_params(self, sx: float, sy: float) -> dict:
        """Parameters (without width/height) for the image resized by (sx, sy)."""

    # optional hook: subclasses with parameter constraints override it (called by __post_init__)
    def _validate(self) -> None:  # noqa: B027  intentionally empty, not abstract
        pass

    @classmethod
    @abc.abstractmethod
    def _limit_deg(cls, params: dict) -> float:
        """Widest full FOV (degrees) the model supports with ``params`` (fov_deg ignored)."""

    # optional hooks of fisheye_like; a model without ``_centred`` (ocam) is not offered by it
    @classmethod
    def _fov_open(cls, params: dict) -> bool:
        """Whether ``_limit_deg(params)`` is an open bound (the FOV must stay below it)."""
        return False

    @classmethod
    def _centred(cls, width: int, height: int, fov_deg: float, params: dict) -> CameraModel:
        """The centred camera whose ray at ``fov_deg`` / 2 touches the image circle of radius
        min(W, H) / 2 (``fov_deg`` already checked against the model's limit)."""
        raise NotImplementedError(f"{cls.model or cls.__name__}: no analytic centred camera")

    @classmethod
    def has_centred(cls) -> bool:
        """Whether the model implements ``_centred`` (and so ``fisheye_like`` supports it)."""
        return cls._centred.__func__ is not CameraModel._centred.__func__

    # -- public API -------------------------------------------------------------
    def __post_init__(self):
        _require(
            isinstance(self.width, int) and self.width > 0,
            self.model,
            f"width must be a positive integer, got {self.width!r}",
        )
        _require(
            isinstance(self.height, int) and self.height > 0,
            self.model,
            f"height must be a positive integer, got {self.height!r}",
        )
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            vals = v if isinstance(v, tuple) else (v,)
            for x in vals:
                if isinstance(x, float):
                    _require(math.isfinite(x), self.model, f"{f.name} must be finite, got {v!r}")
        self._validate()

    def project(self, rays) -> tuple[np.ndarray, np.ndarray]:
        """Rays (..., 3) (any non-zero length) -> pixels (..., 2) float64, valid (...,) bool."""
        rays = _unit_rays(_as_points(rays, 3, "rays"))
        with np.errstate(all="ignore"):
            px, ok = self._project(rays)
        # in_image is False for NaN and infinite coordinates, so it also requires finite pixels
        ok = ok & self.in_image(px)
        return _c_contiguous(px), ok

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

    def resized(self, width: int, height: int) -> CameraModel:
        """The camera of this image resized to (width, height).

        A pixel coordinate x maps to (x + 0.5) * s - 0.5 with s = width / W (and
        likewise for y), so the same ray lands on the same image content.
        """
        sx, sy = width / self.width, height / self.height
        params = self._resized_params(sx, sy)
        return type(self)(width=int(width), height=int(height), **params)

    def max_fov_deg(self) -> float:
        """Widest full FOV (degrees) this model supports with these parameters.

        The limit of the model's invertible domain, independent of any ``fov_deg``
        the camera has (which is at most this). Models whose domain is open at the
        limit (pinhole: 180, stereographic: 360, ...) return the open bound.
        """
        return float(self._limit_deg(self._params()))

    def _params(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("width", "height")}

    def to_dict(self) -> dict:
        """The design.md JSON object; optional parameters that are unset are left out."""
        d = {"model": self.model}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v is None:
                continue
            if isinstance(v, tuple):
                v = list(v)
            d[f.name] = v
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> CameraModel:
        d = dict(d)
        model = d.pop("model", cls.model)
        if cls is CameraModel:
            return camera_from_dict({"model": model, **d})
        _require(model == cls.model, cls.model, f"'model' is {model!r}")
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(names))
        _require(not unknown, cls.model, f"unknown keys {unknown} (known: {sorted(names)})")
        missing = sorted(
            n
            for n, f in names.items()
            if n not in d and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        )
        _require(not missing, cls.model, f"missing keys {missing}")
        kw = {}
        for n, v in d.items():
            ftype = str(names[n].type)
            if n in ("width", "height"):
                _require(
                    isinstance(v, int) and not isinstance(v, bool), cls.model, f"{n} must be an integer, got {v!r}"
                )
                kw[n] = v
            elif "tuple" in ftype:
                ok = (
                    isinstance(v, list)
                    and len(v) > 0
                    and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
                )
                _require(ok, cls.model, f"{n} must be a non-empty list of numbers, got {v!r}")
                kw[n] = tuple(float(x) for x in v)
            elif v is None and "None" in ftype:
                kw[n] = None
            else:
                _require(
                    isinstance(v, (int, float)) and not isinstance(v, bool),
                    cls.model,
                    f"{n} must be a number, got {v!r}",
                )
                kw[n] = float(v)
        return cls(**kw)


# -- the registry ------------------------------------------------------------------

MODELS: dict[str, type[CameraModel]] = {}
"""JSON model name -> camera class, filled by :func:`register` as the model modules load."""

FISHEYE_DEFAULTS: dict[str, dict] = {}
"""Model parameters :func:`~hybridpoint.geometry.cameras.fisheye_like` uses unless given
(each class's ``fisheye_defaults``): an equidistant-like Kannala-Brandt (all k zero),
MEI with xi = 1 and no distortion (then rho = tan(theta / 2), stereographic), and a
double sphere with xi = -0.2, alpha = 0.6 (full FOV up to 244.0 degrees)."""


def register(cls: type[CameraModel]) -> type[CameraModel]:
    """Class decorator: make ``cls`` the model of JSON name ``cls.model``."""
    if not cls.model:
        raise ValueError(f"{cls.__name__}: a registered camera model needs a non-empty 'model' name")
    if MODELS.get(cls.model, cls) is not cls:
        raise ValueError(
            f"camera model {cls.model!r} is registered twice ({MODELS[cls.model].__name__}, {cls.__name__})"
        )
    MODELS[cls.model] = cls
    if cls.fisheye_defaults:
        FISHEYE_DEFAULTS[cls.model] = dict(cls.fisheye_defaults)
    return cls


def camera_from_dict(d: dict) -> CameraModel:
    """The camera of a design.md JSON object, of the registered model its ``model`` key names."""
    if not isinstance(d, dict) or "model" not in d:
        raise CameraError("camera JSON: expected an object with a 'model' key")
    cls = MODELS.get(d["model"])
    if cls is None:
        raise CameraError(f"camera JSON: unknown model {d['model']!r} (known: {', '.join(sorted(MODELS))})")
    return cls.from_dict(d)
