"""The extractor contract (models/extractor.py): the README's five lines for both model families,
one signature and one return shape, the family registry, outputs against the networks run
directly, and an evaluation (eval/methods.py) that never asks which family it has."""

from __future__ import annotations

import ast
import inspect
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from hybridpoint.geometry.warp import down_coords, upsample
from hybridpoint.io import InputError
from hybridpoint.models import FAMILIES, Extractor, HybridAliked, HybridPoint, extractor_class, register_family
from hybridpoint.models.aliked.net import detect
from hybridpoint.models.postprocess import sample_descriptors

REPO = Path(__file__).resolve().parents[3]
EX = REPO / "data" / "examples"


@pytest.fixture(scope="module")
def pair():
    fe = cv2.imread(str(EX / "fisheye.png"), cv2.IMREAD_GRAYSCALE)
    pe = cv2.imread(str(EX / "perspective.png"), cv2.IMREAD_GRAYSCALE)
    assert fe is not None and pe is not None
    return fe, pe


@pytest.fixture(scope="module")
def paper_ckpt(tmp_path_factory):
    """A randomly initialised paper-family checkpoint (tiny preset, batch-norm statistics drawn)."""
    torch.manual_seed(0)
    m = HybridPoint("tiny")
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.running_mean.normal_(0, 0.1)
                mod.running_var.uniform_(0.5, 1.5)
    path = tmp_path_factory.mktemp("paper") / "tiny.pt"
    m.eval().save(path)
    return path


@pytest.fixture(scope="module")
def shipped():
    return HybridPoint.load()


def _readme_five_lines() -> str:
    text = (REPO / "README.md").read_text(encoding="utf-8")
    section = text.split("## Five lines: two images to matches", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def _check_features(f, shape, dim):
    h, w = shape
    kp, sc, de = f["keypoints"], f["scores"], f["descriptors"]
    n = len(kp)
    assert n > 0
    assert kp.dtype == np.float32 and kp.shape == (n, 2)
    assert sc.dtype == np.float32 and sc.shape == (n,)
    assert de.dtype == np.float32 and de.shape == (n, dim)
    assert np.all(sc[:-1] >= sc[1:])
    np.testing.assert_allclose(np.linalg.norm(de, axis=1), 1.0, atol=1e-5)
    # (x, y) in the input's pixels
    assert kp[:, 0].min() >= -0.5 and kp[:, 0].max() <= w - 0.5
    assert kp[:, 1].min() >= -0.5 and kp[:, 1].max() <= h - 0.5


@pytest.mark.parametrize("family", ["hybridpoint", "aliked"])
def test_readme_five_lines_run_for_both_families(family, pair, paper_ckpt):
    code = _readme_five_lines()
    assert code.count("HybridPoint.load()") == 1
    if family == "hybridpoint":  # "(or a path to any checkpoint)"
        code = code.replace("HybridPoint.load()", f"HybridPoint.load({str(paper_ckpt)!r})")
    ns = {"fisheye_gray_uint8": pair[0], "perspective_gray_uint8": pair[1]}
    exec(compile(code, "README.md", "exec"), ns)
    model, f, p, matches = ns["model"], ns["f"], ns["p"], ns["matches"]
    assert model.family == family and isinstance(model, FAMILIES[family])
    dim = 64 if family == "hybridpoint" else 128  # tiny preset; ALIKED-n16
    _check_features(f, pair[0].shape, dim)
    _check_features(p, pair[1].shape, dim)
    matches = np.asarray(matches)
    assert matches.ndim == 2 and matches.shape[1] == 2 and len(matches) > 0
    assert matches[:, 0].max() < len(f["keypoints"]) and matches[:, 1].max() < len(p["keypoints"])
    # each match is a mutual nearest neighbour (distances recomputed here, in float64; up to rounding)
    d = np.linalg.norm(f["descriptors"][:, None].astype(np.float64) - p["descriptors"][None], axis=-1)
    i, j = matches[:, 0], matches[:, 1]
    assert np.all(d[i, j] <= d[i].min(axis=1) + 1e-5) and np.all(d[i, j] <= d[:, j].min(axis=0) + 1e-5)
    assert len(np.unique(i)) == len(i) and len(np.unique(j)) == len(j)


def test_one_signature_and_return_shape(pair, paper_ckpt, shipped):
    paper = HybridPoint.load(paper_ckpt)
    sig = inspect.signature(Extractor.extract)
    for cls in (HybridPoint, HybridAliked):
        assert inspect.signature(cls.extract) == sig
        assert inspect.signature(cls.extract_thresholds) == inspect.signature(Extractor.extract_thresholds)
    assert not any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values())
    small = pair[1][:96, :128]
    for model in (paper, shipped):
        one = model.extract(small, max_keypoints=50)
        two = model.extract([small, small], max_keypoints=50)
        batch = model.extract(torch.from_numpy(np.stack([small, small]).astype(np.float32) / 255)[:, None])
        assert isinstance(one, dict) and set(one) == {"keypoints", "scores", "descriptors"}
        assert isinstance(two, list) and len(two) == 2 and isinstance(batch, list) and len(batch) == 2
        np.testing.assert_array_equal(two[0]["keypoints"], one["keypoints"])
        with pytest.raises(TypeError):  # no option is swallowed
            model.extract(small, no_such_option=1)
        with pytest.raises(TypeError):  # everything but the images is a keyword
            model.extract(small, 50)
        with pytest.raises(InputError, match="fisheye: 1 flags for 2 images"):
            model.extract([small, small], fisheye=[True])
        # extract_thresholds: one forward pass, what extract gives at each threshold
        # (thresholds on the model's score: the shipped model's sigmoid map; the untrained paper
        # model's flat softmax heatmap, near 1/65, cut at its median score)
        flat = model.extract(small, threshold=0.0, fisheye=True, max_keypoints=None)["scores"]
        ths = [0.05, 0.3] if model is shipped else [0.0, float(np.median(flat))]
        many = model.extract_thresholds([small], ths, fisheye=[True], max_keypoints=None)[0]
        for th, got in zip(ths, many):
            want = model.extract(small, threshold=th, fisheye=True, max_keypoints=None)
            for k in want:
                np.testing.assert_array_equal(got[k], want[k])
        assert len(many[0]["scores"]) > len(many[1]["scores"])


