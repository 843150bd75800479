"""Rectified views (hybridpoint.eval.rectify): geometry against hand-derived rays, ownership,
SIFT end to end on a synthetic scene, the perspective path and the errors."""

from __future__ import annotations

import math
import types

import cv2
import numpy as np
import pytest

from hybridpoint.eval import rectify
from hybridpoint.eval.base import Features, Method, MethodConfig
from hybridpoint.eval.methods import OpenCVMethod
from hybridpoint.geometry.cameras import Equidistant, fisheye_like

SIZE, FOV = 480, 190.0
F_FISH = (SIZE / 2) / math.radians(FOV / 2)  # equidistant: r = f theta, the circle touches the border
C_FISH = (SIZE - 1) / 2


@pytest.fixture(scope="module")
def cam():
    return fisheye_like("equidistant", SIZE, FOV)


def equidistant_pixels(rays):
    """The analytic equidistant projection of the 190-degree camera."""
    d = np.asarray(rays, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    rxy = np.hypot(d[..., 0], d[..., 1])
    theta = np.arctan2(rxy, d[..., 2])
    r = F_FISH * theta / np.where(rxy > 0, rxy, 1.0)
    return np.stack([C_FISH + r * d[..., 0], C_FISH + r * d[..., 1]], axis=-1), np.degrees(theta)


# cube faces by hand: the camera-frame ray of the normalised view point (u, v), and the axis
CUBE_RAY = {
    "front": lambda u, v: np.stack([u, v, np.ones_like(u)], -1),
    "right": lambda u, v: np.stack([np.ones_like(u), v, -u], -1),  # facing +x, image right = -z
    "left": lambda u, v: np.stack([-np.ones_like(u), v, u], -1),  # facing -x, image right = +z
    "up": lambda u, v: np.stack([u, -np.ones_like(u), v], -1),  # facing -y, image down = +z
    "down": lambda u, v: np.stack([u, np.ones_like(u), -v], -1),  # facing +y, image down = -z
}
CUBE_AXIS = {"front": (0, 0, 1), "right": (1, 0, 0), "left": (-1, 0, 0), "up": (0, -1, 0), "down": (0, 1, 0)}


def hand_rays(view, pts, f=F_FISH):
    """Camera-frame unit rays of a cube view's pixels, from CUBE_RAY (independent of View.rays);
    ``f``: the view focal, at scale 1 the equidistant camera's f (its axis resolution)."""
    pts = np.asarray(pts, dtype=np.float64)
    c = (math.ceil(2 * f) - 1) / 2  # 90 degrees: the size 2 f tan 45 rounded up
    d = CUBE_RAY[view.name]((pts[..., 0] - c) / f, (pts[..., 1] - c) / f)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


class GridStub(Method):
    """Keypoints at a fixed grid of view pixels; descriptor (call index, x, y); random scores."""

    name, binary = "grid", False

    def __init__(self, step=7.3, cap=None):
        self.calls, self.step = 0, step
        if cap is not None:
            self.cfg = MethodConfig(max_keypoints=cap)

    def extract(self, image):
        h, w = image.shape
        xs, ys = np.meshgrid(np.arange(0.4, w - 0.5, self.step), np.arange(0.2, h - 0.5, self.step))
        kp = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)
        rng = np.random.default_rng(self.calls)
        desc = np.concatenate([np.full((len(kp), 1), self.calls), kp], 1).astype(np.float32)
        self.calls += 1
        return Features(kp, rng.random(len(kp)).astype(np.float32), desc)

    def describe(self):
        return {"method": "grid", "step": self.step}


def test_axis_resolution_any_model():
    assert rectify.axis_resolution(fisheye_like("equidistant", SIZE, FOV)) == pytest.approx(F_FISH, rel=1e-7)
    kb = fisheye_like("kannala_brandt", SIZE, 185.0)
    assert rectify.axis_resolution(kb) == pytest.approx(kb.fx, rel=1e-7)
    ds = fisheye_like("double_sphere", SIZE, 185.0)  # near the axis u = fx theta / (1 + xi)
    assert rectify.axis_resolution(ds) == pytest.approx(ds.fx / (1 + ds.xi), rel=1e-6)
    mei = fisheye_like("mei", SIZE, 185.0)  # u = gamma x / (z + xi)
    assert rectify.axis_resolution(mei) == pytest.approx(mei.gamma1 / (1 + mei.xi), rel=1e-6)
    aniso = Equidistant(width=400, height=300, fx=150.0, fy=130.0, cx=210.0, cy=140.0, fov_deg=180.0)
    assert rectify.axis_resolution(aniso) == pytest.approx(140.0, rel=1e-7)  # the mean of fx and fy


