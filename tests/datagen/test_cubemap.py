"""cubemap2fisheye: geometry against analytic rays, layouts against each other and against
py360convert's panorama, the output folder (valid, resumable, same bytes), bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from datagen import cubemap as cm
from hybridpoint.geometry import cameras

N = 48  # face size of the synthetic cube maps


# -- independent references ----------------------------------------------------------


def face_dirs(face: str, u, v):
    """Canonical face geometry written out per face (tools/cubegeom.py's table), not FACE_AXES."""
    o = np.ones_like(u)
    return {"F": (u, v, o), "R": (o, v, -u), "B": (-u, v, -o), "L": (-o, v, u), "U": (u, -o, v), "D": (u, o, -v)}[face]


def direction_faces(n: int) -> np.ndarray:
    """(6, n, n, 3) float32: every texel stores the unit ray through its centre."""
    j, i = np.meshgrid(np.arange(n), np.arange(n))
    u, v = (2 * j + 1) / n - 1, (2 * i + 1) / n - 1
    out = []
    for f in "FRBLUD":
        d = np.stack(face_dirs(f, u, v), -1)
        out.append(d / np.linalg.norm(d, axis=-1, keepdims=True))
    return np.stack(out).astype(np.float32)


def reference_c2e(faces: dict, h: int, w: int) -> np.ndarray:
    """Independent cube -> equirect (pixel centres, lon = atan2(x, z), lat up): per pixel
    ray, dominant axis by explicit comparisons, per-face bilinear with edge clamping."""
    col, row = np.meshgrid(np.arange(w), np.arange(h))
    lon = ((col + 0.5) / w - 0.5) * 2 * np.pi
    lat = (0.5 - (row + 0.5) / h) * np.pi
    x, y, z = np.cos(lat) * np.sin(lon), -np.sin(lat), np.cos(lat) * np.cos(lon)
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    out = np.zeros((h, w, 3), np.float32)
    sel = {
        "F": (az >= ax) & (az >= ay) & (z > 0),
        "B": (az >= ax) & (az >= ay) & (z <= 0),
        "R": (ax > az) & (ax >= ay) & (x > 0),
        "L": (ax > az) & (ax >= ay) & (x <= 0),
    }
    sel["U"] = ~(sel["F"] | sel["B"] | sel["R"] | sel["L"]) & (y < 0)
    sel["D"] = ~(sel["F"] | sel["B"] | sel["R"] | sel["L"]) & (y >= 0)
    uv = {
        "F": (x / az, y / az),
        "B": (-x / az, y / az),
        "R": (-z / ax, y / ax),
        "L": (z / ax, y / ax),
        "U": (x / ay, z / ay),
        "D": (x / ay, -z / ay),
    }
    for f, m in sel.items():
        u, v = uv[f]
        n = faces[f].shape[0]
        mx = ((u + 1) * n / 2 - 0.5).astype(np.float32)
        my = ((v + 1) * n / 2 - 0.5).astype(np.float32)
        s = cv2.remap(faces[f].astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        out[m] = s[m]
    return out


def angular_error(img: np.ndarray, camera, R) -> tuple[np.ndarray, np.ndarray]:
    rays, valid = camera.unproject(camera.pixel_grid())
    expected = rays @ np.asarray(R).T
    got = img.astype(np.float64)
    got = got / np.maximum(np.linalg.norm(got, axis=-1, keepdims=True), 1e-12)
    err = np.arccos(np.clip((got * expected).sum(-1), -1, 1))
    return err, valid


def all_cameras(size: int, shared: Path | None):
    cams = {
        "pinhole": cameras.fisheye_like("pinhole", size, 120.0),
        "equidistant": cameras.fisheye_like("equidistant", size, 200.0),
        "equisolid": cameras.fisheye_like("equisolid", size, 190.0),
        "stereographic": cameras.fisheye_like("stereographic", size, 200.0),
        "orthographic": cameras.fisheye_like("orthographic", size, 170.0),
        "kannala_brandt": cameras.fisheye_like("kannala_brandt", size, 195.0, k1=0.05, k2=-0.01),
        "mei": cameras.fisheye_like("mei", size, 190.0, xi=2.2, k1=0.02, k2=1.6),
        "double_sphere": cameras.fisheye_like("double_sphere", size, 200.0),
    }
    if shared is not None:
        ocam = cameras.load_camera(shared / "data/calib/ocamcalib/calib_results.txt")
        cams["ocam"] = ocam.resized(ocam.width * size // ocam.height, size)
    return cams


# -- geometry -------------------------------------------------------------------------


def test_face_axes_match_design_convention():
    # design.md: F looks along +z, R along +x, U along -y; faces upright and not mirrored
    # (each face is a right-handed camera: right = down x forward)
    j, i = np.meshgrid(np.arange(4), np.arange(4))
    u, v = (2 * j + 1) / 4 - 1, (2 * i + 1) / 4 - 1
    for k, f in enumerate("FRBLUD"):
        fwd, right, down = cm.FACE_AXES[k]
        np.testing.assert_allclose(np.cross(down, fwd), right)
        ours = fwd + u[..., None] * right + v[..., None] * down
        np.testing.assert_allclose(ours, np.stack(face_dirs(f, u, v), -1))
    assert list(cm.FACE_AXES[[0, 1, 4], 0].tolist()) == [[0, 0, 1], [1, 0, 0], [0, -1, 0]]
    # the fast per-axis formulas of cube_face_coords agree with FACE_AXES
    rays = np.random.default_rng(0).normal(size=(5000, 3))
    face, u, v = cm.cube_face_coords(rays)
    assert np.array_equal(face, np.argmax(rays @ cm.FACE_AXES[:, 0].T, axis=1))
    ax = cm.FACE_AXES[face]
    back = ax[:, 0] + u[:, None] * ax[:, 1] + v[:, None] * ax[:, 2]
    np.testing.assert_allclose(np.cross(back, rays), 0, atol=1e-9)
    assert np.all((back * rays).sum(-1) > 0)


def test_demo_data_is_complete(repo_dir):
    import hashlib

    root = repo_dir / "data" / "cubemaps"
    manifest = json.loads((root / "MANIFEST.json").read_text())
    assert (root / "LICENSE").is_file() and (repo_dir / "data_cards" / "sample-cubemaps.md").is_file()
    locs = cm.discover_locations(root, "faces")
    assert sorted(loc.name for loc in locs) == sorted(manifest["cubemaps"]) and len(locs) >= 4
    for loc in locs:
        for f, path in zip("FRBLUD", loc.files):
            assert (
                hashlib.sha256(Path(path).read_bytes()).hexdigest() == manifest["cubemaps"][loc.name]["png_sha256"][f]
            )


def test_rotation_convention():
    z, x = np.array([0, 0, 1.0]), np.array([1.0, 0, 0])
    np.testing.assert_allclose(cm.rotation_from_ypr(90, 0, 0) @ z, [1, 0, 0], atol=1e-12)  # yaw right
    np.testing.assert_allclose(cm.rotation_from_ypr(0, 90, 0) @ z, [0, -1, 0], atol=1e-12)  # pitch up
    np.testing.assert_allclose(cm.rotation_from_ypr(0, 0, 90) @ x, [0, 1, 0], atol=1e-12)  # roll clockwise
    R = cm.rotation_from_ypr(33, -20, 71)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    # yaw turns about the vertical after pitch: the axis' elevation is the pitch
    assert math.degrees(math.asin(-(R @ z)[1])) == pytest.approx(-20)


@pytest.mark.parametrize("fixed_point", [False, True])
def test_direction_cube_reproduces_rays_for_every_model(fixed_point, shared_dir):
    faces = direction_faces(N)
    env = cm.Environment("cube", faces)
    # the smallest angle one texel spans (at a face corner): a strict unit
    texel = 2 / N * math.sqrt(2) / 3
    for name, cam in all_cameras(128, shared_dir).items():
        for R in (np.eye(3), cm.rotation_from_ypr(37, -24, 15)):
            img = cm.convert(env, cam, R, fixed_point=fixed_point)
            err, valid = angular_error(img, cam, R)
            assert valid.sum() > 1000, name
            assert np.all(img[~valid] == 0), name
            e = err[valid] / texel
            assert np.median(e) < 0.1, (name, np.median(e))
            # seams: rays whose bilinear footprint reaches into the padding
            rays = cam.unproject(cam.pixel_grid())[0][valid] @ R.T
            _, u, v = cm.cube_face_coords(rays)
            seam = np.maximum(np.abs(u), np.abs(v)) > 1 - 1 / N
            assert seam.sum() > 20, name
            # no seam discontinuity: along edges and at cube corners as accurate as inside
            assert e[seam].max() < 0.1 and e[seam].max() <= 2 * e[~seam].max(), (name, e[seam].max(), e[~seam].max())


def test_equirect_direction_panorama_reproduces_rays():
    h, w = 96, 192
    col, row = np.meshgrid(np.arange(w), np.arange(h))
    lon, lat = ((col + 0.5) / w - 0.5) * 2 * np.pi, (0.5 - (row + 0.5) / h) * np.pi
    pano = np.stack([np.cos(lat) * np.sin(lon), -np.sin(lat), np.cos(lat) * np.cos(lon)], -1).astype(np.float32)
    cam = cameras.fisheye_like("equidistant", 128, 240.0)
    R = cm.rotation_from_ypr(170, 10, 0)  # looks across the wraparound column
    err, valid = angular_error(cm.convert(cm.Environment("equirect", pano), cam, R), cam, R)
    # one panorama texel spans 2 pi / w at the equator; the chord error of bilinear on the sphere is second order
    assert np.median(err[valid]) / (2 * np.pi / w) < 0.1


def _real_faces(shared: Path, name: str, n: int) -> dict:
    from hybridpoint.io import read_image

    return {
        f: cv2.resize(read_image(shared / f"data/cubemaps/{name}/{f}.png"), (n, n), interpolation=cv2.INTER_AREA)
        for f in "FRBLUD"
    }


def test_all_layouts_give_the_same_image(tmp_path, shared_dir):
    faces = _real_faces(shared_dir, "hall", 64)
    cam = cameras.fisheye_like("equidistant", 96, 200.0)
    R = cm.rotation_from_ypr(-60, 25, 5)
    ref = cm.convert(cm.cube_environment(faces), cam, R)

    def write(path, img):
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))

    # every cube layout written to disk and read back by discover_locations + load_environment
    dice = np.zeros((192, 256, 3), np.uint8)
    for f, (c, r) in {"F": (1, 1), "R": (2, 1), "B": (3, 1), "L": (0, 1), "U": (1, 0), "D": (1, 2)}.items():
        dice[r * 64 : (r + 1) * 64, c * 64 : (c + 1) * 64] = faces[f]
    write(tmp_path / "dice" / "hall.png", dice)
    write(tmp_path / "horizon" / "hall.png", np.concatenate([faces[f] for f in "FRBLUD"], 1))
    for f, gl in zip("RLUDFB", ("posx", "negx", "posy", "negy", "posz", "negz")):
        write(tmp_path / "opengl" / "hall" / f"{gl}.png", faces[f])
    for f, k in zip("FBLRUD", "123456"):
        write(tmp_path / "omniscv" / "hall" / f"{k}.jpg", faces[f])  # jpg: lossy, compared loosely
    for f in "FRBLUD":
        write(tmp_path / "faces" / "hall" / f"{f}.png", faces[f])
    for layout in ("faces", "dice", "horizon", "opengl"):
        (loc,) = cm.discover_locations(tmp_path / layout, layout)
        got = cm.convert(cm.load_environment(loc), cam, R)
        assert np.array_equal(got, ref), layout
    (loc,) = cm.discover_locations(tmp_path / "omniscv", "omniscv")
    assert np.abs(cm.convert(cm.load_environment(loc), cam, R).astype(int) - ref).mean() < 2.0

    # equirect made by an independent c2e: equal within interpolation error, and the
    # error is far below that of a mirrored panorama (which would be a convention bug)
    pano = np.clip(np.rint(reference_c2e(faces, 256, 512)), 0, 255).astype(np.uint8)
    write(tmp_path / "equirect" / "hall.png", pano)
    (loc,) = cm.discover_locations(tmp_path / "equirect", "equirect")
    env = cm.load_environment(loc)
    valid = cam.valid_mask()
    diff = np.abs(cm.convert(env, cam, R).astype(float) - ref)[valid].mean()
    mirrored = np.abs(cm.convert(cm.Environment("equirect", pano[:, ::-1].copy()), cam, R).astype(float) - ref)[
        valid
    ].mean()
    assert diff < 3.0 and diff < mirrored / 4, (diff, mirrored)


def test_py360convert_panorama_matches_cube_path(shared_dir):
    # nightlights_equirect.png was made by py360convert.c2e from the nightlights faces: an
    # independent check of every face's orientation and of the panorama convention.
    # Looking straight at each face, our equirect path agrees with our cube path within
    # interpolation error, and far better than with that face mirrored or turned.
    from hybridpoint.io import read_image

    faces = {f: read_image(shared_dir / f"data/cubemaps/nightlights/{f}.png") for f in "FRBLUD"}
    pano = read_image(shared_dir / "data/orientation/nightlights_equirect.png")
    cam = cameras.fisheye_like("pinhole", 96, 80.0)
    look = {"F": (0, 0, 0), "R": (90, 0, 0), "B": (180, 0, 0), "L": (-90, 0, 0), "U": (0, 90, 0), "D": (0, -90, 0)}
    wrong = {
        "fliplr": lambda a: a[:, ::-1],
        "rot90": lambda a: np.rot90(a, 1),
        "rot180": lambda a: np.rot90(a, 2),
        "rot270": lambda a: np.rot90(a, 3),
    }
    for f, ypr in look.items():
        R = cm.rotation_from_ypr(*ypr)
        eq = cm.convert(cm.Environment("equirect", pano), cam, R).astype(float)
        d = np.abs(cm.convert(cm.cube_environment(faces), cam, R) - eq).mean()
        assert d < 3.0, (f, d)
        for name, t in wrong.items():
            bad = dict(faces, **{f: np.ascontiguousarray(t(faces[f]))})
            assert d < np.abs(cm.convert(cm.cube_environment(bad), cam, R) - eq).mean() / 5, (f, name)
    # and a whole fisheye view across the panorama's wraparound column
    fe = cameras.fisheye_like("equidistant", 128, 200.0)
    R = cm.rotation_from_ypr(180, 30, 0)
    d = np.abs(
        cm.convert(cm.cube_environment(faces), fe, R).astype(float)
        - cm.convert(cm.Environment("equirect", pano), fe, R)
    )
    assert d[fe.valid_mask()].mean() < 3.0


def test_seam_continuity_on_real_cube(shared_dir):
    # a padded atlas makes bilinear sampling continuous across seams: along a line of rays
    # crossing the F/R seam the step between neighbours at the seam is like elsewhere
    faces = _real_faces(shared_dir, "park", 64)
    env = cm.cube_environment(faces)
    t = np.linspace(math.radians(35), math.radians(55), 400)
    at_seam = np.abs(t[1:] - math.radians(45)) < 0.01
    atlas = cm.cube_atlas(env.data)
    for height in (0.1, -0.5):
        rays = np.stack([np.sin(t), np.full_like(t, height), np.cos(t)], -1)
        face, u, v = cm.cube_face_coords(rays)
        assert set(face.tolist()) == {0, 1}  # F and R
        ox, oy = cm.atlas_origin(face, 64)
        mx = ((u + 1) * 32 - 0.5 + ox).astype(np.float32)[None]
        my = ((v + 1) * 32 - 0.5 + oy).astype(np.float32)[None]
        line = cv2.remap(atlas, mx, my, cv2.INTER_LINEAR).astype(float)[0]
        steps = np.abs(np.diff(line, axis=0)).sum(-1)
        assert steps[at_seam].max() <= 1.5 * np.percentile(steps[~at_seam], 99) + 1, height


def test_random_orientations_seeded_per_location_and_within_tilt():
    cfg = cm.CubemapConfig(rotations=400, max_tilt_deg=30.0, max_roll_deg=10.0, seed=5)
    a = cm.view_orientations(cm.Location("a", "faces", ()), cfg)
    assert a == cm.view_orientations(cm.Location("a", "faces", ()), cfg)
    b = cm.view_orientations(cm.Location("b", "faces", ()), cfg)
    assert a != b
    ypr = np.array(a + b)
    assert np.all(np.abs(ypr[:, 1]) <= 30 + 1e-9) and np.all(np.abs(ypr[:, 2]) <= 10)
    # uniform over directions in the band: sin(pitch) uniform on [-s, s] -> variance s^2 / 3
    s = math.sin(math.radians(30))
    sp = np.sin(np.radians(ypr[:, 1]))
    assert abs(sp.mean()) < 0.05 and sp.var() == pytest.approx(s * s / 3, rel=0.15)
    assert np.all(np.abs(ypr[:, 0]) <= 180) and ypr[:, 0].std() > 90


# -- the command ----------------------------------------------------------------------


def _cli(args, capsys):
    from datagen.cli import main

    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    return e.value.code, capsys.readouterr().err


@pytest.fixture()
def cube_dir(tmp_path, shared_dir):
    root = tmp_path / "cubes"
    for name in ("hall", "park"):
        for f, img in _real_faces(shared_dir, name, 48).items():
            (root / name).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / name / f"{f}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return root


def _folder_bytes(d: Path) -> dict:
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def test_cli_writes_valid_folder_and_resumes(cube_dir, tmp_path, capsys):
    out = tmp_path / "fe"
    args = [
        "cubemap2fisheye",
        cube_dir,
        out,
        "--layout",
        "faces",
        "--model",
        "equidistant",
        "--size",
        "64",
        "--fov",
        "190",
        "--rotations",
        "2",
        "--seed",
        "3",
    ]
    code, err = _cli(args, capsys)
    assert code == 0, err
    cam = cameras.load_camera(out / "camera.json")
    assert cam.to_dict() == cameras.fisheye_like("equidistant", 64, 190.0).to_dict()
    lines = [json.loads(s) for s in (out / "manifest.jsonl").read_text().splitlines()]
    assert [e["source"] for e in lines] == ["hall", "hall", "park", "park"]
    mask = cam.valid_mask()
    for e in lines:
        img = cv2.imread(str(out / e["image"]), cv2.IMREAD_UNCHANGED)
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8
        assert np.all(img[~mask] == 0) and img[mask].mean() > 10
        R = np.array(e["rotation"]["R_cube_from_cam"])
        np.testing.assert_allclose(
            R, cm.rotation_from_ypr(e["rotation"]["yaw_deg"], e["rotation"]["pitch_deg"], e["rotation"]["roll_deg"])
        )
        assert e["inputs"]["F"] == f"{e['source']}/F.png"
    first = _folder_bytes(out)

    # interrupted: one image lost, a temporary left behind, no manifest yet
    (out / lines[1]["image"]).unlink()
    (out / "manifest.jsonl").unlink()
    (out / "images" / ".park_000.abc123.tmp.png").write_bytes(b"partial")
    assert _cli(args, capsys)[0] == 0
    assert _folder_bytes(out) == first

    # same bytes with 2 worker processes
    out2 = tmp_path / "fe2"
    assert _cli(args[:2] + [out2] + args[3:] + ["--workers", "2"], capsys)[0] == 0
    assert _folder_bytes(out2) == {k: v for k, v in first.items() if k != "cubemap2fisheye.json"} | {
        "cubemap2fisheye.json": (out2 / "cubemap2fisheye.json").read_bytes()
    }

    # other options into the same folder: refused, nothing changed
    code, err = _cli(args[:-1] + ["4"], capsys)
    assert code == 2 and "cubemap2fisheye.json" in err and "seed" in err
    code, err = _cli([*args[:7], "--size", "80", *args[9:]], capsys)
    assert code == 2 and "camera.json" in err and len(err.strip().splitlines()) == 1
    assert _folder_bytes(out) == first


def test_cli_grayscale_and_fixed_orientations(cube_dir, tmp_path, capsys):
    out = tmp_path / "g"
    code, err = _cli(
        [
            "cubemap2fisheye",
            cube_dir / "hall",
            out,
            "--layout",
            "faces",
            "--size",
            "48",
            "--fov",
            "180",
            "--grayscale",
            "--orientation",
            "0,0,0",
            "--orientation",
            "90,0,0",
        ],
        capsys,
    )
    assert code == 0, err
    imgs = sorted((out / "images").iterdir())
    assert [p.name for p in imgs] == ["hall_000.png", "hall_001.png"]
    a = cv2.imread(str(imgs[1]), cv2.IMREAD_UNCHANGED)
    assert a.ndim == 2
    # yaw 90 looks at R: equal to the unrotated view of a cube whose F is R (and R is B, ...)
    from hybridpoint.io import read_image

    f = {k: read_image(cube_dir / "hall" / f"{k}.png", grayscale=True) for k in "FRBLUD"}
    turned = {"F": f["R"], "R": f["B"], "B": f["L"], "L": f["F"], "U": np.rot90(f["U"], -1), "D": np.rot90(f["D"], 1)}
    b = cm.convert(cm.cube_environment(turned), cameras.fisheye_like("equidistant", 48, 180.0))
    assert np.abs(a.astype(int) - b).max() <= 1


@pytest.mark.parametrize("problem", ["missing", "sizes", "square", "unreadable", "fov"])
def test_cli_bad_input_exits_2_naming_the_file(problem, cube_dir, tmp_path, capsys):
    loc = cube_dir / "park"
    fov = "190"
    if problem == "missing":
        (loc / "U.png").unlink()
    elif problem == "sizes":
        cv2.imwrite(str(loc / "R.png"), np.zeros((32, 32, 3), np.uint8))
    elif problem == "square":
        cv2.imwrite(str(loc / "D.png"), np.zeros((48, 40, 3), np.uint8))
    elif problem == "unreadable":
        (loc / "B.png").write_bytes(b"not a png")
    else:
        fov = "181"  # beyond orthographic's limit
    out = tmp_path / "o"
    code, err = _cli(
        [
            "cubemap2fisheye",
            cube_dir,
            out,
            "--layout",
            "faces",
            "--size",
            "32",
            "--fov",
            fov,
            "--model",
            "orthographic" if problem == "fov" else "equidistant",
        ],
        capsys,
    )
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    expected = {
        "missing": "park/U.png",
        "sizes": "park/R.png",
        "square": "park/D.png",
        "unreadable": "park/B.png",
        "fov": "--fov",
    }[problem]
    assert expected in err, err
    assert not (out / "manifest.jsonl").exists()