def test_paper_family_checks_and_ignores_fisheye_flags(pair, paper_ckpt):
    paper = HybridPoint.load(paper_ckpt)
    assert not paper.fisheye_rule and paper.floor is None and paper.threshold_grid == ()
    a = paper.extract(pair, fisheye=[True, False])
    b = paper.extract(pair, fisheye=False)
    for x, y in zip(a, b):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])


def test_aliked_fisheye_flag_is_its_rule_against_the_network_run_directly(pair, shipped):
    """The shipped model's extract equals its network run by hand (dense maps): the image upsampled by the
    checkpoint's fisheye_scale, the score map's detections at the threshold, the refined-score
    filter, descriptors at the detections, and the keypoints mapped back to the input."""
    inf = shipped.inference
    assert shipped.fisheye_rule and inf.fisheye_scale != 1.0
    fe = pair[0]
    for fisheye in (True, False):
        s = inf.fisheye_scale if fisheye else inf.perspective_scale
        got = shipped.extract(fe, fisheye=fisheye, max_keypoints=1000)
        x = torch.from_numpy(np.ascontiguousarray(upsample(fe.astype(np.float32) / 255, s)))[None, None]
        with torch.inference_mode():
            fmap, score = shipped.net.dense(x)
            kp, sc = detect(score, 1000, inf.threshold, inf.nms_radius, inf.border)[0]
            keep = sc >= inf.min_score
            kp, sc = kp[keep], sc[keep]
            desc = shipped.net.descriptors(fmap, [kp])[0]
        kp = down_coords(kp, s) if s != 1.0 else kp
        # extract runs the fast path (AlikedNet.features, batch norms folded, channels-last):
        # the same keypoints to rounding, where two scores equal to rounding may swap places
        assert got["keypoints"].shape == tuple(kp.shape)
        d = np.linalg.norm(got["keypoints"][:, None] - kp.numpy()[None], axis=-1)
        j = d.argmin(axis=1)
        assert d[np.arange(len(j)), j].max() < 1e-4 and len(set(j.tolist())) == len(j)
        assert (j != np.arange(len(j))).mean() < 0.02  # swaps of near-ties only
        np.testing.assert_allclose(got["scores"], sc.numpy()[j], atol=5e-5, rtol=0)
        np.testing.assert_allclose(got["descriptors"], desc.numpy()[j], atol=2e-5, rtol=0)
        h, w = fe.shape
        assert got["keypoints"][:, 0].max() <= w - 0.5 and got["keypoints"][:, 1].max() <= h - 0.5


