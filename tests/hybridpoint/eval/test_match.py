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


# -- --fisheye-scale and --detection-threshold: the checkpoint's inference rule overridden ----------

SMALL = CAM.resized(192, 192)
K_SMALL = np.array([[96.0, 0, 95.5], [0, 96.0, 71.5], [0, 0, 1]])


@pytest.fixture(scope="module")
def small_pair(pair, tmp_path_factory):
    """The pair at 192x192 / 192x144: the shipped model runs on it in about a second."""
    d = tmp_path_factory.mktemp("small")
    fe = cv2.resize(cv2.imread(str(pair / "fe.png"), cv2.IMREAD_GRAYSCALE), (192, 192), interpolation=cv2.INTER_AREA)
    persp = render_perspective(fe, SMALL, K_SMALL, R, (192, 144))
    cv2.imwrite(str(d / "fe.png"), fe)
    cv2.imwrite(str(d / "persp.png"), persp)
    save_camera(SMALL, d / "camera.json")
    return d, fe, persp


def _match(small_pair, out, *extra):
    d = small_pair[0]
    args = [d / "fe.png", d / "persp.png", "--camera", d / "camera.json", "--threads", "1", "--out", out]
    args += ["--max-fisheye", "100000", "--max-perspective", "100000", *extra]
    assert run(args) == 0
    return json.loads((out / "matches.json").read_text())


def _predicted(feats):
    """What hybrid-match reports for API features (fisheye, perspective) with no budget:
    the fisheye keypoints with a valid ray, all perspective ones, and their mutual nearest neighbours."""
    from hybridpoint.eval.matching import mutual_nearest_neighbours

    f1, f2 = feats
    keep = SMALL.unproject(f1["keypoints"].astype(np.float64))[1]
    kp1, d1 = f1["keypoints"][keep], f1["descriptors"][keep]
    m = mutual_nearest_neighbours(d1, f2["descriptors"], binary=False)
    return [int(keep.sum()), len(f2["keypoints"])], np.column_stack([kp1[m[:, 0]], f2["keypoints"][m[:, 1]]])


def _check_same(res, feats):
    counts, xy = _predicted(feats)
    assert res["keypoints"] == counts and res["num_matches"] == len(xy)
    np.testing.assert_allclose(np.array(res["matches"]).reshape(-1, 5)[:, :4], xy, atol=1e-3)


def as_json(d: dict) -> dict:
    """``d`` as matches.json holds it (tuples as lists)."""
    return json.loads(json.dumps(d))


def test_detection_threshold_and_fisheye_scale_override_the_shipped_rule(small_pair, tmp_path):
    import dataclasses

    from hybridpoint.models import HybridPoint

    _, fe, persp = small_pair
    default = _match(small_pair, tmp_path / "default")
    low = _match(small_pair, tmp_path / "t", "--detection-threshold", "0.05")
    scaled = _match(small_pair, tmp_path / "s", "--fisheye-scale", "1.5")
    both = _match(small_pair, tmp_path / "ts", "--fisheye-scale", "3", "--detection-threshold", "0.3")

    # the independent computation: the shipped model through the Python API (after the CLI runs, which
    # set torch's threads to 1), extraction cap as hybrid-eval's MethodConfig (5000)
    model = HybridPoint.load()
    own = model.inference
    assert (own.fisheye_scale, own.threshold) != (1.5, 0.05)  # the overrides are real changes

    def api(**change):
        model.inference = dataclasses.replace(own, **change)
        return model.extract([fe, persp], max_keypoints=5000, fisheye=[True, False])

    _check_same(default, api())
    assert default["method"]["inference"] == as_json(dataclasses.asdict(own))
    # the threshold the rule applies: the calibrated score threshold where the checkpoint holds one
    # (detection at the calibration's floor), else the detection threshold
    key = "min_score" if own.min_score > 0 else "threshold"
    if key == "threshold":
        _check_same(low, model.extract([fe, persp], max_keypoints=5000, fisheye=[True, False], threshold=0.05))
    else:  # the same keypoints as the floor's, filtered by their scores in numpy
        model.inference = dataclasses.replace(own, min_score=0.0)
        floor = model.extract([fe, persp], max_keypoints=5000, fisheye=[True, False])
        keep = [f["scores"] >= np.float32(0.05) for f in floor]
        _check_same(low, [{k: f[k][m] for k in ("keypoints", "descriptors")} for f, m in zip(floor, keep)])
    _check_same(low, api(**{key: 0.05}))
    assert low["method"]["inference"] == as_json({**dataclasses.asdict(own), key: 0.05})
    # --fisheye-scale: one scale at every size, in place of the file's size rule
    assert own.fisheye_scale_at(*fe.shape[:2]) != 1.5
    _check_same(scaled, api(fisheye_scale=1.5, fisheye_scales=()))
    assert scaled["method"]["inference"] == as_json(
        {**dataclasses.asdict(own), "fisheye_scale": 1.5, "fisheye_scales": []}
    )
    _check_same(both, api(fisheye_scale=3.0, fisheye_scales=(), **{key: 0.3}))
    # and they change what is extracted: a lower threshold keeps more keypoints in both images,
    # another fisheye scale other fisheye keypoints (the perspective image is untouched)
    assert low["keypoints"][0] > default["keypoints"][0] and low["keypoints"][1] > default["keypoints"][1]
    assert scaled["keypoints"][1] == default["keypoints"][1] and scaled["matches"] != default["matches"]
    # the shipped checkpoint itself is not changed
    assert HybridPoint.load().inference == own


