"""Losses against explicit per-element computations; correspondences against hand-written camera formulas."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hybridpoint.geometry.cameras import Equidistant
from hybridpoint.losses import (
    LossConfig,
    descriptor_correspondences,
    descriptor_loss,
    descriptor_positives,
    detector_loss,
    keypoints_to_labels,
    total_loss,
)
from hybridpoint.models import build_model


def _cell_points(kps, hc, wc):
    """{(i, j): [offset, ...]} in listed order, by explicit loops."""
    cells = {}
    for x, y in kps:
        if not (np.isfinite(x) and np.isfinite(y)):
            continue
        px, py = math.floor(x + 0.5), math.floor(y + 0.5)
        if 0 <= px < 8 * wc and 0 <= py < 8 * hc:
            cells.setdefault((py // 8, px // 8), []).append((py % 8) * 8 + px % 8)
    return cells


KPS = [
    np.array(
        [[0.0, 0.0], [3.4, 7.6], [7.6, 1.0], [12.0, 9.0], [23.5, 15.49], [np.nan, np.nan], [-0.6, 3.0], [5.0, 20.0]]
    ),
    np.array([[17.0, 2.0], [18.0, 3.0], [19.0, 4.0], [30.0, 30.0]]),
]


def test_labels_match_loop_and_random_pick_is_uniform():
    hc, wc = 2, 3
    labels = keypoints_to_labels(KPS, hc, wc, generator=None)
    for b, kps in enumerate(KPS):
        cells = _cell_points(kps, hc, wc)
        for i in range(hc):
            for j in range(wc):
                assert int(labels[b, i, j]) == (cells[(i, j)][0] if (i, j) in cells else 64)
    # NaN-padded (B, M, 2) tensor input gives the same
    padded = torch.full((2, 8, 2), float("nan"))
    for b, k in enumerate(KPS):
        padded[b, : len(k)] = torch.from_numpy(k)
    assert torch.equal(keypoints_to_labels(padded, hc, wc), labels)
    # random picks: reproducible from the generator, and each candidate about equally often
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    assert torch.equal(keypoints_to_labels(KPS, hc, wc, g1), keypoints_to_labels(KPS, hc, wc, g2))
    cand = _cell_points(KPS[1], hc, wc)[(0, 2)]  # three points in one cell
    assert len(cand) == 3
    counts = {c: 0 for c in cand}
    for _ in range(300):
        counts[int(keypoints_to_labels(KPS, hc, wc, g1)[1, 0, 2])] += 1
    assert sum(counts.values()) == 300 and min(counts.values()) > 60


def _ce(logits_cell, label):
    z = sum(math.exp(float(v)) for v in logits_cell)
    return -(float(logits_cell[label]) - math.log(z))


@pytest.mark.parametrize("frac", [1.0, 0.5])
def test_detector_loss_matches_explicit_computation(frac):
    rng = np.random.default_rng(1)
    hc, wc = 2, 3
    logits = rng.normal(size=(2, 65, hc, wc))
    mask = np.ones((2, 16, 24), bool)
    mask[0, :, :6] = False  # cells (., 0) of image 0: 1/4 valid
    mask[0, 12:, 8:] = False  # cells (1, 1), (1, 2): 1/2 valid
    loss = detector_loss(torch.from_numpy(logits).float(), KPS, torch.from_numpy(mask), None, frac)
    per_image = []
    for b in range(2):
        cells = _cell_points(KPS[b], hc, wc)
        total, n = 0.0, 0
        for i in range(hc):
            for j in range(wc):
                valid = mask[b, 8 * i : 8 * i + 8, 8 * j : 8 * j + 8].mean()
                if valid >= frac:
                    label = cells[(i, j)][0] if (i, j) in cells else 64
                    total += _ce(logits[b, :, i, j], label)
                    n += 1
        per_image.append(total / n)
    assert float(loss) == pytest.approx(sum(per_image) / 2, rel=1e-5)


def _equidistant_mapping(cam, K, H, persp_wh):
    """Positive cell per fisheye cell by explicit formulas: theta = r / f (equidistant)."""
    out = {}
    fov = math.radians(cam.fov_deg) / 2
    for i in range(cam.height // 8):
        for j in range(cam.width // 8):
            u, v = 8 * j + 3.5, 8 * i + 3.5
            mx, my = (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy
            r = math.hypot(mx, my)
            theta = r
            if theta > fov:
                continue
            ray = (
                np.array([mx / r * math.sin(theta), my / r * math.sin(theta), math.cos(theta)])
                if r > 0
                else np.array([0, 0, 1.0])
            )
            y = K @ H @ ray
            if y[2] <= 0:
                continue
            x2, y2 = y[0] / y[2], y[1] / y[2]
            w, h = persp_wh
            if -0.5 <= x2 <= w - 0.5 and -0.5 <= y2 <= h - 0.5:
                col, row = min(math.floor((x2 + 0.5) / 8), w // 8 - 1), min(math.floor((y2 + 0.5) / 8), h // 8 - 1)
                out[i * (cam.width // 8) + j] = row * (w // 8) + col
    return out


def _rot(ax, ay):
    cx, sx, cy, sy = math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay)
    return np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])


VIEWS = [
    (np.eye(3), 40.0),
    (_rot(0.3, -0.5) @ np.array([[1.1, 0.1, 0.02], [0.0, 0.9, -0.03], [0, 0, 1]]), 35.0),
    (_rot(0.0, 1.4), 30.0),  # looking 80 degrees sideways: rays beyond 90 degrees exist
    (_rot(0.0, math.pi), 40.0),  # looking backwards: only the > 180 degree rim could map
]


def test_correspondences_match_explicit_camera_mapping():
    cam = Equidistant(width=96, height=80, fx=26.0, fy=25.0, cx=47.3, cy=39.6, fov_deg=200.0)
    ph, pw = 48, 64
    total = 0
    for H, f in VIEWS:
        K = np.array([[f, 0, 31.5], [0, f, 23.5], [0, 0, 1]])
        fi, pi = descriptor_correspondences(cam, K, H, (80, 96), (ph, pw))
        ref = _equidistant_mapping(cam, K, H, (pw, ph))
        assert dict(zip(fi.tolist(), pi.tolist())) == ref
        total += len(ref)
    assert total > 30
    Ks = [np.array([[f, 0, 31.5], [0, f, 23.5], [0, 0, 1]]) for _, f in VIEWS]
    pos = descriptor_positives(cam, Ks, [H for H, _ in VIEWS], (80, 96), (ph, pw))
    assert pos.shape == (4, 120) and pos.dtype == np.int64
    ref0 = _equidistant_mapping(cam, Ks[0], VIEWS[0][0], (pw, ph))
    assert all(pos[0, n] == ref0.get(n, -1) for n in range(120))


def _unit(a, axis):
    return a / np.linalg.norm(a, axis=axis, keepdims=True)


@pytest.mark.parametrize("method", ["gather", "dense"])
def test_descriptor_loss_matches_explicit_computation(method):
    rng = np.random.default_rng(2)
    B, K, D, h, w, h2, w2, tau = 2, 3, 5, 2, 3, 2, 2, 0.15
    fd = _unit(rng.normal(size=(B, D, h, w)), 1)
    pd = _unit(rng.normal(size=(B, K, D, h2, w2)), 2)
    pos = rng.integers(-1, h2 * w2, size=(B, K, h * w))
    pos[1, 2] = -1  # a view without correspondences is left out of its sample's mean
    loss = descriptor_loss(
        torch.from_numpy(fd).float(), torch.from_numpy(pd).float(), torch.from_numpy(pos), tau, method=method
    )
    samples = []
    for b in range(B):
        views = []
        for k in range(K):
            terms = []
            for n in range(h * w):
                if pos[b, k, n] < 0:
                    continue
                d = fd[b, :, n // w, n % w]
                sims = [float(d @ pd[b, k, :, m // w2, m % w2]) for m in range(h2 * w2)]
                p = int(pos[b, k, n])
                terms.append(-math.log(math.exp(sims[p] / tau) / sum(math.exp(s / tau) for s in sims)))
            if terms:
                views.append(sum(terms) / len(terms))
        samples.append(sum(views) / len(views))
    assert float(loss) == pytest.approx(sum(samples) / B, rel=1e-5)


def _joint_batch(model, gen):
    cam = Equidistant(width=48, height=40, fx=14.0, fy=14.0, cx=23.5, cy=19.5, fov_deg=190.0)
    Ks = np.array([[[20.0, 0, 15.5], [0, 20.0, 11.5], [0, 0, 1]]] * 2)
    Hs = np.stack([np.eye(3), _rot(0.1, 0.4)])
    pos = torch.from_numpy(np.stack([descriptor_positives(cam, Ks, Hs, (40, 48), (24, 32))] * 2))
    fish = torch.rand(2, 1, 40, 48, generator=gen)
    persp = torch.rand(4, 1, 24, 32, generator=gen)
    fkp = [torch.rand(12, 2, generator=gen) * torch.tensor([48.0, 40.0]) for _ in range(2)]
    pkp = torch.rand(2, 2, 9, 2, generator=gen) * torch.tensor([32.0, 24.0])
    valid = torch.from_numpy(np.stack([cam.valid_mask()] * 2))
    return fish, persp, fkp, pkp, pos, valid


def test_total_loss_parts_and_gradients_reach_f_g_d():
    torch.manual_seed(0)
    model = build_model("tiny")
    fish, persp, fkp, pkp, pos, valid = _joint_batch(model, torch.Generator().manual_seed(1))
    assert int((pos >= 0).sum()) > 0
    cfg = LossConfig(gamma=0.5)
    out_f, out_p = model(fish), model(persp)
    parts = total_loss(out_f, out_p, fkp, pkp, pos, valid, config=cfg, generator=torch.Generator().manual_seed(3))
    # the parts recomputed by the individual losses
    det_f = detector_loss(out_f["logits"], fkp, valid, torch.Generator().manual_seed(3))
    g = torch.Generator().manual_seed(3)
    keypoints_to_labels(fkp, 5, 6, g)  # advance the generator as total_loss did
    det_p = detector_loss(out_p["logits"], list(pkp.reshape(4, 9, 2)), None, g)
    des = descriptor_loss(out_f["descriptors"], out_p["descriptors"], pos, cfg.tau)
    torch.testing.assert_close(parts["det_fisheye"], det_f)
    torch.testing.assert_close(parts["det_perspective"], det_p)
    torch.testing.assert_close(parts["des"], des)
    torch.testing.assert_close(parts["loss"], det_f + det_p + 0.5 * des)
    parts["loss"].backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and float(p.grad.abs().max()) > 0, name
    # the descriptor head learns only from L_des, the detector head only from L_det
    model.zero_grad()
    total_loss(model(fish), model(persp), fkp, pkp, pos, valid, config=LossConfig(gamma=0.0))["loss"].backward()
    assert all(float(p.grad.abs().max()) == 0 for p in model.descriptor.parameters())
    assert all(float(p.grad.abs().max()) > 0 for p in model.detector.parameters())


def test_loss_config_validation():
    from hybridpoint.io import InputError

    with pytest.raises(InputError, match="tau"):
        LossConfig(tau=0.0)
    assert LossConfig().gamma == 0.001 and LossConfig().tau == 0.15


def test_descriptor_loss_stays_float32_under_bf16_autocast():
    g = torch.Generator().manual_seed(4)
    fd = torch.nn.functional.normalize(torch.randn(2, 16, 3, 4, generator=g), dim=1)
    pd = torch.nn.functional.normalize(torch.randn(2, 2, 16, 3, 3, generator=g), dim=2)
    pos = torch.randint(-1, 9, (2, 2, 12), generator=g)
    ref = descriptor_loss(fd, pd, pos)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = descriptor_loss(fd, pd, pos)
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, ref)
