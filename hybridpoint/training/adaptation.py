"""Homographic Adaptation (paper 3.3, after SuperPoint): pseudo-labels from a trained detector.

For every image: draw N random 2D homographies, warp the image by each (batched on
the device with ``grid_sample``), run the detector on the warped batch, warp the
heatmaps back, average them over the views that see each pixel, then NMS, threshold
and top-k. Label files are written per shard by :mod:`hybridpoint.training.labels`.

Homographies are the paper's parametrisation H = H_R H_s H_k H_h H_T
(``hybridpoint.geometry.homography.compose_homography``, the 9 values a, sx, sy,
kx, ky, hx, hy, tx, ty), applied here as a 2D homography in *normalised image
coordinates*: u = (x + 0.5) / W * 2 - 1, v = (y + 0.5) / H * 2 - 1, so the image
spans [-1, 1]^2, its centre is 0 (rotation and scaling about the centre), and the
coordinates are exactly those of ``grid_sample(align_corners=False)``. A homography
H maps original coordinates to warped ones: warped(u') = image(H^-1 u').
:func:`pixel_homography` converts it to pixel coordinates (design.md convention,
which is also OpenCV's) for ``cv2.warpPerspective``.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from ..config import to_dict
from ..geometry.cameras import camera_from_json
from ..geometry.homography import compose_homography
from ..interrupt import Interrupted, check, deferred
from ..io import InputError, remove_temps, sha256_file
from ..models.paper.model import HybridPoint
from ..models.postprocess import logits_to_heatmap, select_keypoints
from ..shards import ShardSet
from .labels import label_path, pad_keypoints, read_label_info, write_labels


@dataclass
class HomographyRanges:
    """Ranges of the 2D adaptation homographies, normalised image coordinates (image = [-1, 1]^2).

    Each parameter is drawn uniformly from [-x, x] (or the given interval). These
    are image-space ranges (SuperPoint's adaptation defaults), not the ray-space
    ranges of ``HomographyConfig`` used to sample hybrid views.
    """

    rotation_deg: float = 25.0  # in-plane rotation a (H_R), degrees
    scale: tuple[float, float] = (0.8, 1.25)  # sx, sy (H_s), each drawn log-uniformly from this interval
    aspect: float = 0.1  # |log(sx / sy)| <= aspect: keeps the two scales close
    skew: float = 0.05  # kx, ky (H_k)
    perspective: float = 0.2  # hx, hy (H_h), the projective row
    translation: float = 0.2  # tx, ty (H_T), in half image sizes
    min_overlap: float = 0.6  # reject draws whose warped image sees less of the original
    max_tries: int = 100  # rejection-sampling bound per homography

    def __post_init__(self):
        lo, hi = self.scale
        if not 0 < lo <= hi:
            raise InputError(f"adaptation homography: scale must be a range 0 < lo <= hi, got {self.scale}")
        if not 0 < self.min_overlap <= 1 or self.max_tries < 1:
            raise InputError("adaptation homography: min_overlap must be in (0, 1] and max_tries >= 1")


@dataclass
class AdaptationConfig:
    num_homographies: int = 100  # N warps per image (paper: 100)
    include_identity: bool = True  # the first warp is the identity (the image itself, as SuperPoint)
    seed: int = 0  # homography draws: default_rng([seed, sample index in the set, view])
    homography: HomographyRanges = field(default_factory=HomographyRanges)
    chunk: int = 0  # warped views per detector forward (bounds memory); 0 = auto: 64 on GPU,
    # 2 on CPU (small batches stay in cache; bench/adaptation.py --chunk)
    images_per_batch: int = 4  # images adapted together (their B x N warps are chunked as above)
    nms_radius: int = 4  # non-maximum suppression radius, pixels
    threshold: float = 0.015  # minimum averaged score of a keypoint
    max_keypoints: int = 512  # M: keypoints kept per image (top-k by score), label rows
    border: int = 4  # ignore detections this close to the image / valid-mask edge, pixels
    device: str = "auto"  # "auto" = cuda if available, else cpu
    amp: bool = True  # bf16 autocast for the detector on GPU (ignored on CPU)

    def __post_init__(self):
        for name, lo in (
            ("num_homographies", 1),
            ("chunk", 0),
            ("images_per_batch", 1),
            ("nms_radius", 0),
            ("max_keypoints", 1),
            ("border", 0),
        ):
            if getattr(self, name) < lo:
                raise InputError(f"adaptation config: {name} must be >= {lo}, got {getattr(self, name)}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise InputError(f"adaptation config: device must be auto, cpu or cuda, got {self.device!r}")
        if self.threshold < 0:
            raise InputError(f"adaptation config: threshold must be >= 0, got {self.threshold}")


# -- homographies -------------------------------------------------------------------------


def _draw_params(rng: np.random.Generator, r: HomographyRanges) -> np.ndarray:
    """One draw of (a, sx, sy, kx, ky, hx, hy, tx, ty); a in radians."""
    a = math.radians(r.rotation_deg) * rng.uniform(-1, 1)
    lo, hi = math.log(r.scale[0]), math.log(r.scale[1])
    ls = rng.uniform(lo, hi)
    la = rng.uniform(-r.aspect, r.aspect) / 2
    kx, ky = rng.uniform(-r.skew, r.skew, 2)
    hx, hy = rng.uniform(-r.perspective, r.perspective, 2)
    tx, ty = rng.uniform(-r.translation, r.translation, 2)
    return np.array([a, math.exp(ls + la), math.exp(ls - la), kx, ky, hx, hy, tx, ty])


def _overlap(H: np.ndarray, n: int = 16) -> float:
    """Fraction of the warped image (n x n grid) whose source H^-1 u' lies inside [-1, 1]^2."""
    g = (np.arange(n) + 0.5) / n * 2 - 1
    u = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    src = np.concatenate([u, np.ones((len(u), 1))], 1) @ np.linalg.inv(H).T
    z = src[:, 2]
    with np.errstate(all="ignore"):
        xy = src[:, :2] / z[:, None]
    return float(np.mean((z > 0) & np.all(np.abs(xy) <= 1, axis=1)))


def sample_adaptation_homographies(
    rng: np.random.Generator, n: int, ranges: HomographyRanges, include_identity: bool = True
) -> np.ndarray:
    """(n, 3, 3) float64 homographies in normalised image coordinates (original -> warped).

    Each is H = H_R H_s H_k H_h H_T from :func:`compose_homography`, redrawn until the
    warped image sees at least ``min_overlap`` of the original (bounded tries).
    """

    out = np.empty((n, 3, 3))
    for j in range(n):
        if j == 0 and include_identity:
            out[j] = np.eye(3)
            continue
        for _ in range(ranges.max_tries):
            H = np.asarray(compose_homography(_draw_params(rng, ranges)), dtype=np.float64)
            if _overlap(H) >= ranges.min_overlap:
                break
        else:
            raise InputError(
                f"adaptation homography ranges: no draw in {ranges.max_tries} tries keeps "
                f"{ranges.min_overlap:.0%} of the image in view (narrow the ranges)"
            )
        out[j] = H / H[2, 2]
    return out


def pixel_homography(H: np.ndarray, width: int, height: int) -> np.ndarray:
    """A normalised-coordinate homography (..., 3, 3) as the same map on pixel coordinates.

    Pixel (x, y) (centre of pixel (0, 0) at (0, 0)) -> u = (x + 0.5) / W * 2 - 1, so
    H_pix = N^-1 H N with N that affine map; usable with ``cv2.warpPerspective``.
    """
    N = np.array([[2.0 / width, 0, 1.0 / width - 1], [0, 2.0 / height, 1.0 / height - 1], [0, 0, 1]])
    return np.linalg.inv(N) @ np.asarray(H, dtype=np.float64) @ N


# -- warping on the device --------------------------------------------------------------


def _grid(Hs: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Sampling grids (B, H, W, 2) for grid_sample: output pixel u -> Hs[b] u (normalised)."""
    dev, dt = Hs.device, Hs.dtype
    ys = (torch.arange(height, device=dev, dtype=dt) + 0.5) / height * 2 - 1
    xs = (torch.arange(width, device=dev, dtype=dt) + 0.5) / width * 2 - 1
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    pts = torch.stack([gx, gy, torch.ones_like(gx)], -1)  # (H, W, 3)
    m = torch.einsum("bij,hwj->bhwi", Hs, pts)
    z = m[..., 2:]
    # points at or behind the horizon of the homography map far outside the image
    z = torch.where(z.abs() > 1e-8, z, torch.full_like(z, 1e-8))
    xy = m[..., :2] / z
    xy = torch.where(m[..., 2:] > 0, xy, torch.full_like(xy, 4.0))
    return xy.clamp(-4.0, 4.0)


def warp_images(images: torch.Tensor, Hs: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
    """Warp (B, C, H, W) images by normalised homographies Hs (B, 3, 3): out(u') = in(H^-1 u').

    Bilinear, zeros outside the source image (``align_corners=False``, so pixel
    centres sit where design.md puts them).
    """
    B, _, h, w = images.shape
    grid = _grid(torch.linalg.inv(Hs.to(torch.float64)).to(images.dtype), h, w)
    return F.grid_sample(images, grid, mode=mode, padding_mode="zeros", align_corners=False)


def _erode(mask: torch.Tensor, radius: int) -> torch.Tensor:
    """Binary erosion of (B, 1, H, W) {0, 1} masks by a (2r+1)^2 square (outside = 0)."""
    if radius <= 0:
        return mask
    k = 2 * radius + 1
    inv = F.pad(1 - mask, (radius,) * 4, value=1.0)
    # a square is separable: a row max then a column max (2k instead of k^2 compares per pixel)
    return 1 - F.max_pool2d(F.max_pool2d(inv, (1, k), stride=1), (k, 1), stride=1)


def _inside_box(grid: torch.Tensor, border: int) -> torch.Tensor:
    """(B, 1, H, W) {0, 1}: grid positions whose nearest source pixel lies >= border px inside the image.

    Pixel x is at least ``border`` inside when border <= x <= W - 1 - border; its
    nearest-neighbour cell spans u in [2 border / W - 1, 1 - 2 border / W).
    """
    h, w = grid.shape[1:3]
    gx, gy = grid[..., 0], grid[..., 1]
    bx, by = 2.0 * border / w, 2.0 * border / h
    ok = (gx >= bx - 1) & (gx < 1 - bx) & (gy >= by - 1) & (gy < 1 - by)
    return ok.to(grid.dtype)[:, None]


def adapt_heatmaps(
    heatmap_fn, images: torch.Tensor, masks: torch.Tensor | None, Hs: torch.Tensor, cfg: AdaptationConfig
) -> torch.Tensor:
    """Averaged heatmaps of Homographic Adaptation.

    Args:
        heatmap_fn: (n, 1, H, W) float images in [0, 1] -> (n, H, W) detection heatmaps.
        images: (B, 1, H, W) float in [0, 1], on the device.
        masks: (B, 1, H, W) {0, 1} float, the pixels that hold image content (a fisheye
            camera's valid region), or None: the whole image (perspective images; the
            visible region is then computed from the sampling grid, no mask warps).
        Hs: (B, N, 3, 3) normalised homographies, original -> warped.
        cfg: ``chunk`` (views per forward) and ``border``.

    Returns:
        (B, H, W): for each pixel, the mean of the warped-back heatmaps over the views
        in which it lies inside the valid region eroded by ``border`` pixels (in the
        warped view: detections along the artificial edges of a warp do not count); 0
        where no view sees it, and outside the (eroded) original valid region.
    """
    B, _, h, w = images.shape
    N = Hs.shape[1]
    chunk = cfg.chunk if cfg.chunk > 0 else (64 if images.is_cuda else 2)
    flat_H = Hs.reshape(B * N, 3, 3).to(torch.float64)
    owner = torch.arange(B, device=images.device).repeat_interleave(N)
    total = torch.zeros(B, h, w, device=images.device, dtype=torch.float32)
    count = torch.zeros_like(total)
    for s in range(0, B * N, chunk):
        idx = owner[s : s + chunk]
        H = flat_H[s : s + chunk]
        fwd = _grid(torch.linalg.inv(H).float(), h, w)  # warped pixel -> source position
        warped = F.grid_sample(images[idx], fwd, mode="bilinear", padding_mode="zeros", align_corners=False)
        if masks is None:
            valid = _inside_box(fwd, cfg.border)
        else:
            valid = F.grid_sample(masks[idx], fwd, mode="nearest", padding_mode="zeros", align_corners=False)
            valid = _erode(valid, cfg.border)
        heat = heatmap_fn(warped).float().unsqueeze(1) * valid
        back = _grid(H.float(), h, w)  # original pixel -> warped position
        both = F.grid_sample(
            torch.cat([heat, valid], 1), back, mode="bilinear", padding_mode="zeros", align_corners=False
        )
        total.index_add_(0, idx, both[:, 0])
        count.index_add_(0, idx, both[:, 1])
    # the original valid region, eroded, bounds where labels may lie
    inside = _erode(torch.ones_like(images) if masks is None else masks, cfg.border)[:, 0]
    return torch.where(count > 1e-6, total / count.clamp_min(1e-6), torch.zeros_like(total)) * inside


# -- labelling images ---------------------------------------------------------------------


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: no GPU is available")
    return torch.device(name)


def detector_heatmap_fn(net: torch.nn.Module, device: torch.device, amp: bool = True):
    """(n, 1, H, W) images -> (n, H, W) heatmaps of ``net`` (eval mode, no gradients)."""

    net.eval()
    use_amp = amp and device.type == "cuda"

    @torch.no_grad()
    def fn(images: torch.Tensor) -> torch.Tensor:
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_amp):
            logits = net(images)["logits"]
        return logits_to_heatmap(logits.float())

    return fn


def homographies_for(sample_index: int, view: int, cfg: AdaptationConfig) -> np.ndarray:
    """The (N, 3, 3) adaptation homographies of one image: view 0 = the image (fisheye), 1..K = views."""
    rng = np.random.default_rng([cfg.seed, sample_index, view])
    return sample_adaptation_homographies(rng, cfg.num_homographies, cfg.homography, cfg.include_identity)


def label_images(
    heatmap_fn,
    images: np.ndarray,
    masks: np.ndarray | None,
    Hs: np.ndarray,
    cfg: AdaptationConfig,
    device: torch.device,
) -> np.ndarray:
    """Homographic Adaptation of a batch of same-size images -> (B, M, 3) label rows.

    Args:
        heatmap_fn: see :func:`detector_heatmap_fn`.
        images: (B, H, W) uint8 grayscale.
        masks: (B, H, W) bool valid regions (fisheye), or None (all valid).
        Hs: (B, N, 3, 3) normalised homographies (see :func:`homographies_for`).

    Returns:
        (B, M, 3) float32 (x, y, score), best first, NaN-padded (M = cfg.max_keypoints).
    """

    img = torch.from_numpy(np.ascontiguousarray(images)).to(device).float().div_(255.0)[:, None]
    m = None if masks is None else torch.from_numpy(np.ascontiguousarray(masks)).to(device).float()[:, None]
    heat = adapt_heatmaps(heatmap_fn, img, m, torch.from_numpy(Hs).to(device), cfg)
    picked = select_keypoints(
        heat,
        threshold=cfg.threshold,
        max_keypoints=cfg.max_keypoints,
        nms_radius=cfg.nms_radius,
        border=cfg.border,
        valid_mask=None if m is None else m[:, 0] > 0,
    )
    return np.stack([pad_keypoints(k.cpu().numpy(), s.cpu().numpy(), cfg.max_keypoints) for k, s in picked])


def _masks_of(cameras: list[str]) -> np.ndarray:
    """(B, H, W) valid masks of fisheye cameras given as JSON (cached per distinct camera)."""

    cache: dict[str, np.ndarray] = {}
    for c in cameras:
        if c not in cache:
            cache[c] = camera_from_json(c).valid_mask()
    return np.stack([cache[c] for c in cameras])


def label_shard(heatmap_fn, shards, shard: int, cfg: AdaptationConfig, device: torch.device, progress=None) -> dict:
    """The label arrays (``labels.LABEL_DATASETS[kind]``) of shard ``shard`` of a ShardSet."""
    entries = shards.index["shards"]
    start = int(sum(e["count"] for e in entries[:shard]))
    n = int(entries[shard]["count"])
    out: dict[str, list] = {}
    step = max(1, cfg.images_per_batch)
    for b in range(start, start + n, step):
        check()  # a SIGTERM / SIGINT is taken between batches (hybridpoint.interrupt)
        samples = [shards.sample(i) for i in range(b, min(b + step, start + n))]
        ids = [int(s["index"]) for s in samples]
        for name, arr in _label_samples(heatmap_fn, shards.kind, samples, ids, cfg, device).items():
            out.setdefault(name, []).append(arr)
        if progress is not None:
            progress.update(len(samples))
    return {k: np.concatenate(v) for k, v in out.items()}


def _label_samples(heatmap_fn, kind: str, samples: list[dict], ids: list[int], cfg, device) -> dict:
    if kind == "images":
        imgs = np.stack([s["image"] for s in samples])
        Hs = np.stack([homographies_for(i, 0, cfg) for i in ids])
        return {"keypoints": label_images(heatmap_fn, imgs, None, Hs, cfg, device)}
    fe = np.stack([s["fisheye/image"] for s in samples])
    masks = _masks_of([s["fisheye/camera"] for s in samples])
    Hs = np.stack([homographies_for(i, 0, cfg) for i in ids])
    fe_labels = label_images(heatmap_fn, fe, masks, Hs, cfg, device)
    views = np.stack([s["perspective/image"] for s in samples])  # (B, K, h, w)
    B, K = views.shape[:2]
    Hv = np.stack([homographies_for(i, 1 + k, cfg) for i in ids for k in range(K)])
    pv = label_images(heatmap_fn, views.reshape(B * K, *views.shape[2:]), None, Hv, cfg, device)
    return {"fisheye/keypoints": fe_labels, "perspective/keypoints": pv.reshape(B, K, *pv.shape[1:])}


def label_set(checkpoint: str | Path, set_dir: str | Path, out_dir: str | Path, cfg: AdaptationConfig) -> Path:
    """Label every image of a shard set; one label file per shard in ``out_dir``; return ``out_dir``.

    Resumable: a shard whose label file exists (same shard digest, detector digest and
    config) is skipped; a label file made by another detector or config is an error
    (label into a fresh folder). Images (``images`` sets) or the fisheye image and each
    of the K views (``hybrid`` sets) are labelled; fisheye labels stay inside the
    camera's valid region. SIGTERM / SIGINT stop it between batches, dropping the shard in
    progress (``hybridpoint.interrupt``); the same command resumes.
    """

    shards = ShardSet(set_dir)
    if shards.kind not in ("images", "hybrid"):
        raise InputError(
            f"{set_dir}: Homographic Adaptation labels images or hybrid sets, this is a '{shards.kind}' set"
        )
    out_dir = Path(out_dir)
    remove_temps(out_dir)  # label files a killed run was writing (the folder is this set's labels alone)
    digest = sha256_file(checkpoint)
    config = to_dict(cfg)
    todo = []
    for j, e in enumerate(shards.index["shards"]):
        path = label_path(out_dir, e["name"])
        if not path.exists():
            todo.append(j)
            continue
        info = read_label_info(path)
        if (info.source_sha256, info.detector, info.config) != (e["sha256"], digest, json.loads(json.dumps(config))):
            raise InputError(f"{path}: exists but was made for another shard, detector or config; use a fresh folder")
    if not todo:
        return out_dir
    device = resolve_device(cfg.device)
    fn = detector_heatmap_fn(load_detector(checkpoint, device), device, cfg.amp)
    total = sum(shards.index["shards"][j]["count"] for j in todo)
    bar = tqdm(total=total, desc="homographic adaptation", unit="img", file=sys.stderr, disable=None)
    try:
        with deferred(), bar:
            for j in todo:
                e = shards.index["shards"][j]
                arrays = label_shard(fn, shards, j, cfg, device, bar)
                write_labels(label_path(out_dir, e["name"]), shards.kind, arrays, e["sha256"], digest, config)
    except Interrupted as e:
        n = len(shards.index["shards"])
        done = sum(label_path(out_dir, x["name"]).exists() for x in shards.index["shards"])
        raise e.annotate(where=f"with {done} of {n} label files written") from None
    return out_dir


def load_detector(checkpoint: str | Path, device: torch.device) -> torch.nn.Module:
    """The network of a hybridpoint checkpoint (format per docs/architecture.md), on ``device``."""

    return HybridPoint.load(checkpoint, device=device).net.eval()
