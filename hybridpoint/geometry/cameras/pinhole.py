"""The pinhole camera (perspective views): x = fx X/Z + cx, y = fy Y/Z + cy, valid for Z > 0."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .base import CameraModel, _centred_circle, _check_focal, _fx_resized, normalize, register


@register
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

    @classmethod
    def _fov_open(cls, params):
        return True

    @classmethod
    def _centred(cls, width, height, fov_deg, params):
        radius, half, cx, cy = _centred_circle(width, height, fov_deg)
        f = radius / math.tan(half)
        return cls(width=width, height=height, fx=f, fy=f, cx=cx, cy=cy, **params)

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