@pytest.mark.parametrize("fov", [100.0, 110.0])
def test_views_seeing_little_are_skipped(fov):
    cam = fisheye_like("equidistant", SIZE, fov)
    f = (SIZE / 2) / math.radians(fov / 2)
    n = math.ceil(2 * f)
    grid = np.stack(np.meshgrid(np.arange(n), np.arange(n)), -1)
    share = {}
    for name in CUBE_RAY:
        d = hand_rays(types.SimpleNamespace(name=name), grid, f)
        share[name] = np.mean(np.degrees(np.arccos(d[..., 2])) < fov / 2)
    want = [name for name in CUBE_RAY if share[name] >= 0.05]
    assert want == (["front"] if fov == 100 else list(CUBE_RAY))  # side shares 0.035 and 0.099
    assert [v.name for v in rectify.build_views(cam, "cube")] == want


def test_view_geometry_against_hand_rays(cam):
    views = rectify.build_views(cam, "cube")
    assert [v.name for v in views] == list(CUBE_RAY)
    n = math.ceil(2 * F_FISH)  # 90 degrees: 2 f tan 45, rounded up
    for v in views:
        assert v.size == n and v.focal == pytest.approx(F_FISH) and v.centre == (n - 1) / 2
        np.testing.assert_allclose(v.axis, CUBE_AXIS[v.name], atol=1e-12)
        # the remap table at a few pixels: the analytic projection of the hand-derived ray
        pix = np.array([[144, 144], [0, 0], [288, 10], [37, 200], [260, 280]])
        want, theta = equidistant_pixels(hand_rays(v, pix))
        got = np.stack([v.map_x[pix[:, 1], pix[:, 0]], v.map_y[pix[:, 1], pix[:, 0]]], 1)
        inside = theta <= FOV / 2
        np.testing.assert_array_equal(v.valid[pix[:, 1], pix[:, 0]], inside)
        np.testing.assert_allclose(got[inside], want[inside], atol=2e-4)
        # the whole validity mask: the ray within 95 degrees of the axis
        grid = np.stack(np.meshgrid(np.arange(n), np.arange(n)), -1)
        th = equidistant_pixels(hand_rays(v, grid))[1]
        clear = np.abs(th - FOV / 2) > 1e-6
        np.testing.assert_array_equal(v.valid[clear], th[clear] < FOV / 2)
        assert not (v.keep & ~v.valid).any()
        # rendering samples the fisheye image at the table, 0 where invalid
        img = (np.add.outer(np.arange(SIZE), 2 * np.arange(SIZE)) % 251).astype(np.uint8)
        out = v.render(img)
        assert out.shape == (n, n) and out.dtype == np.uint8 and not out[~v.valid].any()


