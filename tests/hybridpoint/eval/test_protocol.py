"""The calibrated protocol (eval/protocol.py): the calibration rule, thresholds applied by score,
the bootstrap, the rotation AUC by pairs, and both steps end to end on tiny sets, checked
against the plain evaluator (eval/evaluate.py) and against analytic values."""

from __future__ import annotations

import functools
import json

import cv2
import numpy as np
import pytest
from conftest import REPO

from hybridpoint.eval import protocol
from hybridpoint.eval.evaluate import EvalConfig, evaluate_set
from hybridpoint.eval.protocol import ProtocolConfig
from hybridpoint.eval.rotation import rotation_auc
from hybridpoint.geometry.cameras import Equidistant
from hybridpoint.geometry.homography import HomographyConfig, sample_view
from hybridpoint.geometry.warp import render_perspective
from hybridpoint.io import InputError
from hybridpoint.shards import generate_set

CAM = Equidistant(width=160, height=160, fx=50.0, fy=50.0, cx=79.5, cy=79.5, fov_deg=185.0)


def _texture(seed: int) -> np.ndarray:
    rng = np.random.default_rng([seed, 5])
    img = np.full((160, 160), 110, np.uint8)
    for _ in range(70):
        x, y = (int(v) for v in rng.integers(0, 150, 2))
        w, h = (int(v) for v in rng.integers(4, 16, 2))
        cv2.rectangle(img, (x, y), (x + w, y + h), int(rng.integers(0, 256)), -1)
    return cv2.GaussianBlur(img, (0, 0), 0.8)


def _sample(index: int, base: int = 0) -> dict:
    rng = np.random.default_rng([11, base, index])
    fe = _texture(base + index)
    Ks, Hs, P, V = [], [], [], []
    for _ in range(2):
        K, H, p = sample_view(rng, CAM, HomographyConfig(size=(96, 96)))
        Ks.append(K), Hs.append(H), P.append(p), V.append(render_perspective(fe, CAM, K, H, (96, 96)))
    return {
        "fisheye/image": fe,
        "fisheye/camera": CAM.to_json(),
        "perspective/image": np.stack(V),
        "perspective/K": np.stack(Ks),
        "perspective/H": np.stack(Hs),
        "perspective/params": np.stack(P),
        "source/id": f"loc{index % 2}_{index:03d}.png",
    }


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("protocol")
    val, test = root / "val", root / "test"
    generate_set(val, "hybrid", 4, functools.partial(_sample, base=0), {"t": "val"}, samples_per_shard=4)
    generate_set(test, "hybrid", 4, functools.partial(_sample, base=50), {"t": "test"}, samples_per_shard=4)
    return val, test


def test_location_of_strips_the_orientation_index_and_extension():
    assert protocol.location_of("hall_003.png") == "hall"
    assert protocol.location_of("aframe_puy_de_sancy_000.png") == "aframe_puy_de_sancy"
    assert protocol.location_of("some/dir/park2_011.jpg") == "park2"
    assert protocol.location_of("plain") == "plain"


def test_the_rule_takes_the_best_mms_above_the_floor_else_the_most_correct():
    t = [
        {"variant": "a@1", "scale": 1.0, "threshold": None, "mms@3": 0.9, "correct@3": 5.0},
        {"variant": "a@1", "scale": 1.0, "threshold": 0.1, "mms@3": 0.5, "correct@3": 12.0},
        {"variant": "a@2", "scale": 2.0, "threshold": 0.1, "mms@3": 0.6, "correct@3": 11.0},
        {"variant": "a@2.5", "scale": 2.5, "threshold": 0.1, "mms@3": 0.6, "correct@3": 13.0},
    ]
    assert protocol.choose(t, 10.0)["variant"] == "a@2"  # 0.9 is below the floor; the tie goes to the smaller scale
    assert protocol.choose(t, 20.0)["variant"] == "a@2.5"  # none qualifies: the most correct matches


