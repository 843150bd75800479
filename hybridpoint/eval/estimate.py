"""Fit the ray-space homography (or a rotation) between a fisheye and a perspective camera.

From matched pixels x1 (fisheye) and x2 (perspective): fisheye rays r1 =
camera.unproject(x1), perspective rays r2 ~ K^-1 [x2, 1]. The model is the one of
design.md, x2 ~ K M r1, with M a general 3x3 ray-space homography (8 dof, minimal
sample 4) or a rotation R_persp_from_fisheye (3 dof, minimal sample 2, the real-rig
case of a distant scene). RANSAC scores a model by the reprojection error in the
perspective image (pixels; a ray that lands behind the perspective camera is an
outlier), then refits on all inliers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..io import InputError


@dataclass
class EstimateConfig:
    model: str = "homography"  # "homography" (ray-space H, 8 dof) or "rotation" (3 dof)
    threshold_px: float = 3.0  # inlier threshold: reprojection error in perspective pixels
    confidence: float = 0.999  # RANSAC stops once an all-inlier sample was drawn with this probability
    max_iterations: int = 5000  # hard cap on RANSAC iterations
    refinements: int = 2  # refit on the inliers this many times
    seed: int = 0  # RANSAC sampling seed

    def validate(self) -> EstimateConfig:
        """InputError for a model this does not fit; else self."""
        if self.model not in MIN_SAMPLES:
            raise InputError(f"estimate: unknown model {self.model!r} (known: {', '.join(MIN_SAMPLES)})")
        return self


@dataclass
class EstimateResult:
    """``matrix`` (3, 3) maps fisheye rays to perspective rays (x2 ~ K matrix r1), with the
    sign for which inlier rays point forward, scaled to det = 1. ``inliers`` (N,) bool."""

    model: str
    matrix: np.ndarray
    inliers: np.ndarray
    errors_px: np.ndarray
    iterations: int

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())

    def to_dict(self) -> dict:
        e = self.errors_px[self.inliers]
        return {
            "model": self.model,
            "matrix": self.matrix.tolist(),
            "inliers": self.num_inliers,
            "matches": int(self.inliers.size),
            "mean_inlier_error_px": float(e.mean()) if e.size else None,
            "iterations": self.iterations,
            "inlier_mask": [bool(b) for b in self.inliers],
        }


MIN_SAMPLES = {"homography": 4, "rotation": 2}


def fit_homography(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """DLT: the M (3, 3) with r2 x (M r1) = 0 in least squares, rays (N, 3), N >= 4."""
    z = np.zeros_like(r1)
    # two independent rows of the cross product per correspondence
    a = np.concatenate([z, -r2[:, 2:3] * r1, r2[:, 1:2] * r1], axis=1)
    b = np.concatenate([r2[:, 2:3] * r1, z, -r2[:, 0:1] * r1], axis=1)
    A = np.concatenate([a, b], axis=0)
    # only V is needed: the thin SVD skips the (2N, 2N) U (0.3 s at N = 1000); with fewer
    # than 9 rows (N = 4) the null vector is only in the full V
    M = np.linalg.svd(A, full_matrices=len(A) < 9)[2][-1].reshape(3, 3)
    # sign: inlier rays must point forward (r2 . M r1 > 0 for most of them)
    if np.sum(np.einsum("ij,ij->i", r1 @ M.T, r2)) < 0:
        M = -M
    d = np.linalg.det(M)
    return M / np.cbrt(abs(d)) if abs(d) > 1e-300 else M


def fit_rotation(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """Kabsch: the rotation R minimising sum |r2 - R r1|^2 over unit rays (N, 3), N >= 2."""
    U, _, Vt = np.linalg.svd(r2.T @ r1)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def reprojection_errors(M: np.ndarray, r1: np.ndarray, x2: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N,) pixel distance between x2 and K M r1 projected; inf where the ray lands behind."""
    q = r1 @ (K @ M).T
    front = q[:, 2] > 1e-12
    p = q[:, :2] / np.where(front, q[:, 2], 1.0)[:, None]
    e = np.linalg.norm(p - x2, axis=1)
    return np.where(front, e, np.inf)


