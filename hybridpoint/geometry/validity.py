"""Where a perspective view of a fisheye image is valid: the fisheye support mask (bilinear
taps inside the image circle), the cell masks and the exact fisheye-coordinate tables of a
view (``view_table``), the checks of a candidate view (``view_valid``, ``table_valid``),
and the sign of H (``orient_homography``). ``hybridpoint.geometry.homography`` samples
views with them (rejection sampling)."""

from __future__ import annotations

import functools
import math

import numpy as np

from .cameras import CameraModel
from .mapping import _homogeneous, _inverse_KH, perspective_to_fisheye


@functools.lru_cache(maxsize=16)
def support_mask(camera: CameraModel, margin_px: float = 1.0) -> np.ndarray:
    """(H, W) bool: fisheye pixels usable as bilinear taps, the valid mask eroded by margin_px."""
    import cv2  # off the start-up path: cv2 (shards' pool workers limit their threads first)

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
    import cv2  # off the start-up path: cv2 (shards' pool workers limit their threads first)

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
    import cv2  # off the start-up path: cv2 (shards' pool workers limit their threads first)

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
