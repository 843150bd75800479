"""The fast paths of cubemap2fisheye change no value: the remap tables equal the plain
per-pixel formula bit for bit, and the PNG encoder changes bytes, never pixels.

Output bytes: since issue 13 cubemap2fisheye writes its PNGs with ``png_mode = "fast"``
(zlib's run-length strategy, PNG's fast filters) instead of zlib level 3 with libpng's
adaptive filters: the fisheye PNGs of an existing set are not byte-identical to a rerun's
(``png_mode = "level"`` gives the old bytes back), their pixels are; the settings file
records the mode, so a folder is never resumed with the other encoder.

cv2.remap rounds map coordinates to 1/32 texel, so a one-ulp difference in a float32 map
can change a pixel: "close" is not enough, the maps must be identical. The reference
below is the formula as it was written before the tables were made fast (commit
3cc9d81: ``_rotate``, ``faces._components_face_coords``, the per-face constants and
``_finish``), copied here so that it stays fixed whatever the module does.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from datagen import cubemap as cm
from datagen import remap
from datagen.atlas import atlas_origin
from hybridpoint.geometry import cameras
from hybridpoint.io import PNG_MODES, encode_png, png_params, write_png_atomic

# -- the plain formula (reference) -----------------------------------------------------


def ref_rotate(rays, R):
    R = np.asarray(R, dtype=np.float64)
    x, y, z = rays
    return tuple(np.float32(R[i, 0]) * x + np.float32(R[i, 1]) * y + np.float32(R[i, 2]) * z for i in range(3))


def ref_face_coords(x, y, z):
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    zmaj = (az >= ax) & (az >= ay)
    xmaj = ~zmaj & (ax >= ay)
    ymaj = ~(zmaj | xmaj)
    i8 = np.int8
    face = np.where(
        zmaj,
        np.where(z > 0, i8(0), i8(2)),
        np.where(xmaj, np.where(x > 0, i8(1), i8(3)), np.where(y < 0, i8(4), i8(5))),
    )
    m = np.where(zmaj, z, np.where(xmaj, x, y))
    s = np.abs(m)
    m = np.where(s > 0, m, 1)
    s = np.where(s > 0, s, 1)
    u = np.where(xmaj, -z, x) / np.where(ymaj, s, m)
    v = np.where(ymaj, -z, y) / np.where(ymaj, m, s)
    return face, np.clip(u, -1, 1, out=u), np.clip(v, -1, 1, out=v)


def ref_finish(mx, my, valid, shape):
    mx = np.where(valid, mx, -4.0).astype(np.float32).reshape(shape)
    my = np.where(valid, my, -4.0).astype(np.float32).reshape(shape)
    return mx, my


def ref_cube_maps(rays, valid, R, face_size, shape):
    face, u, v = ref_face_coords(*ref_rotate(rays, R))
    ox, oy = atlas_origin(np.arange(6), face_size)
    half = face_size / 2
    mx = u * np.float32(half) + (ox + half - 0.5).astype(np.float32)[face]
    my = v * np.float32(half) + (oy + half - 0.5).astype(np.float32)[face]
    return ref_finish(mx, my, valid, shape)


def ref_equirect_maps(rays, valid, R, width, height, shape):
    x, y, z = ref_rotate(rays, R)
    lon = np.arctan2(x, z)
    lat_down = np.arcsin(np.clip(y, -1.0, 1.0))
    mx = (lon / np.float32(2 * math.pi) + 0.5) * width - 0.5 + 1
    my = (lat_down / np.float32(math.pi) + 0.5) * height - 0.5 + 1
    return ref_finish(mx, my, valid, shape)


# -- rotations and cameras ---------------------------------------------------------------

rng = np.random.default_rng(13)
ROTATIONS = [
    np.eye(3),  # rays on the diagonals tie |x| = |y| = |z|: the ties must go the same way
    cm.rotation_from_ypr(45.0, 0.0, 0.0),  # exact ties between faces all along a seam
    cm.rotation_from_ypr(90.0, 90.0, 0.0),
    cm.rotation_from_ypr(-180.0, -35.26438968, 45.0),
    *(cm.rotation_from_ypr(*cm.random_orientation(rng, 90.0, 180.0)) for _ in range(6)),
]
CAMERAS = [
    cameras.fisheye_like("equidistant", 1024, 190.0),  # the benchmark's camera: 16 chunks
    cameras.fisheye_like("equisolid", (161, 97), 200.0),  # chunk boundaries inside rows
    cameras.fisheye_like("stereographic", (300, 257), 120.0),
    cameras.fisheye_like("equidistant", 7, 185.0),  # a few pixels: one short chunk
]


def _ids(items, name):
    return [f"{name}{i}" for i in range(len(items))]


@pytest.mark.parametrize("cam", CAMERAS, ids=_ids(CAMERAS, "cam"))
@pytest.mark.parametrize("face_size", [512, 37])
def test_cube_table_equals_plain_formula_bit_for_bit(cam, face_size):
    rays, valid = remap.camera_rays(cam)
    shape = (cam.height, cam.width)
    assert not remap._table_rays(cam).plain  # the fast path is the one under test
    for R in ROTATIONS if cam.width * cam.height < 10**6 else ROTATIONS[:5]:
        want_x, want_y = ref_cube_maps(rays, valid, R, face_size, shape)
        got = cm.cube_table(cam, R, face_size)
        assert got.map1.dtype == got.map2.dtype == np.float32 and got.map1.shape == shape
        np.testing.assert_array_equal(got.map1.view(np.uint32), want_x.view(np.uint32))
        np.testing.assert_array_equal(got.map2.view(np.uint32), want_y.view(np.uint32))
        np.testing.assert_array_equal(got.valid, valid.reshape(shape))
        fixed = cm.cube_table(cam, R, face_size, fixed_point=True)
        m1, m2 = cv2.convertMaps(want_x, want_y, cv2.CV_16SC2)
        np.testing.assert_array_equal(fixed.map1, m1)
        np.testing.assert_array_equal(fixed.map2, m2)


@pytest.mark.parametrize("cam", CAMERAS[1:], ids=_ids(CAMERAS[1:], "cam"))
def test_equirect_table_equals_plain_formula_bit_for_bit(cam):
    rays, valid = remap.camera_rays(cam)
    shape = (cam.height, cam.width)
    for R in ROTATIONS:
        want_x, want_y = ref_equirect_maps(rays, valid, R, 400, 200, shape)
        got = cm.equirect_table(cam, R, 400, 200)
        np.testing.assert_array_equal(got.map1.view(np.uint32), want_x.view(np.uint32))
        np.testing.assert_array_equal(got.map2.view(np.uint32), want_y.view(np.uint32))


def test_cube_chunks_equal_plain_formula_on_arbitrary_directions():
    """Directions the cameras do not reach evenly: every face, signed zeros, exact ties
    between two and three axes, rays of any length (the fast path's only premise is a
    dominant |component| >= 0.5, which a unit ray's always is: >= 1/sqrt(3))."""
    n = 3 * remap._CHUNK + 123
    g = np.random.default_rng(5)
    d = g.normal(size=(3, n))
    d[:, : n // 4] = np.round(d[:, : n // 4] * 2) / 2  # many exact ties and zeros
    d[0, 10:20], d[2, 10:20] = -0.0, 0.0
    d[:, ~np.any(d, axis=0)] = 1.0
    d = (d / np.linalg.norm(d, axis=0) * g.uniform(0.9, 3.0, n)).astype(np.float32)
    valid = g.random(n) > 0.1
    tr = remap._table_rays_of(d, valid)
    assert not tr.plain
    for R in ROTATIONS[:4]:
        want_x, want_y = ref_cube_maps(d, valid, R, 64, (n,))
        mx, my = remap._cube_maps(tr, R, 64)
        np.testing.assert_array_equal(mx.view(np.uint32), want_x.view(np.uint32))
        np.testing.assert_array_equal(my.view(np.uint32), want_y.view(np.uint32))


def test_camera_with_a_degenerate_valid_ray_uses_the_plain_formula(monkeypatch):
    cam = CAMERAS[3]
    rays, valid = remap.camera_rays(cam)
    rays = rays.copy()
    k = int(np.flatnonzero(valid)[0])
    rays[:, k] = 0.0  # no camera model makes one; the plain formula's guards define it
    monkeypatch.setattr(remap, "camera_rays", lambda camera: (rays, valid))
    remap._table_rays.cache_clear()
    try:
        assert remap._table_rays(cam).plain
        for R in ROTATIONS[:3]:
            want_x, want_y = ref_cube_maps(rays, valid, R, 16, (cam.height, cam.width))
            got = cm.cube_table(cam, R, 16)
            np.testing.assert_array_equal(got.map1, want_x)
            np.testing.assert_array_equal(got.map2, want_y)
    finally:
        remap._table_rays.cache_clear()


# -- PNG: the encoder changes bytes, never pixels ------------------------------------------


def _photo_like(h=96, w=128):
    g = np.random.default_rng(2)
    y, x = np.mgrid[0:h, 0:w] / 16.0
    base = 120 + 60 * np.sin(x)[..., None] * np.cos(y[..., None] + np.arange(3))
    return np.clip(base + g.normal(0, 4, (h, w, 3)), 0, 255).astype(np.uint8)


def test_png_default_is_the_fast_encoder_and_level_mode_keeps_the_old_bytes():
    cfg = cm.CubemapConfig()
    assert (cfg.png_mode, cfg.png_compression) == ("fast", 3)  # the default since issue 13
    assert PNG_MODES == ("level", "fast")
    img = _photo_like()
    old = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 3])[1].tobytes()
    assert encode_png(img, 3, "level") == old  # the encoder before issue 13, byte for byte
    fast = encode_png(img, 3, "fast")
    assert fast != old and encode_png(img, 3, "fast") == fast  # other bytes, deterministic
    for data in (fast, old, encode_png(img[..., 0], 3, "fast"), encode_png(img, 0, "fast")):
        dec = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        want = img[..., 0] if dec.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        np.testing.assert_array_equal(dec, want)
    # under zlib's run-length strategy the level only chooses stored (0) or compressed
    assert encode_png(img, 1, "fast") == encode_png(img, 9, "fast") != encode_png(img, 0, "fast")
    assert png_params(3, "level") == [cv2.IMWRITE_PNG_COMPRESSION, 3]
    with pytest.raises(ValueError, match="PNG mode"):
        png_params(3, "best")


