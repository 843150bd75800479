"""Kannala-Brandt (OpenCV fisheye): the radial family with an odd 9th-degree polynomial theta_d(theta).

theta is the ray's angle off +z (not atan of X/Z as in cv2.fisheye), so the model holds
beyond 90 degrees; construction checks that theta_d increases up to fov_deg / 2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .base import CameraError, _check_focal, _check_fov, _first_nonpositive, _fx_resized, register
from .radial import _RadialFisheye


def _kb_poly(theta, k):
    t2 = theta * theta
    return theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))


def _kb_deriv(theta, k):
    t2 = theta * theta
    return 1 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))


# dense enough that a turning point of an 8th-degree polynomial cannot hide between samples
_MONO_SAMPLES = 20001


@register
@dataclass(frozen=True)
class KannalaBrandt(_RadialFisheye):
    """OpenCV fisheye: r = theta_d = theta (1 + k1 t^2 + k2 t^4 + k3 t^6 + k4 t^8), t = theta.

    Unlike ``cv2.fisheye`` (which works on X/Z and so stops at 90 degrees), theta is
    the ray's angle off +z, so the model holds up to ``fov_deg`` / 2 beyond 90
    degrees. theta_d must increase on [0, fov_deg / 2] (checked on construction);
    unproject solves theta_d(theta) = r by safeguarded Newton steps.
    """

    model: ClassVar[str] = "kannala_brandt"
    fisheye_defaults: ClassVar[dict] = dict(k1=0.0, k2=0.0, k3=0.0, k4=0.0)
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
