"""Hybrid homography: composition, both mappings, rejection sampling, parameter ranges."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hybridpoint.geometry import homography as hg
from hybridpoint.geometry import mapping as mp
from hybridpoint.geometry import validity as va
from hybridpoint.geometry.cameras import Equidistant, Pinhole, fisheye_like, load_camera
from hybridpoint.io import InputError


def rot_y(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def cameras(shared=None):
    cams = {
        "equidistant": fisheye_like("equidistant", 160, 185.0),
        "equisolid": fisheye_like("equisolid", 160, 180.0),
        "stereographic": fisheye_like("stereographic", 160, 200.0),
        "orthographic": fisheye_like("orthographic", 160, 170.0),
        "kannala_brandt": fisheye_like("kannala_brandt", 160, 190.0, k1=0.02, k2=-0.005, k3=0.001, k4=0.0),
        "mei": fisheye_like("mei", 160, 185.0, xi=1.2, k1=-0.05, k2=0.01),
        "double_sphere": fisheye_like("double_sphere", 160, 195.0),
    }
    if shared is not None:
        cams["ocam"] = load_camera(shared / "data/calib/ocamcalib/calib_results.txt").resized(200, 150)
        cams["kitti360_mei"] = load_camera(shared / "data/calib/kitti360/image_02.yaml").resized(176, 176)
    return cams


SMALL = hg.HomographyConfig(size=(48, 40))


def test_compose_matches_paper_factors():
    a, sx, sy, kx, ky, hx, hy, tx, ty = 0.3, 1.2, 0.9, 0.05, -0.07, 0.2, -0.1, 0.6, -0.4
    c, s = math.cos(a), math.sin(a)
    HR = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    Hs = np.diag([sx, sy, 1.0])
    Hk = np.array([[1, kx, 0], [ky, 1, 0], [0, 0, 1]])
    Hh = np.array([[1, 0, 0], [0, 1, 0], [hx, hy, 1]])
    HT = np.array([[1, 0, tx], [0, 1, ty], [0, 0, 1]])
    want = HR @ Hs @ Hk @ Hh @ HT
    p = np.array([a, sx, sy, kx, ky, hx, hy, tx, ty])
    np.testing.assert_allclose(hg.compose_homography(p), want, atol=1e-15)
    batch = hg.compose_homography(np.stack([p, np.r_[0, 1, 1, 0, 0, 0, 0, 0, 0]])[None])
    assert batch.shape == (1, 2, 3, 3)
    np.testing.assert_allclose(batch[0, 1], np.eye(3))
    with pytest.raises(ValueError):
        hg.compose_homography(np.zeros(8))


def test_axis_angle_closed_form():
    K = hg.perspective_K(90.0, (64, 48))
    for tx, ty in [(0, 0), (1, 0), (0.5, -0.5), (-2, 1)]:
        H = hg.compose_homography([0, 1, 1, 0, 0, 0, 0, tx, ty])
        assert mp.view_axis_angle_deg(K, H) == pytest.approx(math.degrees(math.atan(math.hypot(tx, ty))), abs=1e-9)
    # a rotated pinhole camera looks theta off the axis
    assert mp.view_axis_angle_deg(K, rot_y(70.0)) == pytest.approx(70.0, abs=1e-9)
    assert mp.view_axis_angle_deg(K, rot_y(-120.0)) == pytest.approx(120.0, abs=1e-9)
    assert [mp.difficulty_group(v) for v in (0, 29.9, 30, 59.9, 60, 95)] == [
        "axis<30",
        "axis<30",
        "axis 30-60",
        "axis 30-60",
        "axis>60",
        "axis>60",
    ]


def test_identity_view_is_the_pinhole_projection():
    # H = I: x2 = K r / r_z, the pinhole projection of the ray (closed form)
    cam = fisheye_like("equidistant", 200, 185.0)
    K = hg.perspective_K(90.0, (64, 64))
    rng = np.random.default_rng(0)
    x1 = rng.uniform(20, 180, (200, 2))
    x2, ok = mp.fisheye_to_perspective(x1, cam, K, np.eye(3), (64, 64))
    rays, _ = cam.unproject(x1)
    front = rays[:, 2] > 0
    want = (rays[:, :2] / rays[:, 2:]) * K[0, 0] + K[:2, 2]
    np.testing.assert_allclose(x2[front], want[front], atol=1e-9)
    inside = front & np.all((want >= -0.5) & (want <= 63.5), axis=1)
    np.testing.assert_array_equal(ok, inside)
    assert inside.any() and (~inside & front).any() and (~front).any()


def test_rays_behind_the_view_are_invalid():
    cam = fisheye_like("equidistant", 200, 220.0)
    K = hg.perspective_K(170.0, (64, 64))
    # pixels near the rim of a 220-degree fisheye see rays with z < 0: behind an H = I view
    x1 = np.array([[99.5, 2.0], [99.5, 99.5]])
    rays, ok1 = cam.unproject(x1)
    assert ok1.all() and rays[0, 2] < 0 < rays[1, 2]
    _, ok = mp.fisheye_to_perspective(x1, cam, K, np.eye(3), (10**6, 10**6))
    assert ok.tolist() == [False, True]


@pytest.mark.parametrize(
    "name",
    [
        "equidistant",
        "equisolid",
        "stereographic",
        "orthographic",
        "kannala_brandt",
        "mei",
        "double_sphere",
        "ocam",
        "kitti360_mei",
    ],
)
def test_forward_and_backward_are_inverse(name, shared_dir):
    cam = cameras(shared_dir)[name]
    cfg = hg.HomographyConfig(size=(48, 40), max_tries=2000)
    # OCamCalib's inverse polynomial is a fit of the forward model: ~1e-3 px round trip
    tol = 3e-3 if name == "ocam" else 1e-5
    rng = np.random.default_rng([7, len(name)])
    for _ in range(3):
        K, H, _ = hg.sample_view(rng, cam, cfg)
        x2 = rng.uniform([-0.5, -0.5], [47.5, 39.5], (300, 2))
        x1, ok = mp.perspective_to_fisheye(x2, cam, K, H)
        assert ok.all()
        back, ok2 = mp.fisheye_to_perspective(x1, cam, K, H, cfg.size)
        np.testing.assert_allclose(back[ok2], x2[ok2], atol=tol)
        assert ok2.mean() > 0.97  # only points on the very border may round outside
        # and the other way round, from fisheye pixels inside the view's footprint
        again, ok3 = mp.perspective_to_fisheye(back, cam, K, H)
        np.testing.assert_allclose(again[ok3], x1[ok3], atol=tol)


def test_sign_convention_rays_point_along():
    # a view looking 100 degrees off-axis in a 230-degree fisheye: H = R_y(100) must give
    # rays at 100 degrees (the sign of H matters: -H would give rays at 80 degrees behind)
    K = hg.perspective_K(40.0, (32, 32))
    H = rot_y(-100.0)  # x2 ~ K R r with R = R_persp_from_fisheye
    r = mp.perspective_rays(np.array([[15.5, 15.5]]), K, H)[0]
    assert math.degrees(math.acos(r[2])) == pytest.approx(100.0, abs=1e-9)
    assert r[0] > 0  # the camera R_persp_from_fisheye = R_y(-100) is turned towards +x
    np.testing.assert_allclose(va.orient_homography(K, -H), -H)  # -H: centre ray has z > 0 -> kept
    q = H @ r
    assert q[2] > 0


def test_sampled_views_never_sample_outside(shared_dir):
    import cv2

    for name, cam in cameras(shared_dir).items():
        cfg = hg.HomographyConfig(size=(40, 40), margin_px=0.0, max_tries=2000)
        valid = cam.valid_mask()
        # a fisheye image that is 0 inside the valid region and 255 outside: a view that
        # only interpolates valid pixels is all 0 (cv2.remap is the independent judge)
        probe_img = np.where(valid, 0, 255).astype(np.uint8)
        rng = np.random.default_rng([3, len(name)])
        for _ in range(4):
            K, H, _, x1 = hg.sample_view_table(rng, cam, cfg)
            mx, my = x1[..., 0].astype(np.float32), x1[..., 1].astype(np.float32)
            view = cv2.remap(probe_img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            assert view.max() == 0, name
            # every tap: a pixel centre that unprojects to a valid ray
            x0 = np.clip(np.floor(x1).astype(int), 0, [cam.width - 1, cam.height - 1])
            for dx in (0, 1):
                for dy in (0, 1):
                    t = np.minimum(x0 + [dx, dy], [cam.width - 1, cam.height - 1]).reshape(-1, 2)
                    assert cam.unproject(t.astype(float))[1].all(), name


def test_impossible_ranges_raise_input_error():
    narrow = Equidistant(width=100, height=100, fx=90, fy=90, cx=49.5, cy=49.5, fov_deg=60.0)
    cfg = hg.HomographyConfig(size=(32, 32), fov_deg=(100.0, 110.0), max_tries=20)
    with pytest.raises(InputError, match="20 tries"):
        hg.sample_view(np.random.default_rng(0), narrow, cfg)
    with pytest.raises(InputError):
        hg.HomographyConfig(scale_x=(1.0, 0.5)).validate()
    with pytest.raises(InputError):
        hg.homography_preset("nope")


def test_sampled_parameters_follow_the_configured_ranges():
    cfg = hg.homography_preset("extreme")
    rng = np.random.default_rng(11)
    draws = np.stack([hg.sample_homography(rng, cfg)[1] for _ in range(4000)])
    lo, hi = cfg.ranges().T
    assert np.all(draws >= lo) and np.all(draws <= hi)
    u = (draws - lo) / (hi - lo)  # uniform on [0, 1] if the draws follow the ranges
    # Kolmogorov-Smirnov statistic per parameter; 1.63 / sqrt(n) is the 1 % critical value
    s = np.sort(u, axis=0)
    n = len(s)
    ecdf_hi = np.arange(1, n + 1)[:, None] / n
    ks = np.maximum(np.abs(ecdf_hi - s), np.abs(s - (ecdf_hi - 1 / n))).max(axis=0)
    assert np.all(ks < 1.63 / math.sqrt(n)), ks
    assert np.abs(np.corrcoef(u.T) - np.eye(9)).max() < 0.06  # independent draws
    # the rejection sampler only keeps draws inside the ranges, composing to the stored H
    cam = fisheye_like("equidistant", 160, 185.0)
    for _ in range(20):
        K, H, p = hg.sample_view(rng, cam, SMALL)
        lo, hi = SMALL.ranges().T
        assert np.all(p >= lo) and np.all(p <= hi)
        H0 = hg.compose_homography(p)
        assert np.allclose(H, H0) or np.allclose(H, -H0)
        f = K[0, 0]
        fov = 2 * math.degrees(math.atan(SMALL.size[0] / 2 / f))
        assert SMALL.fov_deg[0] - 1e-9 <= fov <= SMALL.fov_deg[1] + 1e-9


def test_same_seed_same_view():
    cam = fisheye_like("equisolid", 160, 180.0)
    a = hg.sample_view(np.random.default_rng([1, 5]), cam, SMALL)
    b = hg.sample_view(np.random.default_rng([1, 5]), cam, SMALL)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_default_ranges_reach_far_off_axis():
    # the default preset covers the fisheye: views in every difficulty group
    cam = fisheye_like("equidistant", 160, 185.0)
    rng = np.random.default_rng(2)
    cfg = hg.HomographyConfig(size=(32, 32))
    groups = {mp.difficulty_group(float(mp.view_axis_angle_deg(*hg.sample_view(rng, cam, cfg)[:2]))) for _ in range(60)}
    assert groups == {"axis<30", "axis 30-60", "axis>60"}


def test_pinhole_K_fov():
    K = hg.perspective_K(90.0, (320, 320))
    cam = Pinhole.from_K(K, 320, 320)
    r, _ = cam.unproject(np.array([[-0.5, 159.5]]))  # the left image border
    assert math.degrees(math.atan2(-r[0, 0], r[0, 2])) == pytest.approx(45.0, abs=1e-9)


def test_interpolated_table_matches_exact_projection(shared_dir):
    # the remap table (exact nodes every 4 px + Catmull-Rom) against projecting every pixel
    for name, cam in cameras(shared_dir).items():
        rng = np.random.default_rng([5, len(name)])
        cfg = hg.HomographyConfig(size=(120, 100), max_tries=2000)
        for _ in range(3):
            K, H, _, table = hg.sample_view_table(rng, cam, cfg)
            xs, ys = np.meshgrid(np.arange(120.0), np.arange(100.0))
            exact, ok = mp.perspective_to_fisheye(np.stack([xs, ys], -1), cam, K, H)
            assert ok.all()
            assert np.abs(table - exact).max() < 1e-2, name  # cv2.remap itself quantises to 1/32 px
    # a node outside the valid region invalidates the pixels whose kernel uses it
    cam = fisheye_like("equidistant", 200, 185.0)
    K = hg.perspective_K(60.0, (64, 64))
    table = va.view_table(cam, K, rot_y(-80.0), (64, 64), step=4)
    exact = va.view_table(cam, K, rot_y(-80.0), (64, 64), step=1)
    bad = np.isnan(table[..., 0])
    assert bad.any() and np.isnan(exact[..., 0]).any()
    ebad = np.isnan(exact[..., 0])
    assert bad.sum() <= ebad.sum() + 2 * 4 * 64  # at most two node columns more than the exact table
    assert np.isnan(table[np.isnan(exact[..., 0])]).all()  # exact-invalid pixels are invalid in the table too
    np.testing.assert_allclose(table[~bad], exact[~bad], atol=2e-3)


def test_table_check_is_sound_against_the_four_tap_rule():
    # table_valid (one nearest-neighbour cv2.remap of a mask) against a brute-force check
    # of the four bilinear taps of every entry: it may be stricter, never looser
    cam = fisheye_like("equidistant", 60, 185.0)
    support = va.support_mask(cam, 1.0)
    rounded = va._rounded_cell_mask(cam, 1.0)
    rng = np.random.default_rng(4)
    accepted = 0
    for _ in range(300):
        centre = rng.uniform(0, 60, 2)
        table = (centre + rng.normal(0, rng.uniform(0.5, 25), (6, 7, 2))).astype(np.float32)
        if rng.random() < 0.3:  # ties: coordinates on half-integers round either way
            table = np.round(table * 2).astype(np.float32) / 2
        x = table.astype(np.float64)
        ok = np.ones(table.shape[:2], bool)
        inside = (x[..., 0] >= -0.5) & (x[..., 0] <= 59.5) & (x[..., 1] >= -0.5) & (x[..., 1] <= 59.5)
        exact = bool((inside & va.taps_valid(x, ok, support)).all())
        got = va.table_valid(table, rounded)
        assert not (got and not exact)
        accepted += got
        # one pixel 1.5 px beyond the valid region, or NaN, is refused
        if got:
            bad = table.copy()
            bad[2, 3] = np.nan
            assert not va.table_valid(bad, rounded)
    assert accepted > 20  # the check is not vacuous
    # entries well inside (1 px from every invalid tap) are accepted
    inner = np.argwhere(va.support_mask(cam, 3.0))[:, ::-1].astype(np.float32)
    assert va.table_valid(inner[None] + np.float32(0.3), rounded)


def _interleave_reference(g, step, n, axis):
    # the polyphase interpolation written plainly: one sepFilter2D per phase, results sliced and assigned
    import cv2

    q = -(-n // step)
    one = np.ones((1, 1), np.float32)
    out = np.empty((g.shape[0], q, step) + g.shape[2:] if axis == 1 else (q, step) + g.shape[1:], np.float32)
    for p, w in enumerate(va._phase_weights(step)):
        k = np.array(w, np.float32)[None]
        if axis == 1:
            out[:, :, p] = cv2.sepFilter2D(g, cv2.CV_32F, k, one, anchor=(0, 0), borderType=cv2.BORDER_CONSTANT)[:, :q]
        else:
            out[:, p] = cv2.sepFilter2D(g, cv2.CV_32F, one, k, anchor=(0, 0), borderType=cv2.BORDER_CONSTANT)[:q]
    if axis == 1:
        return out.reshape((g.shape[0], q * step) + g.shape[2:])[:, :n]
    return out.reshape((q * step,) + g.shape[1:])[:n]


@pytest.mark.parametrize("step", [2, 4, 8])
def test_table_interpolation_is_bit_exact(step):
    # the phases written in place (y) and moved as (x, y) words (x) give the very bits of the plain version,
    # NaN nodes included, with and without a channel axis and for sizes that are not multiples of step
    rng = np.random.default_rng(step)
    for _ in range(40):
        w, h = (int(v) for v in rng.integers(3, 90, 2))
        for shape in ((-(-h // step) + 3, -(-w // step) + 3, 2), (-(-h // step) + 3, -(-w // step) + 3)):
            g = (rng.normal(size=shape) * 100).astype(np.float32)
            g[rng.random(shape) < 0.02] = np.nan
            want = _interleave_reference(_interleave_reference(g, step, w, 1), step, h, 0)
            got = va._interleave_phases(va._interleave_phases(g, step, w, 1), step, h, 0)
            assert got.shape == want.shape and got.dtype == np.float32
            assert np.array_equal(got.view(np.uint32), want.view(np.uint32))
