"""Camera models: round trips, shapes, singular centre, and values against independent references.

References are written out here, independently of the code under test: closed-form
radial mappings, cv2.fisheye (Kannala-Brandt below 90 degrees), cv2.omnidir and the
KITTI-360 devkit / camodocal formulas (MEI), the double-sphere paper's equations, and
OCamCalib's world2cam / cam2world in its own (row, column) frame.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pkgutil
import sys

import cv2
import numpy as np
import pytest
from helpers import synthetic_cameras  # tests/helpers.py

from hybridpoint.geometry.cameras import (
    FISHEYE_DEFAULTS,
    MODELS,
    CameraError,
    CameraModel,
    DoubleSphere,
    KannalaBrandt,
    Mei,
    OCam,
    Pinhole,
    camera_from_dict,
    camera_from_json,
    fisheye_like,
    fov_limit_deg,
    load_camera,
    read_kitti360_yaml,
    read_ocam_calib,
    register,
    save_camera,
)
from hybridpoint.io import InputError

OCAM_TXT = "data/calib/ocamcalib/calib_results.txt"
KITTI = ("data/calib/kitti360/image_02.yaml", "data/calib/kitti360/image_03.yaml")
DS_JSON = ("data/calib/doublesphere/gear360_front.json", "data/calib/doublesphere/gear360_back.json")


def registry_cameras() -> dict[str, CameraModel]:
    """One centred camera (``fisheye_like``) per registered model that offers one, taken from
    the registry, so that a newly registered model runs through the tests below unedited."""
    cams = {}
    for model, cls in sorted(MODELS.items()):
        if cls.has_centred():
            fov = min(0.9 * fov_limit_deg(model, **FISHEYE_DEFAULTS.get(model, {})), 200.0)
            cams[f"registry_{model}"] = fisheye_like(model, (90, 76), fov)
    return cams


# cameras read from the calibration files (shared_dir), with the model each one must have
FILE_CAMERAS = {"ocam_file": "ocam", "kitti360_02": "mei", "gear360": "double_sphere"}


def all_cameras(shared) -> dict[str, CameraModel]:
    cams = {**synthetic_cameras(), **registry_cameras()}
    if shared is not None:
        cams["ocam_file"] = read_ocam_calib(shared / OCAM_TXT).resized(325, 270)
        cams["kitti360_02"] = read_kitti360_yaml(shared / KITTI[0]).resized(175, 175)
        cams["gear360"] = load_camera(shared / DS_JSON[0]).resized(121, 121)
        assert {n: type(cams[n]).model for n in FILE_CAMERAS} == FILE_CAMERAS
    return cams


@pytest.fixture(scope="module")
def cams(shared_dir):
    return all_cameras(shared_dir)


# the cameras of the tests run over all models, and each one's model
CAM_MODELS = {
    **{n: type(c).model for n, c in {**synthetic_cameras(), **registry_cameras()}.items()},
    **FILE_CAMERAS,
}
CAM_NAMES = list(CAM_MODELS)


def sphere_rays(n: int, seed: int = 0) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def angle_deg(a, b):
    """Angle between rays (degrees), accurate for tiny angles too (unlike arccos)."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


# -- properties shared by all models ---------------------------------------------------


def test_every_model_is_covered():
    """Every registered model runs through the round-trip / projection tests (CAM_NAMES): by a
    hand-written camera, a calibration file, or its ``fisheye_like`` camera from the registry."""
    covered = set(CAM_MODELS.values())
    assert covered == set(MODELS), (
        f"not covered: {sorted(set(MODELS) - covered)}; stale: {sorted(covered - set(MODELS))}"
    )
    assert {m for m, c in MODELS.items() if not c.has_centred()} <= {CAM_MODELS[n] for n in FILE_CAMERAS} | {
        type(c).model for c in synthetic_cameras().values()
    }, "a model without fisheye_like needs a hand-written or file camera here"
    import hybridpoint.geometry.cameras as package

    # every module of the package is imported, so a new model file registers itself
    assert all(f"{package.__name__}.{m.name}" in sys.modules for m in pkgutil.iter_modules(package.__path__))


def test_register_a_model():
    """What a new model file does: ``@register`` makes it readable from JSON and known to the
    factory; a second class under a taken name is refused."""

    @dataclasses.dataclass(frozen=True)
    class Toy(Pinhole):
        model = "toy_pinhole"

    try:
        assert register(Toy) is Toy and MODELS["toy_pinhole"] is Toy
        cam = camera_from_json(Toy(width=8, height=6, fx=5.0, fy=5.0, cx=3.5, cy=2.5).to_json())
        assert type(cam) is Toy
        assert type(fisheye_like("toy_pinhole", 20, 90.0)) is Toy  # Pinhole's _centred, inherited
        assert fov_limit_deg("toy_pinhole") == 180.0
    finally:
        MODELS.pop("toy_pinhole", None)
    with pytest.raises(ValueError, match="registered twice"):
        register(dataclasses.make_dataclass("Other", [], bases=(Pinhole,), frozen=True))


