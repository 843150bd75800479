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
from .cameras.base import vector_norm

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

    def __post_init__(self):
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


# -- the mapping both ways ------------------------------------------------------------


def _homogeneous(x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 0 or x.shape[-1] != 2:
        raise ValueError(f"pixels: expected shape (..., 2), got {x.shape}")
    return np.concatenate([x, np.ones(x.shape[:-1] + (1,))], axis=-1)


def _in_size(x, size) -> np.ndarray:
    w, h = size
    return (x[..., 0] >= -0.5) & (x[..., 0] <= w - 0.5) & (x[..., 1] >= -0.5) & (x[..., 1] <= h - 0.5)


def fisheye_to_perspective(pixels, camera: CameraModel, K, H, size) -> tuple[np.ndarray, np.ndarray]:
    """Fisheye pixels (..., 2) -> perspective pixels x2 (..., 2) ~ K H r, and valid (...,).

    valid = the fisheye pixel sees a valid ray AND the ray is in front of the view
    (third coordinate of H r > 0) AND x2 lies inside the (w, h) = size image.
    """
    rays, ok = camera.unproject(pixels)
    q = rays @ (np.asarray(K, dtype=np.float64) @ np.asarray(H, dtype=np.float64)).T
    front = q[..., 2] > 1e-12
    x2 = q[..., :2] / np.where(front, q[..., 2], 1.0)[..., None]
    return x2, ok & front & _in_size(x2, size)


hybrid_homography = fisheye_to_perspective  # the paper's name for the mapping x1 -> x2


def _inverse_KH(K, H) -> np.ndarray:
    """M = (K H)^-1: a view pixel [x2, 1] -> its ray (up to scale)."""
    return np.linalg.inv(np.asarray(K, dtype=np.float64) @ np.asarray(H, dtype=np.float64))


def _unit(r: np.ndarray) -> np.ndarray:
    return r / vector_norm(r)


def perspective_rays(x2, K, H) -> np.ndarray:
    """Perspective pixels (..., 2) -> unit rays (..., 3) r ~ H^-1 K^-1 [x2, 1] (sign as stored)."""
    return _unit(_homogeneous(x2) @ _inverse_KH(K, H).T)


def perspective_to_fisheye(x2, camera: CameraModel, K, H) -> tuple[np.ndarray, np.ndarray]:
    """Perspective pixels (..., 2) -> fisheye pixels x1 = project(H^-1 K^-1 [x2, 1]), valid (...,)."""
    return camera.project(perspective_rays(x2, K, H))


def view_axis_angle_deg(K, H) -> np.ndarray:
    """Angle (degrees) between the view's principal ray H^-1 K^-1 [cx, cy, 1] and the fisheye axis +z.

    K, H: (..., 3, 3) -> (...,).
    """
    K = np.asarray(K, dtype=np.float64)
    H = np.asarray(H, dtype=np.float64)
    c = np.stack([K[..., 0, 2], K[..., 1, 2], np.ones(K.shape[:-2])], axis=-1)
    r = np.linalg.solve(K @ H, c[..., None])[..., 0]
    return np.degrees(np.arctan2(np.linalg.norm(r[..., :2], axis=-1), r[..., 2]))


def difficulty_group(angle_deg: float, edges=(30.0, 60.0), prefix: str = "axis") -> str:
    """Group label of a view axis angle: edges (30, 60) -> "axis<30", "axis 30-60", "axis>60".

    Data generation labels a fisheye image by its views' largest angle (prefix "axis");
    evaluation labels each view (prefix "view").
    """
    edges = list(edges)
    if not edges:
        return "all"
    if angle_deg < edges[0]:
        return f"{prefix}<{edges[0]:g}"
    for lo, hi in zip(edges, edges[1:]):
        if angle_deg < hi:
            return f"{prefix} {lo:g}-{hi:g}"
    return f"{prefix}>{edges[-1]:g}"


# -- rejection sampling ---------------------------------------------------------------


@functools.lru_cache(maxsize=16)
def support_mask(camera: CameraModel, margin_px: float = 1.0) -> np.ndarray:
    """(H, W) bool: fisheye pixels usable as bilinear taps, the valid mask eroded by margin_px."""
    import cv2

    mask = camera.valid_mask()
    r = int(math.ceil(margin_px))
    if r > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        # pixels outside the image count as invalid: pad with zeros before eroding
        mask = cv2.erode(mask.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
    mask.setflags(write=False)
    return mask


@functools.lru_cache(maxsize=16)
def _cell_mask(camera: CameraModel, margin_px: float) -> np.ndarray:
    """(H, W) bool: cell (x0, y0) has all four (clipped) taps x0..x0+1, y0..y0+1 in the support mask."""
    m = support_mask(camera, margin_px)
    right = np.concatenate([m[:, 1:], m[:, -1:]], axis=1)  # clipped like BORDER_REPLICATE
    c = m & right
    c = c & np.concatenate([c[1:], c[-1:]], axis=0)
    c.setflags(write=False)
    return c


@functools.lru_cache(maxsize=16)
def _rounded_cell_mask(camera: CameraModel, margin_px: float) -> np.ndarray:
    """(H, W) uint8, 255 where both cells x-1..x, y-1..y (clipped at 0) are in ``_cell_mask``.

    cv2.remap with INTER_NEAREST reads pixel round(x1) (half to even); floor(x1) is
    round(x1) or round(x1) - 1, so 255 at round(x1) guarantees the cell floor(x1)
    (and its four taps) valid, whichever way a tie rounds. One nearest-neighbour remap
    of this mask therefore checks a whole table (NaN and coordinates outside the image
    read the border value 0). It is stricter than ``_cells_valid`` by at most one pixel.
    """
    c = _cell_mask(camera, margin_px)
    n = c.copy()
    n[:, 1:] &= c[:, :-1]
    n[1:] &= n[:-1].copy()
    out = n.astype(np.uint8) * np.uint8(255)
    out.setflags(write=False)
    return out


def table_valid(x1: np.ndarray, rounded_cells: np.ndarray) -> bool:
    """True if every entry of the table x1 (h, w, 2) float32 has its cell in ``_rounded_cell_mask``."""
    import cv2

    seen = cv2.remap(
        rounded_cells, x1, None, interpolation=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )
    return bool(seen.min() == 255)


def taps_valid(x1, ok, mask: np.ndarray) -> np.ndarray:
    """True where projection ``ok`` and all four bilinear taps of x1 (..., 2) lie in ``mask``.

    Taps are floor(x1) and floor(x1) + 1 per axis, clipped to the image (cv2.remap with
    BORDER_REPLICATE samples the clipped pixels).
    """
    H, W = mask.shape
    fin = ok & np.all(np.isfinite(x1), axis=-1)
    x = np.where(fin, x1[..., 0], 0.0)
    y = np.where(fin, x1[..., 1], 0.0)
    x0 = np.clip(np.floor(x).astype(np.int64), 0, W - 1)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, H - 1)
    x1_ = np.minimum(x0 + 1, W - 1)
    y1_ = np.minimum(y0 + 1, H - 1)
    return fin & mask[y0, x0] & mask[y0, x1_] & mask[y1_, x0] & mask[y1_, x1_]


def _cells_valid(x1: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """``taps_valid`` via the cell mask (one lookup per pixel); NaN counts as invalid.

    If any pixel lies outside the image, only the inside test is returned (the callers
    reject the view when not ``.all()``, so the taps need not be looked up).
    """
    H, W = cells.shape
    x, y = x1[..., 0], x1[..., 1]
    inside = (x >= -0.5) & (x <= W - 0.5) & (y >= -0.5) & (y <= H - 0.5)  # False for NaN
    if not inside.all():
        return inside  # the view is rejected anyway; no need for the taps
    # floor for x >= -0.5 by truncation of x + 1, clipped to the image like BORDER_REPLICATE
    xi = np.minimum(np.maximum((x + 1).astype(np.intp) - 1, 0), W - 1)
    yi = np.minimum(np.maximum((y + 1).astype(np.intp) - 1, 0), H - 1)
    return cells.ravel()[yi * W + xi]


@functools.lru_cache(maxsize=16)
def _probe_points(size, step: int = 8, interior: int = 9) -> np.ndarray:
    """Points of a view checked before the full table: the border densely, the interior coarsely."""
    w, h = size
    xs = np.unique(np.r_[np.arange(0, w, step), w - 1]).astype(np.float64)
    ys = np.unique(np.r_[np.arange(0, h, step), h - 1]).astype(np.float64)
    border = np.concatenate(
        [
            np.stack([xs, np.zeros_like(xs)], -1),
            np.stack([xs, np.full_like(xs, h - 1)], -1),
            np.stack([np.zeros_like(ys), ys], -1),
            np.stack([np.full_like(ys, w - 1), ys], -1),
        ]
    )
    gx, gy = np.meshgrid(np.linspace(0, w - 1, interior), np.linspace(0, h - 1, interior))
    pts = np.concatenate([border, np.stack([gx.ravel(), gy.ravel()], -1)])
    pts.setflags(write=False)
    return pts


@functools.lru_cache(maxsize=16)
def _probe_homogeneous(size) -> np.ndarray:
    """``_homogeneous(_probe_points(size))``, read-only."""
    pts = _homogeneous(_probe_points(size))
    pts.setflags(write=False)
    return pts


def orient_homography(K, H) -> np.ndarray:
    """H with the sign for which the principal ray H^-1 K^-1 [cx, cy, 1] has z >= 0."""
    c = np.array([K[0, 2], K[1, 2], 1.0])
    r = np.linalg.solve(K @ H, c)
    return -H if r[2] < 0 else H


@functools.lru_cache(maxsize=8)
def _phase_weights(step: int) -> tuple[tuple[float, float, float, float], ...]:
    """Catmull-Rom (Keys, a = -1/2) weights of the 4 nodes around each of the ``step`` pixel phases.

    Pixel i = q * step + p lies at node coordinate q + 1 + p / step (node 0 at -step),
    so it interpolates nodes q .. q + 3 with the weights of phase f = p / step, rounded
    to float32 once (the tables are float32).
    """
    out = []
    for p in range(step):
        f = p / step
        w = 0.5 * np.array([-f + 2 * f**2 - f**3, 2 - 5 * f**2 + 3 * f**3, f + 4 * f**2 - 3 * f**3, -(f**2) + f**3])
        out.append(tuple(np.float32(x) for x in w))
    return tuple(out)


@functools.lru_cache(maxsize=8)
def _phase_kernels(step: int) -> tuple[np.ndarray, ...]:
    """``_phase_weights`` as read-only (1, 4) float32 kernels for cv2.sepFilter2D."""
    out = []
    for w in _phase_weights(step):
        k = np.array(w, np.float32)[None]
        k.setflags(write=False)
        out.append(k)
    return tuple(out)


_ONE = np.ones((1, 1), np.float32)  # the identity kernel of the other axis
_ONE.setflags(write=False)
# (x, y) float32 pairs are moved as one 8-byte word (exact: a bit copy) when phases interleave
_PAIR = {(): np.uint32, (2,): np.uint64}


def _interleave_phases(g: np.ndarray, step: int, n: int, axis: int) -> np.ndarray:
    """Catmull-Rom upsampling of nodes g (ny, nx, 2) float32 along ``axis`` (1 = x, 0 = y) to n pixels.

    Polyphase: output pixel q * step + p = sum_k w_p[k] g[q + k] (node q + k along the
    axis), one 4-tap ``cv2.sepFilter2D`` per phase p (anchor 0: a correlation over nodes
    q .. q + 3), the phases interleaved. A NaN node makes every pixel whose 4-node kernel
    touches it NaN (0 * NaN = NaN); a zero-weight node only meets pixels that sit on a
    node, whose value is that exact node anyway.

    Along y each phase is filtered straight into its rows of the output (``dst``: rows
    ``p, p + step, ...``); along x the phase's columns are copied in as whole (x, y)
    pairs. Neither changes a bit of the result: the same filter calls, bit copies.
    """
    import cv2

    q = -(-n // step)
    kernels = _phase_kernels(step)
    if axis == 1:
        out = np.empty((g.shape[0], q, step) + g.shape[2:], np.float32)
        pair = _PAIR.get(g.shape[2:])
        for p, k in enumerate(kernels):
            r = cv2.sepFilter2D(g, cv2.CV_32F, k, _ONE, anchor=(0, 0), borderType=cv2.BORDER_CONSTANT)[:, :q]
            if pair is None:
                out[:, :, p] = r
            else:
                np.copyto(out[:, :, p].view(pair), r.view(pair))
        return np.ascontiguousarray(out.reshape((g.shape[0], q * step) + g.shape[2:])[:, :n])
    m = g.shape[0]
    if m < q:
        raise ValueError(f"_interleave_phases: {m} nodes cannot make {n} pixels at step {step}")
    # rows q * step + p of the table are row q of phase p's output: the output as (rows, step, ...)
    # so that phase p's rows form one strided image that sepFilter2D writes into
    out = np.empty((m, step) + g.shape[1:], np.float32)
    for p, k in enumerate(kernels):
        dst = out[:m, p]
        r = cv2.sepFilter2D(g, cv2.CV_32F, _ONE, k, dst=dst, anchor=(0, 0), borderType=cv2.BORDER_CONSTANT)
        if r is not dst and not np.shares_memory(r, out):  # the binding made its own array
            out[:m, p] = r
    return out.reshape((-1,) + g.shape[1:])[:n]


@functools.lru_cache(maxsize=16)
def _node_grid(w: int, h: int, step: int) -> np.ndarray:
    """(ny, nx, 3) homogeneous view pixels [u, v, 1] of the table nodes (step 1: every pixel)."""
    if step == 1:
        u, v = np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)
    else:  # one node before and two beyond each border: the kernels of the last pixels
        u = (np.arange(-(-w // step) + 3, dtype=np.float64) - 1) * step
        v = (np.arange(-(-h // step) + 3, dtype=np.float64) - 1) * step
    grid = np.stack(np.broadcast_arrays(u[None, :], v[:, None], np.ones((1, 1))), axis=-1)
    grid.setflags(write=False)
    return grid


def view_table(camera: CameraModel, K, H, size, step: int = 1) -> np.ndarray:
    """x1 (h, w, 2) float32: the fisheye pixel seen by every pixel of the (w, h) view (NaN where not valid).

    ``step`` = 1 projects every pixel. ``step`` > 1 projects the nodes of a grid every
    ``step`` pixels (one node before and two beyond each border) and interpolates them
    with separable Catmull-Rom cubics (a polyphase filter: ``step`` fixed 4-tap kernels
    per axis, one cv2.sepFilter2D each, no index gathers). The mapping is smooth
    over a valid view, so for step 4 the table stays within ~3e-3 px of the exact
    projection (checked in tests/hybridpoint/geometry/test_homography.py), below
    cv2.remap's own 1/32-px quantisation of the coordinates, at a fraction of the cost
    (camera.project runs on 1/16 of the points). A pixel is NaN (invalid) unless all
    4 x 4 nodes of its kernel project validly: invalid nodes are NaN and propagate.
    """
    return _view_table(camera, _inverse_KH(K, H), size, step)


def _view_table(camera: CameraModel, M: np.ndarray, size, step: int) -> np.ndarray:
    """``view_table`` of M = (K H)^-1."""
    w, h = size
    rays = _node_grid(int(w), int(h), int(step)) @ M.T  # M [u, v, 1]; project normalises
    x1, ok = camera.project(rays)
    # project's pixels are NaN/inf only where not ok; the where is a copy when every node is valid
    g = x1.astype(np.float32) if ok.all() else np.where(ok[..., None], x1, np.nan).astype(np.float32)
    if step == 1:
        return g
    # x first on the nodes (the small array), then y straight into the (h, w, 2) table
    return _interleave_phases(_interleave_phases(g, step, w, axis=1), step, h, axis=0)


def view_valid(camera: CameraModel, K, H, size, margin_px: float = 1.0, points=None) -> np.ndarray:
    """Validity of view pixels ``points`` (..., 2) (default: every pixel centre, (h, w)).

    A pixel is valid when its ray projects into the fisheye image, inside the field of
    view, and all its bilinear taps lie in ``support_mask(camera, margin_px)``.
    """
    if points is None:
        w, h = size
        xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        points = np.stack([xs, ys], -1)
    x1, ok = perspective_to_fisheye(points, camera, K, H)
    return taps_valid(x1, ok, support_mask(camera, margin_px))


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