def fit_homographies(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """Batched ``fit_homography``: rays (B, S, 3) -> (B, 3, 3), same sign and scale rules."""
    z = np.zeros_like(r1)
    a = np.concatenate([z, -r2[..., 2:3] * r1, r2[..., 1:2] * r1], axis=-1)
    b = np.concatenate([r2[..., 2:3] * r1, z, -r2[..., 0:1] * r1], axis=-1)
    A = np.concatenate([a, b], axis=1)  # (B, 2S, 9); full_matrices: the last row of V^T spans the null space
    M = np.linalg.svd(A)[2][:, -1].reshape(-1, 3, 3)
    flip = np.einsum("bij,bsj,bsi->b", M, r1, r2) < 0
    M[flip] *= -1.0
    d = np.abs(np.linalg.det(M))
    return M / np.where(d > 1e-300, np.cbrt(d), 1.0)[:, None, None]


def fit_rotations(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """Batched ``fit_rotation``: rays (B, S, 3) -> (B, 3, 3) rotations."""
    U, _, Vt = np.linalg.svd(np.einsum("bsi,bsj->bij", r2, r1))
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.zeros((len(U), 3, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = np.where(d == 0, 1.0, d)
    return U @ D @ Vt


def batch_reprojection_errors(M: np.ndarray, r1: np.ndarray, x2: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``reprojection_errors`` for B models (B, 3, 3) at once: (B, N) pixels, inf behind."""
    q = (K @ M) @ r1.T  # (B, 3, N): one matmul, coordinates kept in separate contiguous rows
    front = q[:, 2] > 1e-12
    z = np.where(front, q[:, 2], 1.0)
    dx = q[:, 0] / z - x2[:, 0]
    dy = q[:, 1] / z - x2[:, 1]
    e = np.sqrt(dx * dx + dy * dy)
    e[~front] = np.inf
    return e


def ransac_iterations(inlier_ratio, sample_size: int, confidence: float) -> np.ndarray:
    """The standard adaptive bound: draws needed so that an all-inlier sample was drawn
    with probability ``confidence``: ceil(log(1 - p) / log(1 - w^s)); 0 at w = 1, a huge
    number at w = 0. Vectorised over ``inlier_ratio``."""
    w = np.asarray(inlier_ratio, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        good = np.clip(w, 0.0, 1.0) ** sample_size
        n = np.log(1.0 - confidence) / np.log1p(-np.minimum(good, 1.0))
    n = np.where(good >= 1.0, 0.0, np.where(good <= 0.0, np.inf, np.ceil(np.maximum(n, 0.0))))
    return np.minimum(n, 2.0**62)


def _draw_samples(rng: np.random.Generator, n: int, size: int, count: int) -> np.ndarray:
    """(count, size) index samples, each without repetition (rows with repeats are redrawn)."""
    idx = rng.integers(0, n, (count, size))
    while True:
        srt = np.sort(idx, axis=1)
        bad = np.flatnonzero((srt[:, 1:] == srt[:, :-1]).any(axis=1))
        if bad.size == 0:
            return idx
        idx[bad] = rng.integers(0, n, (bad.size, size))


RANSAC_BATCH = 256  # hypotheses fitted and scored per vectorised round (bounded by N, see below)


def estimate_from_rays(
    r1: np.ndarray, x2: np.ndarray, K: np.ndarray, cfg: EstimateConfig | None = None
) -> EstimateResult:
    """RANSAC fit of x2 ~ K M r1 from fisheye rays r1 (N, 3) and perspective pixels x2 (N, 2).

    Vectorised: hypotheses are drawn, fitted (batched SVD) and scored against all
    matches in rounds of up to ``RANSAC_BATCH``. Within a round, the best-so-far model
    and the adaptive bound ``ransac_iterations`` are tracked per hypothesis in draw
    order, so the search stops at exactly the hypothesis where a sequential RANSAC
    would stop (at most ``cfg.max_iterations``); a model replaces the best only if it
    has more inliers, or as many with a lower mean inlier error.
    """
    cfg = (cfg or EstimateConfig()).validate()
    r1 = np.asarray(r1, dtype=np.float64).reshape(-1, 3)
    x2 = np.asarray(x2, dtype=np.float64).reshape(-1, 2)
    K = np.asarray(K, dtype=np.float64)
    n, s = len(r1), MIN_SAMPLES[cfg.model]
    if n < s:
        raise InputError(f"estimate: {n} matches, the {cfg.model} model needs at least {s}")
    r2 = np.concatenate([x2, np.ones((n, 1))], axis=1) @ np.linalg.inv(K).T
    r2 /= np.linalg.norm(r2, axis=1, keepdims=True)
    fits = fit_homographies if cfg.model == "homography" else fit_rotations
    rng = np.random.default_rng(cfg.seed)
    # scoring key, lexicographic (more inliers, then lower mean error) as one float:
    # count - mean / (threshold + 1) with 0 <= mean <= threshold
    scale = 1.0 / (cfg.threshold_px + 1.0)
    best, best_key, best_count, it = None, -math.inf, 0, 0
    cap = int(max(8, min(RANSAC_BATCH, 4_000_000 // max(3 * n, 1))))  # bounds the (B, 3, N) arrays
    batch = min(32, cap)  # rounds grow 32, 64, ... to cap: easy pairs stop after a few dozen draws
    limit = max(int(cfg.max_iterations), 0)
    while it < limit and it < ransac_iterations(best_count / n, s, cfg.confidence):
        b = min(batch, limit - it)
        batch = min(2 * batch, cap)
        idx = _draw_samples(rng, n, s, b)
        M = fits(r1[idx], r2[idx])
        finite = np.all(np.isfinite(M), axis=(1, 2))
        M = np.where(finite[:, None, None], M, 0.0)
        err = batch_reprojection_errors(M, r1, x2, K)
        inl = err <= cfg.threshold_px
        cnt = inl.sum(1)
        mean = np.where(cnt > 0, np.where(inl, err, 0.0).sum(1) / np.maximum(cnt, 1), 0.0)
        key = np.where(finite, cnt - scale * mean, -math.inf)
        # running best in draw order (strict improvement only), then the running bound
        prev = np.maximum.accumulate(np.concatenate([[best_key], key]))[:-1]
        improved = key > prev
        owner = np.maximum.accumulate(np.where(improved, np.arange(b), -1))  # index of the running best (-1: earlier)
        run_count = np.where(owner >= 0, cnt[np.maximum(owner, 0)], best_count)
        needed = ransac_iterations(run_count / n, s, cfg.confidence)
        stop = np.flatnonzero(it + np.arange(1, b + 1) >= np.minimum(needed, limit))
        last = int(stop[0]) if stop.size else b - 1
        if owner[last] >= 0:
            j = int(owner[last])
            best, best_key, best_count = M[j], float(key[j]), int(cnt[j])
        it += last + 1
        if stop.size:
            break
    if best is None:
        raise InputError(f"estimate: no {cfg.model} model could be fitted to the {n} matches (degenerate rays)")
    fit = fit_homography if cfg.model == "homography" else fit_rotation
    err = reprojection_errors(best, r1, x2, K)
    inl = err <= cfg.threshold_px
    for _ in range(cfg.refinements):
        if inl.sum() < s:
            break
        M = fit(r1[inl], r2[inl])
        e2 = reprojection_errors(M, r1, x2, K)
        i2 = e2 <= cfg.threshold_px
        if i2.sum() < inl.sum():
            break
        best, err, inl = M, e2, i2
    return EstimateResult(cfg.model, best, inl, err, it)


def estimate_between_cameras(
    x1: np.ndarray, x2: np.ndarray, camera, K: np.ndarray, cfg: EstimateConfig | None = None
) -> EstimateResult:
    """RANSAC on rays from matched fisheye pixels x1 (N, 2) and perspective pixels x2 (N, 2).

    Matches whose fisheye pixel has no valid ray are outliers from the start.
    """
    rays, ok = camera.unproject(np.asarray(x1, dtype=np.float64).reshape(-1, 2))
    x2 = np.asarray(x2, dtype=np.float64).reshape(-1, 2)
    idx = np.flatnonzero(ok)
    sub = estimate_from_rays(rays[idx], x2[idx], K, cfg)
    inliers = np.zeros(len(x2), dtype=bool)
    inliers[idx] = sub.inliers
    errors = np.full(len(x2), np.inf)
    errors[idx] = sub.errors_px
    return EstimateResult(sub.model, sub.matrix, inliers, errors, sub.iterations)
