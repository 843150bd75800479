"""The training losses of paper Sec. 3.2: detector cross-entropy, descriptor InfoNCE, total.

Cells: an image of H x W pixels has h x w = H/8 x W/8 cells; cell (i, j) covers
pixels x in 8j..8j+7, y in 8i..8i+7 (design.md: pixel centre (0, 0) at (0.0, 0.0)),
its centroid is (8j + 3.5, 8i + 3.5), and its flat index is i * w + j.

Detector (eq. det-crossentropy): per cell a 65-way cross-entropy. The label of a
cell is the in-cell index dy * 8 + dx of its keypoint's pixel, or 64 ("no point").
A keypoint (x, y) falls in the pixel of its nearest pixel centre,
(floor(x + 0.5), floor(y + 0.5)); keypoints outside the image are ignored. With
several keypoints in a cell one is picked uniformly at random per call (from the
``torch.Generator`` passed in, so a run is reproducible; ``generator=None`` picks the
first listed). A cell is *valid* when at least ``min_valid_fraction`` of its 64
pixels are valid in the image's valid mask (default 1.0: all of them, so cells
straddling a fisheye circle's rim, whose labels are unreliable, do not count);
L(I) is the mean over the valid cells. L_det = L(I) + mean over the K views of L(I'_k).

Descriptor (eq. descriptor): for view k, D_k are the fisheye cells whose centroid
maps inside perspective view k through the hybrid homography, x2 ~ K H r with
r = camera.unproject(centroid) (:func:`hybridpoint.geometry.mapping.fisheye_to_perspective`):
the ray must be valid, in front of the perspective camera (third coordinate of K H r > 0),
and x2 inside [-0.5, w'-0.5] x [-0.5, h'-0.5].
The positive is the perspective cell containing x2: column floor((x2 + 0.5) / 8),
row floor((y2 + 0.5) / 8) (clamped to the last cell for x2 = w' - 0.5 exactly).
L_{d o f}(I, I'_k) = mean over D_k of -log softmax_tau(d . d'), the softmax over ALL
cells of view k; L_des = mean over the views with a non-empty D_k.

Batches: every loss is computed per sample and averaged over the samples (samples
with no valid cell / no correspondence at all are left out of that mean).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from .geometry.cameras import CameraModel
from .geometry.mapping import fisheye_to_perspective
from .io import InputError

CELL = 8
NO_POINT = CELL * CELL  # index of the "no point" bin


@dataclass(frozen=True)
class LossConfig:
    """Weights of the total loss L = L_det + gamma L_des (paper Sec. 6.2)."""

    gamma: float = 0.001  # weight of the descriptor loss (paper: 0.001)
    tau: float = 0.15  # InfoNCE temperature (paper: 0.15)
    # A cell counts in the detector loss if at least this fraction of its pixels is
    # valid (1.0: all 64 pixels inside the image's valid region).
    min_valid_fraction: float = 1.0

    def __post_init__(self):
        if not self.tau > 0:
            raise InputError(f"loss config: tau must be > 0, got {self.tau}")
        if not self.gamma >= 0:
            raise InputError(f"loss config: gamma must be >= 0, got {self.gamma}")
        if not 0 < self.min_valid_fraction <= 1:
            raise InputError(f"loss config: min_valid_fraction must be in (0, 1], got {self.min_valid_fraction}")


# -- detector loss ----------------------------------------------------------------
def keypoint_list(keypoints, device=None) -> list[torch.Tensor]:
    """Keypoints per image as a list of (M_i, 2) float tensors (x, y), NaN rows dropped.

    Accepts a list of (M_i, 2) or (M_i, 3) arrays/tensors (a third column, e.g. a
    pseudo-label score, is ignored), or a (B, M, 2|3) array/tensor, NaN-padded.
    """
    if isinstance(keypoints, (torch.Tensor, np.ndarray)) and keypoints.ndim == 3:
        keypoints = list(keypoints)
    out = []
    for i, k in enumerate(keypoints):
        t = torch.as_tensor(np.asarray(k) if not isinstance(k, torch.Tensor) else k)
        if t.numel() == 0:
            t = t.reshape(0, 2)
        if t.ndim != 2 or t.shape[1] not in (2, 3):
            raise ValueError(f"keypoints[{i}]: expected shape (M, 2) or (M, 3), got {tuple(t.shape)}")
        t = t[:, :2].to(device=device, dtype=torch.float32)
        out.append(t[torch.isfinite(t).all(dim=1)])
    return out


def keypoints_to_labels(
    keypoints, h: int, w: int, generator: torch.Generator | None = None, device=None
) -> torch.Tensor:
    """Detector targets: (B, h, w) int64, dy * 8 + dx of the cell's (picked) keypoint, 64 = none.

    ``h, w`` are the cell grid (image H/8, W/8). With several keypoints in one cell, one
    is picked uniformly at random with ``generator`` (None: the first listed).
    """
    kps = keypoint_list(keypoints, device)
    b = len(kps)
    labels = torch.full((b * h * w,), NO_POINT, dtype=torch.int64, device=device)
    if b == 0:
        return labels.view(0, h, w)
    pts = torch.cat(kps)
    img = torch.cat([torch.full((len(k),), i, dtype=torch.int64, device=device) for i, k in enumerate(kps)])
    ix = torch.floor(pts[:, 0] + 0.5).to(torch.int64)
    iy = torch.floor(pts[:, 1] + 0.5).to(torch.int64)
    inside = (ix >= 0) & (ix < w * CELL) & (iy >= 0) & (iy < h * CELL)
    ix, iy, img = ix[inside], iy[inside], img[inside]
    n = ix.numel()
    if n == 0:
        return labels.view(b, h, w)
    cell = img * (h * w) + (iy // CELL) * w + ix // CELL
    offset = (iy % CELL) * CELL + ix % CELL
    # a random rank per point; each cell keeps its point of smallest rank
    # (scatter_reduce "amin" is deterministic, unlike an overwriting scatter)
    if generator is None:
        rank = torch.arange(n, device=device)
    else:
        rank = torch.randperm(n, generator=generator, device=generator.device).to(device)
    best = torch.full((b * h * w,), n, dtype=torch.int64, device=device)
    best.scatter_reduce_(0, cell, rank, reduce="amin")
    point_of_rank = torch.empty(n, dtype=torch.int64, device=device)
    point_of_rank[rank] = torch.arange(n, device=device)
    has = best < n
    labels[has] = offset[point_of_rank[best[has]]]
    return labels.view(b, h, w)


def cell_validity(
    valid_mask: torch.Tensor | None, h: int, w: int, batch: int, min_valid_fraction: float = 1.0, device=None
) -> torch.Tensor:
    """(B, h, w) bool: cells with at least ``min_valid_fraction`` of their pixels valid.

    ``valid_mask``: (B, 8h, 8w) bool pixel mask, or None (every cell valid).
    """
    if valid_mask is None:
        return torch.ones((batch, h, w), dtype=torch.bool, device=device)
    m = torch.as_tensor(valid_mask, device=device)
    if tuple(m.shape) != (batch, h * CELL, w * CELL):
        raise ValueError(f"valid_mask: expected shape {(batch, h * CELL, w * CELL)}, got {tuple(m.shape)}")
    frac = F.avg_pool2d(m.to(torch.float32)[:, None], CELL)[:, 0]
    return frac >= min_valid_fraction - 1e-6


def detector_loss_per_image(
    logits: torch.Tensor, labels: torch.Tensor, cell_valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per image mean cross-entropy over valid cells: (loss (B,), has_valid_cells (B,) bool).

    logits (B, 65, h, w), labels (B, h, w) int64, cell_valid (B, h, w) bool. Images
    without a valid cell get loss 0.
    """
    ce = F.cross_entropy(logits.float(), labels, reduction="none")
    valid = cell_valid.to(ce.dtype)
    count = valid.sum(dim=(1, 2))
    loss = (ce * valid).sum(dim=(1, 2)) / count.clamp(min=1)
    return loss, count > 0


