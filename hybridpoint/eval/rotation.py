"""Downstream rotation accuracy of fisheye / perspective matches that share a centre.

A perspective view (K, H) of a fisheye image maps the fisheye unit ray r to the pixel
x2 ~ K H r (hybridpoint.geometry.homography; H stored with the sign for which
r ~ H^-1 K^-1 [x2, 1] points along the ray). M = K H is any invertible 3x3 matrix, so
the view is a central pinhole camera: M = s K_eff R (RQ decomposition, s != 0) with
K_eff upper triangular, positive diagonal, K_eff[2, 2] = 1, and R a proper rotation.
Bearings of view pixels are b2 = normalize(K_eff^-1 [x, y, 1]) (z > 0) and of fisheye
pixels b1 = camera.unproject(x1); true correspondences satisfy b2 = R b1.

From matched pixels the rotation is estimated by RANSAC over minimal two-bearing
samples (Kabsch) and compared with the view's R (the angle of R_est R^T, degrees);
a set of errors is summarised by the pose AUC of SuperGlue / LightGlue and the median.
Pixels are (x, y) with pixel centres at integers (docs/design.md). Failures are
``inf`` errors everywhere.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "estimate_rotation",
    "fisheye_bearings",
    "kabsch",
    "median_error",
    "pair_rotation",
    "perspective_bearings",
    "rotation_auc",
    "rotation_error_deg",
    "view_rotation",
]

# hypotheses x points scored at once in RANSAC (bounds the temporary (k, n, 3) arrays)
_CHUNK = 1 << 18


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _as_rows(a, name: str, width: int) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != width:
        raise ValueError(f"{name}: expected shape (N, {width}), got {a.shape}")
    return a


# -- the view as a rotated pinhole ---------------------------------------------------------


def view_rotation(K, H) -> tuple[np.ndarray, np.ndarray]:
    """RQ decomposition of the view M = K H: (K_eff (3, 3), R (3, 3)) with M = s K_eff R.

    K_eff is upper triangular with a positive diagonal and K_eff[2, 2] = 1; R is a proper
    rotation (det +1) with b2 = R b1 between the bearings of corresponding pixels. If
    det M < 0, -M (the same homogeneous pixel map) is decomposed, so s < 0; such a view
    is mirrored (its bearings satisfy b2 = -R b1) and never comes from
    compose_homography, whose det is sx sy (1 - kx ky) > 0. Raises
    ValueError when M is not finite or singular, or (a numerical guard) when the
    rotation factor still has det -1.
    """
    M = np.asarray(K, dtype=np.float64) @ np.asarray(H, dtype=np.float64)
    if M.shape != (3, 3) or not np.isfinite(M).all():
        raise ValueError(f"view_rotation: K H must be a finite 3x3 matrix, got shape {M.shape}")
    det = np.linalg.det(M)
    if not abs(det) > 1e-12 * np.linalg.norm(M) ** 3:
        raise ValueError("view_rotation: K H is singular")
    if det < 0:
        M = -M
    # RQ through QR of the row-reversed transpose: P M = (P Q)(...), P the exchange matrix
    q, r = np.linalg.qr(M[::-1].T)
    K_eff = r.T[::-1, ::-1]
    R = q.T[::-1]
    d = np.sign(np.diag(K_eff))
    d[d == 0] = 1.0
    K_eff = K_eff * d  # scale columns ...
    R = d[:, None] * R  # ... and rows: K_eff R unchanged
    if np.linalg.det(R) < 0:
        raise ValueError("view_rotation: the rotation factor of K H has det -1")
    K_eff = K_eff / K_eff[2, 2]
    K_eff[np.tril_indices(3, -1)] = 0.0
    return K_eff, R


def perspective_bearings(x2, K_eff) -> np.ndarray:
    """Unit bearings (N, 3) normalize(K_eff^-1 [x, y, 1]) of view pixels x2 (N, 2); z > 0."""
    x2 = _as_rows(x2, "x2", 2)
    Kinv = np.linalg.inv(np.asarray(K_eff, dtype=np.float64))
    return _unit(np.concatenate([x2, np.ones((len(x2), 1))], axis=1) @ Kinv.T)


def fisheye_bearings(x1, camera) -> tuple[np.ndarray, np.ndarray]:
    """``camera.unproject(x1)``: unit rays (N, 3) and valid (N,) of fisheye pixels x1 (N, 2)."""
    return camera.unproject(_as_rows(x1, "x1", 2))


# -- estimation ----------------------------------------------------------------------


def _kabsch_from_cov(C: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) maximising trace(R^T C) for C (..., 3, 3) (SVD, det-corrected)."""
    U, _, Vt = np.linalg.svd(C)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def kabsch(b1, b2, weights=None) -> np.ndarray:
    """The rotation R (3, 3) minimising sum_i w_i |b2_i - R b1_i|^2 (b1, b2 (N, 3)); det R = +1."""
    b1 = _as_rows(b1, "b1", 3)
    b2 = _as_rows(b2, "b2", 3)
    if len(b1) != len(b2):
        raise ValueError(f"kabsch: b1 and b2 differ in length ({len(b1)} vs {len(b2)})")
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if len(w) != len(b1):
            raise ValueError(f"kabsch: {len(w)} weights for {len(b1)} points")
        b2 = b2 * w[:, None]
    return _kabsch_from_cov(b2.T @ b1)


