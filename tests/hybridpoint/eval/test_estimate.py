"""RANSAC on rays recovers a known rotation / ray-space homography despite outliers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hybridpoint.eval.estimate import EstimateConfig, estimate_between_cameras, fit_homography
from hybridpoint.geometry.cameras import Equidistant


def rotation(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = math.radians(deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * k @ k  # Rodrigues


def synthetic(M, n=200, outliers=0.35, noise=0.3, seed=0):
    """Correspondences x1 <-> x2 ~ K M r1 through an equidistant fisheye, with gross outliers."""
    cam = Equidistant(width=640, height=640, fx=160.0, fy=160.0, cx=319.5, cy=319.5, fov_deg=220.0)
    K = np.array([[300.0, 0, 319.5], [0, 300.0, 239.5], [0, 0, 1]])
    rng = np.random.default_rng(seed)
    # perspective pixels first, back through M to fisheye pixels (so every point is in view)
    x2 = rng.uniform([0, 0], [639, 479], (n, 2))
    r = np.concatenate([x2, np.ones((n, 1))], 1) @ np.linalg.inv(K @ M).T
    x1, ok = cam.project(r)
    assert ok.all()
    x2_obs = x2 + rng.normal(0, noise, x2.shape)
    bad = rng.random(n) < outliers
    x2_obs[bad] = rng.uniform([0, 0], [639, 479], (int(bad.sum()), 2))
    # an outlier that happens to land near its true position is not really an outlier
    truly_bad = bad & (np.linalg.norm(x2_obs - x2, axis=1) > 6.0)
    return cam, K, x1, x2_obs, truly_bad


def angle_deg(Ra, Rb):
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return math.degrees(math.acos(np.clip(c, -1, 1)))


def test_rotation_recovered():
    R = rotation([0.3, 1.0, 0.2], 60.0)
    cam, K, x1, x2, bad = synthetic(R)
    res = estimate_between_cameras(x1, x2, cam, K, EstimateConfig(model="rotation", threshold_px=2.0))
    assert angle_deg(res.matrix, R) < 0.05
    assert np.linalg.det(res.matrix) == pytest.approx(1.0)
    assert not (res.inliers & bad).any()
    assert res.inliers[~bad].mean() > 0.97


def test_homography_recovered_up_to_positive_scale():
    M = rotation([0.0, 1.0, 0.0], 50.0) @ np.array([[1.2, 0.1, 0.0], [0.05, 0.9, 0.0], [0.02, -0.03, 1.0]])
    cam, K, x1, x2, bad = synthetic(M, seed=1)
    res = estimate_between_cameras(x1, x2, cam, K, EstimateConfig(model="homography", threshold_px=2.0))
    est = res.matrix / np.linalg.norm(res.matrix)
    true = M / np.linalg.norm(M)  # positive scale: the sign must come out right too
    np.testing.assert_allclose(est, true, atol=2e-3)
    assert not (res.inliers & bad).any()
    assert res.inliers[~bad].mean() > 0.97
    assert res.to_dict()["inliers"] == res.num_inliers


def test_dlt_exact_on_clean_rays():
    rng = np.random.default_rng(5)
    M = rng.normal(size=(3, 3))
    r1 = rng.normal(size=(10, 3))
    r1 /= np.linalg.norm(r1, axis=1, keepdims=True)
    r2 = r1 @ M.T
    r2 /= np.linalg.norm(r2, axis=1, keepdims=True)
    est = fit_homography(r1, r2)
    np.testing.assert_allclose(est / np.linalg.norm(est), M / np.linalg.norm(M), atol=1e-9)


def test_too_few_matches_is_an_input_error():
    from hybridpoint.io import InputError

    cam, K, x1, x2, _ = synthetic(np.eye(3), n=3, outliers=0.0)
    with pytest.raises(InputError, match="at least 4"):
        estimate_between_cameras(x1, x2, cam, K)


def test_batched_fits_equal_single_fits():
    from hybridpoint.eval.estimate import fit_homographies, fit_rotation, fit_rotations

    rng = np.random.default_rng(2)
    r1 = rng.normal(size=(6, 4, 3))
    r2 = rng.normal(size=(6, 4, 3))
    H = fit_homographies(r1, r2)
    Rb = fit_rotations(r1[:, :2], r2[:, :2])
    for b in range(6):
        np.testing.assert_allclose(H[b], fit_homography(r1[b], r2[b]), atol=1e-9)
        np.testing.assert_allclose(Rb[b], fit_rotation(r1[b, :2], r2[b, :2]), atol=1e-9)


def test_adaptive_bound_formula():
    from hybridpoint.eval.estimate import ransac_iterations

    # ceil(log(1 - p) / log(1 - w^s)), by hand: w = 0.5, s = 4, p = 0.999 -> 107.03 -> 108
    assert ransac_iterations(0.5, 4, 0.999) == 108
    assert ransac_iterations(0.9, 2, 0.99) == math.ceil(math.log(0.01) / math.log(1 - 0.81))
    assert ransac_iterations(1.0, 4, 0.999) == 0 and ransac_iterations(0.0, 4, 0.999) > 1e18


@pytest.mark.parametrize("model", ["homography", "rotation"])
def test_vectorised_ransac_equals_a_sequential_loop(monkeypatch, model):
    """Same hypotheses in the same order: the batched search must stop at the same draw
    and keep the same model as a plain one-hypothesis-at-a-time RANSAC."""
    from hybridpoint.eval import estimate as est

    M = rotation([0.2, 1.0, 0.1], 35.0)
    cam, K, x1, x2, _ = synthetic(M, n=120, outliers=0.6, seed=4)
    rays, ok = cam.unproject(x1)
    s = est.MIN_SAMPLES[model]
    pool = np.random.default_rng(11).random((6000, len(x1))).argsort(1)[:, :s]  # distinct indices per row
    drawn = []

    def fake_draw(rng, n, size, count):
        start = sum(len(d) for d in drawn)
        drawn.append(pool[start : start + count])
        return drawn[-1]

    monkeypatch.setattr(est, "_draw_samples", fake_draw)
    cfg = EstimateConfig(model=model, threshold_px=2.0, refinements=0)
    res = est.estimate_from_rays(rays, x2, K, cfg)

    # the reference: one hypothesis at a time, the textbook loop
    r2 = np.concatenate([x2, np.ones((len(x2), 1))], 1) @ np.linalg.inv(K).T
    r2 /= np.linalg.norm(r2, axis=1, keepdims=True)
    fit = fit_homography if model == "homography" else est.fit_rotation
    best, best_key, it, needed = None, (-1, math.inf), 0, math.inf
    while it < min(needed, cfg.max_iterations):
        idx = pool[it]
        it += 1
        Mh = fit(rays[idx], r2[idx])
        err = est.reprojection_errors(Mh, rays, x2, K)
        inl = err <= cfg.threshold_px
        key = (int(inl.sum()), float(err[inl].mean()) if inl.any() else 0.0)
        if key[0] > best_key[0] or (key[0] == best_key[0] and key[1] < best_key[1]):
            best, best_key = Mh, key
            w = key[0] / len(x2)
            needed = (
                0 if w >= 1 else math.inf if w == 0 else math.ceil(math.log(1 - cfg.confidence) / math.log(1 - w**s))
            )
    assert res.iterations == it
    np.testing.assert_allclose(res.matrix, best, atol=1e-9)
    assert res.num_inliers == best_key[0]
