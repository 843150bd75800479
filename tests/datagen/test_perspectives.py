"""sample-perspectives / pack-images / pack-pairs end to end, on tiny inputs made from real cube maps."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from datagen.cli import main
from datagen.cubemap import convert, cube_environment, rotation_from_ypr
from hybridpoint.geometry import homography as hg
from hybridpoint.geometry import mapping as mp
from hybridpoint.geometry.cameras import CameraModel, Pinhole, camera_from_json, fisheye_like, normalize, save_camera
from hybridpoint.geometry.warp import render_perspective
from hybridpoint.shards import ShardSet, merge_index, verify_set

LOCATIONS = ("park", "hall", "pillars")
FE = 128  # input fisheye size; stored size 64


def faces(shared: Path, name: str, gray: bool = False) -> dict:
    d = shared / "data" / "cubemaps" / name
    return {
        f: cv2.cvtColor(cv2.imread(str(d / f"{f}.png")), cv2.COLOR_BGR2GRAY if gray else cv2.COLOR_BGR2RGB)
        for f in "FRBLUD"
    }


def run(args, capsys=None) -> tuple[int, str]:
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    err = capsys.readouterr().err if capsys is not None else ""
    return e.value.code, err


@pytest.fixture(scope="module")
def fisheye_dir(shared_dir, tmp_path_factory) -> Path:
    """A fisheye folder as cubemap2fisheye writes it: images/, camera.json, manifest.jsonl."""
    out = tmp_path_factory.mktemp("fe")
    (out / "images").mkdir()
    cam = fisheye_like("equidistant", FE, 185.0)
    lines = []
    for loc in LOCATIONS:
        env = cube_environment(faces(shared_dir, loc))
        for k, yaw in enumerate((0.0, 120.0)):
            name = f"images/{loc}_{k:03d}.png"
            img = convert(env, cam, rotation_from_ypr(yaw, 0.0, 0.0))
            cv2.imwrite(str(out / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            lines.append(json.dumps({"image": name, "source": loc, "index": k}))
    save_camera(cam, out / "camera.json")
    (out / "manifest.jsonl").write_text("\n".join(lines) + "\n")
    return out


@pytest.fixture(scope="module")
def hybrid_set(fisheye_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sets") / "h1"
    code, _ = run(
        ["sample-perspectives", fisheye_dir, out, "--k", 2, "--size", 64, "--samples-per-shard", 2, "--seed", 3]
    )
    assert code == 0
    return out


def digests(set_dir: Path) -> dict:
    return {e["name"]: e["sha256"] for e in json.loads((set_dir / "index.json").read_text())["shards"]}


def test_sample_perspectives_end_to_end(hybrid_set, fisheye_dir):
    assert verify_set(hybrid_set) == []
    s = ShardSet(hybrid_set)
    assert len(s) == 6 and s.kind == "hybrid" and (hybrid_set / "DATACARD.md").is_file()
    src_cam = fisheye_like("equidistant", FE, 185.0)
    cam = src_cam.resized(64, 64)
    cfg = hg.HomographyConfig(size=(64, 64))
    lo, hi = cfg.ranges().T
    manifest = [json.loads(line) for line in (fisheye_dir / "manifest.jsonl").read_text().splitlines()]
    for i in range(len(s)):
        smp = s.sample(i)
        src = cv2.imread(str(fisheye_dir / manifest[i]["image"]), cv2.IMREAD_GRAYSCALE)
        assert smp["source/id"] == Path(manifest[i]["image"]).stem
        # the stored fisheye: the input resized with INTER_AREA, and the camera of that image
        np.testing.assert_array_equal(smp["fisheye/image"], cv2.resize(src, (64, 64), interpolation=cv2.INTER_AREA))
        assert camera_from_json(smp["fisheye/camera"]) == cam
        views, Ks, Hs, P = (
            smp["perspective/image"],
            smp["perspective/K"],
            smp["perspective/H"],
            smp["perspective/params"],
        )
        assert views.shape == (2, 64, 64) and Ks.shape == Hs.shape == (2, 3, 3) and P.shape == (2, 9)
        assert np.all(lo <= P) and np.all(hi >= P)
        angles = []
        for k in range(2):
            H0 = hg.compose_homography(P[k])
            assert np.allclose(Hs[k], H0) or np.allclose(Hs[k], -H0)
            # every view pixel, written out here: r = H^-1 K^-1 [x, 1] must land inside the
            # stored fisheye's valid region, with all bilinear taps on valid pixels
            xs, ys = np.meshgrid(np.arange(64.0), np.arange(64.0))
            rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(Ks[k] @ Hs[k]).T
            x1, ok = cam.project(rays)
            assert ok.all()
            x0 = np.floor(x1).astype(int)
            mask = cam.valid_mask()
            for dx in (0, 1):
                for dy in (0, 1):
                    assert mask[np.minimum(x0[..., 1] + dy, 63), np.minimum(x0[..., 0] + dx, 63)].all()
            # the view is the full-resolution input sampled bilinearly at those rays
            xs1 = ((x1 + 0.5) * (FE / 64) - 0.5).astype(np.float32)
            want = cv2.remap(src, xs1[..., 0], xs1[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            assert np.abs(views[k].astype(int) - want).max() <= 1
            r0 = np.linalg.solve(Ks[k] @ Hs[k], [Ks[k][0, 2], Ks[k][1, 2], 1.0])
            angles.append(math.degrees(math.acos(r0[2] / np.linalg.norm(r0))))
        assert smp["source/group"] == mp.difficulty_group(max(angles))


def test_workers_slices_and_resume_give_the_same_bytes(hybrid_set, fisheye_dir, tmp_path):
    args = [fisheye_dir, None, "--k", 2, "--size", 64, "--samples-per-shard", 2, "--seed", 3]
    two = tmp_path / "w2"
    assert run(["sample-perspectives", *[two if a is None else a for a in args], "--workers", 2])[0] == 0
    assert digests(two) == digests(hybrid_set)
    sliced = tmp_path / "sliced"
    for i in range(2):
        assert (
            run(
                [
                    "sample-perspectives",
                    *[sliced if a is None else a for a in args],
                    "--shard-index",
                    i,
                    "--num-shards",
                    2,
                ]
            )[0]
            == 0
        )
        assert not (sliced / "index.json").exists()
    merge_index(sliced)
    assert digests(sliced) == digests(hybrid_set)
    # an interrupted run: one shard and the index missing -> the rerun fills them in
    resumed = tmp_path / "resumed"
    shutil.copytree(hybrid_set, resumed)
    (resumed / "index.json").unlink()
    (resumed / "shard-00001.h5").unlink()
    assert run(["sample-perspectives", *[resumed if a is None else a for a in args]])[0] == 0
    assert (resumed / "index.json").read_bytes() == (hybrid_set / "index.json").read_bytes()


def test_identity_view_equals_cube_map_pinhole(shared_dir):
    # a fisheye made from a cube map, viewed with H = I and a centred 90-degree K, is the
    # cube map seen through that pinhole camera (rendered straight from the faces)
    env = cube_environment({k: v.astype(np.float32) for k, v in faces(shared_dir, "park", gray=True).items()})
    cam = fisheye_like("equidistant", 640, 185.0)
    fe = convert(env, cam)
    K = hg.perspective_K(90.0, (96, 96))
    view = render_perspective(fe, cam, K, np.eye(3), (96, 96))
    want = convert(env, Pinhole.from_K(K, 96, 96))
    err = np.abs(view - want).mean()
    assert err < 2.0
    assert (
        np.abs(
            render_perspective(fe, cam, K, hg.compose_homography([0, 1, 1, 0, 0, 0, 0, 0.05, 0]), (96, 96)) - want
        ).mean()
        > 3 * err
    )


@dataclasses.dataclass(frozen=True)
class ViewCamera(CameraModel):
    """The rays of a hybrid view, as a camera cubemap.convert can render: r ~ M^-1 [x, 1]."""

    model = "test_view"
    m: tuple = ()

    def _unproject(self, pixels):
        M = np.array(self.m).reshape(3, 3)
        q = np.concatenate([pixels, np.ones(pixels.shape[:-1] + (1,))], -1) @ np.linalg.inv(M).T
        return normalize(q), np.ones(pixels.shape[:-1], bool)

    def _project(self, rays):
        q = rays @ np.array(self.m).reshape(3, 3).T
        front = q[..., 2] > 0
        return q[..., :2] / np.where(front, q[..., 2], 1.0)[..., None], front

    def _resized_params(self, sx, sy):
        S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
        return {"m": tuple((S @ np.array(self.m).reshape(3, 3)).ravel())}

    @classmethod
    def _limit_deg(cls, params):
        return 180.0


def test_sampled_views_match_the_cube_map(hybrid_set, shared_dir):
    # stored views against the cube map rendered directly through each view's rays
    s = ShardSet(hybrid_set)
    errs, wrong = [], []
    for i in (0, 2, 4):  # yaw 0 images of park, hall, pillars
        smp = s.sample(i)
        env = cube_environment(
            {k: v.astype(np.float32) for k, v in faces(shared_dir, LOCATIONS[i // 2], gray=True).items()}
        )
        for k in range(2):
            M = smp["perspective/K"][k] @ smp["perspective/H"][k]
            want = convert(env, ViewCamera(width=64, height=64, m=tuple(M.ravel())))
            errs.append(np.abs(smp["perspective/image"][k] - want).mean())
            Mw = (
                smp["perspective/K"][k] @ hg.compose_homography([0.1, 1, 1, 0, 0, 0, 0, 0, 0]) @ smp["perspective/H"][k]
            )
            wrong.append(
                np.abs(
                    smp["perspective/image"][k] - convert(env, ViewCamera(width=64, height=64, m=tuple(Mw.ravel())))
                ).mean()
            )
    assert max(errs) < 8 and np.mean(errs) < 0.5 * np.mean(wrong), (errs, wrong)


def test_split_by_location(fisheye_dir, tmp_path):
    ids = {}
    for split in ("train", "test"):
        out = tmp_path / split
        assert (
            run(
                [
                    "sample-perspectives",
                    fisheye_dir,
                    out,
                    "--k",
                    1,
                    "--size",
                    32,
                    "--split",
                    split,
                    "--test-fraction",
                    0.5,
                    "--seed",
                    1,
                ]
            )[0]
            == 0
        )
        s = ShardSet(out)
        ids[split] = [s.sample(i)["source/id"] for i in range(len(s))]
    loc = {split: {i.rsplit("_", 1)[0] for i in v} for split, v in ids.items()}
    assert loc["train"] and loc["test"] and not loc["train"] & loc["test"]
    assert sorted(ids["train"] + ids["test"]) == sorted(f"{l}_{k:03d}" for l in LOCATIONS for k in range(2))


def test_bad_inputs_exit_2_and_leave_nothing(fisheye_dir, tmp_path, capsys):
    def bad(folder_edit, extra=(), out_name="out"):
        d = tmp_path / f"in{len(list(tmp_path.iterdir()))}"
        shutil.copytree(fisheye_dir, d)
        folder_edit(d)
        out = tmp_path / out_name / "set"
        code, err = run(["sample-perspectives", d, out, "--k", 1, "--size", 32, *extra], capsys)
        assert code == 2, err
        assert len(err.strip().splitlines()) == 1 and "error:" in err
        assert not out.exists()
        return err

    assert "camera.json" in bad(lambda d: (d / "camera.json").unlink())
    assert "128x128" in bad(lambda d: cv2.imwrite(str(d / "images/park_000.png"), np.zeros((100, 128), np.uint8)))
    assert "no fisheye images" in bad(lambda d: (d / "manifest.jsonl").write_text(""))
    assert "--k" in bad(lambda d: None, ["--k", 0])
    narrow = fisheye_like("equidistant", FE, 40.0)
    assert "tries" in bad(lambda d: save_camera(narrow, d / "camera.json"))
    (tmp_path / "afile").write_text("x")
    assert "afile" in bad(lambda d: None, out_name="afile")
    code, err = run(["sample-perspectives", tmp_path / "nope", tmp_path / "o2"], capsys)
    assert code == 2 and not (tmp_path / "o2").exists()


def test_pack_images(shared_dir, tmp_path):
    d = tmp_path / "photos"
    (d / "sub").mkdir(parents=True)
    f = faces(shared_dir, "park")
    cv2.imwrite(str(d / "a.png"), f["F"][:, :200])  # 200x256 portrait
    cv2.imwrite(str(d / "sub" / "b.png"), f["R"])
    out = tmp_path / "imgs"
    assert run(["pack-images", d, out, "--size", "48x32", "--samples-per-shard", 1])[0] == 0
    assert verify_set(out) == []
    s = ShardSet(out)
    assert [s.sample(i)["source/id"] for i in range(2)] == ["a.png", "sub/b.png"]
    a = cv2.imread(str(d / "a.png"), cv2.IMREAD_GRAYSCALE)  # 256 rows x 200 cols -> crop 133 rows
    top = (256 - round(200 / 1.5)) // 2
    want = cv2.resize(a[top : top + round(200 / 1.5)], (48, 32), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(s.sample(0)["image"], want)
    assert s.sample(1)["image"].shape == (32, 48)
    assert run(["pack-images", tmp_path / "empty_missing", tmp_path / "o"])[0] == 2


def R_y(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def test_pack_pairs(shared_dir, tmp_path, capsys):
    d = tmp_path / "pairs"
    d.mkdir()
    cam = fisheye_like("equidistant", 256, 190.0)
    save_camera(cam, d / "fisheye.json")
    K = np.array([[60.0, 0, 47.5], [0, 60.0, 35.5], [0, 0, 1]])  # a 96x72 perspective camera
    lines = []
    for i, (loc, yaw) in enumerate((("park", 40.0), ("hall", -25.0))):
        env = cube_environment({k: v.astype(np.float32) for k, v in faces(shared_dir, loc, gray=True).items()})
        R = R_y(-yaw) @ np.array(
            [[1, 0, 0], [0, math.cos(0.2), -math.sin(0.2)], [0, math.sin(0.2), math.cos(0.2)]]
        )  # R_persp_from_fisheye
        cv2.imwrite(str(d / f"fe{i}.png"), np.clip(convert(env, cam), 0, 255).round().astype(np.uint8))
        # the perspective camera's rays in the fisheye (= cube) frame: R_cube_from_persp = R^T
        pe = convert(env, Pinhole.from_K(K, 96, 72), R.T)
        cv2.imwrite(str(d / f"pe{i}.png"), np.clip(pe, 0, 255).round().astype(np.uint8))
        line = {
            "id": f"p{i}",
            "fisheye": f"fe{i}.png",
            "perspective": f"pe{i}.png",
            "K": K.tolist(),
            "R_persp_from_fisheye": R.tolist(),
            "fisheye_camera": "fisheye.json" if i == 0 else cam.to_dict(),
        }
        if i == 0:
            line["difficulty"] = "near"
        lines.append(json.dumps(line))
    (d / "pairs.jsonl").write_text("\n".join(lines) + "\n")
    out = tmp_path / "real"
    assert run(["pack-pairs", d / "pairs.jsonl", out, "--size", 64])[0] == 0
    assert verify_set(out) == []
    s = ShardSet(out)
    for i in range(2):
        smp = s.sample(i)
        R = np.array(json.loads(lines[i])["R_persp_from_fisheye"])
        np.testing.assert_allclose(smp["perspective/H"][0], R)
        assert np.isnan(smp["perspective/params"]).all()
        sx, sy = 64 / 96, 64 / 72  # x -> (x + 0.5) s - 0.5
        want_K = np.array([[60 * sx, 0, 48 * sx - 0.5], [0, 60 * sy, 36 * sy - 0.5], [0, 0, 1]])
        np.testing.assert_allclose(smp["perspective/K"][0], want_K)
        assert smp["source/group"] == ("near" if i == 0 else "unlabelled")
        fcam = camera_from_json(smp["fisheye/camera"])
        assert fcam == cam.resized(64, 64)
        # the stored geometry explains the stored images: the view rendered from the stored
        # fisheye by (K, H) matches the stored perspective image, and H = I does not
        persp = smp["perspective/image"][0].astype(float)
        err = np.abs(
            render_perspective(smp["fisheye/image"], fcam, smp["perspective/K"][0], R, (64, 64)) - persp
        ).mean()
        off = np.abs(
            render_perspective(smp["fisheye/image"], fcam, smp["perspective/K"][0], np.eye(3), (64, 64)) - persp
        ).mean()
        assert err < 10 and err < 0.5 * off, (err, off)
    # native sizes (the default): images, camera and K exactly as given
    nat = tmp_path / "native"
    assert run(["pack-pairs", d / "pairs.jsonl", nat])[0] == 0
    assert verify_set(nat) == []
    s = ShardSet(nat)
    for i in range(2):
        smp = s.sample(i)
        assert smp["fisheye/image"].shape == (256, 256) and smp["perspective/image"].shape == (1, 72, 96)
        np.testing.assert_array_equal(smp["fisheye/image"], cv2.imread(str(d / f"fe{i}.png"), cv2.IMREAD_GRAYSCALE))
        np.testing.assert_allclose(smp["perspective/K"][0], K)
        assert camera_from_json(smp["fisheye/camera"]) == cam
        R = np.array(json.loads(lines[i])["R_persp_from_fisheye"])
        persp = smp["perspective/image"][0].astype(float)
        err = np.abs(render_perspective(smp["fisheye/image"], cam, K, R, (96, 72)) - persp).mean()
        assert err < 10, err
    # one size per option; mixed native sizes are refused with the way out named
    mix = tmp_path / "one"
    assert run(["pack-pairs", d / "pairs.jsonl", mix, "--fisheye-size", 128, "--perspective-size", "48x36"])[0] == 0
    smp = ShardSet(mix).sample(0)
    assert smp["fisheye/image"].shape == (128, 128) and smp["perspective/image"].shape == (1, 36, 48)
    cv2.imwrite(str(d / "pe1.png"), cv2.resize(cv2.imread(str(d / "pe1.png")), (80, 60)))
    capsys.readouterr()
    code, err = run(["pack-pairs", d / "pairs.jsonl", tmp_path / "o3"], capsys)
    assert code == 2 and "--perspective-size" in err and "pairs.jsonl" in err and not (tmp_path / "o3").exists()
    # bad pairs: not a rotation; a missing image
    bad = json.loads(lines[0])
    bad["R_persp_from_fisheye"] = (2 * np.eye(3)).tolist()
    (d / "bad.jsonl").write_text(json.dumps(bad) + "\n")
    assert run(["pack-pairs", d / "bad.jsonl", tmp_path / "o1"])[0] == 2
    bad = json.loads(lines[0])
    bad["perspective"] = "nope.png"
    (d / "bad2.jsonl").write_text(json.dumps(bad) + "\n")
    assert run(["pack-pairs", d / "bad2.jsonl", tmp_path / "o2"])[0] == 2
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()
