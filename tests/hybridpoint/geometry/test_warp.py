"""Perspective synthesis: rendered views against an analytic environment seen through pinholes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hybridpoint.geometry import homography as hg
from hybridpoint.geometry.cameras import Pinhole, fisheye_like
from hybridpoint.geometry.warp import perspective_maps, remap, render_perspective


def env(rays: np.ndarray) -> np.ndarray:
    """A smooth grey-level function of the ray direction (the 'scene')."""
    r = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    return (127.5 + 60 * np.sin(3.0 * x + 1.0) * np.cos(2.5 * y) + 40 * z * x).astype(np.float32)


def fisheye_image(cam) -> np.ndarray:
    rays, ok = cam.unproject(cam.pixel_grid())
    return np.where(ok, env(rays), 0).astype(np.float32)


def pinhole_rays(K, size) -> np.ndarray:
    """Rays of a pinhole camera, computed directly: (x - cx) / fx, (y - cy) / fy, 1."""
    w, h = size
    xs, ys = np.meshgrid(np.arange(w), np.arange(h))
    return np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones((h, w))], -1)


def rot(axis, deg):
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


@pytest.mark.parametrize("model,fov", [("equidistant", 185.0), ("kannala_brandt", 190.0), ("double_sphere", 195.0)])
def test_identity_view_equals_pinhole_rendering(model, fov):
    cam = fisheye_like(model, 480, fov)
    fe = fisheye_image(cam)
    K = hg.perspective_K(90.0, (96, 96))
    view = render_perspective(fe, cam, K, np.eye(3), (96, 96))
    want = env(pinhole_rays(K, (96, 96)))
    assert np.abs(view - want).max() < 0.05
    # a wrong geometry is caught: the view 5 degrees off differs clearly
    off = render_perspective(fe, cam, K, rot("y", 5.0), (96, 96))
    assert np.abs(off - want).mean() > 2


def test_rotated_and_sampled_views_equal_their_rays():
    cam = fisheye_like("equidistant", 480, 200.0)
    fe = fisheye_image(cam)
    K = hg.perspective_K(70.0, (80, 64))
    # a real rig: perspective camera R_persp_from_fisheye = R; its rays in the fisheye frame are R^T d
    R = rot("y", 55.0) @ rot("x", -20.0)
    view = render_perspective(fe, cam, K, R, (80, 64))
    want = env(pinhole_rays(K, (80, 64)) @ R)  # (R^T d) for each row vector d
    assert np.abs(view - want).max() < 0.05
    # sampled hybrid homographies: rays = H^-1 K^-1 [x, 1] (sign as stored)
    rng = np.random.default_rng(4)
    cfg = hg.HomographyConfig(size=(80, 64))
    for _ in range(3):
        K, H, _ = hg.sample_view(rng, cam, cfg)
        view = render_perspective(fe, cam, K, H, (80, 64))
        xs, ys = np.meshgrid(np.arange(80), np.arange(64))
        rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K @ H).T
        assert np.all(rays[..., 2] > -1.0)  # sanity: finite
        assert np.abs(view - env(rays)).max() < 0.05


def test_invalid_pixels_are_zero_and_marked():
    cam = fisheye_like("equidistant", 200, 185.0)
    fe = np.full((200, 200), 200, np.uint8)
    K = hg.perspective_K(60.0, (50, 40))
    H = rot("y", -80.0)  # looks 80 degrees off-axis: its far half is beyond 92.5 degrees
    mx, my, valid = perspective_maps(cam, K, H, (50, 40))
    rays = pinhole_rays(K, (50, 40)) @ H  # R^T d
    angle = np.degrees(np.arccos(rays[..., 2] / np.linalg.norm(rays, axis=-1)))
    assert valid.any() and (~valid).any()
    assert not valid[angle > 92.5].any()
    assert valid[angle < 88.0].all()
    assert np.all(mx[~valid] == -1) and np.all(my[~valid] == -1)
    view = render_perspective(fe, cam, K, H, (50, 40))
    assert np.all(view[~valid] == 0) and np.all(view[valid] == 200)
    rgb = render_perspective(np.dstack([fe] * 3), cam, K, H, (50, 40))
    assert rgb.shape == (40, 50, 3) and np.array_equal(rgb[..., 1], view)
    assert np.array_equal(remap(fe, mx, my, valid), view)
    with pytest.raises(ValueError):
        render_perspective(fe[:100], cam, K, H, (50, 40))


def test_pinhole_fisheye_camera_too():
    # the mapping works for any CameraModel, e.g. a wide pinhole as the "fisheye"
    cam = Pinhole(width=300, height=300, fx=100.0, fy=100.0, cx=149.5, cy=149.5)
    fe = fisheye_image(cam)
    K = hg.perspective_K(50.0, (64, 64))
    view = render_perspective(fe, cam, K, np.eye(3), (64, 64))
    assert np.abs(view - env(pinhole_rays(K, (64, 64)))).max() < 0.05