@pytest.mark.parametrize("name", CAM_NAMES)
def test_round_trip_rays(cams, name):
    cam = cams[name]
    rays = sphere_rays(20000)
    px, ok = cam.project(rays)
    assert ok.sum() > 1000
    back, ok2 = cam.unproject(px[ok])
    assert ok2.all()
    tol = 0.05 if isinstance(cam, OCam) else 1e-7  # invpol is a fit of pol's inverse
    assert angle_deg(back, rays[ok]).max() < tol


@pytest.mark.parametrize("name", CAM_NAMES)
def test_round_trip_pixels(cams, name):
    cam = cams[name]
    px = cam.pixel_grid().reshape(-1, 2) + np.random.default_rng(1).uniform(-0.5, 0.5, (cam.width * cam.height, 2))
    rays, ok = cam.unproject(px)
    assert ok.mean() > 0.3
    np.testing.assert_allclose(np.linalg.norm(rays[ok], axis=-1), 1.0, atol=1e-12)
    back, ok2 = cam.project(rays[ok])
    # the image border itself may round to just outside
    assert ok2.mean() > 0.999
    tol = 0.05 if isinstance(cam, OCam) else 1e-6
    assert np.abs(back - px[ok]).max() < tol


@pytest.mark.parametrize("name", CAM_NAMES)
@pytest.mark.parametrize("shape", [(5,), (2, 3, 4), ()])
def test_cardinality(cams, name, shape):
    cam = cams[name]
    rays = sphere_rays(int(np.prod(shape))).reshape(*shape, 3)
    rays[..., 2] = np.abs(rays[..., 2]) + 0.5
    px, ok = cam.project(rays)
    assert px.shape == (*shape, 2) and ok.shape == shape and px.dtype == np.float64 and ok.dtype == bool
    r, ok = cam.unproject(px)
    assert r.shape == (*shape, 3) and ok.shape == shape
    with pytest.raises(ValueError):
        cam.project(np.zeros((4, 2)))


@pytest.mark.parametrize("name", CAM_NAMES)
def test_singular_centre(cams, name):
    cam = cams[name]
    px, ok = cam.project(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 5.0]]))
    assert ok.all() and np.isfinite(px).all()
    centre = {"Mei": lambda c: (c.u0, c.v0), "OCam": lambda c: (c.yc, c.xc)}.get(
        type(cam).__name__, lambda c: (c.cx, c.cy)
    )(cam)
    np.testing.assert_allclose(px, [centre, centre], atol=1e-9)
    ray, ok = cam.unproject(np.array(centre))
    assert ok and np.isfinite(ray).all()
    np.testing.assert_allclose(ray, [0, 0, 1], atol=1e-12)


@pytest.mark.parametrize("name", CAM_NAMES)
def test_json_round_trip(cams, name, tmp_path):
    cam = cams[name]
    again = camera_from_json(cam.to_json())
    assert again == cam and type(again) is type(cam)
    path = tmp_path / "camera.json"
    save_camera(cam, path)
    assert load_camera(path) == cam
    d = json.loads(path.read_text())
    assert d["model"] == cam.model and d["width"] == cam.width
    assert "fov_deg" not in d or d["fov_deg"] is not None


@pytest.mark.parametrize("name", CAM_NAMES)
def test_resized(cams, name):
    cam = cams[name]
    W2, H2 = round(cam.width * 1.5), round(cam.height * 0.75)
    small = cam.resized(W2, H2)
    sx, sy = W2 / cam.width, H2 / cam.height
    rays = sphere_rays(5000, seed=3)
    px, ok = cam.project(rays)
    px2, ok2 = small.project(rays)
    both = ok & ok2
    assert both.sum() > 200
    expect = np.stack([(px[..., 0] + 0.5) * sx - 0.5, (px[..., 1] + 0.5) * sy - 0.5], axis=-1)
    np.testing.assert_allclose(px2[both], expect[both], atol=1e-8)
    # and back again gives the same camera
    back = small.resized(cam.width, cam.height)
    assert type(back) is type(cam)
    np.testing.assert_allclose(back.project(rays[both])[0], px[both], atol=1e-8)


