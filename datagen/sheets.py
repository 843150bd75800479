"""Contact sheets of shard sets, so a person can see that the geometry is right.

- ``hybrid``: one row per sample: the fisheye image with the outline of each
  perspective view drawn on it (the view's border mapped by x1 = project(H^-1 K^-1 x2)),
  the K views beside it framed in the same colours, and a few correspondences
  (view pixel -> fisheye pixel) drawn as lines across the sheet.
- ``images``: a grid of images.
- ``shapes``: a grid of images with their keypoints drawn as circles.

Colours are BGR tuples internally; the sheet is returned and written as RGB.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from hybridpoint.geometry.cameras import camera_from_json
from hybridpoint.geometry.mapping import perspective_to_fisheye
from hybridpoint.io import InputError, write_png_atomic
from hybridpoint.shards import ShardSet

# distinct RGB colours for the views (matplotlib's tab10)
PALETTE = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (188, 189, 34),
    (23, 190, 207),
    (127, 127, 127),
]
GAP = 4  # pixels between tiles


def _rgb(img: np.ndarray) -> np.ndarray:
    return np.repeat(img[..., None], 3, axis=-1) if img.ndim == 2 else img.copy()


def _resize(img: np.ndarray, w: int, h: int) -> np.ndarray:
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if w < img.shape[1] else cv2.INTER_LINEAR)


def view_outline(camera, K, H, size, step: int = 4) -> np.ndarray:
    """The border of a (w, h) view mapped into the fisheye image: (n, 2) pixels, a closed loop."""
    w, h = size
    xs, ys = np.arange(0, w, step, dtype=np.float64), np.arange(0, h, step, dtype=np.float64)
    xs, ys = np.r_[xs, w - 1], np.r_[ys, h - 1]
    b = np.concatenate(
        [
            np.stack([xs, np.zeros_like(xs)], -1),
            np.stack([np.full_like(ys, w - 1), ys], -1),
            np.stack([xs[::-1], np.full_like(xs, h - 1)], -1),
            np.stack([np.zeros_like(ys), ys[::-1]], -1),
        ]
    )
    return perspective_to_fisheye(b, camera, K, H)[0]


def hybrid_row(sample: dict, n_matches: int = 3, seed: int = 0) -> np.ndarray:
    """One contact-sheet row (RGB uint8) of a hybrid sample (keys as ShardSet.sample)."""
    fe = _rgb(sample["fisheye/image"])
    cam = camera_from_json(sample["fisheye/camera"])
    views, Ks, Hs = sample["perspective/image"], sample["perspective/K"], sample["perspective/H"]
    k = len(views)
    hf, wf = fe.shape[:2]
    rows = 1 if k == 1 else 2
    cols = math.ceil(k / rows)
    vh = (hf - GAP * (rows - 1)) // rows
    vw = max(1, round(vh * views.shape[2] / views.shape[1]))
    width = wf + GAP + cols * (vw + GAP)
    sheet = np.full((hf, width, 3), 255, np.uint8)
    sheet[:, :wf] = fe
    rng = np.random.default_rng(seed)
    lines = []
    for j in range(k):
        color = PALETTE[j % len(PALETTE)]
        h, w = views[j].shape[:2]
        loop = view_outline(cam, Ks[j], Hs[j], (w, h))
        ok = np.all(np.isfinite(loop), -1)
        cv2.polylines(sheet, [np.round(loop[ok] * 16).astype(np.int32)], True, color, 1, cv2.LINE_AA, shift=4)
        r, c = divmod(j, cols)
        x0, y0 = wf + GAP + c * (vw + GAP), r * (vh + GAP)
        sheet[y0 : y0 + vh, x0 : x0 + vw] = _resize(_rgb(views[j]), vw, vh)
        cv2.rectangle(sheet, (x0, y0), (x0 + vw - 1, y0 + vh - 1), color, 2)
        # correspondences: random view pixels and the fisheye pixels they see
        x2 = rng.uniform([0.1 * w, 0.1 * h], [0.9 * w, 0.9 * h], size=(n_matches, 2))
        x1, valid = perspective_to_fisheye(x2, cam, Ks[j], Hs[j])
        for a, b, v in zip(x2, x1, valid):
            if v:
                p = (x0 + (a[0] + 0.5) * vw / w - 0.5, y0 + (a[1] + 0.5) * vh / h - 0.5)
                lines.append((p, tuple(b), color))
    for p, q, color in lines:
        P = tuple(int(round(v * 16)) for v in p)
        Q = tuple(int(round(v * 16)) for v in q)
        cv2.line(sheet, P, Q, color, 1, cv2.LINE_AA, shift=4)
        cv2.circle(sheet, P, 3 * 16, color, 1, cv2.LINE_AA, shift=4)
        cv2.circle(sheet, Q, 3 * 16, color, 1, cv2.LINE_AA, shift=4)
    return sheet


def keypoints_tile(image: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """An RGB copy of ``image`` with keypoints (n, 2) (x, y) drawn as red circles."""
    out = _rgb(image)
    for x, y in np.asarray(keypoints, dtype=np.float64).reshape(-1, 2):
        if np.isfinite(x) and np.isfinite(y):
            cv2.circle(out, (int(round(x * 16)), int(round(y * 16))), 2 * 16, (255, 0, 0), 1, cv2.LINE_AA, shift=4)
    return out


def grid(tiles: list[np.ndarray], cols: int) -> np.ndarray:
    """Tiles (RGB, resized to the first tile's size) in a grid of ``cols`` columns."""
    h, w = tiles[0].shape[:2]
    rows = math.ceil(len(tiles) / cols)
    sheet = np.full((rows * h + (rows - 1) * GAP, cols * w + (cols - 1) * GAP, 3), 255, np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        t = t if t.shape[:2] == (h, w) else _resize(t, w, h)
        sheet[r * (h + GAP) : r * (h + GAP) + h, c * (w + GAP) : c * (w + GAP) + w] = t
    return sheet


def stack_rows(rows: list[np.ndarray]) -> np.ndarray:
    width = max(r.shape[1] for r in rows)
    out = []
    for i, r in enumerate(rows):
        pad = np.full((r.shape[0], width - r.shape[1], 3), 255, np.uint8)
        out.append(np.concatenate([r, pad], axis=1))
        if i < len(rows) - 1:
            out.append(np.full((GAP, width, 3), 255, np.uint8))
    return np.concatenate(out, axis=0)


def pick(count: int, n: int) -> list[int]:
    """``n`` sample indices spread evenly over the set (all if it is smaller)."""
    if n >= count:
        return list(range(count))
    return sorted(set(np.linspace(0, count - 1, n).round().astype(int).tolist()))


def contact_sheet(shards, n: int | None = None, seed: int = 0) -> np.ndarray:
    """The sheet (RGB uint8) of a ``hybridpoint.shards.ShardSet``; n samples (defaults by kind)."""
    kind = shards.kind
    if kind == "hybrid":
        idx = pick(len(shards), n or 4)
        return stack_rows([hybrid_row(shards.sample(i), seed=seed + i) for i in idx])
    idx = pick(len(shards), n or 16)
    samples = [shards.sample(i) for i in idx]
    if kind == "images":
        tiles = [_rgb(s["image"]) for s in samples]
    elif kind == "shapes":
        tiles = [keypoints_tile(s["image"], s["keypoints"]) for s in samples]
    else:
        raise InputError(f"{shards.set_dir}: unknown set kind {kind!r}")
    return grid(tiles, cols=min(len(tiles), 4))


def inspect_set(set_dir: str | Path, out: str | Path, n: int | None = None, seed: int = 0) -> Path:
    """Write the contact sheet of a set as a PNG (atomically); returns its path."""
    shards = ShardSet(set_dir, digests="size")
    if len(shards) == 0:
        raise InputError(f"{set_dir}: the set is empty")
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise InputError(f"--out: {out}: the sheet is written as PNG, name it *.png")
    sheet = contact_sheet(shards, n, seed)
    write_png_atomic(out, sheet)
    return out