def test_paper_extract_against_the_network_run_directly(pair, paper_ckpt):
    """Scores are the softmax heatmap of the network (run directly, batch norms unfolded) at the
    keypoints; descriptors its descriptor map sampled there; the settings default to 0.015 / 4 / 4."""
    paper = HybridPoint.load(paper_ckpt)
    assert (paper.inference.threshold, paper.inference.nms_radius, paper.inference.border) == (0.015, 4, 4)
    img = pair[1][:120, :152]  # a multiple of 8: no padding
    got = paper.extract(img, max_keypoints=200, threshold=0.0)
    with torch.no_grad():
        out = paper.net(torch.from_numpy(img.astype(np.float32) / 255)[None, None])
    prob = torch.softmax(out["logits"], 1)[0, :64]
    kp = got["keypoints"].astype(int)
    assert np.all(got["keypoints"] == kp) and len(kp) == 200
    ref = prob[(kp[:, 1] % 8) * 8 + kp[:, 0] % 8, kp[:, 1] // 8, kp[:, 0] // 8].numpy()
    np.testing.assert_allclose(got["scores"], ref, rtol=1e-5)
    desc = sample_descriptors(out["descriptors"], [torch.from_numpy(got["keypoints"])])[0].numpy()
    np.testing.assert_allclose(got["descriptors"], desc, atol=1e-5)
    assert kp[:, 0].min() >= 4 and kp[:, 0].max() <= 152 - 5  # border 4
    # the NMS radius: no two keypoints within 4 px (Chebyshev)
    d = np.abs(kp[:, None] - kp[None]).max(-1).astype(float)
    np.fill_diagonal(d, np.inf)
    assert d.min() > 4


def test_settings_configure_and_use_defaults(paper_ckpt, shipped):
    paper = HybridPoint.load(paper_ckpt)
    paper.use_defaults(nms_radius=2, threshold=0.03)  # a checkpoint without settings takes them
    assert (paper.inference.nms_radius, paper.inference.threshold) == (2, 0.03)
    assert paper.describe_inference() == {"nms_radius": 2, "threshold": 0.03}
    paper.configure(border=6)
    assert paper.describe_inference() == {"nms_radius": 2, "threshold": 0.03, "border": 6}
    own = shipped.inference
    assert shipped.use_defaults(nms_radius=4, threshold=0.015).inference == own  # its own rule stays
    with pytest.raises(InputError, match="hybridpoint family: no inference setting fisheye_scale"):
        paper.configure(fisheye_scale=2.0)


def test_family_registry_and_unknown_family(tmp_path, paper_ckpt):
    assert FAMILIES["hybridpoint"] is HybridPoint and FAMILIES["aliked"] is HybridAliked
    assert extractor_class("aliked") is HybridAliked
    ck = torch.load(paper_ckpt, weights_only=True)
    ck["model_config"] = {**ck["model_config"], "family": "nope"}
    torch.save(ck, tmp_path / "odd.pt")
    for load in (Extractor.load, HybridPoint.load, HybridAliked.load):
        with pytest.raises(InputError, match=r"odd\.pt: unknown model family 'nope' \(known: aliked, hybridpoint\)"):
            load(tmp_path / "odd.pt")
    # the paper's family named explicitly is the same as unnamed
    ck["model_config"]["family"] = "hybridpoint"
    torch.save(ck, tmp_path / "named.pt")
    assert type(HybridAliked.load(tmp_path / "named.pt")) is HybridPoint  # dispatch on the file, not the class
    with pytest.raises(ValueError, match="registered twice"):
        register_family("aliked")(type("Other", (HybridAliked,), {}))
    with pytest.raises(ValueError, match="not an Extractor"):
        register_family("plain")(object)
    assert "plain" not in FAMILIES


def test_aliked_calibration_grid_is_the_evaluations():
    from hybridpoint.eval.base import ALIKED_FLOOR, ALIKED_THRESHOLDS

    assert HybridAliked.threshold_grid == ALIKED_THRESHOLDS and HybridAliked.floor == ALIKED_FLOOR


def test_eval_methods_has_no_family_branch():
    """eval/methods.py uses the contract only: no comparison with a family (or a family's name),
    no isinstance test against a family's class."""
    path = REPO / "hybridpoint" / "eval" / "methods.py"
    src = path.read_text(encoding="utf-8")
    assert "family ==" not in src and "family !=" not in src
    names = set(FAMILIES) | {"paper"}
    classes = {c.__name__ for c in FAMILIES.values()}
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.Compare):
            parts = [node.left, *node.comparators]
            text = ast.unparse(node)
            assert "family" not in text, text
            assert not any(isinstance(p, ast.Constant) and p.value in names for p in parts), text
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "isinstance":
            assert not (set(re.findall(r"\w+", ast.unparse(node.args[1]))) & classes), ast.unparse(node)