def test_pair_auc_mean_is_the_area_under_the_cumulative_curve():
    err = np.array([0.05, 0.1, 0.3, 0.45, 0.8, np.inf, np.nan, 2.0])
    n = len(err)
    for t in (0.25, 0.5, 1.0):
        # the empirical recall curve, integrated numerically on a fine grid (midpoint rule)
        x = (np.arange(200000) + 0.5) * (t / 200000)
        e = np.where(np.isfinite(err), err, np.inf)
        recall = (e[None, :] <= x[:, None]).sum(axis=1) / n
        assert protocol.pair_auc(err, t).mean() == pytest.approx(recall.mean(), abs=1e-5)
        # SuperGlue's pose_auc (rotation.py) draws the curve with trapezoids: within 1/n of it
        assert abs(rotation_auc(err, (t,))[t] - recall.mean()) <= 1.0 / n


def test_bootstrap_interval_matches_the_normal_approximation():
    rng = np.random.default_rng(3)
    U, per = 60, 4
    a, b = [], []
    for u in range(U):
        shift = rng.normal(0.1, 0.2)  # the location effect, shared by a unit's pairs
        for k in range(per):
            pid = f"u{u}#{k}"
            a.append({"id": pid, "location": f"u{u}", "v": 0.5 + shift})
            b.append({"id": pid, "location": f"u{u}", "v": 0.5})
    res = protocol.bootstrap(a, b, "location", lambda r: r["v"], 20000, 0)
    diffs = np.array([np.mean([r["v"] for r in a if r["location"] == f"u{u}"]) - 0.5 for u in range(U)])
    se = diffs.std(ddof=0) / np.sqrt(U)  # the bootstrap's standard error of a mean of U unit values
    assert res["diff"] == pytest.approx(diffs.mean(), abs=1e-12)
    lo, hi = res["diff_ci95"]
    assert lo == pytest.approx(diffs.mean() - 1.96 * se, abs=0.15 * se)
    assert hi == pytest.approx(diffs.mean() + 1.96 * se, abs=0.15 * se)
    assert res["units"] == U and res["pairs"] == U * per


def test_bootstrap_of_identical_methods_is_a_point():
    rows = [{"id": f"{i}", "image": f"im{i // 3}", "v": float(i % 5)} for i in range(30)]
    res = protocol.bootstrap(rows, rows, "image", lambda r: r["v"], 500, 1)
    assert res["diff"] == 0 and res["diff_ci95"] == [0.0, 0.0] and res["ratio_ci95"] == [1.0, 1.0]


def test_a_calibrated_threshold_ships_as_min_score():
    """The calibration filters floor features by the reported score; a model with detection
    threshold = floor and min_score = t extracts exactly those keypoints (the shipped model)."""
    import dataclasses

    from hybridpoint.eval.base import ALIKED_FLOOR
    from hybridpoint.models import HybridPoint

    img = cv2.imread(str(REPO / "data" / "examples" / "fisheye.png"), cv2.IMREAD_GRAYSCALE)
    img = cv2.resize(img, (160, 160), interpolation=cv2.INTER_AREA)
    m = HybridPoint.load()
    m.inference = dataclasses.replace(m.inference, min_score=0.0)  # the floor's features, unfiltered
    low = m.extract(img, max_keypoints=5000, fisheye=True, threshold=ALIKED_FLOOR)
    for t in (0.05, 0.15):
        m.inference = dataclasses.replace(m.inference, threshold=ALIKED_FLOOR, min_score=t)
        at = m.extract(img, max_keypoints=5000, fisheye=True)
        keep = low["scores"] >= t
        assert keep.sum() == len(at["scores"]) > 0
        np.testing.assert_array_equal(low["keypoints"][keep], at["keypoints"])
        np.testing.assert_allclose(low["descriptors"][keep], at["descriptors"], atol=1e-6)
        assert at["scores"].min() >= t
        # not the detection threshold: that one compares the score before sub-pixel refinement
        m.inference = dataclasses.replace(m.inference, threshold=t, min_score=0.0)
        assert len(m.extract(img, max_keypoints=5000, fisheye=True)["scores"]) != keep.sum()