def _angles(R: np.ndarray, b1: np.ndarray, b2: np.ndarray) -> np.ndarray:
    """Angles (rad) between R b1 and b2: R (..., 3, 3), b1 b2 (N, 3) -> (..., N) (atan2: exact near 0)."""
    p = b1 @ np.swapaxes(R, -1, -2)
    return np.arctan2(np.linalg.norm(np.cross(p, b2), axis=-1), np.sum(p * b2, axis=-1))


def estimate_rotation(
    b1, b2, threshold_deg: float, iterations: int = 500, seed: int = 0, min_inliers: int = 3
) -> tuple[np.ndarray | None, np.ndarray]:
    """RANSAC rotation R with b2 ≈ R b1 from bearings b1, b2 (N, 3) (normalised here).

    ``iterations`` minimal samples of two distinct pairs, drawn from
    ``np.random.default_rng(seed)``, each give a hypothesis (Kabsch on the two pairs; all
    are fitted and scored at once). A pair is an inlier when the angle between R b1 and
    b2 is <= ``threshold_deg``; the hypothesis with the most inliers wins (ties: the
    lower summed inlier angle, then the earlier draw). It is refitted by Kabsch on its
    inliers, the inliers recomputed and refitted once more; the returned mask is that of
    the returned R. Returns (None, all False) with fewer than 2 pairs or fewer than
    ``min_inliers`` inliers. Deterministic for a seed.
    """
    b1 = _unit(_as_rows(b1, "b1", 3))
    b2 = _unit(_as_rows(b2, "b2", 3))
    n = len(b1)
    if len(b2) != n:
        raise ValueError(f"estimate_rotation: b1 and b2 differ in length ({n} vs {len(b2)})")
    if not threshold_deg > 0:
        raise ValueError(f"estimate_rotation: threshold_deg must be positive, got {threshold_deg}")
    if iterations < 1:
        raise ValueError(f"estimate_rotation: iterations must be >= 1, got {iterations}")
    none = np.zeros(n, dtype=bool)
    finite = np.isfinite(b1).all(axis=1) & np.isfinite(b2).all(axis=1)
    if n < 2 or finite.sum() < 2:
        return None, none
    thr = math.radians(threshold_deg)

    rng = np.random.default_rng(seed)
    idx = np.flatnonzero(finite)
    m = len(idx)
    i = rng.integers(0, m, size=iterations)
    j = (i + rng.integers(1, m, size=iterations)) % m  # distinct from i
    i, j = idx[i], idx[j]
    C = b2[i, :, None] * b1[i, None, :] + b2[j, :, None] * b1[j, None, :]
    hyps = _kabsch_from_cov(C)

    counts = np.empty(iterations, dtype=np.int64)
    sums = np.empty(iterations)
    step = max(1, _CHUNK // max(n, 1))
    for s in range(0, iterations, step):
        a = _angles(hyps[s : s + step], b1, b2)
        inl = a <= thr  # NaN angles (non-finite bearings) are never inliers
        counts[s : s + step] = inl.sum(axis=1)
        sums[s : s + step] = np.where(inl, a, 0.0).sum(axis=1)
    best = int(np.lexsort((np.arange(iterations), sums, -counts))[0])

    R = hyps[best]
    inliers = _angles(R, b1, b2) <= thr
    for _ in range(2):  # refit, recompute the inliers, refit again
        if inliers.sum() < 2:
            break
        R = kabsch(b1[inliers], b2[inliers])
        inliers = _angles(R, b1, b2) <= thr
    if inliers.sum() < max(min_inliers, 2):
        return None, none
    return R, inliers


# -- errors and their summaries ------------------------------------------------------------


def rotation_error_deg(R_est, R_gt) -> float:
    """The angle (degrees) of R_est R_gt^T; ``inf`` when R_est is None.

    atan2(|vee(E - E^T)| / 2, (trace E - 1) / 2) with E = R_est R_gt^T: for a rotation it
    equals arccos of the clipped cosine, but stays accurate near 0 degrees.
    """
    if R_est is None:
        return math.inf
    E = np.asarray(R_est, dtype=np.float64) @ np.asarray(R_gt, dtype=np.float64).T
    if not np.isfinite(E).all():
        return math.inf
    c = np.clip((np.trace(E) - 1.0) / 2.0, -1.0, 1.0)
    s = 0.5 * math.hypot(E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1])
    return math.degrees(math.atan2(s, c))