def test_keypoints_map_back_to_analytic_projection(cam):
    stub = GridStub()
    m = rectify.RectifiedViews(stub, "grid@rect")
    img = np.random.default_rng(1).integers(0, 256, (SIZE, SIZE), dtype=np.uint8)
    (f,) = m.extract_batch([img], [True], [cam])
    views = m.views(cam)
    assert stub.calls == len(views) == 5 and len(f.keypoints) > 1000
    assert np.all(np.diff(f.scores) <= 0)
    vi = f.descriptors[:, 0].astype(int)
    axes = np.array([CUBE_AXIS[v.name] for v in views], dtype=np.float64)
    rays = np.empty((len(vi), 3))
    for i, v in enumerate(views):
        rays[vi == i] = hand_rays(v, f.descriptors[vi == i, 1:])
    want, theta = equidistant_pixels(rays)
    np.testing.assert_allclose(f.keypoints, want, atol=1e-3)
    assert theta.max() < FOV / 2
    assert np.all(np.argmax(rays @ axes.T, axis=1) == vi)  # kept only by the owning view
    # the black area: a kept point is at least 3 view pixels from it (distance from the view
    # pixels whose hand-derived ray is beyond 95 degrees), and every owned grid point 4.5
    # pixels or more from it comes back
    n_out = np.bincount(vi, minlength=len(views))
    for i, v in enumerate(views):
        grid = np.stack(np.meshgrid(np.arange(v.size), np.arange(v.size)), -1)
        inside = equidistant_pixels(hand_rays(v, grid))[1] < FOV / 2
        dist = cv2.distanceTransform(inside.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        ij = np.rint(f.descriptors[vi == i, 1:]).astype(int)
        assert dist[ij[:, 1], ij[:, 0]].min() >= 3
        kp = GridStub().extract(np.zeros((v.size, v.size), np.uint8)).keypoints
        r = hand_rays(v, kp)
        owned = np.argmax(r @ axes.T, axis=1) == i
        d_kp = dist[np.rint(kp[:, 1]).astype(int), np.rint(kp[:, 0]).astype(int)]
        assert (owned & (d_kp >= 4.5)).sum() <= n_out[i] <= (owned & (d_kp >= 3)).sum()
        assert n_out[i] > 100
    # the base method's cap
    capped = rectify.RectifiedViews(GridStub(cap=10), "g").extract_batch([img], [True], [cam])[0]
    np.testing.assert_array_equal(capped.scores, f.scores[:10])


@pytest.mark.parametrize("layout", ["cube", "tangent"])
def test_every_direction_owned_by_one_view(cam, layout):
    views = rectify.build_views(cam, layout)
    if layout == "tangent":
        assert [v.size for v in views] == [math.ceil(2 * F_FISH * math.tan(math.radians(50)))] * 5
        tilt = math.radians(50)
        want = [(0, 0, 1), (math.sin(tilt), 0, math.cos(tilt)), (-math.sin(tilt), 0, math.cos(tilt))]
        want += [(0, -math.sin(tilt), math.cos(tilt)), (0, math.sin(tilt), math.cos(tilt))]
        np.testing.assert_allclose([v.axis for v in views], want, atol=1e-12)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(40000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    theta = np.degrees(np.arccos(d[:, 2]))
    d, theta = d[theta < FOV / 2], theta[theta < FOV / 2]
    count = np.zeros(len(d), int)
    for i, v in enumerate(views):
        rv = d @ v.rotation.T  # into the view frame: pixel = f (x / z, y / z) + c
        with np.errstate(all="ignore"):
            pix = v.focal * rv[:, :2] / rv[:, 2:] + v.centre
        seen = (rv[:, 2] > 0) & np.all((pix >= -0.5) & (pix <= v.size - 0.5), axis=1)
        px, keep = rectify.RectifiedViews.to_fisheye(views, i, cam, pix[seen])
        np.testing.assert_allclose(px[keep], equidistant_pixels(d[seen][keep])[0], atol=1e-6)
        count[np.flatnonzero(seen)[keep]] += 1
    assert count.max() == 1  # never two views
    # the cube covers the whole 190-degree FOV; the tangent layout leaves out ~1% of it
    # (the diagonal periphery beyond 85 degrees, outside every 100-degree view)
    # (beyond 93 degrees, points within 3 view pixels of the black area are dropped)
    covered = theta < (93 if layout == "cube" else 85)
    assert np.all(count[covered] == 1)
    assert (count[theta < 93] == 0).mean() < (1e-9 if layout == "cube" else 0.02)


def scene_faces(size=300, seed=0):
    """Six random blob textures: a cube-map scene around the camera."""
    rng = np.random.default_rng(seed)
    faces = []
    for _ in range(6):
        small = rng.random((size // 5, size // 5)).astype(np.float32)
        face = cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
        faces.append(cv2.GaussianBlur(face, (0, 0), 1.0))
    lo, hi = min(f.min() for f in faces), max(f.max() for f in faces)
    return [(f - lo) / (hi - lo) * 255 for f in faces]


def sample_scene(faces, rays, rot):
    """Scene brightness seen along camera-frame rays (..., 3); the cube turned by ``rot``."""
    d = rays @ rot.T
    a = np.abs(d)
    k = np.argmax(a, axis=-1)
    size = faces[0].shape[0]
    out = np.zeros(d.shape[:-1], np.float32)
    for axis in range(3):
        o = [j for j in range(3) if j != axis]
        for s, sign in enumerate((1, -1)):
            sel = (k == axis) & (np.sign(d[..., axis]) == sign)
            with np.errstate(all="ignore"):
                uv = d[..., o] / a[..., axis : axis + 1]
            mx = ((uv[..., 0] + 1) / 2 * size - 0.5).astype(np.float32)
            my = ((uv[..., 1] + 1) / 2 * size - 0.5).astype(np.float32)
            mx, my = np.where(sel, mx, 0).astype(np.float32), np.where(sel, my, 0).astype(np.float32)
            val = cv2.remap(faces[2 * axis + s], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            out[sel] = val[sel]
    return out


def test_sift_end_to_end_against_views_rendered_from_the_scene(cam):
    faces = scene_faces()
    rot = cv2.Rodrigues(np.array([0.3, -0.5, 0.2]))[0]
    ray_img, ok = cam.unproject(cam.pixel_grid())
    fish = np.where(ok, sample_scene(faces, ray_img, rot), 0)
    fish = np.clip(np.rint(fish), 0, 255).astype(np.uint8)

    sift = OpenCVMethod("sift")
    m = rectify.RectifiedViews(sift, "sift@rect")
    (f,) = m.extract_batch([fish], [True], [cam])
    assert len(f.keypoints) > 300 and f.descriptors.shape == (len(f.keypoints), 128)
    # every keypoint inside the fisheye's valid region
    assert cam.unproject(f.keypoints.astype(np.float64))[1].all()
    assert np.hypot(*(f.keypoints.astype(np.float64) - C_FISH).T).max() < SIZE / 2

    # reference: SIFT on each view rendered straight from the scene (hand-derived rays),
    # its keypoints carried to the fisheye by the analytic projection
    views = m.views(cam)
    axes = np.array([CUBE_AXIS[v.name] for v in views], dtype=np.float64)
    ref = []
    for i, v in enumerate(views):
        grid = np.stack(np.meshgrid(np.arange(v.size), np.arange(v.size)), -1)
        direct = np.clip(np.rint(sample_scene(faces, hand_rays(v, grid), rot)), 0, 255).astype(np.uint8)
        kp = sift.extract(direct).keypoints
        r = hand_rays(v, kp)
        px, theta = equidistant_pixels(r)
        ref.append(px[(theta < FOV / 2) & (np.argmax(r @ axes.T, axis=1) == i)])
    ref = np.concatenate(ref)

    def share_near(pts, targets, tol=1.5):
        return np.mean(np.linalg.norm(pts[:, None, :] - targets[None, :, :], axis=-1).min(axis=1) < tol)

    kp = f.keypoints.astype(np.float64)
    theta = equidistant_pixels(cam.unproject(kp)[0])[1]
    assert share_near(kp, ref) > 0.75  # measured 0.88
    assert share_near(kp[theta > 70], ref) > 0.75 and (theta > 70).sum() > 500  # the side views too
    ref_theta = equidistant_pixels(cam.unproject(ref)[0])[1]
    assert share_near(ref[ref_theta < 90], kp) > 0.75  # and most reference points are found (0.87)
    # controls: the check fails for keypoints off by 2 px or mirrored left-right (swapped views)
    assert share_near(kp + [2.0, 0.0], ref) < 0.3
    assert share_near(np.stack([2 * C_FISH - kp[:, 0], kp[:, 1]], 1), ref) < 0.3


def test_perspective_path_is_the_base_method(cam):
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.integers(0, 256, (160, 200), dtype=np.uint8), (0, 0), 2.0)
    sift = OpenCVMethod("sift")
    m = rectify.RectifiedViews(sift, "sift@rect")
    ref = sift.extract(img)
    assert m.binary is False and rectify.RectifiedViews(OpenCVMethod("orb"), "o").binary is True
    for f in (m.extract(img), m.extract_batch([img])[0], m.extract_batch([img], [False], [cam])[0]):
        for a, b in zip((f.keypoints, f.scores, f.descriptors), (ref.keypoints, ref.scores, ref.descriptors)):
            assert a.dtype == b.dtype and np.array_equal(a, b)


def test_errors_and_describe(cam):
    m = rectify.RectifiedViews(GridStub(), "grid@rect")
    img = np.zeros((SIZE, SIZE), np.uint8)
    for cams in (None, [None]):
        with pytest.raises(ValueError, match="grid@rect"):
            m.extract_batch([img], [True], cams)
    with pytest.raises(ValueError, match="grid@rect"):
        m.extract_batch([np.zeros((100, 120), np.uint8)], [True], [cam])
    with pytest.raises(ValueError):
        rectify.RectifiedViews(GridStub(), "g", layout="sphere")
    d = m.describe()
    assert d["method"] == "grid" and d["rectified"] == "cube" and d["scale"] == 1.0 and len(d["views"]) == 5
    digests = {
        m.digest(),
        rectify.RectifiedViews(GridStub(), "g", scale=1.5).digest(),
        rectify.RectifiedViews(GridStub(), "g", layout="tangent").digest(),
    }
    assert len(digests) == 3
    # scale: the view focal follows, and the table is cached per camera and scale
    m2 = rectify.RectifiedViews(GridStub(), "g", scale=1.5)
    assert m2.views(cam)[0].focal == pytest.approx(1.5 * F_FISH) and m2.views(cam) is m2.views(cam)


def test_rectified_views_keep_the_base_threshold_grid():
    from hybridpoint.eval.base import ALIKED_FLOOR, ALIKED_THRESHOLDS

    class Scored(Method):
        name, threshold_grid, floor = "scored", ALIKED_THRESHOLDS, ALIKED_FLOOR

        def extract(self, image):
            raise NotImplementedError

        def describe(self):
            return {"method": "scored"}

    r = rectify.RectifiedViews(Scored(), "scored@rect")
    assert r.threshold_grid == ALIKED_THRESHOLDS and r.floor == ALIKED_FLOOR
