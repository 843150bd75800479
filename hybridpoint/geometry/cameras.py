"""Camera models: project / unproject over any leading shape, JSON round trip, resizing.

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

Models (JSON names and parameters of design.md): ``pinhole``; ``equidistant``,
``equisolid``, ``stereographic``, ``orthographic``; ``kannala_brandt`` (OpenCV
fisheye); ``mei`` (unified, camodocal / KITTI-360); ``double_sphere`` (Usenko et al.
2018); ``ocam`` (Scaramuzza / OCamCalib). Readers: :func:`read_ocam_calib`,
:func:`read_kitti360_yaml`, :func:`load_camera` (dispatches on the file's content).
Helpers: ``camera.max_fov_deg()``, :func:`fov_limit_deg`, :func:`fisheye_like`.
"""

from __future__ import annotations

import abc
import dataclasses
import json
import math
import re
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


def _theta_of(rays: np.ndarray) -> np.ndarray:
    """Angle (rad) of unit rays (..., 3) off +z, accurate near the axis too."""
    return np.arctan2(np.hypot(rays[..., 0], rays[..., 1]), rays[..., 2])


def _radial_rays(mx: np.ndarray, my: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Unit rays at angle ``theta`` off +z in the azimuth of (mx, my); the axis at r = 0."""
    r = np.hypot(mx, my)
    safe = np.where(r > 0, r, 1.0)
    s = np.sin(theta)
    return np.stack([np.where(r > 0, mx / safe, 0.0) * s, np.where(r > 0, my / safe, 0.0) * s, np.cos(theta)], axis=-1)


def _radial_pixels(rays: np.ndarray, r: np.ndarray, fx, fy, cx, cy) -> np.ndarray:
    """Pixels at normalised radius ``r`` in the azimuth of each ray; the centre on the axis."""
    rxy = np.hypot(rays[..., 0], rays[..., 1])
    safe = np.where(rxy > 0, rxy, 1.0)
    ux = np.where(rxy > 0, rays[..., 0] / safe, 0.0)
    uy = np.where(rxy > 0, rays[..., 1] / safe, 0.0)
    return np.stack([fx * r * ux + cx, fy * r * uy + cy], axis=-1)


def _first_nonpositive(values: np.ndarray, grid: np.ndarray, default: float) -> float:
    """The grid value just before ``values`` first drops to <= 0 (``default`` if never)."""
    bad = np.nonzero(values <= 0)[0]
    if bad.size == 0:
        return default
    return float(grid[max(bad[0] - 1, 0)])


@dataclass(frozen=True)
class CameraModel(abc.ABC):
    """Base class. Subclasses are frozen dataclasses whose fields are the JSON keys."""

    model: ClassVar[str] = ""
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


@dataclass(frozen=True)
class Pinhole(CameraModel):
    """x = fx X/Z + cx, y = fy Y/Z + cy; valid for Z > 0."""

    model: ClassVar[str] = "pinhole"
    fx: float
    fy: float
    cx: float
    cy: float

    def _validate(self):
        _check_focal(self.model, self.fx, self.fy)

    @classmethod
    def _limit_deg(cls, params):
        return 180.0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @classmethod
    def from_K(cls, K, width: int, height: int) -> Pinhole:
        K = np.asarray(K, dtype=np.float64)
        return cls(
            width=width, height=height, fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2])
        )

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
        return _fx_resized(self, sx, sy)


@dataclass(frozen=True)
class _RadialFisheye(CameraModel):
    """Central fisheye with r = g(theta) on the unit-focal image plane: x = fx r cos(phi) + cx.

    Subclasses give ``_r(theta)``, its inverse ``_theta(r) -> (theta, ok)`` and
    ``_fov_limit`` (the largest full FOV for which g is invertible; open bound
    where ``_fov_limit_strict``).
    """

    _fov_limit: ClassVar[float] = 360.0
    _fov_limit_strict: ClassVar[bool] = False
    fx: float
    fy: float
    cx: float
    cy: float
    fov_deg: float

    def _validate(self):
        _check_focal(self.model, self.fx, self.fy)
        _check_fov(self.model, self.fov_deg, self._fov_limit, self._fov_limit_strict)

    @classmethod
    def _limit_deg(cls, params):
        return cls._fov_limit

    @abc.abstractmethod
    def _r(self, theta):
        """Image-plane radius at unit focal length of a ray theta off the axis."""

    @abc.abstractmethod
    def _theta(self, r):
        """Inverse of ``_r``: (theta, valid) for radius r."""

    def _project(self, rays):
        theta = _theta_of(rays)
        px = _radial_pixels(rays, self._r(theta), self.fx, self.fy, self.cx, self.cy)
        return px, theta <= math.radians(self.fov_deg) / 2 + 1e-12

    def _unproject(self, pixels):
        mx = (pixels[..., 0] - self.cx) / self.fx
        my = (pixels[..., 1] - self.cy) / self.fy
        theta, ok = self._theta(np.hypot(mx, my))
        return _radial_rays(mx, my, theta), ok & (theta <= math.radians(self.fov_deg) / 2 + 1e-12)

    def _resized_params(self, sx, sy):
        return dict(_fx_resized(self, sx, sy), fov_deg=self.fov_deg)

    def _radius(self, theta: float) -> float:
        return float(self._r(np.float64(theta)))


@dataclass(frozen=True)
class Equidistant(_RadialFisheye):
    """r = theta (the ideal f-theta lens); full FOV up to 360 degrees."""

    model: ClassVar[str] = "equidistant"
    _fov_limit: ClassVar[float] = 360.0

    def _r(self, theta):
        return theta

    def _theta(self, r):
        return r, r <= math.pi


@dataclass(frozen=True)
class Equisolid(_RadialFisheye):
    """r = 2 sin(theta / 2) (equal-area); full FOV up to 360 degrees."""

    model: ClassVar[str] = "equisolid"
    _fov_limit: ClassVar[float] = 360.0

    def _r(self, theta):
        return 2.0 * np.sin(theta / 2)

    def _theta(self, r):
        return 2.0 * np.arcsin(np.minimum(r / 2, 1.0)), r <= 2.0


@dataclass(frozen=True)
class Stereographic(_RadialFisheye):
    """r = 2 tan(theta / 2) (conformal); full FOV below 360 degrees."""

    model: ClassVar[str] = "stereographic"
    _fov_limit: ClassVar[float] = 360.0
    _fov_limit_strict: ClassVar[bool] = True

    def _r(self, theta):
        return 2.0 * np.tan(theta / 2)

    def _theta(self, r):
        return 2.0 * np.arctan(r / 2), np.ones(np.shape(r), dtype=bool)


@dataclass(frozen=True)
class Orthographic(_RadialFisheye):
    """r = sin(theta); full FOV up to 180 degrees."""

    model: ClassVar[str] = "orthographic"
    _fov_limit: ClassVar[float] = 180.0

    def _r(self, theta):
        return np.sin(theta)

    def _theta(self, r):
        return np.arcsin(np.minimum(r, 1.0)), r <= 1.0


def _kb_poly(theta, k):
    t2 = theta * theta
    return theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))


def _kb_deriv(theta, k):
    t2 = theta * theta
    return 1 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))


# dense enough that a turning point of an 8th-degree polynomial cannot hide between samples
_MONO_SAMPLES = 20001


@dataclass(frozen=True)
class KannalaBrandt(_RadialFisheye):
    """OpenCV fisheye: r = theta_d = theta (1 + k1 t^2 + k2 t^4 + k3 t^6 + k4 t^8), t = theta.

    Unlike ``cv2.fisheye`` (which works on X/Z and so stops at 90 degrees), theta is
    the ray's angle off +z, so the model holds up to ``fov_deg`` / 2 beyond 90
    degrees. theta_d must increase on [0, fov_deg / 2] (checked on construction);
    unproject solves theta_d(theta) = r by safeguarded Newton steps.
    """

    model: ClassVar[str] = "kannala_brandt"
    k1: float
    k2: float
    k3: float
    k4: float

    @property
    def k(self) -> tuple[float, float, float, float]:
        return (self.k1, self.k2, self.k3, self.k4)

    @classmethod
    def _limit_deg(cls, params):
        k = [params.get(n, 0.0) for n in ("k1", "k2", "k3", "k4")]
        grid = np.linspace(0.0, math.pi, _MONO_SAMPLES)
        return math.degrees(2 * _first_nonpositive(_kb_deriv(grid, k), grid, math.pi))

    def _validate(self):
        _check_focal(self.model, self.fx, self.fy)
        _check_fov(self.model, self.fov_deg, 360.0)
        half = math.radians(self.fov_deg) / 2
        grid = np.linspace(0.0, half, _MONO_SAMPLES)
        d = _kb_deriv(grid, self.k)
        if np.any(d <= 0):
            bad = math.degrees(grid[np.nonzero(d <= 0)[0][0]])
            raise CameraError(
                f"{self.model} camera: theta_d(theta) is not monotonic over [0, fov_deg/2] "
                f"(it stops increasing at {bad:.2f} degrees, fov_deg/2 = {self.fov_deg / 2:g}); "
                f"reduce fov_deg or fix k1..k4"
            )

    def _r(self, theta):
        return _kb_poly(theta, self.k)

    def _theta(self, r):
        tmax = math.radians(self.fov_deg) / 2
        rmax = float(_kb_poly(np.float64(tmax), self.k))
        target = np.clip(r, 0.0, rmax)  # beyond rmax: invalid; solving for rmax keeps the loop short
        lo, hi = np.zeros_like(r), np.full_like(r, tmax)
        t = np.clip(r, 0.0, tmax)
        for _ in range(40):
            f = _kb_poly(t, self.k) - target
            if np.all(np.abs(f) <= 1e-15 * (1 + target)):
                break
            # keep a bracket so a Newton step that leaves it falls back to bisection
            lo = np.where(f < 0, t, lo)
            hi = np.where(f > 0, t, hi)
            step = t - f / _kb_deriv(t, self.k)
            t = np.where((step >= lo) & (step <= hi), step, 0.5 * (lo + hi))
        return t, r <= rmax * (1 + 1e-12)

    def _resized_params(self, sx, sy):
        return dict(_fx_resized(self, sx, sy), fov_deg=self.fov_deg, k1=self.k1, k2=self.k2, k3=self.k3, k4=self.k4)


# -- unified / MEI ----------------------------------------------------------------


def _mei_rho(theta, xi):
    """Undistorted normalised radius of a ray at angle theta: sin / (cos + xi)."""
    return np.sin(theta) / (np.cos(theta) + xi)


def _mei_lift(mx, my, xi):
    """camodocal CataCamera::liftProjective's closed form: undistorted m -> ray (not unit)."""
    rho2 = mx * mx + my * my
    if xi == 1.0:
        lam = 2.0 / (rho2 + 1.0)
        return np.stack([lam * mx, lam * my, lam - 1.0], axis=-1)
    z = 1.0 - xi * (rho2 + 1.0) / (xi + np.sqrt(1.0 + (1.0 - xi * xi) * rho2))
    return np.stack([mx, my, z], axis=-1)


def _mei_limits(xi, k1, k2):
    """(theta_domain, rho_domain, rho_mono): where the sphere->plane map and the radial
    distortion stop being invertible (inf where they never do)."""
    if xi > 1:
        # the radius sin/(cos + xi) peaks where cos = -1/xi
        theta_dom, rho_dom = math.acos(-1.0 / xi), 1.0 / math.sqrt(xi * xi - 1.0)
    else:
        theta_dom, rho_dom = math.acos(-xi), math.inf
    # d/drho [rho (1 + k1 rho^2 + k2 rho^4)] = 1 + 3 k1 s + 5 k2 s^2, s = rho^2
    roots = np.roots([5 * k2, 3 * k1, 1.0]) if (k1 or k2) else np.array([])
    pos = [r.real for r in np.atleast_1d(roots) if abs(r.imag) < 1e-12 and r.real > 0]
    rho_mono = math.sqrt(min(pos)) if pos else math.inf
    return theta_dom, rho_dom, rho_mono


def _mei_theta_at(rho, xi):
    if math.isinf(rho):
        return math.acos(-xi) if xi <= 1 else math.acos(-1.0 / xi)
    r = _mei_lift(np.float64(rho), np.float64(0.0), xi)
    return float(math.atan2(r[0], r[2]))


@dataclass(frozen=True)
class Mei(CameraModel):
    """Unified (MEI) model as in camodocal's CataCamera and the KITTI-360 devkit.

    Project: Xs = X / |X|, m = (Xs_x, Xs_y) / (Xs_z + xi), radial-tangential
    distortion m_d = m + d(m) with d = (mx (k1 rho^2 + k2 rho^4) + 2 p1 mx my + p2 (rho^2 + 2 mx^2),
    my (k1 rho^2 + k2 rho^4) + 2 p2 mx my + p1 (rho^2 + 2 my^2)), then
    u = gamma1 m_dx + u0, v = gamma2 m_dy + v0.
    Domain: Xs_z > -xi for xi <= 1, Xs_z >= -1/xi for xi > 1 (where the radius
    peaks), and rho below the first turning point of the radial distortion; and
    theta <= fov_deg / 2 when ``fov_deg`` is given. Unproject: Newton steps on the
    distortion (camodocal iterates m_u = m_d - d(m_u) 8 times, which is not exact for
    strong k2 as in KITTI-360), then camodocal's closed-form lifting.
    """

    model: ClassVar[str] = "mei"
    xi: float
    k1: float
    k2: float
    p1: float
    p2: float
    gamma1: float
    gamma2: float
    u0: float
    v0: float
    fov_deg: float | None = None

    @classmethod
    def _limit_deg(cls, params):
        xi, k1, k2 = params["xi"], params.get("k1", 0.0), params.get("k2", 0.0)
        _require(xi >= 0, cls.model, f"xi must be >= 0, got {xi:g}")
        theta_dom, rho_dom, rho_mono = _mei_limits(xi, k1, k2)
        theta = theta_dom if rho_mono >= rho_dom else _mei_theta_at(rho_mono, xi)
        return math.degrees(2 * theta)

    def _validate(self):
        _check_focal(self.model, self.gamma1, self.gamma2, names="gamma1, gamma2")
        _require(self.xi >= 0, self.model, f"xi must be >= 0, got {self.xi:g}")
        theta_dom, rho_dom, rho_mono = _mei_limits(self.xi, self.k1, self.k2)
        open_bound = self.xi <= 1 and rho_mono >= rho_dom
        limit = self._limit_deg(self._params())
        if self.fov_deg is not None:
            if rho_mono < rho_dom and self.fov_deg > limit:
                raise CameraError(
                    f"{self.model} camera: the radial distortion (k1={self.k1:g}, k2={self.k2:g}) is not "
                    f"invertible up to fov_deg/2 = {self.fov_deg / 2:g} degrees (only up to {limit / 2:.4g})"
                )
            _check_fov(self.model, self.fov_deg, limit, strict=open_bound)
        theta_lim = math.radians(limit) / 2 if self.fov_deg is None else math.radians(self.fov_deg) / 2
        rho_lim = min(rho_dom, rho_mono)
        if self.fov_deg is not None:
            rho_lim = min(rho_lim, float(_mei_rho(theta_lim, self.xi)))
        object.__setattr__(self, "_theta_lim", theta_lim)
        object.__setattr__(self, "_rho_lim", rho_lim)
        object.__setattr__(self, "_open", open_bound and self.fov_deg is None)

    def _distortion(self, mx, my):
        mx2, my2, mxy = mx * mx, my * my, mx * my
        rho2 = mx2 + my2
        rad = self.k1 * rho2 + self.k2 * rho2 * rho2
        return (
            mx * rad + 2 * self.p1 * mxy + self.p2 * (rho2 + 2 * mx2),
            my * rad + 2 * self.p2 * mxy + self.p1 * (rho2 + 2 * my2),
        )

    def _project(self, rays):
        x, y, z = rays[..., 0], rays[..., 1], rays[..., 2]
        den = z + self.xi
        ok = den > 0
        den = np.where(ok, den, 1.0)
        mx, my = x / den, y / den
        dx, dy = self._distortion(mx, my)
        px = np.stack([self.gamma1 * (mx + dx) + self.u0, self.gamma2 * (my + dy) + self.v0], axis=-1)
        theta = _theta_of(rays)
        ok &= (theta < self._theta_lim) if self._open else (theta <= self._theta_lim + 1e-12)
        return px, ok

    def _undistort(self, mdx, mdy):
        """Solve m_u + d(m_u) = m_d by Newton steps -> (mx, my, converged); flat arrays.

        Only points that can lie in the domain are iterated (the distorted radius at
        rho_lim bounds them, with a margin for the tangential terms); the others keep
        the radial first guess and are marked invalid.
        """
        k1, k2, p1, p2 = self.k1, self.k2, self.p1, self.p2
        rho2 = mdx * mdx + mdy * mdy
        scale = 1 + k1 * rho2 + k2 * rho2 * rho2
        scale = np.where(scale > 0.1, scale, 1.0)
        mx, my = mdx / scale, mdy / scale
        r = min(self._rho_lim, 1e6)
        bound = 1.1 * r * (1 + abs(k1) * r * r + abs(k2) * r**4) + 4 * (abs(p1) + abs(p2)) * r * r + 1e-9
        idx = np.nonzero(rho2 <= bound * bound)[0]
        ok = np.zeros(mdx.shape, dtype=bool)
        x, y, tx, ty = mx[idx], my[idx], mdx[idx], mdy[idx]
        for _ in range(30):
            dx, dy = self._distortion(x, y)
            fx, fy = x + dx - tx, y + dy - ty
            if np.all(np.hypot(fx, fy) <= 1e-15 * (1 + np.hypot(tx, ty))):
                break
            r2 = x * x + y * y
            rad = k1 * r2 + k2 * r2 * r2
            g = 2 * (k1 + 2 * k2 * r2)
            a = 1 + rad + x * x * g + 2 * p1 * y + 6 * p2 * x
            b = x * y * g + 2 * p1 * x + 2 * p2 * y
            d = 1 + rad + y * y * g + 2 * p2 * x + 6 * p1 * y
            det = a * d - b * b
            x, y = x - (d * fx - b * fy) / det, y - (a * fy - b * fx) / det
        dx, dy = self._distortion(x, y)
        ok[idx] = np.hypot(x + dx - tx, y + dy - ty) <= 1e-10 * (1 + np.hypot(tx, ty))
        mx[idx], my[idx] = x, y
        return mx, my, ok

    def _unproject(self, pixels):
        mdx = (pixels[..., 0] - self.u0) / self.gamma1
        mdy = (pixels[..., 1] - self.v0) / self.gamma2
        if self.k1 == self.k2 == self.p1 == self.p2 == 0.0:
            mx, my, ok = mdx, mdy, np.ones(mdx.shape, dtype=bool)
        else:
            shape = mdx.shape
            mx, my, ok = (a.reshape(shape) for a in self._undistort(mdx.ravel(), mdy.ravel()))
        rho = np.hypot(mx, my)
        rays = normalize(_mei_lift(mx, my, self.xi))
        ok &= (rho <= self._rho_lim * (1 + 1e-12)) & (_theta_of(rays) <= self._theta_lim + 1e-12)
        return rays, ok

    def _resized_params(self, sx, sy):
        return dict(
            xi=self.xi,
            k1=self.k1,
            k2=self.k2,
            p1=self.p1,
            p2=self.p2,
            gamma1=self.gamma1 * sx,
            gamma2=self.gamma2 * sy,
            u0=(self.u0 + 0.5) * sx - 0.5,
            v0=(self.v0 + 0.5) * sy - 0.5,
            fov_deg=self.fov_deg,
        )


# -- double sphere ---------------------------------------------------------------


def _ds_w2(xi, alpha):
    w1 = alpha / (1 - alpha) if alpha <= 0.5 else (1 - alpha) / alpha
    return (w1 + xi) / math.sqrt(2 * w1 * xi + xi * xi + 1)


@dataclass(frozen=True)
class DoubleSphere(CameraModel):
    """Double sphere (Usenko, Demmel, Cremers, 3DV 2018), with fx fy cx cy xi alpha.

    d1 = |X|, d2 = |(x, y, xi d1 + z)|, u = fx x / (alpha d2 + (1 - alpha)(xi d1 + z)) + cx.
    Domain (paper eq. 45): z > -w2 d1 with w1 = alpha / (1 - alpha) if alpha <= 0.5
    else (1 - alpha) / alpha, w2 = (w1 + xi) / sqrt(2 w1 xi + xi^2 + 1); unproject
    needs r^2 <= 1 / (2 alpha - 1) when alpha > 0.5. xi in [-1, 1], alpha in [0, 1].
    """

    model: ClassVar[str] = "double_sphere"
    fx: float
    fy: float
    cx: float
    cy: float
    xi: float
    alpha: float
    fov_deg: float | None = None

    @classmethod
    def _limit_deg(cls, params):
        xi, alpha = params["xi"], params["alpha"]
        _require(-1 <= xi <= 1, cls.model, f"xi must be in [-1, 1], got {xi:g}")
        _require(0 <= alpha <= 1, cls.model, f"alpha must be in [0, 1], got {alpha:g}")
        return math.degrees(2 * math.acos(-_ds_w2(xi, alpha)))

    def _validate(self):
        _check_focal(self.model, self.fx, self.fy)
        limit = self._limit_deg(self._params())
        if self.fov_deg is not None:
            _check_fov(self.model, self.fov_deg, limit, strict=True)
        object.__setattr__(self, "_w2", _ds_w2(self.xi, self.alpha))

    def _project(self, rays):
        x, y, z = rays[..., 0], rays[..., 1], rays[..., 2]
        xi, a = self.xi, self.alpha
        zz = xi + z  # d1 = 1 for unit rays
        d2 = np.sqrt(x * x + y * y + zz * zz)
        den = a * d2 + (1 - a) * zz
        ok = (z > -self._w2) & (den > 0)
        den = np.where(den > 0, den, 1.0)
        px = np.stack([self.fx * x / den + self.cx, self.fy * y / den + self.cy], axis=-1)
        if self.fov_deg is not None:
            ok &= _theta_of(rays) <= math.radians(self.fov_deg) / 2 + 1e-12
        return px, ok

    def _unproject(self, pixels):
        xi, a = self.xi, self.alpha
        mx = (pixels[..., 0] - self.cx) / self.fx
        my = (pixels[..., 1] - self.cy) / self.fy
        r2 = mx * mx + my * my
        ok = np.ones(r2.shape, dtype=bool) if a <= 0.5 else r2 <= 1.0 / (2 * a - 1)
        mz = (1 - a * a * r2) / (a * np.sqrt(np.maximum(1 - (2 * a - 1) * r2, 0.0)) + 1 - a)
        k = (mz * xi + np.sqrt(mz * mz + (1 - xi * xi) * r2)) / (mz * mz + r2)
        rays = normalize(np.stack([k * mx, k * my, k * mz - xi], axis=-1))
        ok &= rays[..., 2] > -self._w2 - 1e-12
        if self.fov_deg is not None:
            ok &= _theta_of(rays) <= math.radians(self.fov_deg) / 2 + 1e-12
        return rays, ok

    def _resized_params(self, sx, sy):
        return dict(_fx_resized(self, sx, sy), xi=self.xi, alpha=self.alpha, fov_deg=self.fov_deg)


# -- Scaramuzza / OCamCalib ---------------------------------------------------------

# invpol is a fit of the inverse of pol; beyond the radius where the two disagree by
# more than this (pixels), world2cam no longer inverts cam2world, so rays are invalid.
OCAM_INVPOL_TOL_PX = 0.1


@dataclass(frozen=True)
class OCam(CameraModel):
    """Scaramuzza's omnidirectional model, exactly as OCamCalib's cam2world / world2cam.

    OCamCalib works in (row, column): a pixel m = (row, col) = (y, x) here, the
    centre (xc, yc) = (row, col), and [row - xc; col - yc] = [c d; e 1] [p0; p1].
    cam2world: rho = |p|, its 3D point is (p0, p1, pol(rho)) with
    pol(rho) = sum pol[i] rho^i. world2cam: theta_o = atan(Z_o / |(X_o, Y_o)|),
    rho = sum invpol[i] theta_o^i, p = (X_o, Y_o) rho / |(X_o, Y_o)|.
    OCamCalib's frame has x along rows, y along columns and z pointing away from the
    scene (pol[0] < 0), so our ray (x right, y down, z forward) is (Y_o, X_o, -Z_o).
    Domain: rho up to the farthest image corner, while the ray's angle increases with
    rho and invpol inverts pol within ``OCAM_INVPOL_TOL_PX``.
    """

    model: ClassVar[str] = "ocam"
    pol: tuple[float, ...]
    invpol: tuple[float, ...]
    xc: float
    yc: float
    c: float
    d: float
    e: float

    @classmethod
    def _limit_deg(cls, params):
        return cls(**params).max_fov_deg()

    def max_fov_deg(self) -> float:
        return math.degrees(2 * self._theta_lim)

    def _validate(self):
        _require(len(self.pol) >= 1 and len(self.invpol) >= 1, self.model, "pol and invpol must be non-empty")
        _require(
            self.pol[0] < 0,
            self.model,
            f"pol[0] must be negative (OCamCalib's z points away from the scene), got {self.pol[0]:g}",
        )
        det = self.c - self.d * self.e
        _require(abs(det) > 1e-9, self.model, f"the affine matrix [c d; e 1] is singular (c - d e = {det:g})")
        # farthest image corner in the affine-corrected plane
        corners = np.array(
            [[-0.5, -0.5], [-0.5, self.width - 0.5], [self.height - 0.5, -0.5], [self.height - 0.5, self.width - 0.5]]
        )
        p = self._to_plane(corners[:, 0], corners[:, 1])
        rho_corner = float(np.max(np.hypot(*p)))
        rho = np.linspace(0.0, rho_corner, 8193)
        with np.errstate(all="ignore"):
            theta = np.arctan2(rho, -self._pol(rho))
            inv = self._invpol(np.arctan(self._pol(rho[1:]) / rho[1:]))
        err = np.concatenate([[0.0], np.abs(inv - rho[1:])])
        mono = np.concatenate([[1.0], np.diff(theta)])
        good = (mono > 0) & (err <= OCAM_INVPOL_TOL_PX)
        bad = np.nonzero(~good)[0]
        last = bad[0] - 1 if bad.size else rho.size - 1
        _require(last > 0, self.model, "invpol does not invert pol near the centre (is this an OCamCalib calibration?)")
        object.__setattr__(self, "_rho_lim", float(rho[last]))
        object.__setattr__(self, "_theta_lim", float(theta[last]))

    def _pol(self, rho):
        return np.polynomial.polynomial.polyval(rho, self.pol)

    def _invpol(self, t):
        return np.polynomial.polynomial.polyval(t, self.invpol)

    def _to_plane(self, row, col):
        det = self.c - self.d * self.e
        dr, dc = row - self.xc, col - self.yc
        return (dr - self.d * dc) / det, (-self.e * dr + self.c * dc) / det

    def _unproject(self, pixels):
        p0, p1 = self._to_plane(pixels[..., 1], pixels[..., 0])
        rho = np.hypot(p0, p1)
        zo = self._pol(rho)
        rays = normalize(np.stack([p1, p0, -zo], axis=-1))
        return rays, rho <= self._rho_lim

    def _project(self, rays):
        xo, yo, zo = rays[..., 1], rays[..., 0], -rays[..., 2]
        n = np.hypot(xo, yo)
        safe = np.where(n > 0, n, 1.0)
        rho = self._invpol(np.arctan(zo / safe))
        p0, p1 = np.where(n > 0, xo / safe * rho, 0.0), np.where(n > 0, yo / safe * rho, 0.0)
        row = p0 * self.c + p1 * self.d + self.xc
        col = p0 * self.e + p1 + self.yc
        return np.stack([col, row], axis=-1), _theta_of(rays) <= self._theta_lim

    def _resized_params(self, sx, sy):
        # rows scale by sy, columns by sx: diag(sy, sx) [c d; e 1] = [c' d'; e' 1] * sx
        # with c' = c sy/sx, d' = d sy/sx, e' = e, and the plane point p scales by sx.
        k = sx
        return dict(
            pol=tuple(a * k ** (1 - i) for i, a in enumerate(self.pol)),
            invpol=tuple(a * k for a in self.invpol),
            xc=(self.xc + 0.5) * sy - 0.5,
            yc=(self.yc + 0.5) * sx - 0.5,
            c=self.c * sy / sx,
            d=self.d * sy / sx,
            e=self.e,
        )


MODELS: dict[str, type[CameraModel]] = {
    c.model: c
    for c in (Pinhole, Equidistant, Equisolid, Stereographic, Orthographic, KannalaBrandt, Mei, DoubleSphere, OCam)
}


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
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise CameraError(f"camera JSON: not valid JSON ({e.msg} at line {e.lineno})") from None
    return camera_from_dict(d)


def save_camera(camera: CameraModel, path: str | Path) -> None:
    from ..io import write_json_atomic

    write_json_atomic(path, camera.to_dict())


# -- helpers for generators --------------------------------------------------------


def fov_limit_deg(model: str, **params) -> float:
    """Widest full FOV (degrees) that ``model`` supports with these parameters.

    ``params`` are the model's parameters other than fx/fy/cx/cy/fov_deg that the
    limit depends on (kannala_brandt: k1..k4; mei: xi, k1, k2; double_sphere: xi,
    alpha; ocam: the whole camera including width/height). Radial models and
    pinhole have fixed limits (pinhole, stereographic: open bounds 180 / 360).
    """
    cls = MODELS.get(model)
    if cls is None:
        raise CameraError(f"unknown camera model {model!r} (known: {', '.join(sorted(MODELS))})")
    return float(cls._limit_deg(params))


FISHEYE_DEFAULTS: dict[str, dict] = {
    "kannala_brandt": dict(k1=0.0, k2=0.0, k3=0.0, k4=0.0),
    "mei": dict(xi=1.0, k1=0.0, k2=0.0, p1=0.0, p2=0.0),
    "double_sphere": dict(xi=-0.2, alpha=0.6),
}
"""Model parameters :func:`fisheye_like` uses unless given: an equidistant-like
Kannala-Brandt (all k zero), MEI with xi = 1 and no distortion (then
rho = tan(theta / 2), stereographic), and a double sphere with xi = -0.2,
alpha = 0.6 (full FOV up to 244.0 degrees)."""


def fisheye_like(model: str, size, fov_deg: float, **params) -> CameraModel:
    """A centred camera of ``model`` whose ray at ``fov_deg`` / 2 touches the image border.

    Args:
        model: a name of :data:`MODELS` (not ``ocam``, which has no analytic form).
        size: ``S`` (square) or ``(width, height)``; the principal point is the image
            centre ((W - 1) / 2, (H - 1) / 2) and the image circle has radius
            min(W, H) / 2 pixels, so it touches the nearer pair of borders.
        fov_deg: full field of view; CameraError if beyond the model's limit.
        params: model parameters overriding :data:`FISHEYE_DEFAULTS`.
    Returns:
        The camera, with ``fov_deg`` set (also for mei / double_sphere) so that its
        valid region is exactly that circle. Focal lengths are equal (square pixels).
    """
    cls = MODELS.get(model)
    if cls is None or cls is OCam:
        known = ", ".join(sorted(m for m in MODELS if m != "ocam"))
        raise CameraError(f"fisheye_like: unsupported model {model!r} (known: {known})")
    w, h = (int(size), int(size)) if np.ndim(size) == 0 else (int(size[0]), int(size[1]))
    p = {**FISHEYE_DEFAULTS.get(model, {}), **params}
    limit = fov_limit_deg(model, **p)
    strict = cls in (Pinhole, Stereographic, DoubleSphere) or (cls is Mei and p["xi"] <= 1)
    _check_fov(model, float(fov_deg), limit, strict=strict)
    radius, half = min(w, h) / 2, math.radians(fov_deg) / 2
    cx, cy = (w - 1) / 2, (h - 1) / 2
    if cls is Pinhole:
        f = radius / math.tan(half)
        return Pinhole(width=w, height=h, fx=f, fy=f, cx=cx, cy=cy, **p)
    if cls is Mei:
        rho = float(_mei_rho(half, p["xi"]))
        rho_d = rho * (1 + p["k1"] * rho**2 + p["k2"] * rho**4)
        g = radius / rho_d
        return Mei(width=w, height=h, gamma1=g, gamma2=g, u0=cx, v0=cy, fov_deg=float(fov_deg), **p)
    if cls is DoubleSphere:
        probe = DoubleSphere(width=w, height=h, fx=1.0, fy=1.0, cx=0.0, cy=0.0, **p)
        r = float(probe._project(np.array([math.sin(half), 0.0, math.cos(half)]))[0][0])
        return DoubleSphere(width=w, height=h, fx=radius / r, fy=radius / r, cx=cx, cy=cy, fov_deg=float(fov_deg), **p)
    probe = cls(width=w, height=h, fx=1.0, fy=1.0, cx=0.0, cy=0.0, fov_deg=float(fov_deg), **p)
    f = radius / probe._radius(half)
    return cls(width=w, height=h, fx=f, fy=f, cx=cx, cy=cy, fov_deg=float(fov_deg), **p)


# -- calibration file readers ------------------------------------------------------

_NUM = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


def _numbers(path, header: str, lines: list[str]) -> list[float]:
    toks = " ".join(lines).split()
    bad = [t for t in toks if not _NUM.match(t)]
    if bad:
        raise CameraError(f"{path}: section '#{header}' holds a non-number {bad[0]!r}")
    return [float(t) for t in toks]


def read_ocam_calib(path: str | Path, width: int | None = None, height: int | None = None) -> OCam:
    """Read OCamCalib's ``calib_results.txt`` into an :class:`OCam` camera.

    Sections are found by their ``#`` headers (pol: "DIRECT mapping", invpol:
    "inverse mapping", "center", "affine", "image size"); others (e.g.
    pyomniunwarp's ROI and crop sections) are ignored. The polynomials start with
    their length. The image size comes from the file (height then width); where the
    file has none, ``width``/``height`` must be given; where both exist they must
    agree (use ``camera.resized`` for another size).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise CameraError(f"{path}: cannot read ({e.strerror})") from None
    sections: dict[str, list[str]] = {}
    current = None
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("#"):
            current = s[1:].strip()
            sections[current] = []
        elif s:
            if current is None:
                raise CameraError(f"{path}: not an OCamCalib calib_results.txt (text before the first '#' header)")
            sections[current].append(s)

    def find(*keys, required=True):
        for h in sections:
            if all(k.lower() in h.lower() for k in keys):
                return h, _numbers(path, h, sections[h])
        if required:
            raise CameraError(
                f"{path}: no '#... {' '.join(keys)} ...' section (is this an OCamCalib calib_results.txt?)"
            )
        return None, None

    def poly(keys):
        h, v = find(*keys)
        n = int(v[0]) if v and v[0] == int(v[0]) else -1
        if n < 1 or len(v) != n + 1:
            raise CameraError(
                f"{path}: section '#{h}' must hold its length and then that many coefficients, got {len(v)} numbers"
            )
        return tuple(v[1:])

    pol, invpol = poly(("direct", "mapping")), poly(("inverse", "mapping"))
    h, centre = find("center")
    if len(centre) != 2:
        raise CameraError(f"{path}: section '#{h}' must hold 2 numbers (row, column), got {len(centre)}")
    h, aff = find("affine")
    if len(aff) != 3:
        raise CameraError(f"{path}: section '#{h}' must hold 3 numbers (c, d, e), got {len(aff)}")
    h, sz = find("image size", required=False)
    if sz is not None:
        if len(sz) != 2 or any(v != int(v) or v <= 0 for v in sz):
            raise CameraError(f"{path}: section '#{h}' must hold 2 positive integers (height, width), got {sz}")
        fh, fw = int(sz[0]), int(sz[1])
        if (width is not None and width != fw) or (height is not None and height != fh):
            raise CameraError(
                f"{path}: the file's image size is {fw}x{fh}, not {width}x{height} "
                "(use camera.resized for another size)"
            )
        width, height = fw, fh
    if width is None or height is None:
        raise CameraError(f"{path}: no image size section; pass width and height")
    try:
        return OCam(
            width=int(width),
            height=int(height),
            pol=pol,
            invpol=invpol,
            xc=centre[0],
            yc=centre[1],
            c=aff[0],
            d=aff[1],
            e=aff[2],
        )
    except CameraError as e:
        raise CameraError(f"{path}: {e}") from None


def _parse_opencv_yaml(path, text: str) -> dict:
    """The subset of OpenCV FileStorage YAML that camodocal writes: nested maps of scalars."""
    lines = text.splitlines()
    if not lines or not lines[0].startswith("%YAML"):
        raise CameraError(f"{path}: not an OpenCV YAML file (first line must be %YAML:1.0)")
    root: dict = {}
    stack = [(-1, root)]
    for no, line in enumerate(lines[1:], start=2):
        s = line.split("#", 1)[0].rstrip()
        if not s.strip() or s.strip() == "---":
            continue
        indent = len(s) - len(s.lstrip(" "))
        key, sep, value = s.strip().partition(":")
        if not sep or not key:
            raise CameraError(f"{path}: line {no}: expected 'key: value', got {line.strip()!r}")
        while stack[-1][0] >= indent:
            stack.pop()
        parent = stack[-1][1]
        value = value.strip()
        if not value:
            parent[key] = {}
            stack.append((indent, parent[key]))
        else:
            if value.startswith(("!!", "[", "{")):
                raise CameraError(f"{path}: line {no}: unsupported value {value!r}")
            parent[key] = float(value) if _NUM.match(value) else value.strip("\"'")
    return root


def read_kitti360_yaml(path: str | Path) -> Mei:
    """Read a KITTI-360 / camodocal MEI calibration (``image_02.yaml``) into :class:`Mei`.

    Expects ``model_type: MEI``, ``image_width``, ``image_height``,
    ``mirror_parameters: xi``, ``distortion_parameters: k1 k2 p1 p2`` and
    ``projection_parameters: gamma1 gamma2 u0 v0``; the first line is ``%YAML:1.0``
    (a ``---`` line after it is accepted).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise CameraError(f"{path}: cannot read ({e.strerror})") from None
    y = _parse_opencv_yaml(path, text)
    if str(y.get("model_type", "MEI")).upper() != "MEI":
        raise CameraError(f"{path}: model_type is {y['model_type']!r}, only MEI is supported")

    def get(section, key):
        v = (
            y.get(key)
            if section is None
            else (y.get(section) or {}).get(key)
            if isinstance(y.get(section, {}), dict)
            else None
        )
        if not isinstance(v, float):
            where = key if section is None else f"{section}.{key}"
            raise CameraError(f"{path}: missing or non-numeric {where}")
        return v

    w, h = get(None, "image_width"), get(None, "image_height")
    if w != int(w) or h != int(h):
        raise CameraError(f"{path}: image_width/image_height must be integers, got {w:g}, {h:g}")
    params = dict(xi=get("mirror_parameters", "xi"))
    params.update({k: get("distortion_parameters", k) for k in ("k1", "k2", "p1", "p2")})
    params.update({k: get("projection_parameters", k) for k in ("gamma1", "gamma2", "u0", "v0")})
    try:
        return Mei(width=int(w), height=int(h), **params)
    except CameraError as e:
        raise CameraError(f"{path}: {e}") from None


def load_camera(path: str | Path, width: int | None = None, height: int | None = None) -> CameraModel:
    """Load a camera file, recognised by its content: camera JSON (``{``), KITTI-360 /
    OpenCV YAML (``%YAML``), or OCamCalib ``calib_results.txt`` (``#`` sections;
    ``width``/``height`` only for files without an image size section)."""
    path = Path(path)
    try:
        head = path.read_text(encoding="utf-8", errors="replace").lstrip()[:200]
    except OSError as e:
        raise CameraError(f"{path}: cannot read ({e.strerror or e})") from None
    if head.startswith("{"):
        from ..io import read_json

        try:
            return camera_from_dict(read_json(path))
        except CameraError as e:
            raise CameraError(f"{path}: {e}") from None
    if head.startswith("%YAML"):
        return read_kitti360_yaml(path)
    if head.startswith("#"):
        return read_ocam_calib(path, width, height)
    raise CameraError(
        f"{path}: not a camera file (expected camera JSON, a %YAML KITTI-360 file or OCamCalib calib_results.txt)"
    )
