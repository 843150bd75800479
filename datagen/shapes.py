"""Synthetic shapes: the detector pre-training set (paper 3.3, after SuperPoint's generator).

Each sample is one primitive drawn over a blurred textured background, with the
interest points that the primitive makes unambiguous:

| primitive | keypoints |
| --- | --- |
| ``lines`` | both ends of every segment (segments never touch each other) |
| ``polygon`` | every vertex (L-junctions; convex and reflex) |
| ``multiple_polygons`` | every vertex of every polygon (polygons never touch) |
| ``ellipses`` | none (no point on an ellipse is distinguished) |
| ``star`` | the centre (a junction of 3-5 branches) and every branch end |
| ``checkerboard`` | every grid vertex (X-, T- and L-junctions) |
| ``stripes`` | both ends of every stripe border (T-junctions, L at the outer corners) |
| ``cube`` | the 7 visible vertices of a box showing three faces (Y-, arrow-, L-junctions) |
| ``gaussian_noise`` | none |

Keypoints are (x, y) in the design.md pixel convention (the centre of pixel (0, 0)
is (0.0, 0.0)) and kept only inside ``[0, W-1] x [0, H-1]``; nothing is ever drawn
over a labelled point, so none is occluded.

Shapes are drawn with OpenCV at ``supersample`` times the resolution (8-bit, 1/16
sub-pixel fixed point) and reduced by area averaging, which gives anti-aliased edges
in the right place: a polygon's pixels have the area and centroid of its labelled
vertices to within 0.06 px of edge offset and 0.1 px (tests/datagen/test_shapes.py).
OpenCV's own anti-aliased polygon fill is not used: it rounds vertex rows to whole
pixels. Every colour differs from every background pixel by at least
``min_contrast`` grey levels, and colours that meet at a labelled junction differ
from each other by as much, so each labelled corner has a visible corner response.

Determinism: sample ``index`` is a pure function of ``(config, index)``; its random
draws come from ``np.random.default_rng([seed, index])`` and its primitive is
``primitives[index % len(primitives)]`` (an exact balance over the set).
"""

from __future__ import annotations

import multiprocessing
from dataclasses import dataclass

import cv2
import numpy as np

from hybridpoint.config import to_dict
from hybridpoint.io import InputError
from hybridpoint.shards import generate_set

from .cards import write_card
from .perspectives import check_output

PRIMITIVES = (
    "lines",
    "polygon",
    "multiple_polygons",
    "ellipses",
    "star",
    "checkerboard",
    "stripes",
    "cube",
    "gaussian_noise",
)

_SHIFT = 4  # OpenCV fixed-point bits: 1/16 of a (supersampled) pixel
_ATTEMPTS = 100  # rejection-sampling bound per primitive; failures give an empty sample


@dataclass(frozen=True)
class ShapesConfig:
    """How the ``shapes`` set is drawn. Lengths are in output pixels unless said otherwise."""

    seed: int = 0  # per-sample generator: np.random.default_rng([seed, index])
    width: int = 320  # output image size (paper: 320 x 320)
    height: int = 320
    primitives: tuple[str, ...] = PRIMITIVES  # drawn in turn: sample i shows primitives[i % len]
    max_keypoints: int = 128  # cap per image: multiple polygons stop adding shapes before it
    supersample: int = 4  # drawing resolution factor (SuperPoint drew 4x larger and shrank too)
    min_contrast: int = 40  # grey levels between a shape and the background, and between touching shapes
    background_range: int = 60  # background texture spans mean +- range/2 grey levels
    blur_sigma_max: float = 1.0  # final Gaussian blur, sigma uniform in [0, this] (pixels)
    clean: bool = False  # uniform background, no final blur: for tests and inspection

    def validate(self) -> ShapesConfig:
        unknown = sorted(set(self.primitives) - set(PRIMITIVES))
        if unknown or not self.primitives:
            raise InputError(
                f"--primitives: unknown {unknown} (known: {', '.join(PRIMITIVES)})"
                if unknown
                else "--primitives: empty"
            )
        if self.width < 32 or self.height < 32:
            raise InputError(f"--size: images must be at least 32x32, got {self.width}x{self.height}")
        if not 1 <= self.supersample <= 8:
            raise InputError(f"supersample: expected 1..8, got {self.supersample}")
        if self.max_keypoints < 64:  # a checkerboard has up to 8 x 8 vertices, all labelled
            raise InputError(f"max_keypoints: expected at least 64, got {self.max_keypoints}")
        d = self.min_contrast + self.background_range // 2
        if self.min_contrast < 10 or self.background_range < 0 or 2 * d + 2 * self.min_contrast > 255:
            # three colours must fit pairwise min_contrast apart, each d from the background mean
            raise InputError(
                f"min_contrast={self.min_contrast}, background_range={self.background_range}: "
                "need 2 (min_contrast + range/2) + 2 min_contrast <= 255"
            )
        return self


