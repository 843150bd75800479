"""Rotation accuracy of fisheye / perspective pairs: RQ, Kabsch, RANSAC, errors, AUC, end to end."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from hybridpoint.eval.rotation import (
    estimate_rotation,
    fisheye_bearings,
    kabsch,
    median_error,
    pair_rotation,
    perspective_bearings,
    rotation_auc,
    rotation_error_deg,
    view_rotation,
)
from hybridpoint.geometry.cameras import fisheye_like
from hybridpoint.geometry.homography import PRESETS, HomographyConfig, perspective_K, sample_homography, sample_view
from hybridpoint.geometry.mapping import fisheye_to_perspective


def axis_angle(axis, deg):
    """Rodrigues: the rotation by ``deg`` about ``axis``."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    a = math.radians(deg)
    S = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * S + (1 - math.cos(a)) * S @ S


def random_rotation(rng):
    return axis_angle(rng.normal(size=3), rng.uniform(5, 175))


def random_unit(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def horn(b1, b2):
    """Horn's closed-form quaternion least-squares rotation b2 ≈ R b1 (independent of SVD)."""
    S = b1.T @ b2  # S[a, b] = sum b1_a b2_b
    (xx, xy, xz), (yx, yy, yz), (zx, zy, zz) = S
    N = np.array(
        [
            [xx + yy + zz, yz - zy, zx - xz, xy - yx],
            [yz - zy, xx - yy - zz, xy + yx, zx + xz],
            [zx - xz, xy + yx, -xx + yy - zz, yz + zy],
            [xy - yx, zx + xz, yz + zy, -xx - yy + zz],
        ]
    )
    w, x, y, z = np.linalg.eigh(N)[1][:, -1]
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def cv2_rq(M):
    """cv2.RQDecomp3x3 of M (or -M if det < 0) with the diagonal made positive and K[2, 2] = 1."""
    M = -M if np.linalg.det(M) < 0 else M
    _, Kc, Qc, *_ = cv2.RQDecomp3x3(M)
    d = np.sign(np.diag(Kc))
    Kc, Qc = Kc * d, d[:, None] * Qc
    return Kc / Kc[2, 2], Qc


# -- view_rotation ------------------------------------------------------------------------


def sampled_views(n=40):
    rng = np.random.default_rng(7)
    for i in range(n):
        cfg = PRESETS["extreme"] if i % 2 else HomographyConfig()
        K = perspective_K(rng.uniform(*cfg.fov_deg), cfg.size)
        H, _ = sample_homography(rng, cfg)
        yield K, H


@pytest.mark.parametrize("flip", [False, True])
def test_view_rotation_matches_cv2_rq(flip):
    for K, H in sampled_views():
        H = -H if flip else H  # det(K H) < 0: the same pixel map, -M is decomposed
        M = K @ H
        K_eff, R = view_rotation(K, H)
        K_cv, R_cv = cv2_rq(M)
        np.testing.assert_allclose(K_eff, K_cv, rtol=1e-9, atol=1e-9 * np.abs(K_cv).max())
        np.testing.assert_allclose(R, R_cv, atol=1e-10)
        # structure, and K_eff R = M / scale with the scale fixed by R's unit third row
        assert np.all(np.tril(K_eff, -1) == 0) and np.all(np.diag(K_eff) > 0) and K_eff[2, 2] == 1
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
        scale = np.sign(np.linalg.det(M)) * np.linalg.norm(M[2])
        np.testing.assert_allclose(K_eff @ R, M / scale, rtol=1e-10, atol=1e-10 * np.abs(M / scale).max())


def test_view_rotation_pure_rotation_and_bearings():
    # H = R_true with K a pinhole: K_eff = K, R = R_true; view bearings are R_true r exactly
    rng = np.random.default_rng(1)
    R_true = axis_angle([0.3, -1.0, 0.2], 25.0)
    K = perspective_K(90.0, (320, 240))
    K_eff, R = view_rotation(K, R_true)
    np.testing.assert_allclose(K_eff, K, atol=1e-12)
    np.testing.assert_allclose(R, R_true, atol=1e-14)
    r = random_unit(rng, 50)
    r[:, 2] = np.abs(r[:, 2]) + 0.5
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    q = r @ (K @ R_true).T
    front = q[:, 2] > 0
    assert front.sum() > 30
    b2 = perspective_bearings(q[front, :2] / q[front, 2:], K_eff)
    np.testing.assert_allclose(np.linalg.norm(b2, axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(b2, r[front] @ R_true.T, atol=1e-12)


def test_view_rotation_rejects_singular():
    K = perspective_K(90.0, (320, 320))
    with pytest.raises(ValueError):
        view_rotation(K, np.diag([1.0, 1.0, 0.0]))
    with pytest.raises(ValueError):
        view_rotation(K, np.full((3, 3), np.nan))


# -- kabsch -------------------------------------------------------------------------------


def test_kabsch_exact_on_rotated_points():
    R_true = axis_angle([1.0, 2.0, -0.5], 73.0)
    # the unit axes scaled: the optimum is R_true itself, analytically
    b1 = np.diag([1.0, 2.0, 3.0])
    np.testing.assert_allclose(kabsch(b1, b1 @ R_true.T), R_true, atol=1e-14)
    rng = np.random.default_rng(2)
    p = rng.normal(size=(30, 3)) * [1.0, 3.0, 0.2]
    np.testing.assert_allclose(kabsch(p, p @ R_true.T), R_true, atol=1e-13)
    # two pairs determine the rotation exactly
    np.testing.assert_allclose(kabsch(p[:2], p[:2] @ R_true.T), R_true, atol=1e-12)


def test_kabsch_least_squares_matches_horn_and_weights():
    rng = np.random.default_rng(3)
    R_true = random_rotation(rng)
    b1 = random_unit(rng, 100)
    b2 = b1 @ R_true.T + rng.normal(scale=0.05, size=b1.shape)
    np.testing.assert_allclose(kabsch(b1, b2), horn(b1, b2), atol=1e-12)
    # weights: zero weight on corrupted pairs recovers the rotation; weights = repeated pairs
    bad = b2.copy()
    bad[:30] = random_unit(rng, 30)
    w = np.r_[np.zeros(30), np.ones(70)]
    np.testing.assert_allclose(kabsch(b1, bad, w), horn(b1[30:], bad[30:]), atol=1e-12)
    w = rng.integers(1, 4, size=100)
    np.testing.assert_allclose(kabsch(b1, b2, w), horn(np.repeat(b1, w, 0), np.repeat(b2, w, 0)), atol=1e-12)


def test_kabsch_returns_a_proper_rotation_for_a_reflection():
    rng = np.random.default_rng(4)
    b1 = random_unit(rng, 20)
    R = kabsch(b1, b1 * [1.0, 1.0, -1.0])
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


# -- estimate_rotation --------------------------------------------------------------------


def corrupted(rng, R_true, n=200, outlier_frac=0.4, noise_deg=0.0):
    b1 = random_unit(rng, n)
    b2 = b1 @ R_true.T
    if noise_deg:
        b2 = b2 + rng.normal(scale=math.radians(noise_deg), size=b2.shape)
        b2 /= np.linalg.norm(b2, axis=1, keepdims=True)
    out = rng.random(n) < outlier_frac
    b2[out] = random_unit(rng, int(out.sum()))
    return b1, b2, ~out


def test_estimate_rotation_noise_free_with_outliers():
    rng = np.random.default_rng(5)
    for _ in range(3):
        R_true = random_rotation(rng)
        b1, b2, good = corrupted(rng, R_true)
        R, inl = estimate_rotation(b1, b2, threshold_deg=0.5)
        assert rotation_error_deg(R, R_true) < 1e-6
        np.testing.assert_array_equal(inl, good)


def test_estimate_rotation_noisy():
    rng = np.random.default_rng(6)
    noise = 0.05  # degrees per bearing component
    R_true = random_rotation(rng)
    b1, b2, good = corrupted(rng, R_true, n=300, noise_deg=noise)
    R, inl = estimate_rotation(b1, b2, threshold_deg=10 * noise)
    # per bearing the angular noise is ~0.07 deg; over ~180 inliers the fit averages it down
    assert rotation_error_deg(R, R_true) < 0.5 * noise
    np.testing.assert_array_equal(inl, good)  # the noise stays far below the threshold
    # the result is the least-squares fit on its inliers, and those are the threshold rule
    np.testing.assert_allclose(R, horn(b1[inl], b2[inl]), atol=1e-12)
    ang = np.degrees(np.arccos(np.clip(np.sum((b1 @ R.T) * b2, axis=1), -1, 1)))
    np.testing.assert_array_equal(inl, ang <= 10 * noise)


def test_estimate_rotation_failures_and_determinism():
    rng = np.random.default_rng(8)
    b1 = random_unit(rng, 50)
    b2 = random_unit(rng, 50)  # no rotation explains these
    R, inl = estimate_rotation(b1, b2, threshold_deg=0.1, min_inliers=5)
    assert R is None and inl.shape == (50,) and not inl.any()
    R, inl = estimate_rotation(b1[:1], b2[:1], threshold_deg=1.0, min_inliers=1)
    assert R is None and not inl.any()
    R, inl = estimate_rotation(np.zeros((0, 3)), np.zeros((0, 3)), threshold_deg=1.0)
    assert R is None and inl.shape == (0,)
    R_true = random_rotation(rng)
    b1, b2, _ = corrupted(rng, R_true, noise_deg=0.1, outlier_frac=0.6)
    Ra, ia = estimate_rotation(b1, b2, 0.5, seed=3)
    Rb, ib = estimate_rotation(b1, b2, 0.5, seed=3)
    np.testing.assert_array_equal(Ra, Rb)
    np.testing.assert_array_equal(ia, ib)


# -- errors and AUC -----------------------------------------------------------------------


@pytest.mark.parametrize("deg", [1e-5, 0.3, 37.0, 120.0, 179.5])
def test_rotation_error_deg_analytic(deg):
    rng = np.random.default_rng(9)
    R_gt = random_rotation(rng)
    R_est = axis_angle(rng.normal(size=3), deg) @ R_gt
    assert rotation_error_deg(R_est, R_gt) == pytest.approx(deg, rel=1e-8, abs=1e-9)
    assert rotation_error_deg(R_gt, R_gt) == pytest.approx(0.0, abs=1e-12)
    assert rotation_error_deg(None, R_gt) == math.inf


def test_rotation_auc_by_hand():
    # sorted errors 0.1, 0.2 (and a failure): recall (0, 0), (0.1, 1/3), (0.2, 2/3), flat to t
    auc = rotation_auc([0.2, np.inf, 0.1], thresholds=(0.25, 0.5, 1.0))
    # t = 0.5: [0.1 * (0 + 1/3) / 2 + 0.1 * (1/3 + 2/3) / 2 + 0.3 * 2/3] / 0.5 = (1/60 + 3/60 + 12/60) / 0.5
    assert auc[0.5] == pytest.approx(8 / 15)
    assert auc[0.25] == pytest.approx((1 / 60 + 3 / 60 + 0.05 * 2 / 3) / 0.25)  # 0.4
    assert auc[1.0] == pytest.approx(1 / 60 + 3 / 60 + 0.8 * 2 / 3)  # 0.6
    assert rotation_auc([0.1, 0.2, np.nan], (0.5,))[0.5] == pytest.approx(8 / 15)  # NaN = failure
    assert rotation_auc([0.0, 0.0], (1.0,))[1.0] == pytest.approx(1.0)
    assert rotation_auc([np.inf, 5.0], (1.0,))[1.0] == 0.0
    assert math.isnan(rotation_auc([], (1.0,))[1.0])


def test_median_error():
    assert median_error([3.0, 1.0, 2.0]) == 2.0
    assert median_error([0.5, np.nan, np.inf, 0.1]) == math.inf
    assert median_error([0.5, np.nan, 0.1]) == 0.5


# -- end to end ---------------------------------------------------------------------------


def synthetic_pair(seed, n=300, outlier_frac=0.4):
    rng = np.random.default_rng(seed)
    cam = fisheye_like("equidistant", 480, 190.0)
    cfg = HomographyConfig()
    K, H, _ = sample_view(rng, cam, cfg)
    x1 = rng.uniform(-0.5, 479.5, size=(20 * n, 2))
    x2, ok = fisheye_to_perspective(x1, cam, K, H, cfg.size)
    x1, x2 = x1[ok][:n], x2[ok][:n]
    assert len(x1) == n
    out = rng.random(n) < outlier_frac
    x2[out] = rng.uniform(0, 319, size=(int(out.sum()), 2))
    # matches whose fisheye pixel is outside the 190-degree circle (the image corners)
    corners = np.array([[0.0, 0.0], [479.0, 0.0], [0.0, 479.0], [479.0, 479.0]])
    x1 = np.concatenate([x1, corners])
    x2 = np.concatenate([x2, rng.uniform(0, 319, size=(4, 2))])
    return cam, K, H, x1, x2, int((~out).sum())


def test_pair_rotation_end_to_end():
    cam, K, H, x1, x2, n_good = synthetic_pair(0)
    assert not fisheye_bearings(x1[-4:], cam)[1].any()
    res = pair_rotation(x1, x2, cam, K, H, threshold_px=3.0)
    assert set(res) == {"rot_err", "rot_inliers", "rot_matches"}
    assert res["rot_matches"] == len(x1)
    assert res["rot_inliers"] == n_good
    assert res["rot_err"] < 0.01
    # independently: the rotation cv2's RQ of K H gives, recovered by Horn on the true matches
    K_cv, R_cv = cv2_rq(K @ H)
    b1 = cam.unproject(x1[:-4])[0]
    b2 = perspective_bearings(x2[:-4], K_cv)
    R, inl = estimate_rotation(b1, b2, threshold_deg=math.degrees(math.atan(3.0 / K_cv[0, 0])))
    assert rotation_error_deg(R, R_cv) < 0.01
    assert rotation_error_deg(horn(b1[inl], b2[inl]), R_cv) < 1e-6
    # determinism: the same seed, the same result
    assert pair_rotation(x1, x2, cam, K, H, threshold_px=3.0) == res


def test_pair_rotation_noisy_and_failure():
    cam, K, H, x1, x2, _ = synthetic_pair(1, outlier_frac=0.3)
    rng = np.random.default_rng(11)
    noisy = x2 + rng.normal(scale=0.5, size=x2.shape)
    res = pair_rotation(x1, noisy, cam, K, H, threshold_px=3.0)
    K_cv, R_cv = cv2_rq(K @ H)
    f = 0.5 * (K_cv[0, 0] + K_cv[1, 1])
    assert res["rot_err"] < math.degrees(0.5 / f)  # well under one pixel's worth of angle
    # the threshold is atan(threshold_px / f): with 2 px noise some inliers fall outside it;
    # count them independently (true rotation, cv2's K_eff) and compare
    noisy = x2 + rng.normal(scale=2.0, size=x2.shape)
    res = pair_rotation(x1, noisy, cam, K, H, threshold_px=3.0)
    b1, ok = cam.unproject(x1)
    b2 = perspective_bearings(noisy, K_cv)
    ang = np.arccos(np.clip(np.sum((b1 @ R_cv.T) * b2, axis=1), -1, 1))
    expected = int((ok & (ang <= math.atan(3.0 / f))).sum())
    assert 0.5 * ok.sum() < expected < 0.7 * ok.sum()  # the threshold bites
    assert abs(res["rot_inliers"] - expected) <= 3
    assert res["rot_err"] < math.degrees(1.0 / f)  # 2 px noise per match, averaged over ~100 inliers
    empty = pair_rotation(np.zeros((0, 2)), np.zeros((0, 2)), cam, K, H)
    assert empty == {"rot_err": math.inf, "rot_inliers": 0, "rot_matches": 0}
