"""G2D captures -> cube map locations, on a synthetic G2D tree made from real cube maps.

Each screenshot is 16:9 (vertical FOV 90 degrees) with the face as its centre square and
noise beside it. The in-plane turn of the up/down captures taken at another yaw is
derived here by hand: looking up at yaw psi + 90 the image's right points along +z and
its down along -x, so the screenshot shows np.rot90(U, 1); looking down at yaw psi + 180
its right is -x and its down +z, so it shows np.rot90(D, 2).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from datagen import cubemap as cm
from datagen import g2d
from hybridpoint.geometry import cameras
from hybridpoint.io import InputError, read_image

N, W = 54, 96  # face size; screenshot width (16:9)


def _faces(shared: Path, name: str) -> dict:
    return {
        f: cv2.resize(read_image(shared / f"data/cubemaps/{name}/{f}.png"), (N, N), interpolation=cv2.INTER_AREA)
        for f in "FRBLUD"
    }


def _screenshot(face: np.ndarray, rng) -> np.ndarray:
    shot = rng.integers(0, 256, (N, W, 3), dtype=np.uint8)
    x0 = (W - N) // 2
    shot[:, x0 : x0 + N] = face
    return shot


def _captures(faces: dict, psi: float, turned: bool) -> list[tuple[str, np.ndarray, float, float]]:
    """(face, screenshot content, pitch, yaw) of one location; yaw +90 turns left."""
    caps = [
        ("F", faces["F"], 0.0, psi),
        ("L", faces["L"], 0.0, psi + 90),
        ("B", faces["B"], 0.0, psi + 180),
        ("R", faces["R"], 0.0, psi + 270),
    ]
    if turned:
        caps += [("U", np.rot90(faces["U"], 1), 90.0, psi + 90), ("D", np.rot90(faces["D"], 2), -90.0, psi + 180)]
    else:
        caps += [("U", faces["U"], 90.0, psi), ("D", faces["D"], -90.0, psi)]
    return caps


def make_g2d_tree(root: Path, locations: list[dict], seed: int = 0) -> dict:
    """Write dataset/images/<idx>.jpg and dataset/6dpose_list.txt; returns {(location, face): image path}.

    ``locations``: dicts with faces, psi, position, turned, and optional drop (face names
    left out) / extra (additional (face, pitch, yaw) captures).
    """
    rng = np.random.default_rng(seed)
    ds = root / "dataset"
    (ds / "images").mkdir(parents=True)
    rows, where = [], {}
    per_loc = []
    for li, loc in enumerate(locations):
        caps = [
            c for c in _captures(loc["faces"], loc["psi"], loc.get("turned", False)) if c[0] not in loc.get("drop", ())
        ]
        caps += [(f, loc["faces"][f], p, y) for f, p, y in loc.get("extra", ())]
        per_loc.append([(li, *c) for c in caps])
    # F of every location first (it defines the cube frame), the rest interleaved
    order = [c[0] for c in per_loc] + [c for caps in per_loc for c in caps[1:]]
    rest = order[len(per_loc) :]
    rng.shuffle(rest)
    order = order[: len(per_loc)] + rest
    for idx, (li, face, img, pitch, yaw) in enumerate(order):
        path = ds / "images" / f"{idx}.jpg"
        bgr = cv2.cvtColor(_screenshot(img, rng), cv2.COLOR_RGB2BGR)
        cv2.imwrite(
            str(path),
            bgr,
            [cv2.IMWRITE_JPEG_QUALITY, 100, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444],
        )
        pos = np.array(locations[li]["position"]) + rng.uniform(-1e-3, 1e-3, 3)  # below the tolerance
        noise = rng.uniform(-0.3, 0.3, 3)  # degrees, below the tolerance
        name = f"{idx}.jpg" if idx % 2 else str(idx)  # both spellings of <img>
        rows.append(
            f"{name} {pos[0]:.6f} {pos[1]:.6f} {pos[2]:.6f} "
            f"{pitch + noise[0]:.4f} {noise[1]:.4f} {(yaw + noise[2]) % 360:.4f}"
        )
        where.setdefault((li, face), []).append(path.resolve())
    (ds / "6dpose_list.txt").write_text("\n".join(rows) + "\n")
    return where


def test_gta_rotation_convention():
    # yaw +90 turns left: the forward axis (+y, north) goes to -x (west)
    np.testing.assert_allclose(g2d.gta_rotation(0, 0, 90) @ [0, 1, 0], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(g2d.gta_rotation(90, 0, 0) @ [0, 1, 0], [0, 0, 1], atol=1e-12)  # pitch up
    # in the cube frame: yaw psi + 90 is L, pitch +90 is U (x right, y down, z forward)
    cap = g2d.Capture(Path("x"), 1, (0, 0, 0), 0.0, 0.0, 123.0 + 90)
    np.testing.assert_allclose(g2d.r_cube_from_capture(cap, 123.0)[:, 2], [-1, 0, 0], atol=1e-12)
    cap = g2d.Capture(Path("x"), 1, (0, 0, 0), 90.0, 0.0, 123.0)
    np.testing.assert_allclose(g2d.r_cube_from_capture(cap, 123.0)[:, 2], [0, -1, 0], atol=1e-12)


def test_grouping_identifies_every_face(tmp_path, shared_dir):
    hall, park = _faces(shared_dir, "hall"), _faces(shared_dir, "park")
    where = make_g2d_tree(
        tmp_path,
        [
            dict(faces=hall, psi=300.0, position=(100.0, 200.0, 30.0), turned=True),
            dict(faces=park, psi=0.0, position=(100.05, 200.0, 30.0)),  # 5 cm away: another location
        ],
    )
    locs = cm.discover_locations(tmp_path / "dataset", "g2d", g2d_cfg=g2d.G2DConfig(position_tol=0.01))
    assert len(locs) == 2
    for li, (loc, faces) in enumerate(zip(locs, (hall, park))):
        assert [Path(p) for p in loc.files] == [where[(li, f)][0] for f in "FRBLUD"]
        env = cm.load_environment(loc)
        for k, f in enumerate("FRBLUD"):
            err = np.abs(env.data[k].astype(int) - faces[f]).mean()
            others = min(np.abs(env.data[k].astype(int) - faces[o]).mean() for o in "FRBLUD" if o != f)
            wrong_turn = min(np.abs(env.data[k].astype(int) - np.rot90(faces[f], r)).mean() for r in (1, 2, 3))
            assert err < 1.5 and err < others / 5 and err < wrong_turn / 5, (li, f, err)
    # the location's views equal those of the same cube map given as faces
    cam = cameras.fisheye_like("equidistant", 64, 190.0)
    R = cm.rotation_from_ypr(20, 10, 0)
    a = cm.convert(cm.load_environment(locs[0]), cam, R).astype(int)
    b = cm.convert(cm.cube_environment(hall), cam, R)
    assert np.abs(a - b)[cam.valid_mask()].mean() < 1.5


def test_cli_g2d_matches_faces_layout(tmp_path, shared_dir, capsys):
    from datagen.cli import main

    hall = _faces(shared_dir, "hall")
    make_g2d_tree(tmp_path, [dict(faces=hall, psi=45.0, position=(1.0, 2.0, 3.0), turned=True)])
    with pytest.raises(SystemExit) as e:
        main(
            [
                "cubemap2fisheye",
                str(tmp_path / "dataset"),
                str(tmp_path / "out"),
                "--layout",
                "g2d",
                "--size",
                "64",
                "--fov",
                "200",
            ]
        )
    assert e.value.code == 0, capsys.readouterr().err
    import json

    (entry,) = [json.loads(s) for s in (tmp_path / "out/manifest.jsonl").read_text().splitlines()]
    assert entry["source"] == "loc_0" and entry["inputs"]["F"] == "images/0.jpg" and len(entry["position"]) == 3
    got = read_image(tmp_path / "out" / entry["image"]).astype(int)
    cam = cameras.fisheye_like("equidistant", 64, 200.0)
    assert np.abs(got - cm.convert(cm.cube_environment(hall), cam))[cam.valid_mask()].mean() < 1.5


@pytest.mark.parametrize("case", ["missing", "duplicate", "off_angle"])
def test_bad_locations_are_refused_naming_the_location(case, tmp_path, shared_dir):
    hall, park = _faces(shared_dir, "hall"), _faces(shared_dir, "park")
    bad = dict(faces=park, psi=10.0, position=(50.0, -7.0, 3.0))
    if case == "missing":
        bad["drop"] = ("U",)
    elif case == "duplicate":
        bad["extra"] = (("R", 0.0, 10.0 + 270 - 360),)  # R again, its yaw written another way
    else:
        bad["drop"] = ("D",)
        bad["extra"] = (("D", -90.0, 10.0 + 45),)  # a diagonal in-plane turn is no cube face
    make_g2d_tree(tmp_path, [dict(faces=hall, psi=0.0, position=(0.0, 0.0, 0.0)), bad])
    with pytest.raises(InputError) as e:
        cm.discover_locations(tmp_path / "dataset", "g2d")
    msg = str(e.value)
    assert "location loc_1 at (" in msg and "6dpose_list.txt" in msg, msg
    assert {
        "missing": "face U missing",
        "duplicate": "face R appears twice",
        "off_angle": "degrees off every cube face",
    }[case] in msg


def test_malformed_pose_list_and_missing_image(tmp_path):
    ds = tmp_path / "dataset"
    (ds / "images").mkdir(parents=True)
    (ds / "6dpose_list.txt").write_text("0 1 2 3 0 0\n")
    with pytest.raises(InputError, match=r"6dpose_list.txt:1: expected"):
        g2d.read_pose_list(ds)
    (ds / "6dpose_list.txt").write_text("0 1 2 3 0 0 0\n")
    with pytest.raises(InputError, match=r"images/0.jpg: capture listed in 6dpose_list.txt:1 not found"):
        g2d.read_pose_list(ds)


def test_centre_square_crop():
    img = np.tile(np.arange(0, 200, 2, dtype=np.uint8), (10, 1))  # 100 x 10, value = 2 * column
    np.testing.assert_array_equal(g2d.centre_square(img), img[:, 45:55])
    odd = img[:, :99]  # 99 wide: the centre falls between two columns
    np.testing.assert_array_equal(g2d.centre_square(odd)[0], np.arange(89, 109, 2))  # 2 * (44.5 + k)
    with pytest.raises(InputError, match="wider than tall"):
        g2d.centre_square(img.T)