def _failures_inf(errors_deg) -> np.ndarray:
    e = np.asarray(errors_deg, dtype=np.float64).reshape(-1)
    e = np.where(np.isnan(e), np.inf, e)
    if (e < 0).any():
        raise ValueError("rotation errors must be non-negative")
    return e


def rotation_auc(errors_deg, thresholds=(0.25, 0.5, 1.0)) -> dict[float, float]:
    """Pose AUC (SuperGlue / LightGlue ``pose_auc``): {t: area under the recall curve up to t, / t}.

    The errors are sorted; the recall curve runs through (0, 0) and (e_k, k / n), the
    area is the trapezoid rule over the errors below t, held flat from the last one to t.
    Failures (inf / NaN) count as errors above every threshold. NaN for no errors.
    """
    e = np.sort(_failures_inf(errors_deg))
    n = len(e)
    out: dict[float, float] = {}
    for t in thresholds:
        t = float(t)
        if not t > 0:
            raise ValueError(f"rotation_auc: thresholds must be positive, got {t}")
        if n == 0:
            out[t] = math.nan
            continue
        errs = np.r_[0.0, e]
        recall = np.r_[0.0, np.arange(1, n + 1) / n]
        last = int(np.searchsorted(errs, t))
        r = np.r_[recall[:last], recall[last - 1]]
        x = np.r_[errs[:last], t]
        out[t] = float(np.sum(np.diff(x) * (r[1:] + r[:-1]) / 2) / t)
    return out


def median_error(errors) -> float:
    """Median of the errors, failures (inf / NaN) counted as inf; NaN for no errors."""
    e = _failures_inf(errors)
    return float(np.median(e)) if len(e) else math.nan


# -- one image pair -------------------------------------------------------------------------


def pair_rotation(kp1, kp2, camera, K, H, threshold_px: float = 3.0, iterations: int = 500, seed: int = 0) -> dict:
    """Rotation accuracy of one fisheye / view pair from its matches.

    kp1 (M, 2) fisheye pixels and kp2 (M, 2) view pixels of the M matches; (K, H) the
    view. Matches whose fisheye pixel does not unproject validly are dropped; RANSAC
    (:func:`estimate_rotation`) runs with the angular threshold atan(threshold_px / f),
    f the mean of K_eff's two focal lengths (:func:`view_rotation`), and its rotation is
    compared with the view's R. Returns ``rot_err`` (degrees, inf on failure),
    ``rot_inliers`` (int) and ``rot_matches`` (M).
    """
    kp1 = _as_rows(kp1, "kp1", 2)
    kp2 = _as_rows(kp2, "kp2", 2)
    if len(kp1) != len(kp2):
        raise ValueError(f"pair_rotation: {len(kp1)} fisheye and {len(kp2)} perspective keypoints")
    K_eff, R_gt = view_rotation(K, H)
    f = 0.5 * (K_eff[0, 0] + K_eff[1, 1])
    threshold_deg = math.degrees(math.atan(threshold_px / f))
    b1, valid = fisheye_bearings(kp1, camera)
    valid = valid & np.isfinite(kp2).all(axis=1)
    b2 = perspective_bearings(kp2[valid], K_eff)
    R, inliers = estimate_rotation(b1[valid], b2, threshold_deg, iterations=iterations, seed=seed)
    return {
        "rot_err": rotation_error_deg(R, R_gt),
        "rot_inliers": int(inliers.sum()),
        "rot_matches": len(kp1),
    }