def test_png_mode_is_validated_and_recorded():
    with pytest.raises(cm.InputError, match="png_mode"):
        cm.CubemapConfig(png_mode="zopfli").validate()
    assert cm.CubemapConfig(png_mode="level").validate().png_mode == "level"


def _cubes(root, n=24):
    faces = {f: np.full((n, n, 3), 40 * i + 20, np.uint8) for i, f in enumerate("FRBLUD")}
    for name in ("a", "b"):
        (root / name).mkdir(parents=True)
        for f, img in faces.items():
            noisy = np.clip(img.astype(int) + np.random.default_rng(ord(f)).integers(-9, 9, img.shape), 0, 255)
            cv2.imwrite(str(root / name / f"{f}.png"), noisy.astype(np.uint8))
    return root


def test_fisheye_pixels_do_not_depend_on_the_png_mode(tmp_path):
    root = _cubes(tmp_path / "cubes")
    cam = cameras.fisheye_like("equidistant", 48, 190.0)
    images = {}
    for mode in PNG_MODES:
        out = cm.cubemap2fisheye(root, tmp_path / mode, cam, cm.CubemapConfig(rotations=3, png_mode=mode))
        images[mode] = {p.name: p.read_bytes() for p in sorted((out / "images").glob("*.png"))}
    assert list(images["fast"]) == list(images["level"]) and len(images["fast"]) == 6
    for name, data in images["fast"].items():
        assert data != images["level"][name]
        np.testing.assert_array_equal(
            cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED),
            cv2.imdecode(np.frombuffer(images["level"][name], np.uint8), cv2.IMREAD_UNCHANGED),
        )


def test_background_write_errors_reach_the_caller(tmp_path, monkeypatch):
    root = _cubes(tmp_path / "cubes")
    cam = cameras.fisheye_like("equidistant", 32, 190.0)
    calls = []

    def failing(path, image, compression, mode):
        calls.append(path.name)
        if len(calls) == 2:
            raise OSError(f"{path}: disk full")
        write_png_atomic(path, image, compression, mode)

    monkeypatch.setattr(cm, "write_png_atomic", failing)
    loc = cm.discover_locations(root, "faces", (), cm.CubemapConfig().g2d())[0]
    (tmp_path / "out" / "images").mkdir(parents=True)
    with pytest.raises(OSError, match="disk full"):
        cm.render_location(loc, cam, cm.CubemapConfig(rotations=3), root, tmp_path / "out")
    assert calls == ["a_000.png", "a_001.png"]  # the error stops the location at the next image
    assert [p.name for p in (tmp_path / "out" / "images").iterdir()] == ["a_000.png"]
