"""Radial fisheye models r = g(theta): equidistant, equisolid, stereographic, orthographic.

:class:`_RadialFisheye` is the family's base (also of Kannala-Brandt, kannala_brandt.py):
fx fy cx cy fov_deg, a pixel at normalised radius g(theta) in the ray's azimuth. A new
radial model is a subclass giving ``_r``, ``_theta`` and ``_fov_limit``, decorated with
``@register``.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .base import (
    CameraModel,
    _centred_circle,
    _check_focal,
    _check_fov,
    _fx_resized,
    _radial_pixels,
    _radial_rays,
    _theta_of,
    register,
)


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

    @classmethod
    def _fov_open(cls, params):
        return cls._fov_limit_strict

    @classmethod
    def _centred(cls, width, height, fov_deg, params):
        radius, half, cx, cy = _centred_circle(width, height, fov_deg)
        probe = cls(width=width, height=height, fx=1.0, fy=1.0, cx=0.0, cy=0.0, fov_deg=fov_deg, **params)
        f = radius / probe._radius(half)
        return cls(width=width, height=height, fx=f, fy=f, cx=cx, cy=cy, fov_deg=fov_deg, **params)

    @abc.abstractmethod
    def _r(self, theta):
        """Image-plane radius at unit focal length of a ray theta off the axis."""

    @abc.abstractmethod
    def _theta(self, r):
        """Inverse of ``_r``: (theta, valid) for radius r."""

    def _project(self, rays):
        rxy = np.hypot(rays[..., 0], rays[..., 1])
        theta = _theta_of(rays, rxy)
        px = _radial_pixels(rays, self._r(theta), self.fx, self.fy, self.cx, self.cy, rxy)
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


@register
@dataclass(frozen=True)
class Equidistant(_RadialFisheye):
    """r = theta (the ideal f-theta lens); full FOV up to 360 degrees."""

    model: ClassVar[str] = "equidistant"
    _fov_limit: ClassVar[float] = 360.0

    def _r(self, theta):
        return theta

    def _theta(self, r):
        return r, r <= math.pi


@register
@dataclass(frozen=True)
class Equisolid(_RadialFisheye):
    """r = 2 sin(theta / 2) (equal-area); full FOV up to 360 degrees."""

    model: ClassVar[str] = "equisolid"
    _fov_limit: ClassVar[float] = 360.0

    def _r(self, theta):
        return 2.0 * np.sin(theta / 2)

    def _theta(self, r):
        return 2.0 * np.arcsin(np.minimum(r / 2, 1.0)), r <= 2.0


@register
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


@register
@dataclass(frozen=True)
class Orthographic(_RadialFisheye):
    """r = sin(theta); full FOV up to 180 degrees."""

    model: ClassVar[str] = "orthographic"
    _fov_limit: ClassVar[float] = 180.0

    def _r(self, theta):
        return np.sin(theta)

    def _theta(self, r):
        return np.arcsin(np.minimum(r, 1.0)), r <= 1.0
