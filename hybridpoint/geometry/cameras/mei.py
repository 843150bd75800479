"""The unified (MEI) model of camodocal's CataCamera and the KITTI-360 devkit: a unit sphere
shifted by xi, then radial-tangential distortion (k1 k2 p1 p2) and gamma1 gamma2 u0 v0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .base import (
    CameraError,
    CameraModel,
    _centred_circle,
    _check_focal,
    _check_fov,
    _require,
    _theta_of,
    normalize,
    register,
)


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


@register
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
    fisheye_defaults: ClassVar[dict] = dict(xi=1.0, k1=0.0, k2=0.0, p1=0.0, p2=0.0)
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

    @classmethod
    def _fov_open(cls, params):
        return params["xi"] <= 1

    @classmethod
    def _centred(cls, width, height, fov_deg, params):
        radius, half, cx, cy = _centred_circle(width, height, fov_deg)
        rho = float(_mei_rho(half, params["xi"]))
        rho_d = rho * (1 + params["k1"] * rho**2 + params["k2"] * rho**4)
        g = radius / rho_d
        return cls(width=width, height=height, gamma1=g, gamma2=g, u0=cx, v0=cy, fov_deg=fov_deg, **params)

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
