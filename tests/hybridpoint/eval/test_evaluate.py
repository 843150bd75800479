"""hybrid-eval end to end on tiny hybrid sets (synthetic views and a real-rig-like pair set)."""

from __future__ import annotations

import functools
import json
import math

import cv2
import numpy as np
import pytest

from hybridpoint.eval import evaluate
from hybridpoint.eval.evaluate import EvalConfig, evaluate_set
from hybridpoint.geometry.cameras import Equidistant
from hybridpoint.geometry.homography import HomographyConfig, sample_view
from hybridpoint.geometry.warp import render_perspective
from hybridpoint.io import InputError
from hybridpoint.shards import generate_set

CAM = Equidistant(width=160, height=160, fx=50.0, fy=50.0, cx=79.5, cy=79.5, fov_deg=185.0)


def texture(seed: int) -> np.ndarray:
    rng = np.random.default_rng([seed, 99])
    img = np.full((160, 160), 100, np.uint8)
    for _ in range(60):
        x, y = (int(v) for v in rng.integers(0, 150, 2))
        w, h = (int(v) for v in rng.integers(4, 16, 2))
        cv2.rectangle(img, (x, y), (x + w, y + h), int(rng.integers(0, 256)), -1)
    return cv2.GaussianBlur(img, (0, 0), 0.8)


def make_sample(index: int, real: bool = False) -> dict:
    rng = np.random.default_rng([7, index])
    fe = texture(index)
    Ks, Hs, P, V = [], [], [], []
    for k in range(3):
        if real:
            a = math.radians(
                25.0 * (k - 1)
            )  # a "rig": rotations about y, the views reach outside 185 degrees at k != 1
            H = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
            K = np.array([[40.0, 0, 47.5], [0, 40.0, 47.5], [0, 0, 1]])
            p = np.full(9, np.nan)
        else:
            K, H, p = sample_view(rng, CAM, HomographyConfig(size=(96, 96)))
        Ks.append(K), Hs.append(H), P.append(p), V.append(render_perspective(fe, CAM, K, H, (96, 96)))
    return {
        "fisheye/image": fe,
        "fisheye/camera": CAM.to_json(),
        "perspective/image": np.stack(V),
        "perspective/K": np.stack(Ks),
        "perspective/H": np.stack(Hs),
        "perspective/params": np.stack(P),
        "source/id": f"loc{index}",
        "source/group": "near" if index % 2 == 0 else "far",
    }


@pytest.fixture(scope="module")
def synthetic_set(tmp_path_factory):
    d = tmp_path_factory.mktemp("set") / "hybrid"
    generate_set(d, "hybrid", 3, functools.partial(make_sample, real=False), {"test": "synthetic"}, samples_per_shard=2)
    return d


@pytest.fixture(scope="module")
def real_set(tmp_path_factory):
    d = tmp_path_factory.mktemp("set") / "pairs"
    generate_set(d, "hybrid", 2, functools.partial(make_sample, real=True), {"test": "real"}, samples_per_shard=2)
    return d


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    import torch

    from hybridpoint.models import HybridPoint, build_model

    torch.manual_seed(0)
    p = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    HybridPoint(build_model("tiny")).save(p)
    return p


def test_view_mapping_matches_pointwise_formula():
    s = make_sample(0)
    K, H = s["perspective/K"][1], s["perspective/H"][1]
    to_p, to_f = evaluate.view_mapping(CAM, K, H, (96, 96))
    pts = np.array([[79.5, 79.5], [20.0, 100.0], [150.0, 30.0], [1.0, 1.0]])
    x2, ok = to_p(pts)
    for p, q, v in zip(pts, x2, ok):
        ray, valid = CAM.unproject(p)
        h = K @ H @ ray
        if valid and h[2] > 0:
            np.testing.assert_allclose(q, h[:2] / h[2], atol=1e-9)
        assert v == (valid and h[2] > 0 and np.all((h[:2] / h[2] >= -0.5) & (h[:2] / h[2] <= 95.5)))
    back, okb = to_f(x2[ok])
    assert okb.all()
    np.testing.assert_allclose(back, pts[ok], atol=1e-6)


