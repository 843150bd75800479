"""Metrics against brute-force loops on small hand-made keypoint sets."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from hybridpoint.eval import matching, metrics
from hybridpoint.geometry.cameras import Equidistant


def rot_y(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


class LoopMapping:
    """x2 ~ K H r written point by point (design.md), independent of hybridpoint.geometry.homography."""

    def __init__(self, cam, K, H, size):
        self.cam, self.K, self.H, self.size = cam, K, H, size

    def to_perspective(self, pts):
        out, ok = np.zeros((len(pts), 2)), np.zeros(len(pts), bool)
        w, h = self.size
        for n, p in enumerate(np.asarray(pts, float)):
            ray, valid = self.cam.unproject(p)
            v = self.H @ ray
            if not valid or v[2] <= 0:
                continue
            q = self.K @ v
            out[n] = q[:2] / q[2]
            ok[n] = -0.5 <= out[n, 0] <= w - 0.5 and -0.5 <= out[n, 1] <= h - 0.5
        return out, ok

    def to_fisheye(self, pts):
        out, ok = np.zeros((len(pts), 2)), np.zeros(len(pts), bool)
        for n, p in enumerate(np.asarray(pts, float)):
            r = np.linalg.inv(self.H) @ np.linalg.inv(self.K) @ np.array([p[0], p[1], 1.0])
            x1, valid = self.cam.project(r / np.linalg.norm(r))
            out[n], ok[n] = x1, valid
        return out, ok


def make_scene(rot_deg, seed, n1=80, n2=40, dim=16, binary=False):
    cam = Equidistant(width=64, height=64, fx=18.0, fy=18.0, cx=31.5, cy=31.5, fov_deg=200.0)
    K = np.array([[30.0, 0, 23.5], [0, 30.0, 23.5], [0, 0, 1]])
    mp = LoopMapping(cam, K, rot_y(rot_deg), (48, 48))
    rng = np.random.default_rng(seed)
    # perspective points: half of them mapped from fisheye points (plus noise), half random
    kp1 = rng.uniform(-0.5, 63.5, (n1, 2))  # includes corners outside the circle and points behind
    x12, ok = mp.to_perspective(kp1)
    src = np.flatnonzero(ok)[: n2 // 2]
    kp2 = np.concatenate([x12[src] + rng.normal(0, 2.0, (len(src), 2)), rng.uniform(-0.5, 47.5, (n2 - len(src), 2))])
    kp2 = np.clip(kp2, -0.5, 47.5)
    s1, s2 = rng.random(n1), rng.random(n2)
    if binary:
        d1 = rng.integers(0, 256, (n1, dim), dtype=np.uint8)
        d2 = rng.integers(0, 256, (n2, dim), dtype=np.uint8)
        d2[: len(src)] = d1[src] ^ (rng.random((len(src), dim)) < 0.05).astype(np.uint8)
    else:
        d1 = rng.normal(size=(n1, dim)).astype(np.float32)
        d2 = rng.normal(size=(n2, dim)).astype(np.float32)
        d2[: len(src)] = d1[src] + 0.3 * rng.normal(size=(len(src), dim))
    return mp, kp1, s1, d1, kp2, s2, d2


def brute_force(mp, kp1, s1, d1, kp2, s2, d2, eps, binary, max1, max2):
    """Every metric by explicit loops over points."""
    m12, ok1 = mp.to_perspective(kp1)
    _, ok2 = mp.to_fisheye(kp2)
    c1 = sorted([i for i in range(len(kp1)) if ok1[i]], key=lambda i: (-s1[i], i))[:max1]
    c2 = sorted([j for j in range(len(kp2)) if ok2[j]], key=lambda j: (-s2[j], j))[:max2]

    def dist(a, b):
        if binary:
            return cv2.norm(a, b, cv2.NORM_HAMMING)
        return float(np.sqrt(((a.astype(float) - b.astype(float)) ** 2).sum()))

    # mutual nearest neighbours, ties to the lower index
    nn12 = {i: min(c2, key=lambda j: (dist(d1[i], d2[j]), c2.index(j))) for i in c1} if c2 else {}
    nn21 = {j: min(c1, key=lambda i: (dist(d1[i], d2[j]), c1.index(i))) for j in c2} if c1 else {}
    matches = [(i, j) for i, j in nn12.items() if nn21[j] == i]
    out = {"n1": len(c1), "n2": len(c2), "matches": len(matches)}
    for e in eps:
        rep = 0
        for i in c1:
            rep += any(np.hypot(*(m12[i] - kp2[j])) <= e for j in c2)
        for j in c2:
            rep += any(np.hypot(*(m12[i] - kp2[j])) <= e for i in c1)
        correct = sum(np.hypot(*(m12[i] - kp2[j])) <= e for i, j in matches)
        n1, n2 = len(c1), len(c2)
        out[f"rep@{e:g}"] = rep / (n1 + n2) if n1 + n2 else math.nan
        out[f"mms@{e:g}"] = (correct / max(n1, 1) + correct / max(n2, 1)) / 2 if n1 + n2 else math.nan
        out[f"precision@{e:g}"] = correct / len(matches) if matches else math.nan
        out[f"correct@{e:g}"] = correct
    return out, c1, c2, matches


@pytest.mark.parametrize("rot_deg", [20.0, 75.0, 100.0])
@pytest.mark.parametrize("binary", [False, True])
@pytest.mark.parametrize("budget", [(1000, 300), (25, 12)])
def test_pair_metrics_match_brute_force(rot_deg, binary, budget):
    mp, kp1, s1, d1, kp2, s2, d2 = make_scene(rot_deg, seed=int(rot_deg) + binary, binary=binary)
    eps = (3.0, 5.0)
    want, c1, c2, want_matches = brute_force(mp, kp1, s1, d1, kp2, s2, d2, eps, binary, *budget)
    got, kept, m, err = metrics.pair_metrics(
        kp1, s1, d1, kp2, s2, d2, mp.to_perspective, mp.to_fisheye, eps, binary, *budget
    )
    assert list(kept.idx1) == c1 and list(kept.idx2) == c2
    assert sorted((int(kept.idx1[i]), int(kept.idx2[j])) for i, j in m) == sorted(want_matches)
    for k, v in want.items():
        if isinstance(v, float) and math.isnan(v):
            assert math.isnan(got[k]), k
        else:
            assert got[k] == pytest.approx(v, abs=1e-12), k
    assert want["matches"] > 0 and want["correct@5"] > 0


def test_scene_has_every_kind_of_point():
    """The hand-made scenes really contain points outside the circle, behind the camera and outside the view."""
    mp, kp1, *_ = make_scene(75.0, 0)
    cam = mp.cam
    rays, valid = cam.unproject(kp1)
    assert (~valid).any()  # outside the fisheye valid circle
    behind = valid & ((rays @ mp.H.T)[:, 2] <= 0)
    assert behind.any()
    x12, ok = mp.to_perspective(kp1)
    assert (valid & ~behind & ~ok).any()  # in front but outside the perspective image
    grid = np.stack(np.meshgrid(np.arange(48.0), np.arange(48.0)), -1).reshape(-1, 2)
    _, ok2 = mp.to_fisheye(grid)
    assert (~ok2).any() and ok2.any()  # part of the perspective view lies outside the fisheye FOV


def test_hand_computed_values():
    """Three fisheye and three perspective points with a shift mapping, values worked out by hand."""

    def to_p(x):
        x = np.asarray(x, float)
        return x + [1.0, 0.0], x[:, 0] < 10  # the point at x=20 is outside the shared region

    def to_f(x):
        x = np.asarray(x, float)
        return x - [1.0, 0.0], x[:, 1] < 10  # the point at y=30 is outside

    kp1 = np.array([[0.0, 0.0], [5.0, 5.0], [20.0, 0.0]])  # maps to (1,0), (6,5), outside
    kp2 = np.array([[1.0, 2.0], [6.0, 9.0], [0.0, 30.0]])
    s = np.ones(3)
    d1 = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], np.float32)
    d2 = np.array([[1.0, 0.1], [0.1, 1.0], [5.0, 5.0]], np.float32)
    got, kept, m, err = metrics.pair_metrics(kp1, s, d1, kp2, s, d2, to_p, to_f, (3.0, 5.0), False)
    # shared: fisheye {0, 1}, perspective {0, 1}; distances (1,0)-(1,2) = 2, (6,5)-(6,9) = 4
    assert (got["n1"], got["n2"], got["matches"]) == (2, 2, 2)
    assert got["rep@3"] == pytest.approx(2 / 4)  # only the pair at distance 2 repeats
    assert got["rep@5"] == pytest.approx(1.0)
    assert got["mms@3"] == pytest.approx((1 / 2 + 1 / 2) / 2)
    assert got["precision@3"] == pytest.approx(0.5) and got["precision@5"] == pytest.approx(1.0)
    np.testing.assert_allclose(np.sort(err), [2.0, 4.0])


def test_empty_cases():
    none = lambda x: (np.asarray(x, float), np.zeros(len(x), bool))  # noqa: E731
    kp = np.zeros((4, 2))
    d = np.zeros((4, 8), np.float32)
    got, *_ = metrics.pair_metrics(kp, np.ones(4), d, kp, np.ones(4), d, none, none, (3.0,), False)
    assert got["n1"] == got["n2"] == got["matches"] == 0
    assert math.isnan(got["rep@3"]) and math.isnan(got["mms@3"]) and math.isnan(got["precision@3"])
    agg = metrics.aggregate([got, {**got, "rep@3": 0.5, "mms@3": 0.25, "precision@3": 1.0, "matches": 4}], (3.0,))
    # the empty pair is a failure for rep and mms (0 in the mean), undefined for precision (left out)
    assert agg == {"pairs": 2, "rep@3": 0.25, "mms@3": 0.125, "precision@3": 1.0, "matches": 2.0}
    assert metrics.aggregate([got], (3.0,)) == {
        "pairs": 1,
        "rep@3": 0.0,
        "mms@3": 0.0,
        "precision@3": None,
        "matches": 0.0,
    }
    assert metrics.aggregate([], (3.0,))["mms@3"] is None


@pytest.mark.parametrize("binary", [False, True])
def test_mutual_nn_against_opencv_crosscheck(binary):
    rng = np.random.default_rng(3)
    if binary:
        d1 = rng.integers(0, 256, (60, 64), dtype=np.uint8)
        d2 = rng.integers(0, 256, (45, 64), dtype=np.uint8)
        d2[:20] = d1[:20] ^ (rng.random((20, 64)) < 0.03).astype(np.uint8)
        norm = cv2.NORM_HAMMING
    else:
        d1 = rng.normal(size=(60, 32)).astype(np.float32)
        d2 = rng.normal(size=(45, 32)).astype(np.float32)
        norm = cv2.NORM_L2
    dist = matching.descriptor_distances(d1, d2, binary)
    ref = np.array([[cv2.norm(a, b, norm) for b in d2] for a in d1])
    np.testing.assert_allclose(dist, ref, rtol=1e-6, atol=1e-5)
    # random distances may tie for Hamming; keep the check to rows/columns with a unique minimum
    m = {tuple(x) for x in matching.mutual_nearest_neighbours(d1, d2, binary)}
    cv = {(x.queryIdx, x.trainIdx) for x in cv2.BFMatcher(norm, crossCheck=True).match(d1, d2)}
    uniq_r = (ref == ref.min(1, keepdims=True)).sum(1) == 1
    uniq_c = (ref == ref.min(0, keepdims=True)).sum(0) == 1
    keep = lambda s: {(i, j) for i, j in s if uniq_r[i] and uniq_c[j]}  # noqa: E731
    assert keep(m) == keep(cv) and len(keep(m)) >= 15


def test_top_k_ties_and_mask():
    s = np.array([0.5, 0.9, 0.5, 0.1, 0.9])
    assert list(metrics.top_k(s, 3)) == [1, 4, 0]
    assert list(metrics.top_k(s, 10, s < 0.6)) == [0, 2, 3]


@pytest.mark.parametrize("nbytes", [32, 61])
def test_hamming_word_popcount_against_opencv(nbytes):
    # 61 bytes (AKAZE) is not a whole number of 64-bit words; chunk=7 crosses chunk edges
    rng = np.random.default_rng(nbytes)
    d1 = rng.integers(0, 256, (23, nbytes), dtype=np.uint8)
    d2 = rng.integers(0, 256, (17, nbytes), dtype=np.uint8)
    ref = np.array([[cv2.norm(a, b, cv2.NORM_HAMMING) for b in d2] for a in d1])
    np.testing.assert_array_equal(matching._hamming_distances(d1, d2, chunk=7), ref)


def test_repeatability_with_precomputed_nearest_matches_brute_force():
    rng = np.random.default_rng(9)
    a, b = rng.uniform(0, 20, (30, 2)), rng.uniform(0, 20, (12, 2))
    near = metrics.nearest_distances(a, b)
    for eps in (0.5, 2.0, 5.0):
        rep_a = sum(any(math.dist(p, q) <= eps for q in b) for p in a)
        rep_b = sum(any(math.dist(p, q) <= eps for p in a) for q in b)
        expect = (rep_a + rep_b) / (len(a) + len(b))
        assert metrics.repeatability(a, b, eps, near) == pytest.approx(expect)
        assert metrics.repeatability(a, b, eps) == pytest.approx(expect)
