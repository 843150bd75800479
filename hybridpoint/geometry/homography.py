"""The hybrid homography between a fisheye image and a perspective view (paper sec. 4).

A fisheye pixel x1 with unit ray r = camera.unproject(x1) corresponds to the pixel

    x2 ~ K H r                       (paper eq. hybrid-homography2)

of a perspective view with intrinsics K (3, 3) and ray-space homography H (3, 3).
H is stored with the sign for which r = H^-1 K^-1 [x2, 1] points along the ray
(not against it), so ``H r`` has a positive third coordinate for every ray the view
sees. A real rig whose perspective camera is rotated by ``R_persp_from_fisheye``
(distant scene) is the special case H = R.

What H does to rays: H = identity with K a centred pinhole of field of view phi is
the pinhole view of FOV phi looking along the fisheye axis (+z). The paper's factors
H = H_R H_s H_k H_h H_T act on the normalised image plane of that view:

- ``H_T`` (tx, ty): the ray through the view's principal point becomes (-tx, -ty, 1),
  i.e. the view looks atan(|t|) off the fisheye axis (the image plane stays parallel
  to z = 1, so far off-axis views are oblique);
- ``H_h`` (hx, hy): projective shear, tilts the image plane (with h close to
  -t / (1 + |t|^2) and a matching H_s the view becomes a rotated pinhole);
- ``H_k`` (kx, ky) skew, ``H_s`` (sx, sy) zoom (> 1 zooms in), ``H_R`` (a) in-plane
  rotation about the principal point.

Parameters are the 9 values of design.md in this order: a (radians), sx, sy, kx, ky,
hx, hy, tx, ty.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from ..io import InputError
from .cameras import CameraModel
from .mapping import _inverse_KH, _unit
from .validity import (  # the masks and tables that the rejection sampling below checks views with
    _cell_mask,
    _cells_valid,
    _probe_homogeneous,
    _rounded_cell_mask,
    _view_table,
    orient_homography,
    table_valid,
)

PARAM_NAMES = ("a", "sx", "sy", "kx", "ky", "hx", "hy", "tx", "ty")


@dataclass(frozen=True)
class HomographyConfig:
    """Ranges (lo, hi) of the uniform draws of H = H_R H_s H_k H_h H_T and of K.

    The defaults keep the views natural (moderate zoom, skew and tilt) while the
    translation range reaches about 65 degrees off the fisheye axis at the corners of
    its square, and the projective shear tilts the view further out, so the
    periphery of a 185-degree fisheye is sampled too (the paper's point: interest
    points far off-axis, where fisheye distortion is strongest). Which draws survive
    depends on the camera: rejection keeps only views entirely inside its valid region.
    """

    rotation_deg: tuple[float, float] = (-30.0, 30.0)  # a, in-plane rotation (params store radians)
    scale_x: tuple[float, float] = (0.8, 1.25)  # sx, > 1 zooms in
    scale_y: tuple[float, float] = (0.8, 1.25)  # sy
    skew_x: tuple[float, float] = (-0.1, 0.1)  # kx
    skew_y: tuple[float, float] = (-0.1, 0.1)  # ky
    shear_x: tuple[float, float] = (-0.4, 0.4)  # hx, projective shear (tilt of the view plane)
    shear_y: tuple[float, float] = (-0.4, 0.4)  # hy
    trans_x: tuple[float, float] = (-1.5, 1.5)  # tx; the view's centre ray is (-tx, -ty, 1)
    trans_y: tuple[float, float] = (-1.5, 1.5)  # ty
    size: tuple[int, int] = (320, 320)  # (width, height) of the perspective view, pixels (paper: 320x320)
    fov_deg: tuple[float, float] = (80.0, 100.0)  # horizontal FOV of the centred pinhole K
    margin_px: float = 1.0  # every bilinear tap must lie this far inside the fisheye valid region
    max_tries: int = 200  # rejection sampling: draws per view before giving up
    table_step: int = 4  # remap table: exact projection every 4 px, Catmull-Rom between (~3e-3 px; 1 = every pixel)
    group_edges_deg: tuple[float, ...] = (30.0, 60.0)  # difficulty groups by the view axis' angle off the fisheye axis

    def validate(self) -> HomographyConfig:
        """InputError naming the first value out of range; else self."""
        for name in (
            "rotation_deg",
            "scale_x",
            "scale_y",
            "skew_x",
            "skew_y",
            "shear_x",
            "shear_y",
            "trans_x",
            "trans_y",
            "fov_deg",
        ):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise InputError(f"homography config: {name} must be a range (lo, hi) with lo <= hi, got {(lo, hi)}")
        if min(self.scale_x + self.scale_y) <= 0:
            raise InputError("homography config: scale ranges must be positive")
        if not (self.fov_deg[0] > 0 and self.fov_deg[1] < 180):
            raise InputError(f"homography config: fov_deg must lie in (0, 180), got {self.fov_deg}")
        w, h = self.size
        if w < 2 or h < 2:
            raise InputError(f"homography config: size must be at least 2x2, got {self.size}")
        if self.max_tries < 1:
            raise InputError("homography config: max_tries must be >= 1")
        if self.table_step not in (1, 2, 4, 8):
            raise InputError(f"homography config: table_step must be 1, 2, 4 or 8, got {self.table_step}")
        if list(self.group_edges_deg) != sorted(self.group_edges_deg):
            raise InputError("homography config: group_edges_deg must be increasing")
        return self

    def ranges(self) -> np.ndarray:
        """(9, 2) lo/hi of the parameters in PARAM_NAMES order (a in radians)."""
        r = [
            tuple(math.radians(v) for v in self.rotation_deg),
            self.scale_x,
            self.scale_y,
            self.skew_x,
            self.skew_y,
            self.shear_x,
            self.shear_y,
            self.trans_x,
            self.trans_y,
        ]
        return np.array(r, dtype=np.float64)


PRESETS: dict[str, HomographyConfig] = {
    "default": HomographyConfig(),
    # The paper's "extreme" homographies: large rotation, zoom, skew and tilt, and
    # look directions up to ~70 degrees off-axis along the diagonal.
    "extreme": HomographyConfig(
        rotation_deg=(-180.0, 180.0),
        scale_x=(0.5, 2.0),
        scale_y=(0.5, 2.0),
        skew_x=(-0.3, 0.3),
        skew_y=(-0.3, 0.3),
        shear_x=(-0.8, 0.8),
        shear_y=(-0.8, 0.8),
        trans_x=(-2.0, 2.0),
        trans_y=(-2.0, 2.0),
        fov_deg=(60.0, 120.0),
        max_tries=500,
    ),
}


def homography_preset(name: str) -> HomographyConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise InputError(f"homography preset {name!r}: unknown (known: {', '.join(PRESETS)})") from None


# -- composition --------------------------------------------------------------------


def compose_homography(params) -> np.ndarray:
    """H = H_R H_s H_k H_h H_T from params (..., 9) = a, sx, sy, kx, ky, hx, hy, tx, ty -> (..., 3, 3)."""
    p = np.asarray(params, dtype=np.float64)
    if p.shape[-1] != 9:
        raise ValueError(f"params: expected shape (..., 9), got {p.shape}")
    if p.ndim == 1:  # one draw: plain 3x3 products (the rejection sampler's hot path)
        a, sx, sy, kx, ky, hx, hy, tx, ty = p.tolist()
        c, s = math.cos(a), math.sin(a)
        return (
            np.array([[c, s, 0], [-s, c, 0], [0, 0, 1.0]])
            @ np.diag([sx, sy, 1.0])
            @ np.array([[1, kx, 0], [ky, 1, 0], [0, 0, 1.0]])
            @ np.array([[1, 0, 0], [0, 1, 0], [hx, hy, 1.0]])
            @ np.array([[1, 0, tx], [0, 1, ty], [0, 0, 1.0]])
        )
    a, sx, sy, kx, ky, hx, hy, tx, ty = np.moveaxis(p, -1, 0)
    one, zero = np.ones_like(a), np.zeros_like(a)

    def m(*rows):
        return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)

    c, s = np.cos(a), np.sin(a)
    HR = m((c, s, zero), (-s, c, zero), (zero, zero, one))
    Hs = m((sx, zero, zero), (zero, sy, zero), (zero, zero, one))
    Hk = m((one, kx, zero), (ky, one, zero), (zero, zero, one))
    Hh = m((one, zero, zero), (zero, one, zero), (hx, hy, one))
    HT = m((one, zero, tx), (zero, one, ty), (zero, zero, one))
    return HR @ Hs @ Hk @ Hh @ HT


@functools.lru_cache(maxsize=16)
def _ranges(cfg: HomographyConfig) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi - lo) of ``cfg.ranges()``, read-only (built once per config, not once per draw)."""
    r = cfg.ranges()
    lo, span = r[:, 0], r[:, 1] - r[:, 0]
    lo.setflags(write=False)
    span.setflags(write=False)
    return lo, span


