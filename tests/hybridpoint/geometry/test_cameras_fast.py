"""The fast paths of camera.project and the view tables give the plain formulas' bits (issue 13).

``CameraModel.project`` normalises rays with component-wise operations in the order
np.linalg.norm sums them, keeps them in planar memory so that the models' formulas run
on contiguous components, and drops the finiteness test that the image-bounds test
implies; the radial models compute hypot(x, y) once. None of this may change a bit: the
shards made from these tables are compared byte for byte (issue 10). Each test here
compares against the code as it was (copied below), over many cameras, rays and views.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from helpers import synthetic_cameras  # tests/helpers.py

from hybridpoint.geometry import homography as hg
from hybridpoint.geometry import mapping as mp
from hybridpoint.geometry import validity as va
from hybridpoint.geometry.cameras import (
    FISHEYE_DEFAULTS,
    MODELS,
    fisheye_like,
    fov_limit_deg,
    load_camera,
    normalize,
    read_kitti360_yaml,
    read_ocam_calib,
)
from hybridpoint.geometry.cameras.base import vector_norm
from hybridpoint.geometry.cameras.radial import _RadialFisheye

# -- the plain formulas (the code before issue 13) ---------------------------------------


def ref_normalize(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def ref_theta_of(rays):
    return np.arctan2(np.hypot(rays[..., 0], rays[..., 1]), rays[..., 2])


def ref_radial_pixels(rays, r, fx, fy, cx, cy):
    rxy = np.hypot(rays[..., 0], rays[..., 1])
    safe = np.where(rxy > 0, rxy, 1.0)
    ux = np.where(rxy > 0, rays[..., 0] / safe, 0.0)
    uy = np.where(rxy > 0, rays[..., 1] / safe, 0.0)
    return np.stack([fx * r * ux + cx, fy * r * uy + cy], axis=-1)


def ref_project(cam, rays):
    rays = ref_normalize(np.asarray(rays, dtype=np.float64))
    with np.errstate(all="ignore"):
        if isinstance(cam, _RadialFisheye):
            theta = ref_theta_of(rays)
            px = ref_radial_pixels(rays, cam._r(theta), cam.fx, cam.fy, cam.cx, cam.cy)
            ok = theta <= math.radians(cam.fov_deg) / 2 + 1e-12
        else:  # the model's own formula, on C-contiguous rays
            px, ok = cam._project(rays)
    ok = ok & np.all(np.isfinite(px), axis=-1) & cam.in_image(px)
    return px, ok


def ref_perspective_rays(x2, K, H):
    M = np.linalg.inv(np.asarray(K, dtype=np.float64) @ np.asarray(H, dtype=np.float64))
    r = mp._homogeneous(x2) @ M.T
    return r / np.linalg.norm(r, axis=-1, keepdims=True)


def ref_view_table(camera, K, H, size, step):
    w, h = size
    M = np.linalg.inv(np.asarray(K, dtype=np.float64) @ np.asarray(H, dtype=np.float64))
    rays = va._node_grid(int(w), int(h), int(step)) @ M.T
    x1, ok = ref_project(camera, rays)
    g = np.where(ok[..., None], x1, np.nan).astype(np.float32)
    if step == 1:
        return g
    return va._interleave_phases(va._interleave_phases(g, step, w, axis=1), step, h, axis=0)


def same_bits(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and np.ascontiguousarray(a).tobytes() == b.tobytes()


# -- cameras and rays -------------------------------------------------------------------


def cameras(shared) -> dict:
    base = dict(width=96, height=80)
    cams = {
        **synthetic_cameras(),
        "equidistant_fx_eq_fy": MODELS["equidistant"](**base, fx=30.0, fy=30.0, cx=47.5, cy=39.5, fov_deg=185.0),
    }
    for model, cls in sorted(MODELS.items()):  # a newly registered model is covered unedited
        if cls.has_centred():
            limit = fov_limit_deg(model, **FISHEYE_DEFAULTS.get(model, {}))
            for size, fov in (((90, 76), min(0.9 * limit, 200.0)), ((320, 320), min(0.98 * limit, 185.0))):
                cams[f"registry_{model}_{size[0]}"] = fisheye_like(model, size, fov)
    cams["ocam_file"] = read_ocam_calib(shared / "data/calib/ocamcalib/calib_results.txt").resized(325, 270)
    cams["kitti360_02"] = read_kitti360_yaml(shared / "data/calib/kitti360/image_02.yaml").resized(175, 175)
    cams["gear360"] = load_camera(shared / "data/calib/doublesphere/gear360_front.json").resized(121, 121)
    return cams


@pytest.fixture(scope="module")
def cams(shared_dir):
    return cameras(shared_dir)


def ray_sets(seed: int = 0) -> dict[str, np.ndarray]:
    """Rays of every kind project meets: any direction and length, on and behind the axis, non-finite."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(20000, 3)) * np.exp(rng.uniform(-8, 8, (20000, 1)))
    special = np.array(
        [
            [0.0, 0.0, 1.0],
            [0.0, 0.0, -1.0],
            [0.0, 0.0, 3.5],
            [-0.0, 0.0, 1.0],
            [0.0, 0.0, 0.0],
            [1e-300, 0.0, 1.0],
            [1e-160, -1e-160, 1e-160],
            [1e300, 1e300, 1e300],
            [1.0, 0.0, 0.0],
            [0.0, -1.0, 0.0],
            [np.nan, 0.0, 1.0],
            [np.inf, 0.0, 1.0],
            [0.0, -np.inf, 1.0],
            [0.0, 0.0, np.inf],
            [0.3, 0.4, np.nan],
        ]
    )
    grid = rng.normal(size=(37, 41, 3))
    grid[..., 2] = np.abs(grid[..., 2])
    return {
        "sphere": v,
        "special": special,
        "one": np.array([0.2, -0.1, 0.9]),
        "grid": grid,
        "batch": rng.normal(size=(3, 7, 11, 3)),
        "strided": v[::3],
        "fortran": np.asfortranarray(grid),
        "list": [[0.1, 0.2, 0.9], [0.0, 0.0, 1.0]],
        "empty": np.zeros((0, 3)),
    }


