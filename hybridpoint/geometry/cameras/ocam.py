"""Scaramuzza's omnidirectional model, exactly as OCamCalib's cam2world / world2cam (pol, invpol, affine).

It has no analytic inverse, so :func:`~hybridpoint.geometry.cameras.fisheye_like` does not
offer it; cameras come from calibration files (:func:`~hybridpoint.geometry.cameras.read_ocam_calib`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .base import CameraModel, _require, _theta_of, normalize, register

# invpol is a fit of the inverse of pol; beyond the radius where the two disagree by
# more than this (pixels), world2cam no longer inverts cam2world, so rays are invalid.
OCAM_INVPOL_TOL_PX = 0.1
# the domain (monotonic theta, invpol inverting pol) must reach min(width, height) / this
# from the centre (a fisheye image circle is at least that large)
MIN_DOMAIN_FRACTION = 4.0


@register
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
        # a calibration describes (nearly) the whole image circle; a domain that ends close to
        # the centre is a polynomial that turns back (theta stops increasing) or a wrong invpol
        need = min(self.width, self.height) / MIN_DOMAIN_FRACTION
        if rho[last] < need:
            why = (
                "theta(rho) stops increasing (pol is not monotonic)"
                if mono[last + 1] <= 0
                else f"invpol stops inverting pol (by more than {OCAM_INVPOL_TOL_PX} px)"
            )
            _require(
                False,
                self.model,
                f"{why} at {rho[last]:.1f} px from the centre, less than 1/{MIN_DOMAIN_FRACTION:g} of the "
                f"{self.width}x{self.height} image's short side ({need:g} px): is this the calibration of this camera?",
            )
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