def test_calibrate_then_evaluate_agree_with_the_plain_evaluator(sets, tmp_path):
    val, test = sets
    cfg = ProtocolConfig(methods="sift,orb", scales=(1.0, 2.0), bootstrap=200)
    cal_path = protocol.calibrate([val], tmp_path / "cal", cfg)
    cal = json.loads(cal_path.read_text())
    assert cal["locations"] == ["loc0", "loc1"] and cal["pairs"] == 8
    # the floor: 1.2 x SIFT at scale 1, computed by the plain evaluator on the same set
    plain = json.loads(evaluate_set(val, tmp_path / "plain-val", EvalConfig(methods="sift", figures=0)).read_text())
    correct = np.mean([r["correct@3"] for r in plain["pairs"]])
    assert cal["reference"]["correct@3"] == pytest.approx(correct)
    for m in ("sift", "orb"):
        c = cal["methods"][m]
        assert c["threshold"] is None and {r["variant"] for r in c["table"]} == {f"{m}@1", f"{m}@2"}
        best = protocol.choose(c["table"], cal["reference"]["floor"])
        assert c["variant"] == best["variant"]
        # each table row is the plain evaluator's mean for that variant
        for row in c["table"]:
            res = evaluate_set(val, tmp_path / f"plain-{row['variant']}", EvalConfig(methods=row["variant"], figures=0))
            assert row["mms@3"] == pytest.approx(json.loads(res.read_text())["methods"][row["variant"]]["all"]["mms@3"])
    summary = json.loads(protocol.evaluate([test], tmp_path / "test", cal_path, cfg).read_text())
    assert summary["points"] == ["cal", "k1000", "k500"] and summary["locations"] == ["loc0", "loc1"]
    for m in ("sift", "orb"):
        v = cal["methods"][m]["variant"]
        res = json.loads(evaluate_set(test, tmp_path / f"plain-test-{v}", EvalConfig(methods=v, figures=0)).read_text())
        assert summary["all"][m]["cal"]["mms@3"] == pytest.approx(res["methods"][v]["all"]["mms@3"])
        assert summary["all"][m]["cal"]["variant"] == v
        a = summary["all"][m]["cal"]
        assert 0.0 <= a["rot_auc@0.25"] <= a["rot_auc@0.5"] <= a["rot_auc@1"] <= 1.0
        # per-location tables pool back to the whole
        locs = summary["by_location"]
        n = sum(locs[x][m]["pairs"] for x in locs)
        assert n == a["pairs"] == 8
    assert "headline" not in summary  # no checkpoint of ours in this run
    page = (tmp_path / "test" / "report.md").read_text()
    assert "## Per test location" in page and "| sift |" in page


def test_headline_compares_ours_with_the_best_peer(sets, tmp_path):
    import torch

    from hybridpoint.models import HybridPoint, build_model

    val, test = sets
    torch.manual_seed(0)
    ck = tmp_path / "tiny.pt"
    HybridPoint(build_model("tiny")).save(ck)
    cfg = ProtocolConfig(methods=f"ours={ck},sift,orb", scales=(1.0,), bootstrap=300)
    cal = protocol.calibrate([val], tmp_path / "cal", cfg)
    s = json.loads(protocol.evaluate([test], tmp_path / "test", cal, cfg).read_text())
    h = s["headline"]
    best = max(("sift", "orb"), key=lambda m: s["all"][m]["cal"]["mms@3"])
    assert h["best_peer"] == best and s["roles"] == {"ours": "ours", "sift": "peer", "orb": "peer"}
    iv = h["intervals"]["mms@3"]["location"]
    assert iv["diff"] == pytest.approx(s["all"]["ours"]["cal"]["mms@3"] - s["all"][best]["cal"]["mms@3"])
    assert iv["diff_ci95"][0] <= iv["diff"] <= iv["diff_ci95"][1]
    assert str(ck) in s["checkpoints"]


def test_seed_groups_report_mean_and_sample_std():
    all_ = {
        f"ours-s{i}": {"cal": {"mms@3": v, "correct@3": 10 * v, "rot_auc@0.5": v / 2}} for i, v in enumerate([1, 2, 4])
    }
    g = protocol.seed_groups({**all_, "sift": {"cal": {"mms@3": 0.3}}})
    assert list(g) == ["ours"] and g["ours"]["members"] == ["ours-s0", "ours-s1", "ours-s2"]
    assert g["ours"]["mms@3"]["mean"] == pytest.approx(7 / 3)
    assert g["ours"]["mms@3"]["std"] == pytest.approx(np.std([1, 2, 4], ddof=1))