def test_detection_threshold_of_a_paper_family_checkpoint(small_pair, tmp_path, capsys):
    import torch

    from hybridpoint.models import HybridPoint, build_model

    torch.manual_seed(0)
    ckpt = tmp_path / "tiny.pt"
    HybridPoint(build_model("tiny")).save(ckpt)
    model = HybridPoint.load(ckpt)
    assert not model.fisheye_rule and not model.stores_inference  # no fisheye rule, no settings in the file
    _, fe, persp = small_pair
    # as hybrid-eval's HybridPointMethod runs it (MethodConfig: cap 5000, NMS radius 4, threshold 0.015);
    # T: the median score at the default threshold (an untrained heatmap is flat near 1/65), so
    # that T keeps about half the keypoints
    base = model.extract([fe, persp], max_keypoints=5000, nms_radius=4, threshold=0.015)
    t = float(f"{np.median(np.concatenate([f['scores'] for f in base])):.6f}")
    res = _match(small_pair, tmp_path / "o", "--checkpoint", ckpt, "--detection-threshold", str(t))
    feats = model.extract([fe, persp], max_keypoints=5000, nms_radius=4, threshold=t)
    _check_same(res, feats)
    assert res["method"]["threshold"] == t
    n, n0 = [len(f["keypoints"]) for f in feats], [len(f["keypoints"]) for f in base]
    assert 0 < n[0] < n0[0] and 0 < n[1] < n0[1] and res["num_matches"] > 0, (n, n0)  # T changed something
    # it has no fisheye rule: --fisheye-scale is refused in one line
    capsys.readouterr()
    d = small_pair[0]
    args = [d / "fe.png", d / "persp.png", "--camera", d / "camera.json", "--checkpoint", ckpt]
    assert run(args + ["--fisheye-scale", "2", "--out", tmp_path / "no"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "paper-family" in err and "ours@2" in err
    assert not (tmp_path / "no" / "matches.json").exists()


@pytest.mark.parametrize(
    ("extra", "says"),
    [
        (["--fisheye-scale", "0"], "--fisheye-scale: expected 0 < S <= 8"),
        (["--fisheye-scale", "-1.5"], "--fisheye-scale: expected 0 < S <= 8"),
        (["--fisheye-scale", "8.01"], "--fisheye-scale: expected 0 < S <= 8"),
        (["--fisheye-scale", "nan"], "--fisheye-scale: expected 0 < S <= 8"),
        (["--fisheye-scale", "0.1"], "makes the 192x192 fisheye image 19x19"),
        (["--detection-threshold", "-0.01"], "--detection-threshold: expected 0 <= T < 1"),
        (["--detection-threshold", "1"], "--detection-threshold: expected 0 <= T < 1"),
        (["--detection-threshold", "0.1", "--method", "sift"], "method sift is not a HybridPoint checkpoint"),
        (["--fisheye-scale", "1", "--method", "ours@2"], "--method ours@2 sets the fisheye image's scale already"),
    ],
)
def test_bad_overrides_exit_2_with_one_line(small_pair, tmp_path, capsys, extra, says):
    d = small_pair[0]
    args = [d / "fe.png", d / "persp.png", "--camera", d / "camera.json", "--out", tmp_path / "o", *extra]
    assert run(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("hybrid-match: error: ") and err.count("\n") == 1 and says in err, err
    assert not (tmp_path / "o").exists()


def test_help_shows_the_override_flags_with_the_shipped_defaults(capsys):
    from hybridpoint.models import read_checkpoint, shipped_checkpoint

    assert run(["--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    inf = read_checkpoint(shipped_checkpoint())["inference"]
    assert "--fisheye-scale S Upsample the fisheye image by S (0 < S <= 8)" in text
    points = ", ".join(f"{side} px: {scale:g}" for side, scale in inf["fisheye_scales"])  # its size rule
    assert f"(the shipped model's by the image's longer side, nearest of {points})" in text
    assert "--detection-threshold T Detection threshold T (0 <= T < 1)" in text
    rule = inf["min_score"] if inf.get("min_score", 0) > 0 else inf["threshold"]  # the threshold its rule applies
    assert f"(the shipped model: {rule:g}" in text
    assert "--fisheye-scale 1.5 --detection-threshold 0.1" in text  # the example
