"""From network outputs to keypoints and descriptors (batched torch, CPU or GPU).

Conventions (design.md): pixel (x, y) = (column, row), the centre of pixel (0, 0) at
(0.0, 0.0). Cell (i, j) covers pixels x in 8j..8j+7, y in 8i..8i+7; its descriptor
sits at the cell centroid (8j + 3.5, 8i + 3.5). Interpolation between cell descriptors
is bicubic (the paper; PyTorch's cubic convolution kernel, a = -0.75), replicating the
border cells beyond the outermost centroids.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .paper.presets import CELL


def logits_to_heatmap(logits: torch.Tensor, cell: int = CELL) -> torch.Tensor:
    """Detector logits (B, cell^2 + 1, h, w) -> point probability per pixel (B, h*cell, w*cell).

    Softmax over the 65 bins of each cell, the "no point" bin dropped, depth-to-space:
    channel c = dy * cell + dx goes to pixel (row 8i + dy, column 8j + dx).
    """
    prob = torch.softmax(logits.float(), dim=1)[:, :-1]
    return F.pixel_shuffle(prob, cell)[:, 0]


def nms(scores: torch.Tensor, radius: int, iterations: int = 2, threshold: float | None = None) -> torch.Tensor:
    """Non-maximum suppression by max-pooling: (B, H, W) scores -> (B, H, W) bool keep mask.

    A pixel is kept if it is the maximum of its (2r+1)^2 window. As in SuperGlue's
    ``simple_nms``, ``iterations`` further rounds recover maxima that were suppressed
    only by already suppressed pixels. Exact ties (kept pixels within the window of each
    other can only be equal) are broken towards the larger raster index, so no two kept
    pixels lie within ``radius`` in the max norm (|dx| <= r and |dy| <= r). Pixels with
    scores <= ``threshold`` (if given) are dropped before the tie break.
    """
    if radius < 0:
        raise ValueError(f"nms radius must be >= 0, got {radius}")
    keep = _nms_mask(scores, radius, iterations)
    if threshold is not None:
        keep &= scores > threshold
    if radius == 0:
        return keep
    b, h, w = scores.shape
    # raster index of each kept pixel (float64 keeps indices exact beyond 2^24 pixels)
    dtype = torch.float32 if h * w < 2**24 else torch.float64
    index = torch.arange(h * w, device=scores.device, dtype=dtype).view(1, h, w).expand(b, h, w)
    marked = torch.where(keep, index, torch.full_like(index, -1.0))
    return keep & (marked == _max_pool(marked, radius))


def _max_pool(x: torch.Tensor, radius: int) -> torch.Tensor:
    """(B, H, W) -> the maximum over each (2r+1)^2 window (outside the image ignored).

    Separable: a max over rows, then over columns, equals the square window's max
    exactly, at 2 (2r+1) instead of (2r+1)^2 comparisons per pixel (r = 4: 5x faster
    than one 9x9 ``max_pool2d`` on a 640x640 heatmap on CPU).
    """
    b, h, w = x.shape
    k = 2 * radius + 1
    rows = F.max_pool1d(x.reshape(b * h, 1, w), k, stride=1, padding=radius).view(b, h, w)
    cols = rows.transpose(1, 2).reshape(b * w, 1, h)
    return F.max_pool1d(cols, k, stride=1, padding=radius).view(b, w, h).transpose(1, 2)


def _nms_mask(scores: torch.Tensor, radius: int, iterations: int) -> torch.Tensor:
    if radius == 0:
        return torch.ones_like(scores, dtype=torch.bool)
    zeros = torch.zeros_like(scores)
    keep = scores == _max_pool(scores, radius)
    for _ in range(iterations):
        suppressed = _max_pool(keep.to(scores.dtype), radius) > 0
        rest = torch.where(suppressed, zeros, scores)
        keep = keep | ((rest == _max_pool(rest, radius)) & ~suppressed)
    return keep


def select_keypoints(
    heatmap: torch.Tensor,
    threshold: float = 0.015,
    max_keypoints: int | None = 1000,
    nms_radius: int = 4,
    border: int = 4,
    valid_mask: torch.Tensor | None = None,
    image_sizes: list[tuple[int, int]] | None = None,
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Keypoints from a batch of heatmaps.

    Args:
        heatmap: (B, H, W) point probabilities.
        threshold: keep scores > threshold (>= 0).
        max_keypoints: keep the best this many per image (None or < 0: all).
        nms_radius: NMS window radius in pixels (0: no NMS).
        border: drop keypoints closer than this many pixels to the image edge
            (x < border or x > w - 1 - border), applied after NMS.
        valid_mask: optional (B, H, W) bool; invalid pixels are zeroed *before* NMS
            (e.g. outside a fisheye circle), so they neither become keypoints nor
            suppress valid ones.
        image_sizes: optional (h, w) per image when the heatmaps are padded (the
            image occupies the top-left corner): outside it is invalid, and ``border``
            is measured from the image's own edges.

    Returns:
        Per image ``(keypoints (N, 2) float32 (x, y), scores (N,))``, by descending
        score (ties in raster order).
    """
    if threshold < 0:
        raise ValueError(f"threshold must be >= 0, got {threshold}")
    b, h, w = heatmap.shape
    scores = heatmap.float()
    valid = torch.ones_like(scores, dtype=torch.bool) if valid_mask is None else valid_mask.to(torch.bool).clone()
    sizes = image_sizes or [(h, w)] * b
    if len(sizes) != b:
        raise ValueError(f"image_sizes: expected {b} sizes, got {len(sizes)}")
    for i, (hi, wi) in enumerate(sizes):
        valid[i, hi:], valid[i, :, wi:] = False, False
    scores = torch.where(valid, scores, torch.zeros_like(scores))
    keep = nms(scores, nms_radius, threshold=threshold)
    out = []
    for i, (hi, wi) in enumerate(sizes):
        k = keep[i].clone()
        if border > 0:
            k[:border], k[max(hi - border, 0) :], k[:, :border], k[:, max(wi - border, 0) :] = (
                False,
                False,
                False,
                False,
            )
        ys, xs = torch.nonzero(k, as_tuple=True)  # raster order
        s = scores[i, ys, xs]
        order = torch.sort(s, descending=True, stable=True).indices
        if max_keypoints is not None and max_keypoints >= 0:
            order = order[:max_keypoints]
        kp = torch.stack([xs[order], ys[order]], dim=-1).to(torch.float32)
        out.append((kp, s[order]))
    return out