@pytest.mark.parametrize("name", [n for n in CAM_NAMES if CAM_MODELS[n] != "pinhole"])
def test_valid_mask(cams, name):
    """The mask is the inside of the projected FOV boundary (theta = max FOV / 2), within the image."""
    cam = cams[name]
    m = cam.valid_mask()
    assert m.shape == (cam.height, cam.width) and m.dtype == bool and m.any()
    assert cam.valid_mask(cam.width // 2, cam.height // 2).shape == (cam.height // 2, cam.width // 2)
    half = math.radians(getattr(cam, "fov_deg", None) or cam.max_fov_deg()) / 2 - 1e-9
    phi = np.linspace(0, 2 * np.pi, 721)[:-1]
    edge = cam._project(
        np.stack([np.sin(half) * np.cos(phi), np.sin(half) * np.sin(phi), np.full_like(phi, np.cos(half))], axis=-1)
    )[0]
    edge = np.clip(edge, -1e4, 1e4).astype(np.float32)
    px = cam.pixel_grid().reshape(-1, 2)
    dist = np.array([cv2.pointPolygonTest(edge, (float(x), float(y)), True) for x, y in px]).reshape(m.shape)
    assert m[dist > 0.5].all() and not m[dist < -0.5].any()


# -- closed forms ----------------------------------------------------------------------

CLOSED_FORMS = {
    "equidistant": lambda t: t,
    "equisolid": lambda t: 2 * np.sin(t / 2),
    "stereographic": lambda t: 2 * np.tan(t / 2),
    "orthographic": lambda t: np.sin(t),
    "pinhole": lambda t: np.tan(t),
    "kannala_brandt": lambda t: t * (1 + 0.05 * t**2 - 0.01 * t**4 + 0.002 * t**6 - 0.0005 * t**8),
}


@pytest.mark.parametrize("name", list(CLOSED_FORMS))
def test_closed_form_values(name):
    cam = synthetic_cameras()[name]
    half = math.radians(getattr(cam, "fov_deg", 170.0)) / 2
    theta = np.linspace(0.01, half - 1e-6, 50)
    phi = np.linspace(0, 2 * np.pi, 50)
    rays = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1)
    r = CLOSED_FORMS[name](theta)
    expect = np.stack([cam.cx + cam.fx * r * np.cos(phi), cam.cy + cam.fy * r * np.sin(phi)], axis=-1)
    px, _ = cam.project(rays)
    np.testing.assert_allclose(px, expect, rtol=0, atol=1e-9)
    back, _ = cam.unproject(expect)
    assert angle_deg(back, rays).max() < 1e-7


def test_radial_fov_limits_and_validity():
    for name in ("equidistant", "equisolid", "stereographic", "orthographic", "kannala_brandt"):
        cam = dataclasses.replace(synthetic_cameras()[name], width=400, height=400, cx=199.5, cy=199.5)
        half = cam.fov_deg / 2
        theta = np.radians([half - 0.1, half + 0.1] if half < 90 else [half - 0.1, half, 90.0])
        rays = np.stack([np.sin(theta), 0 * theta, np.cos(theta)], axis=-1)
        px, ok = cam.project(rays)
        assert ok.tolist() == ([True, False] if half < 90 else [True, True, True])
        r_max = CLOSED_FORMS.get(
            name, lambda t, name=name: {"equisolid": 2 * np.sin(t / 2), "stereographic": 2 * np.tan(t / 2)}[name]
        )(math.radians(half))
        # pixels just inside / outside the image circle of radius fx * g(fov / 2)
        ok = cam.unproject([[cam.cx + cam.fx * r_max * 0.999, cam.cy], [cam.cx + cam.fx * r_max * 1.001, cam.cy]])[1]
        assert ok.tolist() == [True, False], name
    for model, limit, strict in [
        ("equidistant", 360, False),
        ("equisolid", 360, False),
        ("stereographic", 360, True),
        ("orthographic", 180, False),
    ]:
        cls = MODELS[model]
        assert fov_limit_deg(model) == limit
        args = dict(width=10, height=10, fx=3.0, fy=3.0, cx=4.5, cy=4.5)
        if not strict:
            cls(**args, fov_deg=float(limit))
        with pytest.raises(CameraError, match="fov_deg"):
            cls(**args, fov_deg=float(limit) + (0 if strict else 0.5))


def test_kannala_brandt_vs_opencv_below_90():
    cam = synthetic_cameras()["kannala_brandt"]
    rays = sphere_rays(3000, seed=5)
    rays = rays[rays[:, 2] > 0.05]
    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]])
    ref, _ = cv2.fisheye.projectPoints(rays[:, None, :], np.zeros(3), np.zeros(3), K, np.array(cam.k))
    px, ok = cam.project(rays)
    np.testing.assert_allclose(px, ref[:, 0], atol=1e-7)
    # OpenCV clamps theta_d to pi/2 when undistorting
    px = px[CLOSED_FORMS["kannala_brandt"](np.arccos(rays[:, 2])) < np.pi / 2 - 1e-3]
    und = cv2.fisheye.undistortPoints(
        px[:, None, :], K, np.array(cam.k), criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-14)
    )
    rays_ref = np.concatenate([und[:, 0], np.ones((len(und), 1))], axis=1)
    rays_ref /= np.linalg.norm(rays_ref, axis=1, keepdims=True)
    assert angle_deg(cam.unproject(px)[0], rays_ref).max() < 1e-5


def test_kannala_brandt_beyond_90_and_monotonicity():
    cam = dataclasses.replace(synthetic_cameras()["kannala_brandt"], width=200, height=200, cx=99.5, cy=99.5)
    t = math.radians(104.0)
    px, ok = cam.project([math.sin(t), 0.0, math.cos(t)])
    assert ok
    assert px[0] == pytest.approx(cam.cx + cam.fx * CLOSED_FORMS["kannala_brandt"](t), abs=1e-9)
    # theta_d' = 1 - 1.5 t^2 vanishes at t = 0.8165 rad = 46.78 degrees
    args = dict(width=10, height=10, fx=3.0, fy=3.0, cx=4.5, cy=4.5, k2=0.0, k3=0.0, k4=0.0)
    with pytest.raises(CameraError, match="not monotonic"):
        KannalaBrandt(**args, k1=-0.5, fov_deg=100.0)
    KannalaBrandt(**args, k1=-0.5, fov_deg=93.0)
    assert fov_limit_deg("kannala_brandt", k1=-0.5, k2=0, k3=0, k4=0) == pytest.approx(
        2 * math.degrees(math.sqrt(1 / 1.5)), abs=0.02
    )