# -- drawing -----------------------------------------------------------------------------


class _Canvas:
    """Shapes drawn at ``s`` times the output size, composited over a background at 1x.

    A point x (output pixels, design.md convention) lies at (x + 0.5) s - 0.5 on the
    large canvas. ``color`` holds shape grey levels where ``cover`` is 255, so their
    area-averaged reductions are the premultiplied colour and the coverage.
    """

    def __init__(self, width: int, height: int, s: int):
        self.w, self.h, self.s = width, height, s
        self.color = np.zeros((height * s, width * s), np.uint8)
        self.cover = np.zeros_like(self.color)

    def _fix(self, pts, inset: float = 0.0) -> np.ndarray:
        p = (np.asarray(pts, np.float64) + 0.5) * self.s - 0.5
        if inset:
            p = _inset(p, inset)
        return np.round(p * (1 << _SHIFT)).astype(np.int32)

    def polygon(self, pts, color: int) -> None:
        # fillPoly also fills the pixels whose centres lie on the outline, which grows a
        # shape by about half a (large-canvas) pixel: draw the outline inset by as much
        q = [self._fix(pts, 0.5).reshape(-1, 1, 2)]
        cv2.fillPoly(self.color, q, int(color), cv2.LINE_8, _SHIFT)
        cv2.fillPoly(self.cover, q, 255, cv2.LINE_8, _SHIFT)

    def tiles(self, outline, polys, colors) -> None:
        """Polygons sharing edges (cells, faces), clipped to their union ``outline``.

        Tiles cannot each be inset without leaving background seams between them, so
        they are filled as they are and clipped to the inset outline; shared edges then
        sit within half a large-canvas pixel of their true place.
        """
        clip = np.zeros_like(self.cover)
        cv2.fillPoly(clip, [self._fix(outline, 0.5).reshape(-1, 1, 2)], 255, cv2.LINE_8, _SHIFT)
        layer = np.zeros_like(self.color)
        for p, c in zip(polys, colors):
            cv2.fillPoly(layer, [self._fix(p).reshape(-1, 1, 2)], int(c), cv2.LINE_8, _SHIFT)
        inside = clip > 0
        self.color[inside] = layer[inside]
        self.cover |= clip

    def line(self, p, q, color: int, thickness: float) -> None:
        a, b = self._fix(p), self._fix(q)
        t = max(1, int(round(thickness * self.s)))
        for img, c in ((self.color, int(color)), (self.cover, 255)):
            cv2.line(img, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), c, t, cv2.LINE_8, _SHIFT)

    def ellipse(self, center, axes, angle_deg: float, color: int) -> None:
        c = self._fix(center)
        ax = np.round(np.asarray(axes, np.float64) * self.s * (1 << _SHIFT)).astype(int)
        for img, v in ((self.color, int(color)), (self.cover, 255)):
            cv2.ellipse(
                img,
                (int(c[0]), int(c[1])),
                (int(ax[0]), int(ax[1])),
                float(angle_deg),
                0,
                360,
                v,
                -1,
                cv2.LINE_8,
                _SHIFT,
            )

    def composite(self, background: np.ndarray) -> np.ndarray:
        size = (self.w, self.h)
        premult = cv2.resize(self.color, size, interpolation=cv2.INTER_AREA).astype(np.float32)
        alpha = cv2.resize(self.cover, size, interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        # where alpha > 0 the colour is premult / alpha; compositing adds the background share
        out = background.astype(np.float32) * (1.0 - alpha) + premult
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)


class _Occupancy:
    """Output-resolution mask of what is drawn, grown by a margin, to keep shapes apart."""

    def __init__(self, width: int, height: int, margin: int):
        self.mask = np.zeros((height, width), np.uint8)
        self.margin = margin

    def _stamp(self, draw) -> np.ndarray:
        m = np.zeros_like(self.mask)
        draw(m)
        if self.margin > 0:
            k = 2 * self.margin + 1
            m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
        return m

    def try_add(self, draw) -> bool:
        m = self._stamp(draw)
        if np.any(m & self.mask):
            return False
        self.mask |= m
        return True