def _masked_mean(values: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
    okf = ok.to(values.dtype)
    # a batch with nothing valid gives 0, still attached to the graph
    return (values * okf).sum() / okf.sum().clamp(min=1)


def detector_loss(
    logits: torch.Tensor,
    keypoints,
    valid_mask: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    min_valid_fraction: float = 1.0,
    reduction: str = "mean",
) -> torch.Tensor:
    """Eq. det-crossentropy over a batch.

    Args:
        logits: (B, 65, h, w) detector logits.
        keypoints: per image (M_i, 2) points (x, y) in pixels (see ``keypoint_list``).
        valid_mask: optional (B, 8h, 8w) bool pixel mask (see ``cell_validity``).
        generator: draws the keypoint kept in cells holding several.
        reduction: "mean" (over images that have valid cells) or "none" ((B,)).
    """
    b, c, h, w = logits.shape
    if c != NO_POINT + 1:
        raise ValueError(f"logits: expected {NO_POINT + 1} channels, got {c}")
    labels = keypoints_to_labels(keypoints, h, w, generator, device=logits.device)
    if labels.shape[0] != b:
        raise ValueError(f"keypoints: {labels.shape[0]} sets for a batch of {b}")
    valid = cell_validity(valid_mask, h, w, b, min_valid_fraction, device=logits.device)
    loss, ok = detector_loss_per_image(logits, labels, valid)
    if reduction == "none":
        return loss
    return _masked_mean(loss, ok)


# -- descriptor correspondences (numpy, for the data loader) ----------------------
def descriptor_correspondences(
    fisheye_camera: CameraModel, K, H, fisheye_hw: tuple[int, int], persp_hw: tuple[int, int], cell: int = CELL
) -> tuple[np.ndarray, np.ndarray]:
    """The set D_k of one view and its positives, in float64.

    Args:
        fisheye_camera: the fisheye camera at the resolution of the fisheye image.
        K, H: (3, 3) perspective intrinsics and hybrid homography (x2 ~ K H r).
        fisheye_hw, persp_hw: (height, width) of the fisheye and perspective images
            fed to the network (multiples of ``cell``); the cell grids are defined on them.

    Returns:
        ``(fisheye_cell_idx, persp_cell_idx)``: int64 (M,) flat cell indices
        (i * w + j) of the fisheye cells in D_k, ascending, and of their positives.
    """
    (fh, fw), (ph, pw) = fisheye_hw, persp_hw
    for name, (a, b_) in (("fisheye_hw", fisheye_hw), ("persp_hw", persp_hw)):
        if a % cell or b_ % cell or a <= 0 or b_ <= 0:
            raise ValueError(f"{name}: sizes must be positive multiples of {cell}, got {a}x{b_}")
    K = np.asarray(K, dtype=np.float64)
    H = np.asarray(H, dtype=np.float64)
    if K.shape != (3, 3) or H.shape != (3, 3):
        raise ValueError(f"K and H must be (3, 3), got {K.shape} and {H.shape}")
    hc, wc = fh // cell, fw // cell
    jj, ii = np.meshgrid(np.arange(wc), np.arange(hc))
    centroids = np.stack([cell * jj + (cell - 1) / 2, cell * ii + (cell - 1) / 2], axis=-1).reshape(-1, 2)
    x2y2, ok = fisheye_to_perspective(centroids, fisheye_camera, K, H, (pw, ph))
    x2, y2 = x2y2[:, 0], x2y2[:, 1]
    pwc, phc = pw // cell, ph // cell
    col = np.clip(np.floor((x2[ok] + 0.5) / cell).astype(np.int64), 0, pwc - 1)
    row = np.clip(np.floor((y2[ok] + 0.5) / cell).astype(np.int64), 0, phc - 1)
    return np.flatnonzero(ok).astype(np.int64), row * pwc + col


def descriptor_positives(fisheye_camera: CameraModel, Ks, Hs, fisheye_hw, persp_hw, cell: int = CELL) -> np.ndarray:
    """(K, N) int64 for the K views of one sample: the positive perspective cell of each of
    the N = (H/8)(W/8) fisheye cells, or -1 where the cell is not in D_k.

    This fixed-shape form is what ``descriptor_loss`` takes (stacked to (B, K, N));
    a data loader precomputes it per sample.
    """
    Ks, Hs = np.asarray(Ks, dtype=np.float64), np.asarray(Hs, dtype=np.float64)
    n = (fisheye_hw[0] // cell) * (fisheye_hw[1] // cell)
    out = np.full((len(Ks), n), -1, dtype=np.int64)
    for k in range(len(Ks)):
        f_idx, p_idx = descriptor_correspondences(fisheye_camera, Ks[k], Hs[k], fisheye_hw, persp_hw, cell)
        out[k, f_idx] = p_idx
    return out


# -- descriptor loss (torch) ----------------------------------------------------------
def descriptor_loss_per_view(
    fisheye_desc: torch.Tensor,
    persp_desc: torch.Tensor,
    positive: torch.Tensor,
    tau: float = 0.15,
    method: str = "gather",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. descriptor per (sample, view): (loss (B, K), has_correspondences (B, K) bool).

    Args:
        fisheye_desc: (B, D, h, w) unit cell descriptors of the fisheye images.
        persp_desc: (B, K, D, h', w') or (B*K, D, h', w') of the perspective views.
        positive: (B, K, h*w) int64, the positive cell of view k per fisheye cell, -1 if none.
        method: "gather" computes similarities only for the fisheye cells in D_k
            (padded to the largest |D_k| of the batch); "dense" for all fisheye cells,
            masked. Same values; see bench/descriptor_loss.py for their speed.
    """
    b, d, h, w = fisheye_desc.shape
    kv = positive.shape[1]
    if persp_desc.ndim == 4:
        persp_desc = persp_desc.reshape(b, kv, *persp_desc.shape[1:])
    if persp_desc.shape[:3] != (b, kv, d) or positive.shape != (b, kv, h * w):
        raise ValueError(
            f"descriptor_loss: shapes disagree: fisheye {tuple(fisheye_desc.shape)}, "
            f"perspective {tuple(persp_desc.shape)}, positive {tuple(positive.shape)}"
        )
    positive = positive.to(device=fisheye_desc.device, dtype=torch.int64)
    # similarities / tau reach 1 / 0.15: bf16 autocast would round them by ~0.03
    with torch.autocast(fisheye_desc.device.type, enabled=False):
        return _descriptor_nll(fisheye_desc.float(), persp_desc.float(), positive, tau, method)


def _descriptor_nll(fisheye_desc, persp_desc, positive, tau, method):
    b, d, h, w = fisheye_desc.shape
    kv = positive.shape[1]
    fd = fisheye_desc.flatten(2).transpose(1, 2)  # (B, N, D)
    pd = persp_desc.flatten(3)  # (B, K, D, N')
    valid = positive >= 0
    if method == "dense":
        logits = torch.einsum("bnd,bkdm->bknm", fd, pd) / tau  # (B, K, N, N')
        pos, rows = positive.clamp(min=0), valid
    elif method == "gather":
        counts = valid.sum(-1)
        m = max(int(counts.max()), 1)
        # valid rows first, in index order
        idx = torch.argsort((~valid).to(torch.int8), dim=-1, stable=True)[..., :m]  # (B, K, M)
        anchors = torch.gather(fd[:, None].expand(b, kv, h * w, d), 2, idx[..., None].expand(b, kv, m, d))
        logits = anchors @ pd / tau  # (B, K, M, N')
        pos = torch.gather(positive, 2, idx).clamp(min=0)
        rows = torch.arange(m, device=idx.device) < counts[..., None]
    else:
        raise ValueError(f"descriptor_loss: unknown method {method!r}")
    nll = torch.logsumexp(logits, dim=-1) - torch.gather(logits, -1, pos[..., None])[..., 0]
    rowsf = rows.to(nll.dtype)
    count = rowsf.sum(-1)
    return (nll * rowsf).sum(-1) / count.clamp(min=1), count > 0


def descriptor_loss(
    fisheye_desc: torch.Tensor,
    persp_desc: torch.Tensor,
    positive: torch.Tensor,
    tau: float = 0.15,
    reduction: str = "mean",
    method: str = "gather",
) -> torch.Tensor:
    """L_des: per sample the mean over its views with correspondences, then the batch mean
    ("mean", over samples with any) or per sample ("none", (B,))."""
    per_view, ok = descriptor_loss_per_view(fisheye_desc, persp_desc, positive, tau, method)
    per_sample = (per_view * ok).sum(-1) / ok.sum(-1).clamp(min=1)
    if reduction == "none":
        return per_sample
    return _masked_mean(per_sample, ok.any(-1))


# -- total loss ----------------------------------------------------------------
def _flat_views(keypoints, b: int, k: int) -> list:
    """Perspective keypoints as B*K sets, sample-major."""
    if isinstance(keypoints, (torch.Tensor, np.ndarray)) and keypoints.ndim == 4:
        return list(keypoints.reshape(b * k, *keypoints.shape[2:]))
    keypoints = list(keypoints)
    if len(keypoints) == b and all(isinstance(v, (list, tuple)) for v in keypoints):
        keypoints = [kp for views in keypoints for kp in views]
    if len(keypoints) != b * k:
        raise ValueError(f"perspective keypoints: expected {b} x {k} sets, got {len(keypoints)}")
    return keypoints


def total_loss(
    fisheye: dict[str, torch.Tensor],
    perspective: dict[str, torch.Tensor],
    fisheye_keypoints,
    perspective_keypoints,
    positive: torch.Tensor,
    fisheye_valid: torch.Tensor | None = None,
    perspective_valid: torch.Tensor | None = None,
    config: LossConfig = LossConfig(),
    generator: torch.Generator | None = None,
) -> dict[str, torch.Tensor]:
    """L = L_det + gamma L_des (eq. Loss) over a batch of B fisheye images with K views each.

    Args:
        fisheye: the network's output on the fisheye images: logits (B, 65, h, w),
            descriptors (B, D, h, w).
        perspective: its output on the views, (B*K, ...) sample-major (or (B, K, ...)).
        fisheye_keypoints: B keypoint sets (pseudo-labels Y), see ``keypoint_list``.
        perspective_keypoints: B*K sets (a flat list, B lists of K, or (B, K, M, 2|3)).
        positive: (B, K, h*w) int64 from ``descriptor_positives``.
        fisheye_valid: optional (B, H, W) bool fisheye valid mask.
        perspective_valid: optional (B*K, H', W') bool.

    Returns:
        ``{"loss", "det", "det_fisheye", "det_perspective", "des"}`` scalars (batch means;
        "loss" = "det" + gamma "des", "det" = "det_fisheye" + "det_perspective").
    """
    positive = torch.as_tensor(positive, device=fisheye["logits"].device)
    b, kv = positive.shape[:2]
    f_logits = fisheye["logits"]
    p_logits = perspective["logits"]
    p_logits = p_logits.reshape(b * kv, *p_logits.shape[-3:])
    p_desc = perspective["descriptors"]
    p_desc = p_desc.reshape(b, kv, *p_desc.shape[-3:])
    frac = config.min_valid_fraction

    h, w = f_logits.shape[-2:]
    labels = keypoints_to_labels(fisheye_keypoints, h, w, generator, device=f_logits.device)
    det_f, ok_f = detector_loss_per_image(
        f_logits, labels, cell_validity(fisheye_valid, h, w, b, frac, f_logits.device)
    )
    h2, w2 = p_logits.shape[-2:]
    labels = keypoints_to_labels(_flat_views(perspective_keypoints, b, kv), h2, w2, generator, device=f_logits.device)
    det_p, ok_p = detector_loss_per_image(
        p_logits, labels, cell_validity(perspective_valid, h2, w2, b * kv, frac, f_logits.device)
    )
    det_p, ok_p = det_p.view(b, kv), ok_p.view(b, kv)
    det_p = (det_p * ok_p).sum(-1) / ok_p.sum(-1).clamp(min=1)

    det_fisheye = _masked_mean(det_f, ok_f)
    det_perspective = _masked_mean(det_p, ok_p.any(-1))
    des = descriptor_loss(fisheye["descriptors"], p_desc, positive, config.tau)
    det = det_fisheye + det_perspective
    return {
        "loss": det + config.gamma * des,
        "det": det,
        "det_fisheye": det_fisheye,
        "det_perspective": det_perspective,
        "des": des,
    }