# -- MEI / KITTI-360 --------------------------------------------------------------------


def devkit_cam2image(points, fi):
    """KITTI-360 devkit kitti360scripts/helpers/project.py CameraFisheye.cam2image (no p1, p2)."""
    norm = np.linalg.norm(points, axis=1)
    x, y, z = points[:, 0] / norm, points[:, 1] / norm, points[:, 2] / norm
    x = x / (z + fi["xi"])
    y = y / (z + fi["xi"])
    ro2 = x * x + y * y
    x = x * (1 + fi["k1"] * ro2 + fi["k2"] * ro2 * ro2)
    y = y * (1 + fi["k1"] * ro2 + fi["k2"] * ro2 * ro2)
    return np.stack([fi["gamma1"] * x + fi["u0"], fi["gamma2"] * y + fi["v0"]], axis=1)


def camodocal_space_to_plane(P, p):
    """camodocal CataCamera::spaceToPlane, one point at a time as in the C++."""
    z = P[2] + p["xi"] * math.sqrt(P[0] ** 2 + P[1] ** 2 + P[2] ** 2)
    mx, my = P[0] / z, P[1] / z
    mx2, my2, mxy = mx * mx, my * my, mx * my
    rho2 = mx2 + my2
    rad = p["k1"] * rho2 + p["k2"] * rho2 * rho2
    dx = mx * rad + 2 * p["p1"] * mxy + p["p2"] * (rho2 + 2 * mx2)
    dy = my * rad + 2 * p["p2"] * mxy + p["p1"] * (rho2 + 2 * my2)
    return p["gamma1"] * (mx + dx) + p["u0"], p["gamma2"] * (my + dy) + p["v0"]


@pytest.mark.parametrize("rel", KITTI)
def test_kitti360_yaml(shared_dir, rel):
    path = shared_dir / rel
    cam = read_kitti360_yaml(path)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    ref = dict(xi=fs.getNode("mirror_parameters").getNode("xi").real())
    for k in ("k1", "k2", "p1", "p2"):
        ref[k] = fs.getNode("distortion_parameters").getNode(k).real()
    for k in ("gamma1", "gamma2", "u0", "v0"):
        ref[k] = fs.getNode("projection_parameters").getNode(k).real()
    assert (
        (cam.width, cam.height)
        == (int(fs.getNode("image_width").real()), int(fs.getNode("image_height").real()))
        == (1400, 1400)
    )
    for k, v in ref.items():
        assert getattr(cam, k) == v
    assert load_camera(path) == cam

    rays = sphere_rays(4000, seed=7)
    px, ok = cam.project(rays)
    assert ok.mean() > 0.3
    # devkit (radial only) against our model with p1 = p2 = 0
    radial = dataclasses.replace(cam, p1=0.0, p2=0.0)
    np.testing.assert_allclose(radial.project(rays[ok])[0], devkit_cam2image(rays[ok] * 3.0, ref), atol=1e-8)
    # camodocal (full model) and cv2.omnidir
    expect = np.array([camodocal_space_to_plane(r * 2.0, ref) for r in rays[ok][:300]])
    np.testing.assert_allclose(px[ok][:300], expect, atol=1e-8)
    K = np.array([[ref["gamma1"], 0, ref["u0"]], [0, ref["gamma2"], ref["v0"]], [0, 0, 1]])
    D = np.array([[ref["k1"], ref["k2"], ref["p1"], ref["p2"]]])
    ocv, _ = cv2.omnidir.projectPoints(rays[ok][:, None, :], np.zeros(3), np.zeros(3), K, ref["xi"], D)
    np.testing.assert_allclose(px[ok], ocv[:, 0], atol=1e-6)
    # domain: Xs_z >= -1/xi (xi > 1), where sin/(cos + xi) peaks
    t_peak = math.acos(-1 / ref["xi"])
    t = np.array([t_peak - 1e-3, t_peak + 1e-3])
    dom = cam._project(np.stack([np.sin(t) * 0.01, np.sin(t), np.cos(t)], axis=-1) / np.hypot(1, 0.01))[1]
    assert dom.tolist() == [True, False]


def test_mei_unproject_vs_camodocal_lifting():
    cam = synthetic_cameras()["mei"]
    xi = cam.xi
    rays = sphere_rays(2000, seed=11)
    px, ok = cam.project(rays)
    got, ok2 = cam.unproject(px[ok])
    # camodocal's lifting of the undistorted point m = Xs_xy / (Xs_z + xi)
    Xs = rays[ok]
    mx, my = Xs[:, 0] / (Xs[:, 2] + xi), Xs[:, 1] / (Xs[:, 2] + xi)
    rho2 = mx * mx + my * my
    P = np.stack([mx, my, 1.0 - xi * (rho2 + 1.0) / (xi + np.sqrt(1.0 + (1.0 - xi * xi) * rho2))], axis=1)
    P /= np.linalg.norm(P, axis=1, keepdims=True)
    assert ok2.all() and angle_deg(got, P).max() < 1e-7
    # xi = 1 uses camodocal's other branch: lambda = 2 / (rho^2 + 1)
    c1 = fisheye_like("mei", 50, 200.0)
    ray = c1.unproject([[40.0, 20.0]])[0][0]
    m = (np.array([40.0, 20.0]) - [c1.u0, c1.v0]) / c1.gamma1
    lam = 2 / (m @ m + 1)
    np.testing.assert_allclose(ray, [lam * m[0], lam * m[1], lam - 1], atol=1e-12)