def _grid(keypoints: torch.Tensor, h: int, w: int, cell: int) -> torch.Tensor:
    """Pixel (x, y) -> grid_sample coordinates (align_corners=False) of an (h, w) cell grid.

    Coarse coordinate u = (x + 0.5) / cell - 0.5 puts cell j's centroid 8j + 3.5 at u = j;
    normalised g = (2u + 1) / w - 1 = 2 (x + 0.5) / (cell w) - 1.
    """
    size = torch.tensor([cell * w, cell * h], dtype=keypoints.dtype, device=keypoints.device)
    return 2.0 * (keypoints + 0.5) / size - 1.0


def sample_descriptors(coarse: torch.Tensor, keypoints, cell: int = CELL):
    """Bicubic descriptors at keypoints, L2-normalised.

    Args:
        coarse: (B, D, h, w) cell descriptors.
        keypoints: a list of B (N_i, 2) tensors (x, y) in pixels, or a (B, N, 2) tensor.

    Returns:
        A list of (N_i, D) tensors, or (B, N, D) for a tensor input.
    """
    b, dim, h, w = coarse.shape
    as_list = not isinstance(keypoints, torch.Tensor)
    kps = list(keypoints) if as_list else [k for k in keypoints]
    if len(kps) != b:
        raise ValueError(f"sample_descriptors: {len(kps)} keypoint sets for a batch of {b}")
    n = max([len(k) for k in kps] + [1])
    grid = coarse.new_zeros((b, 1, n, 2), dtype=torch.float32)
    for i, k in enumerate(kps):
        if len(k):
            grid[i, 0, : len(k)] = _grid(torch.as_tensor(k, dtype=torch.float32, device=coarse.device), h, w, cell)
    # float32: bicubic grid_sample is not implemented for bf16 everywhere
    desc = F.grid_sample(coarse.float(), grid, mode="bicubic", padding_mode="border", align_corners=False)
    desc = F.normalize(desc[:, :, 0].transpose(1, 2), p=2, dim=-1, eps=1e-12)  # (B, n, D)
    if as_list:
        return [desc[i, : len(k)] for i, k in enumerate(kps)]
    return desc


def upsample_descriptors(coarse: torch.Tensor, cell: int = CELL) -> torch.Tensor:
    """Dense pixel descriptors (B, D, h*cell, w*cell): bicubic upsampling, L2-normalised.

    Equals ``sample_descriptors`` at every pixel centre (same kernel, same border rule).
    """
    dense = F.interpolate(coarse.float(), scale_factor=cell, mode="bicubic", align_corners=False)
    return F.normalize(dense, p=2, dim=1, eps=1e-12)