def test_evaluate_synthetic(synthetic_set, tiny_checkpoint, tmp_path):
    out = tmp_path / "eval"
    cfg = EvalConfig(methods="ours,sift,orb", checkpoint=str(tiny_checkpoint), figures=2, chunk=2)
    path = evaluate_set(synthetic_set, out, cfg)
    res = json.loads(path.read_text())
    assert res["config"]["eps"] == [3.0, 5.0] and res["config"]["set_kind"] == "synthetic"
    assert res["config"]["fisheye_size"] == [160, 160] and res["config"]["perspective_size"] == [96, 96]
    assert "fisheye 160x160, perspective 96x96" in (out / "report.md").read_text()
    assert list(res["methods"]) == ["ours", "sift", "orb"]
    keys = {"pairs", "rep@3", "rep@5", "mms@3", "mms@5", "precision@3", "precision@5", "matches"}
    for name, per in res["methods"].items():
        assert set(per["all"]) == keys
        rows = [r for r in res["pairs"] if r["method"] == name]
        assert per["all"]["pairs"] == len(rows) == 9
        # aggregates are the means over pairs (None = undefined pairs left out)
        for k in keys - {"pairs"}:
            v = np.array([r[k] for r in rows if r[k] is not None], float)
            assert per["all"][k] == pytest.approx(v.mean() if v.size else None)
        assert {"near", "far"} <= set(per)
        assert per["near"]["pairs"] + per["far"]["pairs"] == 9  # groups partition the pairs
        axis = [g for g in per if g.startswith("view")]
        assert sum(per[g]["pairs"] for g in axis) == 9
        for r in rows:
            assert 0 <= r["n1"] <= 1000 and 0 <= r["n2"] <= 300 and r["matches"] <= min(r["n1"], r["n2"])
            assert r["correct@3"] <= r["correct@5"] <= r["matches"]
    # SIFT on exactly rendered views must find correct matches
    assert res["methods"]["sift"]["all"]["mms@5"] > 0.05
    report = (out / "report.md").read_text()
    sift = res["methods"]["sift"]["all"]
    assert (
        f"| sift | {sift['mms@3']:.3f} | {sift['mms@5']:.3f} | {sift['matches']:.1f} | "
        f"{sift['rep@3']:.3f} | {sift['rep@5']:.3f} |" in report
    )
    assert "## Set group `near` (source/group)" in report and "degrees off the fisheye axis" in report
    figs = sorted((out / "figures").glob("*.png"))
    assert [f.name for f in figs] == ["00000_loc0_0.png", "00002_loc2_2.png"]
    img = cv2.imread(str(figs[0]))
    assert img.shape[1] == 160 + 8 + 96 and img.shape[0] >= 3 * 160
    # rerun: the feature cache is reused (files untouched) and the results are identical
    caches = sorted((out / "features").rglob("*.npz"))
    assert len(caches) == 3 * 2
    mtimes = [c.stat().st_mtime_ns for c in caches]
    before = path.read_bytes()
    evaluate_set(synthetic_set, out, cfg)
    assert [c.stat().st_mtime_ns for c in caches] == mtimes
    assert path.read_bytes() == before
    # other metric settings reuse the same features
    evaluate_set(synthetic_set, out, EvalConfig(methods="sift", eps=(2.0,), figures=0, chunk=2))
    assert sorted((out / "features").rglob("*.npz")) == caches
    assert "rep@2" in json.loads(path.read_text())["methods"]["sift"]["all"]


def test_evaluate_real_pairs_uses_5_10(real_set, tmp_path):
    path = evaluate_set(real_set, tmp_path / "e", EvalConfig(methods="akaze,brisk", figures=1))
    res = json.loads(path.read_text())
    assert res["config"]["eps"] == [5.0, 10.0] and res["config"]["set_kind"] == "real"
    assert {"rep@5", "rep@10", "mms@10", "precision@10"} <= set(res["methods"]["akaze"]["all"])
    # the side views reach outside the fisheye FOV: fewer perspective points are in the shared region
    rows = {(r["sample"], r["view"]): r for r in res["pairs"] if r["method"] == "akaze"}
    assert rows[(0, 0)]["n2"] < rows[(0, 1)]["n2"]


def test_bad_inputs(tmp_path, synthetic_set):
    with pytest.raises(InputError, match="nope"):
        evaluate_set(tmp_path / "nope", tmp_path / "o", EvalConfig(methods="sift"))
    with pytest.raises(InputError, match="nope.pt: checkpoint not found"):
        evaluate_set(synthetic_set, tmp_path / "o", EvalConfig(checkpoint=str(tmp_path / "nope.pt")))


def test_cli(synthetic_set, tmp_path):
    from hybridpoint.cli.evaluate import main

    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    with pytest.raises(SystemExit) as e:
        main([str(tmp_path / "missing"), "--methods", "sift", "--out", str(tmp_path / "o")])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main([str(synthetic_set), "--methods", "brisk", "--eps", "4", "--figures", "0", "--out", str(tmp_path / "o")])
    assert e.value.code == 0
    assert "rep@4" in json.loads((tmp_path / "o" / "results.json").read_text())["methods"]["brisk"]["all"]


def test_cli_config_file(synthetic_set, tmp_path):
    from hybridpoint.cli.evaluate import main

    (tmp_path / "bad.toml").write_text("max_fisheye = 10\nepss = [1]\n")
    with pytest.raises(SystemExit) as e:
        main(
            [
                str(synthetic_set),
                "--methods",
                "sift",
                "--config",
                str(tmp_path / "bad.toml"),
                "--out",
                str(tmp_path / "o"),
            ]
        )
    assert e.value.code == 2
    (tmp_path / "ok.toml").write_text(
        "max_fisheye = 10\nmax_perspective = 5\neps = [4]\nfigures = 0\n[method]\nmax_keypoints = 50\n"
    )
    with pytest.raises(SystemExit) as e:
        main(
            [
                str(synthetic_set),
                "--methods",
                "sift",
                "--config",
                str(tmp_path / "ok.toml"),
                "--out",
                str(tmp_path / "o"),
            ]
        )
    assert e.value.code == 0
    res = json.loads((tmp_path / "o" / "results.json").read_text())
    assert res["config"]["max_fisheye"] == 10 and res["config"]["method"]["max_keypoints"] == 50
    assert all(r["n1"] <= 10 and r["n2"] <= 5 for r in res["pairs"])