def sample_params(rng: np.random.Generator, cfg: HomographyConfig) -> np.ndarray:
    """(9,) parameters, each uniform in its configured range (a in radians)."""
    try:
        lo, span = _ranges(cfg)
    except TypeError:  # a config with unhashable (list) ranges: built for this draw
        r = cfg.ranges()
        lo, span = r[:, 0], r[:, 1] - r[:, 0]
    return lo + span * rng.random(9)


def sample_homography(rng: np.random.Generator, cfg: HomographyConfig) -> tuple[np.ndarray, np.ndarray]:
    """One unconstrained draw: (H (3, 3), params (9,)). No validity check (see sample_view)."""
    params = sample_params(rng, cfg)
    return compose_homography(params), params


def perspective_K(fov_deg: float, size: tuple[int, int]) -> np.ndarray:
    """Centred square-pixel pinhole K (3, 3) of horizontal FOV ``fov_deg`` for a (w, h) image."""
    w, h = size
    f = (w / 2) / math.tan(math.radians(fov_deg) / 2)
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


# -- rejection sampling of valid views (validity.py has the masks and tables) -----------------


def sample_view(
    rng: np.random.Generator, camera: CameraModel, cfg: HomographyConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Draw (K (3, 3), H (3, 3), params (9,)) whose whole view lies inside the fisheye valid region.

    Each try draws the FOV of K and the 9 parameters uniformly from ``cfg``; H is
    ``compose_homography(params)`` up to the sign fixed by ``orient_homography``. A
    draw is kept only if every pixel of the (w, h) = cfg.size view has all four
    bilinear taps inside ``support_mask(camera, cfg.margin_px)``: a cheap probe of the
    border and a coarse interior grid first, then the whole remap table that renders
    the view (``view_table`` with ``cfg.table_step``, checked by ``table_valid``, which is
    at most one pixel stricter than the four-tap rule). Raises InputError after
    ``cfg.max_tries`` rejected draws.
    """
    K, H, params, _ = sample_view_table(rng, camera, cfg)
    return K, H, params


def sample_view_table(rng: np.random.Generator, camera: CameraModel, cfg: HomographyConfig):
    """``sample_view`` that also returns its remap table x1 (h, w, 2) float32 (fisheye pixels).

    The validity check runs on exactly this table, so rendering with it never samples
    outside the valid region.
    """
    probe = _probe_homogeneous(tuple(cfg.size))
    w, h = cfg.size
    cells = _cell_mask(camera, float(cfg.margin_px))
    rounded = _rounded_cell_mask(camera, float(cfg.margin_px))
    for _ in range(cfg.max_tries):
        fov = cfg.fov_deg[0] + (cfg.fov_deg[1] - cfg.fov_deg[0]) * rng.random()
        K = perspective_K(fov, cfg.size)
        H, params = sample_homography(rng, cfg)
        if abs(np.linalg.det(H)) < 1e-12:
            continue
        H = orient_homography(K, H)
        M = _inverse_KH(K, H)  # perspective_to_fisheye and view_table, sharing M and the probe's [x2, 1]
        x1, ok = camera.project(_unit(probe @ M.T))
        if not (ok.all() and _cells_valid(x1, cells).all()):
            continue
        x1 = _view_table(camera, M, cfg.size, cfg.table_step)
        # the whole table that renders the view, in one nearest-neighbour remap of the mask
        if table_valid(x1, rounded):
            return K, H, params, x1
    fov = getattr(camera, "fov_deg", None)
    raise InputError(
        f"homography config: no perspective view of size {w}x{h} drawn from the configured ranges "
        f"fits inside the valid region of the {camera.model} camera ({camera.width}x{camera.height}"
        f"{f', fov {fov:g} deg' if fov else ''}) in {cfg.max_tries} tries; "
        "narrow the translation/shear/FOV ranges or raise the zoom"
    )