def test_mei_limits():
    # xi <= 1: Xs_z > -xi; xi > 1: Xs_z >= -1/xi
    assert fov_limit_deg("mei", xi=0.5, k1=0, k2=0) == pytest.approx(2 * math.degrees(math.acos(-0.5)))
    assert fov_limit_deg("mei", xi=2.0, k1=0, k2=0) == pytest.approx(2 * math.degrees(math.acos(-0.5)))
    # distortion turning point, found by brute force on the projected radius
    xi, k1, k2 = 0.9, 0.0, -0.3
    t = np.linspace(0, math.acos(-xi) - 1e-6, 200001)
    rho = np.sin(t) / (np.cos(t) + xi)
    rd = rho * (1 + k1 * rho**2 + k2 * rho**4)
    assert fov_limit_deg("mei", xi=xi, k1=k1, k2=k2) == pytest.approx(2 * math.degrees(t[np.argmax(rd)]), abs=0.01)
    base = dict(width=10, height=10, k1=k1, k2=k2, p1=0.0, p2=0.0, gamma1=5.0, gamma2=5.0, u0=4.5, v0=4.5)
    with pytest.raises(CameraError, match="not invertible"):
        Mei(**base, xi=xi, fov_deg=2 * math.degrees(t[np.argmax(rd)]) + 1)


# -- double sphere ----------------------------------------------------------------------


def ds_paper_project(P, fx, fy, cx, cy, xi, alpha):
    """Usenko et al. 2018, eqs. 40-45."""
    x, y, z = P[:, 0], P[:, 1], P[:, 2]
    d1 = np.sqrt(x * x + y * y + z * z)
    d2 = np.sqrt(x * x + y * y + (xi * d1 + z) ** 2)
    den = alpha * d2 + (1 - alpha) * (xi * d1 + z)
    w1 = alpha / (1 - alpha) if alpha <= 0.5 else (1 - alpha) / alpha
    w2 = (w1 + xi) / np.sqrt(2 * w1 * xi + xi * xi + 1)
    return np.stack([fx * x / den + cx, fy * y / den + cy], axis=1), z > -w2 * d1


def ds_paper_unproject(u, fx, fy, cx, cy, xi, alpha):
    """Usenko et al. 2018, eqs. 46-51."""
    mx, my = (u[:, 0] - cx) / fx, (u[:, 1] - cy) / fy
    r2 = mx * mx + my * my
    mz = (1 - alpha * alpha * r2) / (alpha * np.sqrt(1 - (2 * alpha - 1) * r2) + 1 - alpha)
    s = (mz * xi + np.sqrt(mz * mz + (1 - xi * xi) * r2)) / (mz * mz + r2)
    P = s[:, None] * np.stack([mx, my, mz], axis=1) - np.array([0, 0, xi])
    return P / np.linalg.norm(P, axis=1, keepdims=True)


@pytest.mark.parametrize("rel", DS_JSON)
def test_double_sphere_file(shared_dir, rel):
    path = shared_dir / rel
    cam = load_camera(path)
    raw = json.loads(path.read_text())
    assert isinstance(cam, DoubleSphere) and cam.to_dict() == raw
    p = {k: raw[k] for k in ("fx", "fy", "cx", "cy", "xi", "alpha")}
    rays = sphere_rays(5000, seed=13) * 4.0
    ref, dom = ds_paper_project(rays, **p)
    px, ok = cam.project(rays)
    assert (ok <= dom).all() and ok.sum() > 1000
    np.testing.assert_allclose(px[ok], ref[ok], atol=1e-8)
    grid = cam.pixel_grid()[::97, ::97].reshape(-1, 2)
    r, ok = cam.unproject(grid)
    np.testing.assert_allclose(r[ok], ds_paper_unproject(grid[ok], **p), atol=1e-12)
    # nearest image border ~1920 px from the centre sees ~92-93 degrees off axis
    border = np.array([[-0.5, cam.cy], [cam.width - 0.5, cam.cy], [cam.cx, -0.5], [cam.cx, cam.height - 0.5]])
    r, ok = cam.unproject(border)
    assert ok.all()
    assert 91.5 < np.degrees(np.arccos(r[:, 2])).min() < 93.5


def test_double_sphere_limits():
    for xi, alpha in [(-0.2, 0.6), (0.3, 0.4), (0.0, 0.5)]:
        w1 = alpha / (1 - alpha) if alpha <= 0.5 else (1 - alpha) / alpha
        w2 = (w1 + xi) / math.sqrt(2 * w1 * xi + xi * xi + 1)
        assert fov_limit_deg("double_sphere", xi=xi, alpha=alpha) == pytest.approx(2 * math.degrees(math.acos(-w2)))
    with pytest.raises(CameraError, match="fov_deg"):
        DoubleSphere(width=10, height=10, fx=3.0, fy=3.0, cx=4.5, cy=4.5, xi=-0.2, alpha=0.6, fov_deg=245.0)


