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
            "model": self.model, "matrix": self.matrix.tolist(), "inliers": self.num_inliers,
            "matches": int(self.inliers.size), "mean_inlier_error_px": float(e.mean()) if e.size else None,
            "iterations": self.iterations, "inlier_mask": [bool(b) for b in self.inliers],
        }


MIN_SAMPLES = {"homography": 4, "rotation": 2}


def fit_homography(r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """DLT: the M (3, 3) with r2 x (M r1) = 0 in least squares, rays (N, 3), N >= 4."""
    z = np.zeros_like(r1)
    # two independent rows of the cross product per correspondence
    a = np.concatenate([z, -r2[:, 2:3] * r1, r2[:, 1:2] * r1], axis=1)
    b = np.concatenate([r2[:, 2:3] * r1, z, -r2[:, 0:1] * r1], axis=1)
    A = np.concatenate([a, b], axis=0)
    M = np.linalg.svd(A)[2][-1].reshape(3, 3)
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


def estimate_from_rays(r1: np.ndarray, x2: np.ndarray, K: np.ndarray, cfg: EstimateConfig | None = None) -> EstimateResult:
    """RANSAC fit of x2 ~ K M r1 from fisheye rays r1 (N, 3) and perspective pixels x2 (N, 2)."""
    cfg = cfg or EstimateConfig()
    if cfg.model not in MIN_SAMPLES:
        raise InputError(f"estimate: unknown model {cfg.model!r} (known: {', '.join(MIN_SAMPLES)})")
    r1 = np.asarray(r1, dtype=np.float64).reshape(-1, 3)
    x2 = np.asarray(x2, dtype=np.float64).reshape(-1, 2)
    K = np.asarray(K, dtype=np.float64)
    n, s = len(r1), MIN_SAMPLES[cfg.model]
    if n < s:
        raise InputError(f"estimate: {n} matches, the {cfg.model} model needs at least {s}")
    r2 = np.concatenate([x2, np.ones((n, 1))], axis=1) @ np.linalg.inv(K).T
    r2 /= np.linalg.norm(r2, axis=1, keepdims=True)
    fit = fit_homography if cfg.model == "homography" else fit_rotation
    rng = np.random.default_rng(cfg.seed)
    best, best_key, it, needed = None, (-1, math.inf), 0, cfg.max_iterations
    while it < min(needed, cfg.max_iterations):
        it += 1
        idx = rng.choice(n, size=s, replace=False)
        M = fit(r1[idx], r2[idx])
        if not np.all(np.isfinite(M)):
            continue
        err = reprojection_errors(M, r1, x2, K)
        inl = err <= cfg.threshold_px
        key = (int(inl.sum()), float(err[inl].mean()) if inl.any() else math.inf)
        if key[0] > best_key[0] or (key[0] == best_key[0] and key[1] < best_key[1]):
            best, best_key = M, key
            w = key[0] / n
            if w >= 1.0:
                needed = it
            elif w > 0:
                needed = int(math.ceil(math.log(1 - cfg.confidence) / math.log(max(1 - w**s, 1e-300))))
    if best is None:
        raise InputError(f"estimate: no {cfg.model} model could be fitted to the {n} matches (degenerate rays)")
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


def estimate_between_cameras(x1: np.ndarray, x2: np.ndarray, camera, K: np.ndarray, cfg: EstimateConfig | None = None) -> EstimateResult:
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