def _poly_mask(pts):
    q = [np.round(np.asarray(pts) * 16).astype(np.int32).reshape(-1, 1, 2)]
    return lambda m: cv2.fillPoly(m, q, 255, cv2.LINE_8, 4)


# -- colours and background --------------------------------------------------------------


class _Palette:
    """Grey levels at least ``d`` from the background mean (so ``min_contrast`` from every pixel)."""

    def __init__(self, rng, mean: int, cfg: ShapesConfig):
        self.rng = rng
        self.d = cfg.min_contrast + (0 if cfg.clean else cfg.background_range // 2)
        self.allowed = np.array([c for c in range(256) if abs(c - mean) >= self.d])
        self.min_contrast = cfg.min_contrast

    def one(self) -> int:
        return int(self.rng.choice(self.allowed))

    def distinct(self, k: int) -> list[int]:
        """k colours that also differ pairwise by ``min_contrast``."""
        for _ in range(_ATTEMPTS):
            c = self.rng.choice(self.allowed, size=k)
            if k == 1 or np.min(np.abs(c[:, None] - c[None, :]) + 999 * np.eye(k)) >= self.min_contrast:
                return [int(v) for v in c]
        # rare: take the first k of a greedy spread (validate() guarantees at least 3 exist)
        spread = [int(self.allowed[0])]
        for c in self.allowed[1:]:
            if c - spread[-1] >= self.min_contrast:
                spread.append(int(c))
        return spread[:k]


def _background(rng, cfg: ShapesConfig) -> tuple[np.ndarray, int]:
    """(H, W) uint8 background and its mean level.

    Textured: thresholded uniform noise plus random discs, blurred with a large kernel
    (SuperPoint's recipe, with three box passes for a smooth result), then rescaled
    into mean +- background_range / 2 so that shape colours keep their contrast
    everywhere.
    """
    h, w = cfg.height, cfg.width
    half = cfg.background_range // 2
    mean = int(rng.integers(cfg.min_contrast + half, 256 - cfg.min_contrast - half))
    if cfg.clean:
        return np.full((h, w), mean, np.uint8), mean
    dim = max(h, w)
    img = (rng.random((h, w)) > rng.random()).astype(np.uint8) * 255
    n = int(rng.integers(20, 60))
    centres = rng.uniform(0, 1, (n, 2)) * (w, h)
    radii = rng.uniform(0.01, 0.06, n) * dim
    levels = rng.integers(0, 256, n)
    for (x, y), r, v in zip(centres, radii, levels):
        cv2.circle(img, (int(x), int(y)), max(1, int(r)), int(v), -1)
    # three box blurs ~ a Gaussian: one box blur of discs leaves square blobs with corners
    k = int(rng.integers(max(3, dim // 32), max(4, dim // 8)))
    img = img.astype(np.float32)
    for _ in range(3):
        img = cv2.blur(img, (k, k), borderType=cv2.BORDER_REFLECT)
    lo, hi = float(img.min()), float(img.max())
    scale = (2 * half) / (hi - lo) if hi > lo else 0.0
    img = (img - lo) * scale + (mean - half)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), mean


# -- geometry helpers --------------------------------------------------------------------


def _inset(pts: np.ndarray, d: float) -> np.ndarray:
    """The polygon with every edge moved ``d`` towards the inside (mitred vertices)."""
    e = np.roll(pts, -1, axis=0) - pts
    e /= np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-12)
    x, y = pts[:, 0], pts[:, 1]
    ccw = np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0  # positive area: counter-clockwise in (x, y)
    n = np.stack([-e[:, 1], e[:, 0]], axis=1) * (1.0 if ccw else -1.0)  # inward normal of edge i
    n_prev = np.roll(n, 1, axis=0)
    denom = 1.0 + np.sum(n * n_prev, axis=1, keepdims=True)
    return pts + d * (n + n_prev) / np.maximum(denom, 1e-6)


def _turn_angles(pts: np.ndarray) -> np.ndarray:
    """Angle (degrees, 0..360) from the next edge to the previous one at each vertex.

    Interior or exterior depending on the orientation; callers use only its distance
    from 0, 180 and 360 degrees, which is the same either way.
    """
    prev = np.roll(pts, 1, axis=0) - pts
    nxt = np.roll(pts, -1, axis=0) - pts
    a = np.degrees(np.arctan2(prev[:, 1], prev[:, 0]) - np.arctan2(nxt[:, 1], nxt[:, 0]))
    return np.mod(a, 360.0)


def _good_polygon(pts: np.ndarray, min_angle: float, min_edge: float) -> bool:
    """Every vertex a clear corner (angle away from 0 and 180 degrees), no short edge."""
    edges = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)
    if edges.min() < min_edge:
        return False
    ang = _turn_angles(pts)
    # orientation-free: a vertex is clear when its angle is far from 0, 180 and 360
    dev = np.minimum(np.abs(ang - 180.0), np.minimum(ang, 360.0 - ang))
    if dev.min() < min_angle:
        return False
    # edges that are not neighbours must stay apart: a near-pinch looks like an unlabelled junction
    n = len(pts)
    for i in range(n):
        for j in range(i + 2, n):
            if (j + 1) % n == i:
                continue
            if _seg_dist(pts[i], pts[(i + 1) % n], pts[j], pts[(j + 1) % n]) < min_edge / 2:
                return False
    return True


def _random_polygon(rng, center, radius: float, nmin: int, nmax: int) -> np.ndarray:
    """A star-shaped simple polygon: 3..n vertices at sorted angles around the centre."""
    n = int(rng.integers(nmin, nmax + 1))
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    r = radius * rng.uniform(0.5, 1.0, n)
    return np.asarray(center) + np.stack([r * np.cos(ang), r * np.sin(ang)], axis=1)


def _seg_dist(p, q, a, b) -> float:
    """Smallest distance between segments pq and ab (0 when they cross)."""

    def pt_seg(x, u, v):
        d = v - u
        t = np.clip(np.dot(x - u, d) / max(np.dot(d, d), 1e-12), 0.0, 1.0)
        return float(np.linalg.norm(x - (u + t * d)))

    def cross(o, u, v):
        return (u[0] - o[0]) * (v[1] - o[1]) - (u[1] - o[1]) * (v[0] - o[0])

    d1, d2, d3, d4 = cross(a, b, p), cross(a, b, q), cross(p, q, a), cross(p, q, b)
    if d1 * d2 < 0 and d3 * d4 < 0:
        return 0.0
    return min(pt_seg(p, a, b), pt_seg(q, a, b), pt_seg(a, p, q), pt_seg(b, p, q))


# -- primitives: each draws on the canvas and returns keypoints (K, 2) ----------------------


def _lines(rng, cv: _Canvas, pal: _Palette, cfg) -> np.ndarray:
    dim = min(cfg.width, cfg.height)
    segs, kps = [], []
    want = int(rng.integers(1, 9))
    for _ in range(10 * want):
        if len(segs) == want:
            break
        p = rng.uniform(0.05, 0.95, 2) * (cfg.width, cfg.height)
        q = rng.uniform(0.05, 0.95, 2) * (cfg.width, cfg.height)
        t = float(rng.uniform(1.0, max(1.5, dim * 0.01)))
        if np.linalg.norm(q - p) < dim * 0.1:
            continue
        # keep segments apart, so no end touches another line (that would be a T-junction)
        if any(_seg_dist(p, q, a, b) < (t + tb) / 2 + dim * 0.03 for a, b, tb in segs):
            continue
        segs.append((p, q, t))
        cv.line(p, q, pal.one(), t)
        kps += [p, q]
    return np.array(kps).reshape(-1, 2)


def _polygon(rng, cv: _Canvas, pal: _Palette, cfg) -> np.ndarray:
    dim = min(cfg.width, cfg.height)
    for _ in range(_ATTEMPTS):
        radius = rng.uniform(0.15, 0.45) * dim
        center = rng.uniform(0.25, 0.75, 2) * (cfg.width, cfg.height)
        pts = _random_polygon(rng, center, radius, 3, 6)
        inside = np.all((pts >= 0) & (pts <= (cfg.width - 1, cfg.height - 1)))
        if inside and _good_polygon(pts, 30.0, dim * 0.08):
            cv.polygon(pts, pal.one())
            return pts
    return np.zeros((0, 2))


def _multiple_polygons(rng, cv: _Canvas, pal: _Palette, cfg) -> np.ndarray:
    dim = min(cfg.width, cfg.height)
    occ = _Occupancy(cfg.width, cfg.height, max(2, dim // 40))
    kps = []
    for _ in range(30):
        radius = rng.uniform(0.06, 0.18) * dim
        center = rng.uniform(0, 1, 2) * (cfg.width, cfg.height)
        pts = _random_polygon(rng, center, radius, 3, 5)
        if not _good_polygon(pts, 30.0, dim * 0.05):
            continue
        if len(kps) + len(pts) > cfg.max_keypoints or not occ.try_add(_poly_mask(pts)):
            continue
        cv.polygon(pts, pal.one())
        kps.extend(pts)
    return np.array(kps).reshape(-1, 2)


def _ellipses(rng, cv: _Canvas, pal: _Palette, cfg) -> np.ndarray:
    dim = min(cfg.width, cfg.height)
    occ = _Occupancy(cfg.width, cfg.height, max(2, dim // 40))
    for _ in range(20):
        c = rng.uniform(0, 1, 2) * (cfg.width, cfg.height)
        a = rng.uniform(0.04, 0.16) * dim
        b = a / rng.uniform(1.0, 2.5)  # bounded elongation: a thin ellipse would make corner-like tips
        ang = rng.uniform(0, 180)
        ci = np.round(c * 16).astype(int)
        ax = (int(round(a * 16)), int(round(b * 16)))
        if occ.try_add(
            lambda m, ci=ci, ax=ax, ang=ang: cv2.ellipse(
                m, (int(ci[0]), int(ci[1])), ax, float(ang), 0, 360, 255, -1, cv2.LINE_8, 4
            )
        ):
            cv.ellipse(c, (a, b), ang, pal.one())
    return np.zeros((0, 2))


def _star(rng, cv: _Canvas, pal: _Palette, cfg) -> np.ndarray:
    dim = min(cfg.width, cfg.height)
    for _ in range(_ATTEMPTS):
        n = int(rng.integers(3, 6))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        gaps = np.diff(np.concatenate([ang, ang[:1] + 2 * np.pi]))
        if gaps.min() < np.radians(40):
            continue
        # a 3-branch star with a straight pair is a T-junction, still a corner; a nearly
        # straight 2+1 with a tiny third angle is excluded by the 40-degree gap above
        center = rng.uniform(0.3, 0.7, 2) * (cfg.width, cfg.height)
        r = rng.uniform(0.15, 0.4) * dim * rng.uniform(0.6, 1.0, n)
        ends = center + np.stack([r * np.cos(ang), r * np.sin(ang)], axis=1)
        t = float(rng.uniform(1.0, max(1.5, dim * 0.01)))
        color = pal.one()
        for e in ends:
            cv.line(center, e, color, t)
        return np.vstack([center[None], ends])
    return np.zeros((0, 2))


def _homography(rng, cfg, spread: float) -> np.ndarray:
    """A random similarity plus mild perspective, centred in the image."""
    w, h = cfg.width, cfg.height
    a = rng.uniform(0, 2 * np.pi)
    s = rng.uniform(0.8, 1.2)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    P = np.eye(3)
    P[2, :2] = rng.uniform(-spread, spread, 2) / min(w, h)
    T = np.array([[s, 0, w / 2 + rng.uniform(-0.1, 0.1) * w], [0, s, h / 2 + rng.uniform(-0.1, 0.1) * h], [0, 0, 1.0]])
    return T @ P @ R


def _apply_h(H, pts):
    p = np.c_[pts, np.ones(len(pts))] @ H.T
    return p[:, :2] / p[:, 2:3]


def _checkerboard(rng, cv: _Canvas, pal: _Palette, cfg) -> np.ndarray:
    dim = min(cfg.width, cfg.height)
    for _ in range(_ATTEMPTS):
        rows, cols = int(rng.integers(2, 8)), int(rng.integers(2, 8))
        cell = rng.uniform(0.08, 0.2) * dim
        gx, gy = np.meshgrid((np.arange(cols + 1) - cols / 2) * cell, (np.arange(rows + 1) - rows / 2) * cell)
        H = _homography(rng, cfg, 0.6)
        flat = np.stack([gx.ravel(), gy.ravel()], axis=1)
        if np.min(np.c_[flat, np.ones(len(flat))] @ H[2]) < 0.3:  # board must stay in front of the camera
            continue
        grid = _apply_h(H, flat).reshape(rows + 1, cols + 1, 2)
        quads = [grid[[i, i, i + 1, i + 1], [j, j + 1, j + 1, j]] for i in range(rows) for j in range(cols)]
        if not all(_good_polygon(q, 35.0, dim * 0.04) for q in quads):
            continue
        a, b = pal.distinct(2)
        colors = [a if (i + j) % 2 == 0 else b for i in range(rows) for j in range(cols)]
        outline = grid[[0, 0, -1, -1], [0, -1, -1, 0]]  # a homography maps the board's border to a quad
        cv.tiles(outline, quads, colors)
        return grid.reshape(-1, 2)
    return np.zeros((0, 2))


def _stripes(rng, cv: _Canvas, pal: _Palette, cfg) -> np.ndarray:
    dim = min(cfg.width, cfg.height)
    for _ in range(_ATTEMPTS):
        n = int(rng.integers(3, 10))
        bw, bh = rng.uniform(0.5, 1.0) * dim, rng.uniform(0.3, 0.8) * dim
        xs = np.sort(rng.uniform(0, bw, n - 1))
        xs = np.concatenate([[0.0], xs, [bw]]) - bw / 2
        if np.diff(xs).min() < dim * 0.04:
            continue
        H = _homography(rng, cfg, 0.0)  # affine: borders stay parallel, as in SuperPoint
        top = _apply_h(H, np.stack([xs, np.full_like(xs, -bh / 2)], axis=1))
        bot = _apply_h(H, np.stack([xs, np.full_like(xs, bh / 2)], axis=1))
        a, b = pal.distinct(2)
        quads = [np.array([top[k], top[k + 1], bot[k + 1], bot[k]]) for k in range(n)]
        cv.tiles(np.array([top[0], top[-1], bot[-1], bot[0]]), quads, [a if k % 2 == 0 else b for k in range(n)])
        return np.vstack([top, bot])
    return np.zeros((0, 2))


_CUBE_FACES = ((0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3))


def _cube(rng, cv: _Canvas, pal: _Palette, cfg) -> np.ndarray:
    """A box seen orthographically showing exactly three faces; labels its 7 visible vertices."""
    dim = min(cfg.width, cfg.height)
    # vertex v = (x, y, z) bits: index 4x + 2y + z; faces above list outward-ordered quads
    corners = np.array([[(v >> 2) & 1, (v >> 1) & 1, v & 1] for v in range(8)], np.float64)
    for _ in range(_ATTEMPTS):
        size = rng.uniform(0.15, 0.35, 3) * dim
        q, _r = np.linalg.qr(rng.normal(size=(3, 3)))
        R = q * np.sign(np.linalg.det(q))
        P = ((corners - 0.5) * size) @ R.T
        normals = []
        for f in _CUBE_FACES:
            c = P[list(f)]
            n = np.cross(c[1] - c[0], c[3] - c[0])
            normals.append(n / np.linalg.norm(n) * np.sign(np.dot(n, c.mean(0))))  # outward
        normals = np.array(normals)
        visible = [i for i, n in enumerate(normals) if n[2] < -0.25]  # camera looks along +z
        if len(visible) != 3:
            continue
        center = rng.uniform(0.3, 0.7, 2) * (cfg.width, cfg.height)
        img = P[:, :2] + center
        verts = sorted({v for i in visible for v in _CUBE_FACES[i]})
        pv = img[verts]
        dmin = np.min(np.linalg.norm(pv[:, None] - pv[None], axis=-1) + 1e9 * np.eye(len(pv)))
        faces2d = [img[list(_CUBE_FACES[i])] for i in visible]
        if dmin < dim * 0.06 or not all(_good_polygon(f, 25.0, dim * 0.06) for f in faces2d):
            continue
        hull = cv2.convexHull(pv.astype(np.float32)).reshape(-1, 2).astype(np.float64)  # silhouette of a convex box
        cv.tiles(hull, faces2d, pal.distinct(3))
        return pv
    return np.zeros((0, 2))


def _gaussian_noise(rng, cv, pal, cfg):
    return np.zeros((0, 2))


_DRAW = {
    "lines": _lines,
    "polygon": _polygon,
    "multiple_polygons": _multiple_polygons,
    "ellipses": _ellipses,
    "star": _star,
    "checkerboard": _checkerboard,
    "stripes": _stripes,
    "cube": _cube,
    "gaussian_noise": _gaussian_noise,
}


# -- samples ----------------------------------------------------------------------------


def draw_sample(cfg: ShapesConfig, index: int) -> tuple[np.ndarray, np.ndarray, str]:
    """Sample ``index``: (image (H, W) uint8, keypoints (K, 2) float32 (x, y), primitive)."""
    rng = np.random.default_rng([cfg.seed, index])
    primitive = cfg.primitives[index % len(cfg.primitives)]
    if primitive == "gaussian_noise":
        img = rng.integers(0, 256, (cfg.height, cfg.width), dtype=np.uint8)
        if not cfg.clean:
            img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.3, 1.5)))
        return img, np.zeros((0, 2), np.float32), primitive
    background, mean = _background(rng, cfg)
    pal = _Palette(rng, mean, cfg)
    canvas = _Canvas(cfg.width, cfg.height, cfg.supersample)
    kps = np.asarray(_DRAW[primitive](rng, canvas, pal, cfg), np.float64).reshape(-1, 2)
    img = canvas.composite(background)
    if not cfg.clean and cfg.blur_sigma_max > 0:
        sigma = float(rng.uniform(0.0, cfg.blur_sigma_max))
        if sigma > 0.05:
            img = cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    inside = (kps[:, 0] >= 0) & (kps[:, 0] <= cfg.width - 1) & (kps[:, 1] >= 0) & (kps[:, 1] <= cfg.height - 1)
    kps = kps[inside]
    return img, kps.astype(np.float32), primitive


def make_sample(cfg: ShapesConfig, index: int) -> dict:
    """One ``shapes`` sample with the design.md dataset names.

    Returns ``{"image": (H, W) uint8, "keypoints": (K, 2) float32 (x, y),
    "num_keypoints": int32 K, "source/id": "<primitive>/<seed>/<index>"}``; the shard
    writer NaN-pads ``keypoints`` to the largest K of the shard.
    """
    img, kps, primitive = draw_sample(cfg, index)
    return {
        "image": img,
        "keypoints": kps,
        "num_keypoints": np.int32(len(kps)),
        "source/id": f"{primitive}/{cfg.seed}/{index}",
    }


class ShapesSampler:
    """``make_sample`` bound to ``cfg``: the picklable ``index -> dict`` that generate_set takes.

    In a worker process it first limits OpenCV to one thread: one sample is a few
    milliseconds of small operations, the parallelism comes from the processes, and
    OpenCV's thread pool in every worker only adds contention (measured 2x slower on
    2 loaded cores). Results are the same with any number of threads.
    """

    def __init__(self, cfg: ShapesConfig):
        self.cfg = cfg.validate()

    def __call__(self, index: int) -> dict:
        global _WORKER_THREADS_SET
        if not _WORKER_THREADS_SET and multiprocessing.current_process().name != "MainProcess":
            cv2.setNumThreads(1)
            _WORKER_THREADS_SET = True
        return make_sample(self.cfg, index)


_WORKER_THREADS_SET = False


def make_shapes_set(
    out_dir,
    cfg: ShapesConfig,
    count: int,
    samples_per_shard: int = 1024,
    workers: int = 1,
    shard_index: int = 0,
    num_shards: int = 1,
    facts: dict | None = None,
) -> dict:
    """synthetic-shapes: the ``shapes`` shard set of ``count`` samples (or one job-array slice) -> index."""
    cfg = cfg.validate()
    out_dir = check_output(out_dir)
    config = {"generator": "synthetic-shapes", "shapes": to_dict(cfg)}
    facts = {
        "name": f"synthetic shapes ({count} images)",
        "summary": "Geometric primitives over blurred textured backgrounds with their unambiguous corners and "
        "junctions, for detector pre-training (paper 3.3; SuperPoint's synthetic shapes).",
        "licence": "MIT, like the generator (drawn from scratch, no third-party images)",
        "seeds": {"seed": cfg.seed, "per_sample": "numpy default_rng([seed, index])"},
        "notes": "Primitive of sample i: primitives[i % len(primitives)]. Keypoints (x, y) with the centre of "
        "pixel (0, 0) at (0, 0); ellipses and gaussian_noise have none.",
        **(facts or {}),
    }
    return generate_set(
        out_dir,
        "shapes",
        count,
        ShapesSampler(cfg),
        config,
        samples_per_shard,
        workers,
        shard_index,
        num_shards,
        desc="shapes",
        card_writer=write_card,
        card_facts=facts,
    )