# -- OCamCalib ----------------------------------------------------------------------


def ocam_cam2world(m, o):
    """OCamCalib ocam_functions.cpp cam2world, literally: m = (row, col), returns its 3D point."""
    invdet = 1 / (o["c"] - o["d"] * o["e"])
    xp = invdet * ((m[0] - o["xc"]) - o["d"] * (m[1] - o["yc"]))
    yp = invdet * (-o["e"] * (m[0] - o["xc"]) + o["c"] * (m[1] - o["yc"]))
    r = math.sqrt(xp * xp + yp * yp)
    zp, r_i = o["pol"][0], 1.0
    for i in range(1, len(o["pol"])):
        r_i *= r
        zp += r_i * o["pol"][i]
    invnorm = 1 / math.sqrt(xp * xp + yp * yp + zp * zp)
    return invnorm * xp, invnorm * yp, invnorm * zp


def ocam_world2cam(M, o):
    """OCamCalib ocam_functions.cpp world2cam, literally: returns (row, col)."""
    norm = math.sqrt(M[0] * M[0] + M[1] * M[1])
    if norm == 0:
        return o["xc"], o["yc"]
    theta = math.atan(M[2] / norm)
    rho, t_i = o["invpol"][0], 1.0
    for i in range(1, len(o["invpol"])):
        t_i *= theta
        rho += t_i * o["invpol"][i]
    x, y = M[0] / norm * rho, M[1] / norm * rho
    return x * o["c"] + y * o["d"] + o["xc"], x * o["e"] + y + o["yc"]


def read_ocam_reference(path):
    """The five standard sections, read by position as OCamCalib's get_ocam_model does."""
    lines = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    pol = [float(v) for v in lines[0].split()[1:]]
    invpol = [float(v) for v in lines[1].split()[1:]]
    xc, yc = map(float, lines[2].split())
    c, d, e = map(float, lines[3].split())
    height, width = map(int, lines[4].split())
    return dict(pol=pol, invpol=invpol, xc=xc, yc=yc, c=c, d=d, e=e, width=width, height=height)


def test_ocam_file_against_ocamcalib(shared_dir):
    path = shared_dir / OCAM_TXT
    cam = read_ocam_calib(path)
    o = read_ocam_reference(path)
    assert (cam.width, cam.height) == (o["width"], o["height"]) == (1300, 1080)
    assert (cam.xc, cam.yc, list(cam.pol), list(cam.invpol)) == (o["xc"], o["yc"], o["pol"], o["invpol"])
    assert load_camera(path) == cam
    rng = np.random.default_rng(17)
    rc = np.stack([rng.uniform(0, 1079, 300), rng.uniform(0, 1299, 300)], axis=1)  # (row, col)
    rays, ok = cam.unproject(rc[:, ::-1])
    assert ok.all()
    for (row, col), ray in zip(rc, rays):
        Xo = ocam_cam2world((row, col), o)
        # OCamCalib frame (x along rows, y along columns, z away from the scene) -> ours
        np.testing.assert_allclose(ray, [Xo[1], Xo[0], -Xo[2]], atol=1e-12)
    dirs = sphere_rays(2000, seed=19)
    px, ok = cam.project(dirs)
    assert ok.sum() > 300
    for p, ray in zip(px[ok], dirs[ok]):
        row, col = ocam_world2cam((ray[1], ray[0], -ray[2]), o)
        np.testing.assert_allclose(p, [col, row], atol=1e-9)
    # the axis ray meets the centre (row xc, column yc)
    np.testing.assert_allclose(cam.project([0, 0, 1.0])[0], [o["yc"], o["xc"]], atol=1e-12)
    assert cam.max_fov_deg() > 2 * 117  # the mirror ring reaches 117 degrees at 600 px


OCAM_STANDARD = """#polynomial coefficients for the DIRECT mapping function (ocam_model.ss in MATLAB). These are used by cam2world

4 -1.000000e+02 0.000000e+00 2.000000e-03 1.000000e-06

#polynomial coefficients for the inverse mapping function (ocam_model.invpol in MATLAB). These are used by world2cam

{invpol}

#center: "row" and "column", starting from 0 (C convention)

{xc} {yc}

#affine parameters "c", "d", "e"

1.0 0.0 0.0
{size}"""  # noqa: E501  the OCamCalib calib_results.txt header, verbatim


def _ocam_text(size=True, invpol=None, xc=60.0, yc=80.0):
    if invpol is None:
        # fit an inverse polynomial the way OCamCalib's findinvpoly does (theta -> rho)
        rho = np.linspace(0, 200, 400)
        z = -100 + 2e-3 * rho**2 + 1e-6 * rho**3
        th = np.arctan(z[1:] / rho[1:])
        coef = np.polynomial.polynomial.polyfit(th, rho[1:], 10)
        invpol = f"{len(coef)} " + " ".join(f"{c:.12e}" for c in coef)
    sz = '\n#image size: "height" and "width"\n\n120 160\n' if size else ""
    return OCAM_STANDARD.format(invpol=invpol, xc=xc, yc=yc, size=sz)


