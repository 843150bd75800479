"""The double sphere model (Usenko, Demmel, Cremers, 3DV 2018): fx fy cx cy xi alpha, closed-form both ways."""

from __future__ import annotations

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
    _require,
    _theta_of,
    normalize,
    register,
)


def _ds_w2(xi, alpha):
    w1 = alpha / (1 - alpha) if alpha <= 0.5 else (1 - alpha) / alpha
    return (w1 + xi) / math.sqrt(2 * w1 * xi + xi * xi + 1)


@register
@dataclass(frozen=True)
class DoubleSphere(CameraModel):
    """Double sphere (Usenko, Demmel, Cremers, 3DV 2018), with fx fy cx cy xi alpha.

    d1 = |X|, d2 = |(x, y, xi d1 + z)|, u = fx x / (alpha d2 + (1 - alpha)(xi d1 + z)) + cx.
    Domain (paper eq. 45): z > -w2 d1 with w1 = alpha / (1 - alpha) if alpha <= 0.5
    else (1 - alpha) / alpha, w2 = (w1 + xi) / sqrt(2 w1 xi + xi^2 + 1); unproject
    needs r^2 <= 1 / (2 alpha - 1) when alpha > 0.5. xi in [-1, 1], alpha in [0, 1].
    """

    model: ClassVar[str] = "double_sphere"
    fisheye_defaults: ClassVar[dict] = dict(xi=-0.2, alpha=0.6)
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

    @classmethod
    def _fov_open(cls, params):
        return True

    @classmethod
    def _centred(cls, width, height, fov_deg, params):
        radius, half, cx, cy = _centred_circle(width, height, fov_deg)
        probe = cls(width=width, height=height, fx=1.0, fy=1.0, cx=0.0, cy=0.0, **params)
        r = float(probe._project(np.array([math.sin(half), 0.0, math.cos(half)]))[0][0])
        return cls(width=width, height=height, fx=radius / r, fy=radius / r, cx=cx, cy=cy, fov_deg=fov_deg, **params)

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
