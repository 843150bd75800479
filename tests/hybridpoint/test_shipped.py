"""The shipped model: loads with no path, fits its size budget, and matches the example pair
(data/examples, a test-set pair from a location never used in training), judged by the
pair's own ground truth (the stored K and H of the view). The comparison with SIFT and the
other peers is a claim about a set, not a pair: docs/results.md."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from conftest import REPO

from hybridpoint.eval.matching import mutual_nearest_neighbours
from hybridpoint.eval.methods import MethodConfig, OpenCVMethod
from hybridpoint.geometry.cameras import camera_from_json
from hybridpoint.geometry.mapping import fisheye_to_perspective
from hybridpoint.models import HybridPoint, shipped_checkpoint
from hybridpoint.models.aliked.model import HybridAliked

EX = REPO / "data" / "examples"


def example():
    fe = cv2.imread(str(EX / "fisheye.png"), cv2.IMREAD_GRAYSCALE)
    pe = cv2.imread(str(EX / "perspective.png"), cv2.IMREAD_GRAYSCALE)
    cam = camera_from_json((EX / "camera.json").read_text())
    view = json.loads((EX / "view.json").read_text())
    return fe, pe, cam, np.array(view["K"]), np.array(view["H"])


def correct_matches(kp1, d1, kp2, d2, cam, K, H, binary=False, eps=3.0):
    m = mutual_nearest_neighbours(d1, d2, binary=binary)
    x2, ok = fisheye_to_perspective(kp1[m[:, 0]].astype(np.float64), cam, K, H, (320, 320))
    err = np.linalg.norm(x2 - kp2[m[:, 1]], axis=-1)
    return int((ok & (err <= eps)).sum()), len(m)


def test_shipped_model_loads_and_is_small():
    path = shipped_checkpoint()
    assert path.stat().st_size < 10 * 2**20
    m = HybridPoint.load()
    assert isinstance(m, HybridAliked) and m.config.variant == "aliked-n16"
    assert m.inference.fisheye_scale == 2.0 and 0 < m.inference.threshold < 1


def test_shipped_model_matches_the_example_pair():
    fe, pe, cam, K, H = example()
    m = HybridPoint.load()
    f, p = m.extract([fe, pe], max_keypoints=1000, fisheye=[True, False])
    c_ours, n_ours = correct_matches(
        f["keypoints"], f["descriptors"], p["keypoints"][:300], p["descriptors"][:300], cam, K, H
    )
    assert c_ours >= 20 and c_ours / n_ours >= 0.5, (c_ours, n_ours)  # all keypoints: no shared-region restriction here
    # the same check finds SIFT's correct matches on this pair (a sanity check of the ground truth)
    sift = OpenCVMethod("sift", MethodConfig())
    a, b = sift.extract(fe), sift.extract(pe)
    c_sift, n_sift = correct_matches(
        a.keypoints[:1000], a.descriptors[:1000], b.keypoints[:300], b.descriptors[:300], cam, K, H
    )
    assert c_sift >= 10 and c_sift / n_sift >= 0.5, (c_sift, n_sift)
    # and a wrong ground truth (another view's H) finds almost none
    c_wrong, _ = correct_matches(
        f["keypoints"], f["descriptors"], p["keypoints"][:300], p["descriptors"][:300], cam, K, H.T
    )
    assert c_wrong < 0.2 * c_ours


def test_hybrid_match_runs_out_of_the_box(tmp_path):
    from hybridpoint.cli.match import main

    view = json.loads((EX / "view.json").read_text())
    K = view["K"]
    with pytest.raises(SystemExit) as e:
        main(
            [
                str(EX / "fisheye.png"),
                str(EX / "perspective.png"),
                "--camera",
                str(EX / "camera.json"),
                "--perspective-K",
                f"{K[0][0]},{K[1][1]},{K[0][2]},{K[1][2]}",
                "--estimate",
                "--out",
                str(tmp_path / "m"),
            ]
        )
    assert e.value.code == 0
    out = json.loads((tmp_path / "m" / "matches.json").read_text())
    assert out["method"]["checkpoint"].endswith("hybridpoint-aliked-n16.pt")
    # the fitted ray-space homography (x2 ~ K M r) is the view's own H up to scale
    M = np.array(out["estimate"]["matrix"])
    H = np.array(view["H"])
    M, H = M / np.cbrt(np.linalg.det(M)), H / np.cbrt(np.linalg.det(H))
    assert np.abs(M - H).max() < 0.05, (M, H)
    assert (tmp_path / "m" / "matches.png").stat().st_size > 10_000