def test_compare_arms_averages_seeds_per_pair_and_shifts_exactly():
    """--compare A,B: arm A's seeds are averaged per pair (checked against the mean of the seeds'
    values computed here); when every pair of A is B's plus 0.05 the difference is 0.05 with a
    zero-width interval, overall and in each view-angle group; names without members are refused."""
    from hybridpoint.eval.protocol_report import comparison_table

    rng = np.random.default_rng(0)

    def rows(values):
        return [
            {
                "id": f"p{i}",
                "location": f"loc{i % 4}",
                "image": f"im{i // 3}",
                "group": ["<30", "30-60", ">60"][i % 3],
                "mms@3": float(v),
                "correct@3": 100 * float(v),
                "rot_err": 0.1,
            }
            for i, v in enumerate(values)
        ]

    base = rng.uniform(0.2, 0.6, 36)
    noise = rng.normal(0, 0.02, 36)
    cal = {
        "hyb-s0": rows(base + 0.05 + noise),
        "hyb-s1": rows(base + 0.05 - noise),  # the seeds' mean is base + 0.05 exactly
        "persp": rows(base),
        "hyb-other": rows(base * 0),  # not a seed of "hyb": left out
    }
    cfg = ProtocolConfig(compare="hyb,persp", bootstrap=300)
    c = protocol.compare_arms(cal, cfg)
    assert c["members"] == {"hyb": ["hyb-s0", "hyb-s1"], "persp": ["persp"]}
    assert c["all"]["mms@3"]["a"] == pytest.approx(float(np.mean(base + 0.05)))
    for entry in [c["all"], *c["by_group"].values()]:
        for unit in ("location", "image"):
            iv = entry["mms@3"][unit]
            assert iv["diff"] == pytest.approx(0.05) and iv["diff_ci95"] == pytest.approx([0.05, 0.05])
            assert entry["correct@3"][unit]["diff"] == pytest.approx(5.0)
    assert list(c["by_group"]) == ["<30", "30-60", ">60"] and c["by_group"][">60"]["mms@3"]["location"]["pairs"] == 12
    assert "hyb is ahead" in "\n".join(comparison_table(c))
    with pytest.raises(InputError, match="nope"):
        protocol.compare_arms(cal, ProtocolConfig(compare="hyb,nope"))
    with pytest.raises(InputError, match="two"):
        protocol.compare_arms(cal, ProtocolConfig(compare="hyb"))


def test_a_pair_with_no_kept_keypoint_counts_zero_in_tables_and_comparisons_alike():
    """A pair where a method kept nothing in the shared region (mms and rep NaN) is its failure:
    the calibrated table's mean (protocol.aggregate) and the comparison's (compare_arms) both
    count it 0, so the page's tables and intervals describe the same numbers."""
    mms = [0.4, float("nan"), 0.2, 0.6]

    def rows(values):
        return [
            {
                "id": f"p{i}",
                "location": f"loc{i % 2}",
                "image": f"im{i}",
                "group": None,
                "n1": 0 if np.isnan(v) else 10,
                "n2": 0 if np.isnan(v) else 10,
                "matches": 0 if np.isnan(v) else 5,
                "rep@3": v,
                "mms@3": v,
                "precision@3": float("nan") if np.isnan(v) else 0.8,
                "correct@3": 0 if np.isnan(v) else 4,
                "rot_err": None,
            }
            for i, v in enumerate(values)
        ]

    expected = (0.4 + 0.0 + 0.2 + 0.6) / 4
    agg = protocol.aggregate(rows(mms), (3.0,))
    assert agg["mms@3"] == pytest.approx(expected) and agg["rep@3"] == pytest.approx(expected)
    assert agg["precision@3"] == pytest.approx(0.8)  # undefined without matches: left out
    c = protocol.compare_arms({"a": rows(mms), "b": rows([0.1] * 4)}, ProtocolConfig(compare="a,b", bootstrap=50))
    assert c["all"]["mms@3"]["a"] == pytest.approx(expected)


