"""The padded atlas of an environment: what one ``cv2.remap`` samples.

The six faces are tiled ``ATLAS_COLS`` x 2 (F R B over L U D), each padded by ``PAD``
texels whose values are bilinear samples of the neighbouring faces at the padded
texels' own directions (at the tile corners, where three faces meet, a linear
extrapolation), so bilinear interpolation across a seam blends the two faces' boundary
texels the same way from both sides (continuous up to interpolation error). The
equirect atlas wraps columns and pads the top/bottom row with the row itself turned by
180 degrees of longitude (the texels just across the pole). ``atlas_origin`` is where
each face's texel (0, 0) lies (the remap tables use it).
"""

from __future__ import annotations

import functools

import numpy as np

from .faces import FACE_AXES, Environment, cube_face_coords

#: Texels of padding around each face in the atlas (bilinear needs 1).
PAD = 1
#: Atlas grid: faces F R B in the top row of tiles, L U D in the bottom row.
ATLAS_COLS = 3


def atlas_origin(face: np.ndarray, face_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Atlas (x, y) of texel (0, 0) of each face."""
    tile = face_size + 2 * PAD
    return (face % ATLAS_COLS) * tile + PAD, (face // ATLAS_COLS) * tile + PAD


@functools.lru_cache(maxsize=8)
def _padding_table(face_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Where the padding texels of the atlas come from.

    Returns (dst (m,) flat atlas indices, src (m, 4) flat indices into the (6, N, N)
    faces, w (m, 4) float32 bilinear weights, corners (24, 4) flat atlas indices
    (corner, a, b, c)). A padding texel beside an edge of face f lies on the extension
    of f's plane; its direction falls on the neighbouring face, where it is sampled
    bilinearly. At the tile corners three faces meet and no face holds the extended
    plane's direction, so the corner is extrapolated linearly from its two edge
    neighbours and the face's corner texel (a + b - c), which keeps bilinear sampling
    there as accurate as along the edges.
    """
    assert PAD == 1, "the corner rule below assumes one texel of padding"
    n, tile = face_size, face_size + 2 * PAD
    last, width = tile - 1, ATLAS_COLS * tile
    jj, ii = np.meshgrid(np.arange(tile), np.arange(tile))
    edge = (ii < PAD) | (ii >= PAD + n) | (jj < PAD) | (jj >= PAD + n)
    edge &= ~(((ii == 0) | (ii == last)) & ((jj == 0) | (jj == last)))
    ii, jj = ii[edge], jj[edge]
    dst, src, wts, corners = [], [], [], []
    for f in range(6):
        u = (2 * (jj - PAD) + 1) / n - 1
        v = (2 * (ii - PAD) + 1) / n - 1
        fwd, right, down = FACE_AXES[f]
        d = fwd + u[:, None] * right + v[:, None] * down
        g, gu, gv = cube_face_coords(d)
        x = np.clip((gu + 1) * n / 2 - 0.5, 0, n - 1)
        y = np.clip((gv + 1) * n / 2 - 0.5, 0, n - 1)
        x0 = np.minimum(np.floor(x).astype(np.int64), max(n - 2, 0))
        y0 = np.minimum(np.floor(y).astype(np.int64), max(n - 2, 0))
        x1, y1 = np.minimum(x0 + 1, n - 1), np.minimum(y0 + 1, n - 1)
        ax, ay = x - x0, y - y0
        base = g * n * n
        src.append(np.stack([base + y0 * n + x0, base + y0 * n + x1, base + y1 * n + x0, base + y1 * n + x1], 1))
        wts.append(np.stack([(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay], 1))
        ox, oy = atlas_origin(np.array(f), n)
        dst.append((oy - PAD + ii) * width + (ox - PAD + jj))

        def at(i, j, ox=ox, oy=oy):
            return (oy - PAD + i) * width + (ox - PAD + j)

        for ci, cj in ((0, 0), (0, last), (last, 0), (last, last)):
            ni, nj = (1 if ci == 0 else last - 1), (1 if cj == 0 else last - 1)  # just inside
            corners.append([at(ci, cj), at(ci, nj), at(ni, cj), at(ni, nj)])
    return np.concatenate(dst), np.concatenate(src), np.concatenate(wts).astype(np.float32), np.array(corners)


def cube_atlas(faces: np.ndarray) -> np.ndarray:
    """Padded atlas (2 T, 3 T[, C]) of faces (6, N, N[, C]), T = N + 2 PAD (same dtype)."""
    n = faces.shape[1]
    tile = n + 2 * PAD
    rows = -(-6 // ATLAS_COLS)
    atlas = np.empty((rows * tile, ATLAS_COLS * tile) + faces.shape[3:], dtype=faces.dtype)
    for f in range(6):
        ox, oy = atlas_origin(np.array(f), n)
        atlas[oy : oy + n, ox : ox + n] = faces[f]
    dst, src, w, corners = _padding_table(n)
    flat_faces = faces.reshape((6 * n * n, -1))
    vals = sum(w[:, k, None] * flat_faces[src[:, k]] for k in range(4))
    flat = atlas.reshape((atlas.shape[0] * atlas.shape[1], -1))
    integer = np.issubdtype(faces.dtype, np.integer)
    flat[dst] = np.clip(np.rint(vals), 0, np.iinfo(faces.dtype).max) if integer else vals
    c = flat[corners[:, 1]].astype(np.float32) + flat[corners[:, 2]] - flat[corners[:, 3]]
    flat[corners[:, 0]] = np.clip(c, 0, np.iinfo(faces.dtype).max) if integer else c
    return atlas


def equirect_atlas(pano: np.ndarray) -> np.ndarray:
    """Panorama (H, W[, C]) padded by one texel: columns wrap around, the rows beyond the
    poles are the first/last row turned by half a revolution."""
    w = pano.shape[1]
    top = np.roll(pano[:1], w // 2, axis=1)
    bottom = np.roll(pano[-1:], w // 2, axis=1)
    rows = np.concatenate([top, pano, bottom], axis=0)
    return np.concatenate([rows[:, -1:], rows, rows[:, :1]], axis=1)


def environment_atlas(env: Environment) -> np.ndarray:
    return cube_atlas(env.data) if env.kind == "cube" else equirect_atlas(env.data)