def test_ocam_reader_variants(tmp_path):
    p = tmp_path / "calib_results.txt"
    p.write_text(_ocam_text(size=True))
    cam = load_camera(p)
    assert (cam.width, cam.height, cam.xc, cam.yc) == (160, 120, 60.0, 80.0)
    rays = sphere_rays(3000, seed=23)
    px, ok = cam.project(rays)
    assert ok.sum() > 100 and angle_deg(cam.unproject(px[ok])[0], rays[ok]).max() < 0.05
    p.write_text(_ocam_text(size=False))
    with pytest.raises(CameraError, match="pass width and height"):
        read_ocam_calib(p)
    assert read_ocam_calib(p, width=160, height=120) == cam
    assert load_camera(p, width=160, height=120) == cam
    p.write_text(_ocam_text(size=True))
    with pytest.raises(CameraError, match="160x120"):
        read_ocam_calib(p, width=200, height=100)


@pytest.mark.parametrize(
    "text, match",
    [
        (_ocam_text(invpol="5 1 2 3"), "length"),
        (_ocam_text(invpol="3 1 two 3"), "non-number"),
        (_ocam_text().replace("#center", "#centre"), "center"),
        ("12 13 14\n" + _ocam_text(), "not a camera file"),
        (_ocam_text(invpol="2 1.0 0.0"), "invpol does not invert pol"),
    ],
)
def test_ocam_malformed(tmp_path, text, match):
    p = tmp_path / "calib_results.txt"
    p.write_text(text)
    with pytest.raises(CameraError, match=match) as e:
        load_camera(p)
    assert str(p) in str(e.value)


# -- fisheye_like and limits ------------------------------------------------------------


@pytest.mark.parametrize(
    "model, fov",
    [
        ("pinhole", 120.0),
        ("equidistant", 185.0),
        ("equisolid", 230.0),
        ("stereographic", 200.0),
        ("orthographic", 180.0),
        ("kannala_brandt", 220.0),
        ("mei", 210.0),
        ("double_sphere", 200.0),
    ],
)
def test_fisheye_like(model, fov):
    S = 41
    cam = fisheye_like(model, S, fov)
    assert type(cam).model == model and (cam.width, cam.height) == (S, S)
    t = math.radians(fov) / 2
    px, ok = cam.project(np.array([[math.sin(t), 0, math.cos(t)], [0, -math.sin(t), math.cos(t)]]))
    np.testing.assert_allclose(px, [[S - 0.5, (S - 1) / 2], [(S - 1) / 2, -0.5]], atol=1e-9)
    if model != "pinhole":
        yy, xx = np.mgrid[:S, :S]
        d = np.hypot(xx - (S - 1) / 2, yy - (S - 1) / 2)
        m = cam.valid_mask()
        assert m[d < S / 2 - 1e-6].all() and not m[d > S / 2 + 1e-6].any()
    rect = fisheye_like(model, (60, 40), fov)
    assert rect.project([math.sin(t), 0, math.cos(t)])[0][0] == pytest.approx(29.5 + 20, abs=1e-9)


def test_fisheye_like_defaults_and_errors():
    assert fisheye_like("double_sphere", 20, 200.0).alpha == FISHEYE_DEFAULTS["double_sphere"]["alpha"]
    assert fisheye_like("double_sphere", 20, 200.0, xi=0.1, alpha=0.5).xi == 0.1
    assert fisheye_like("mei", 20, 200.0).xi == 1.0
    for model, fov in [
        ("orthographic", 181.0),
        ("stereographic", 360.0),
        ("pinhole", 180.0),
        ("double_sphere", 250.0),
        ("mei", 360.0),
    ]:
        with pytest.raises(CameraError, match="fov_deg"):
            fisheye_like(model, 20, fov)
    with pytest.raises(CameraError, match="unsupported model"):
        fisheye_like("ocam", 20, 180.0)
    with pytest.raises(CameraError, match="unknown camera model"):
        fov_limit_deg("fisheye")


# -- bad parameters -------------------------------------------------------------------