# -- the tests ----------------------------------------------------------------------------


def test_vector_norm_is_linalg_norm():
    rng = np.random.default_rng(1)
    for shape in [(1, 3), (7, 3), (170, 3), (83, 83, 3), (2, 5, 9, 3), (0, 3)]:
        v = rng.normal(size=shape) * np.exp(rng.uniform(-30, 30, shape))
        for a in (v, v[::2], np.asfortranarray(v)):
            assert same_bits(vector_norm(a), np.linalg.norm(a, axis=-1, keepdims=True)), shape
    for a in (np.array([3.0, 4.0, 12.0]), rng.normal(size=(5, 2)), rng.normal(size=(4, 3)).astype(np.float32)):
        assert same_bits(vector_norm(a), np.linalg.norm(a, axis=-1, keepdims=True))


def test_normalize_is_the_plain_formula():
    for name, v in ray_sets(2).items():
        v = np.asarray(v, dtype=np.float64)
        with np.errstate(all="ignore"):
            assert same_bits(normalize(v), ref_normalize(v)), name


def test_project_is_the_plain_formula(cams):
    for cname, cam in cams.items():
        for rname, rays in ray_sets(3).items():
            with np.errstate(all="ignore"):  # the huge and non-finite rays overflow in both
                px, ok = cam.project(rays)
                ref_px, ref_ok = ref_project(cam, rays)
            assert same_bits(px, ref_px), (cname, rname)
            assert same_bits(ok, ref_ok), (cname, rname)
            assert px.flags.c_contiguous, (cname, rname)


def test_view_tables_are_the_plain_formula(cams):
    """Views of every camera as sample_view_table draws them (accepted or not), steps 1 and 4."""
    cfg = hg.HomographyConfig(size=(48, 40))
    rng = np.random.default_rng(4)
    probe = va._probe_points(tuple(cfg.size))
    for cname, cam in cams.items():
        for i in range(12):
            K = hg.perspective_K(cfg.fov_deg[0] + (cfg.fov_deg[1] - cfg.fov_deg[0]) * rng.random(), cfg.size)
            H = va.orient_homography(K, hg.sample_homography(rng, cfg)[0])
            assert same_bits(mp.perspective_rays(probe, K, H), ref_perspective_rays(probe, K, H)), cname
            x1, ok = mp.perspective_to_fisheye(probe, cam, K, H)
            rx1, rok = ref_project(cam, ref_perspective_rays(probe, K, H))
            assert same_bits(x1, rx1) and same_bits(ok, rok), cname
            for step in (1, 4) if i < 3 else (4,):
                assert same_bits(va.view_table(cam, K, H, cfg.size, step), ref_view_table(cam, K, H, cfg.size, step)), (
                    cname,
                    i,
                    step,
                )


def test_sampled_views_of_the_datagen_camera():
    """The camera and view size of sample-perspectives (185-degree equidistant, 320 px): many draws."""
    cam = fisheye_like("equidistant", 640, 185.0).resized(320, 320)
    cfg = hg.HomographyConfig()
    for seed in range(40):
        K, H, _, x1 = hg.sample_view_table(np.random.default_rng([7, seed]), cam, cfg)
        assert same_bits(x1, ref_view_table(cam, K, H, cfg.size, cfg.table_step)), seed


def ref_sample_view_table(rng, camera, cfg):
    """sample_view_table as it was: perspective_to_fisheye on the probe points, then view_table."""
    probe = va._probe_points(tuple(cfg.size))
    cells = va._cell_mask(camera, float(cfg.margin_px))
    rounded = va._rounded_cell_mask(camera, float(cfg.margin_px))
    for _ in range(cfg.max_tries):
        fov = cfg.fov_deg[0] + (cfg.fov_deg[1] - cfg.fov_deg[0]) * rng.random()
        K = hg.perspective_K(fov, cfg.size)
        r = cfg.ranges()
        params = r[:, 0] + (r[:, 1] - r[:, 0]) * rng.random(9)
        H = hg.compose_homography(params)
        if abs(np.linalg.det(H)) < 1e-12:
            continue
        H = va.orient_homography(K, H)
        x1, ok = ref_project(camera, ref_perspective_rays(probe, K, H))
        if not (ok.all() and va._cells_valid(x1, cells).all()):
            continue
        x1 = ref_view_table(camera, K, H, cfg.size, cfg.table_step)
        if va.table_valid(x1, rounded):
            return K, H, params, x1
    return None


@pytest.mark.parametrize("preset", ["default", "extreme"])
def test_sample_view_table_draws_as_before(preset):
    """The same draws, rejections and tables as the loop before issue 13.

    The extreme preset rejects about a quarter of its draws here.
    """
    cfg = dataclasses.replace(hg.homography_preset(preset), size=(128, 112))
    cams = [
        fisheye_like("equidistant", 200, 185.0),
        fisheye_like("kannala_brandt", (160, 120), 200.0),
        fisheye_like("mei", 150, 190.0),
    ]
    for cam in cams:
        for seed in range(15):
            want = ref_sample_view_table(np.random.default_rng([seed, 1]), cam, cfg)
            got = hg.sample_view_table(np.random.default_rng([seed, 1]), cam, cfg)
            assert all(same_bits(a, b) for a, b in zip(got, want)), (cam.model, seed)