def test_seed_headline_averages_every_seed_of_ours_against_the_best_peer():
    """With ours-s0 and ours-s1 whose per-pair mean is 1.25 x the peer's on every pair, the
    seed headline's MMS@3 ratio is 1.25 with a zero-width interval and its difference the mean
    of 0.25 x the peer's values (computed here); no group (ours alone, or one seed): none."""
    from hybridpoint.eval.protocol_report import seeds_headline

    rng = np.random.default_rng(1)
    peer = rng.uniform(0.2, 0.6, 24)
    spread = rng.normal(0, 0.03, 24)

    def rows(values):
        return [
            {"id": f"p{i}", "location": f"loc{i % 4}", "image": f"im{i // 2}", "group": None,
             "mms@3": float(v), "correct@3": 50 * float(v), "rot_err": 0.2}
            for i, v in enumerate(values)
        ]  # fmt: skip

    cal = {"ours-s0": rows(1.25 * peer + spread), "ours-s1": rows(1.25 * peer - spread), "sift": rows(peer)}
    c = protocol.seed_headline(cal, ProtocolConfig(ours="ours-s1", bootstrap=200), "sift")
    assert c["members"] == {"ours": ["ours-s0", "ours-s1"], "sift": ["sift"]}
    loc = c["all"]["mms@3"]["location"]
    assert loc["ratio"] == pytest.approx(1.25) and loc["ratio_ci95"] == pytest.approx([1.25, 1.25])
    assert loc["diff"] == pytest.approx(float(np.mean(0.25 * peer)))
    assert c["all"]["correct@3"]["image"]["diff"] == pytest.approx(float(np.mean(50 * 0.25 * peer)))
    assert "Over all 2 training seeds (ours-s0, ours-s1" in "\n".join(seeds_headline(c))
    assert protocol.seed_headline(cal, ProtocolConfig(ours="sift", bootstrap=200), "ours-s0") is None
    one = {"ours-s0": cal["ours-s0"], "sift": cal["sift"]}
    assert protocol.seed_headline(one, ProtocolConfig(ours="ours-s0", bootstrap=200), "sift") is None
    assert seeds_headline(None) == []


def test_bad_calibration_file_and_unknown_method(sets, tmp_path):
    val, test = sets
    bad = tmp_path / "c.json"
    bad.write_text('{"kind": "other"}')
    with pytest.raises(InputError, match="not a calibration.json"):
        protocol.evaluate([test], tmp_path / "o", bad, ProtocolConfig(methods="sift"))
    cal = protocol.calibrate([val], tmp_path / "cal", ProtocolConfig(methods="sift", scales=(1.0,)))
    with pytest.raises(InputError, match="was not calibrated"):
        protocol.evaluate([test], tmp_path / "o", cal, ProtocolConfig(methods="orb", scales=(1.0,)))
    with pytest.raises(InputError, match="chooses the scale"):
        protocol.calibrate([val], tmp_path / "cal2", ProtocolConfig(methods="sift@2"))


def test_cli_refuses_both_steps_at_once(sets, tmp_path):
    from hybridpoint.cli.evaluate import main

    val, _ = sets
    with pytest.raises(SystemExit) as e:
        main([str(val), "--calibrate", "--calibration", str(tmp_path / "x.json"), "--out", str(tmp_path / "o")])
    assert e.value.code == 2


def test_floor_features_are_not_filtered_by_a_checkpoint_s_min_score():
    """A checkpoint that ships a calibrated score threshold (min_score, as the shipped model) is
    calibrated again on its floor's features: detect_floor drops its min_score (for ours and the
    start, which runs by the shipped rule), so the grid below it is not cut off."""
    import dataclasses

    from hybridpoint.eval.base import ALIKED_FLOOR, MethodConfig
    from hybridpoint.eval.methods import build_method, parse_methods

    img = cv2.resize(
        cv2.imread(str(REPO / "data" / "examples" / "fisheye.png"), cv2.IMREAD_GRAYSCALE),
        (160, 160),
        interpolation=cv2.INTER_AREA,
    )
    for spec in parse_methods("ours,start"):
        m = build_method(spec, MethodConfig(detect_floor=True))
        assert m.model.inference.min_score == 0.0
        f = m.extract(img)
        plain = build_method(spec, MethodConfig())
        plain.model.inference = dataclasses.replace(plain.model.inference, threshold=ALIKED_FLOOR, min_score=0.0)
        np.testing.assert_array_equal(f.keypoints, plain.extract(img).keypoints)
        assert (f.scores < 0.05).any()  # below any calibrated score threshold the shipped file holds