@pytest.mark.parametrize(
    "d, match",
    [
        (
            {"model": "pinhole", "width": 10, "height": 10, "fx": -1, "fy": 1, "cx": 5, "cy": 5},
            "focal lengths must be positive",
        ),
        (
            {"model": "equidistant", "width": 10, "height": 10, "fx": 1, "fy": 0, "cx": 5, "cy": 5, "fov_deg": 180},
            "focal lengths must be positive",
        ),
        (
            {"model": "equidistant", "width": 10, "height": 10, "fx": 1, "fy": 1, "cx": 5, "cy": 5, "fov_deg": 361},
            "fov_deg",
        ),
        (
            {"model": "orthographic", "width": 10, "height": 10, "fx": 1, "fy": 1, "cx": 5, "cy": 5, "fov_deg": 190},
            "fov_deg",
        ),
        (
            {"model": "equidistant", "width": 10, "height": 10, "fx": 1, "fy": 1, "cx": 5, "cy": 5},
            "missing keys \\['fov_deg'\\]",
        ),
        (
            {"model": "pinhole", "width": 10, "height": 10, "fx": 1, "fy": 1, "cx": 5, "cy": 5, "k1": 0},
            "unknown keys \\['k1'\\]",
        ),
        (
            {"model": "pinhole", "width": 10.5, "height": 10, "fx": 1, "fy": 1, "cx": 5, "cy": 5},
            "width must be an integer",
        ),
        ({"model": "pinhole", "width": 10, "height": 10, "fx": "1", "fy": 1, "cx": 5, "cy": 5}, "fx must be a number"),
        ({"model": "pinhole", "width": 10, "height": 10, "fx": float("nan"), "fy": 1, "cx": 5, "cy": 5}, "finite"),
        (
            {
                "model": "mei",
                "width": 10,
                "height": 10,
                "xi": -0.1,
                "k1": 0,
                "k2": 0,
                "p1": 0,
                "p2": 0,
                "gamma1": 5,
                "gamma2": 5,
                "u0": 5,
                "v0": 5,
            },
            "xi must be >= 0",
        ),
        (
            {
                "model": "mei",
                "width": 10,
                "height": 10,
                "xi": 2.0,
                "k1": 0,
                "k2": 0,
                "p1": 0,
                "p2": 0,
                "gamma1": -5,
                "gamma2": 5,
                "u0": 5,
                "v0": 5,
            },
            "positive",
        ),
        (
            {
                "model": "mei",
                "width": 10,
                "height": 10,
                "xi": 2.0,
                "k1": 0,
                "k2": 0,
                "p1": 0,
                "p2": 0,
                "gamma1": 5,
                "gamma2": 5,
                "u0": 5,
                "v0": 5,
                "fov_deg": 250,
            },
            "fov_deg",
        ),
        (
            {
                "model": "double_sphere",
                "width": 10,
                "height": 10,
                "fx": 1,
                "fy": 1,
                "cx": 5,
                "cy": 5,
                "xi": 1.5,
                "alpha": 0.5,
            },
            "xi must be in \\[-1, 1\\]",
        ),
        (
            {
                "model": "double_sphere",
                "width": 10,
                "height": 10,
                "fx": 1,
                "fy": 1,
                "cx": 5,
                "cy": 5,
                "xi": 0.0,
                "alpha": 1.2,
            },
            "alpha must be in",
        ),
        (
            {
                "model": "ocam",
                "width": 10,
                "height": 10,
                "pol": [100.0],
                "invpol": [1.0],
                "xc": 5,
                "yc": 5,
                "c": 1,
                "d": 0,
                "e": 0,
            },
            "pol\\[0\\] must be negative",
        ),
        (
            {
                "model": "ocam",
                "width": 10,
                "height": 10,
                "pol": [-100.0],
                "invpol": [1.0],
                "xc": 5,
                "yc": 5,
                "c": 0,
                "d": 1,
                "e": 0,
            },
            "singular",
        ),
        (
            {
                "model": "ocam",
                "width": 10,
                "height": 10,
                "pol": -100.0,
                "invpol": [1.0],
                "xc": 5,
                "yc": 5,
                "c": 1,
                "d": 0,
                "e": 0,
            },
            "list of numbers",
        ),
        ({"model": "fisheye", "width": 10, "height": 10}, "unknown model 'fisheye'"),
    ],
)
def test_bad_parameters(d, match):
    with pytest.raises(CameraError, match=match):
        camera_from_dict(d)


def test_bad_files(tmp_path, shared_dir):
    assert issubclass(CameraError, InputError)
    bad_json = tmp_path / "cam.json"
    bad_json.write_text('{"model": "pinhole", "width": 10,')
    with pytest.raises(InputError, match="not valid JSON"):
        load_camera(bad_json)
    bad_json.write_text(
        '{"model": "pinhole", "width": 10, "height": 10, "fx": 1, "fy": 1, "cx": 5, "cy": 5, "skew": 0}'
    )
    with pytest.raises(CameraError, match=f"{bad_json}.*unknown keys"):
        load_camera(bad_json)
    with pytest.raises(CameraError, match="cannot read"):
        load_camera(tmp_path / "missing.yaml")
    text = (shared_dir / KITTI[0]).read_text()
    y = tmp_path / "image_02.yaml"
    y.write_text(text.replace("%YAML:1.0\n", "%YAML:1.0\n---\n"))
    assert read_kitti360_yaml(y) == read_kitti360_yaml(shared_dir / KITTI[0])
    y.write_text(text.replace("   k2: ", "   k3: "))
    with pytest.raises(CameraError, match="distortion_parameters.k2"):
        load_camera(y)
    y.write_text(text.replace("MEI", "KANNALA_BRANDT"))
    with pytest.raises(CameraError, match="only MEI"):
        load_camera(y)
    y.write_text(text.replace("mirror_parameters:", "mirror_parameters"))
    with pytest.raises(CameraError, match="line 6"):
        load_camera(y)
    y.write_text(text.replace("xi: 2.21", "xi: -2.21"))
    with pytest.raises(CameraError, match=f"{y}.*xi must be >= 0"):
        load_camera(y)
    y.write_text(text[len("%YAML:1.0\n") :])
    with pytest.raises(CameraError, match="not a camera file"):
        load_camera(y)
