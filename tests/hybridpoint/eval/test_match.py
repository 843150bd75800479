"""hybrid-match on a rendered 640x640 fisheye / 640x480 perspective pair."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from hybridpoint.cli.match import main
from hybridpoint.eval.matching import parse_K
from hybridpoint.geometry.cameras import Equidistant, save_camera
from hybridpoint.geometry.warp import render_perspective
from hybridpoint.io import InputError

CAM = Equidistant(width=640, height=640, fx=200.0, fy=200.0, cx=319.5, cy=319.5, fov_deg=185.0)
K = np.array([[320.0, 0, 319.5], [0, 320.0, 239.5], [0, 0, 1]])
A = math.radians(30.0)
R = np.array([[math.cos(A), 0, math.sin(A)], [0, 1, 0], [-math.sin(A), 0, math.cos(A)]])


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("pair")
    rng = np.random.default_rng(0)
    fe = np.full((640, 640), 110, np.uint8)
    for _ in range(400):
        x, y = (int(v) for v in rng.integers(0, 630, 2))
        w, h = (int(v) for v in rng.integers(5, 30, 2))
        cv2.rectangle(fe, (x, y), (x + w, y + h), int(rng.integers(0, 256)), -1)
    fe = cv2.GaussianBlur(fe, (0, 0), 1.0)
    persp = render_perspective(fe, CAM, K, R, (640, 480))
    cv2.imwrite(str(d / "fe.png"), fe)
    cv2.imwrite(str(d / "persp.png"), persp)
    save_camera(CAM, d / "camera.json")
    (d / "K.json").write_text(json.dumps({"K": K.tolist()}))
    return d


def run(args):
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    return e.value.code


def test_sift_estimate_recovers_rotation(pair, tmp_path, capsys):
    code = run(
        [
            pair / "fe.png",
            pair / "persp.png",
            "--camera",
            pair / "camera.json",
            "--method",
            "sift",
            "--perspective-K",
            "320,320,319.5,239.5",
            "--estimate",
            "--model",
            "rotation",
            "--out",
            tmp_path,
        ]
    )
    assert code == 0
    res = json.loads((tmp_path / "matches.json").read_text())
    out = capsys.readouterr().out
    assert f"{res['num_matches']} matches" in out and "inliers" in out
    est = np.array(res["estimate"]["matrix"])
    ang = math.degrees(math.acos(np.clip((np.trace(est.T @ R) - 1) / 2, -1, 1)))
    assert ang < 0.2, ang
    assert res["estimate"]["inliers"] >= 20
    assert len(res["matches"]) == res["num_matches"] and len(res["estimate"]["inlier_mask"]) == res["num_matches"]
    # inliers really are correct matches under the true rotation
    m = np.array(res["matches"])
    rays, _ = CAM.unproject(m[:, :2])
    q = rays @ (K @ R).T
    err = np.linalg.norm(q[:, :2] / q[:, 2:] - m[:, 2:4], axis=1)
    inl = np.array(res["estimate"]["inlier_mask"])
    assert np.all(err[inl] < 3.5)
    assert cv2.imread(str(tmp_path / "matches.png")).shape == (22 + 640, 640 + 8 + 640, 3)


def test_ours_tiny_checkpoint_homography(pair, tmp_path):
    import torch

    from hybridpoint.models import HybridPoint, build_model

    torch.manual_seed(0)
    ckpt = tmp_path / "tiny.pt"
    HybridPoint(build_model("tiny")).save(ckpt)
    code = run(
        [
            pair / "fe.png",
            pair / "persp.png",
            "--camera",
            pair / "camera.json",
            "--checkpoint",
            ckpt,
            "--perspective-K",
            pair / "K.json",
            "--estimate",
            "--out",
            tmp_path / "o",
        ]
    )
    assert code == 0
    res = json.loads((tmp_path / "o" / "matches.json").read_text())
    assert res["keypoints"][0] <= 1000 and res["keypoints"][1] <= 300 and res["num_matches"] > 0
    assert res["estimate"]["model"] == "homography"


def test_bad_inputs(pair, tmp_path):
    base = [
        pair / "fe.png",
        pair / "persp.png",
        "--camera",
        pair / "camera.json",
        "--method",
        "sift",
        "--out",
        tmp_path,
    ]
    assert run(base + ["--estimate"]) == 2  # no K
    assert run(base + ["--perspective-K", "1,2,3"]) == 2
    small = CAM.resized(320, 320)
    save_camera(small, tmp_path / "small.json")
    assert (
        run(
            [
                pair / "fe.png",
                pair / "persp.png",
                "--camera",
                tmp_path / "small.json",
                "--method",
                "sift",
                "--out",
                tmp_path,
            ]
        )
        == 2
    )
    assert (
        run(base[:2] + ["--camera", pair / "camera.json", "--checkpoint", tmp_path / "nope.pt", "--out", tmp_path]) == 2
    )
    assert not (tmp_path / "matches.json").exists()
    # ours without --checkpoint is the shipped model
    assert run(base[:2] + ["--camera", pair / "camera.json", "--out", tmp_path / "shipped"]) == 0
    assert json.loads((tmp_path / "shipped" / "matches.json").read_text())["method"]["checkpoint"].endswith(
        "hybridpoint-aliked-n16.pt"
    )
    assert run(["--help"]) == 0


def test_parse_K(tmp_path):
    np.testing.assert_allclose(parse_K("100,110,50,40"), [[100, 0, 50], [0, 110, 40], [0, 0, 1]])
    (tmp_path / "p.json").write_text(
        json.dumps({"model": "pinhole", "width": 10, "height": 10, "fx": 5, "fy": 6, "cx": 4.5, "cy": 4.5})
    )
    np.testing.assert_allclose(parse_K(str(tmp_path / "p.json")), [[5, 0, 4.5], [0, 6, 4.5], [0, 0, 1]])
    (tmp_path / "bad.json").write_text("[[1, 2], [3, 4]]")
    with pytest.raises(InputError, match="3x3"):
        parse_K(str(tmp_path / "bad.json"))
    with pytest.raises(InputError, match="valid intrinsics"):
        parse_K("-1,1,0,0")


def test_stage_timings_and_fisheye_points_inside_the_circle(pair, tmp_path):
    from hybridpoint.eval.matching import MatchConfig, match_images

    t: dict = {}
    res = match_images(
        pair / "fe.png", pair / "persp.png", pair / "camera.json", tmp_path, MatchConfig(method="sift"), timings=t
    )
    assert set(t) == {"read", "load", "extract", "match", "estimate", "figure", "write"} and all(
        v >= 0 for v in t.values()
    )
    x1 = np.array(res["matches"])[:, :2]
    assert CAM.unproject(x1)[1].all() and res["num_matches"] > 20
