"""ONNX export (``hybrid-train export``): onnxruntime on CPU gives the shipped model's keypoints,
scores, descriptors and dense maps on the example images; the file's metadata holds the
inference rule; bad input is one line and exit 2.

Tolerances: keypoints 1e-3 px, scores, descriptors and dense maps 1e-4. Measured with
onnxruntime 1.32 on CPU (torch 2.13): keypoints 3.1e-5 px, scores 6.3e-6, descriptors 2.1e-6,
dense maps 3.6e-6 on these inputs (up to 512x512 at the network); the full 320x320 fisheye
image at scale 2 (640x640): scores 3.4e-5, dense maps 1.3e-5. Keypoints are matched as sets:
two whose scores differ by ~1e-6 may swap places.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from hybridpoint.geometry.warp import upsample
from hybridpoint.io import InputError
from hybridpoint.models import HybridPoint

EX = Path(__file__).resolve().parents[3] / "data" / "examples"
MISSING = [m for m in ("onnx", "onnxruntime", "onnxscript") if importlib.util.find_spec(m) is None]
needs_onnx = pytest.mark.skipif(
    bool(MISSING), reason=f"ONNX export needs {', '.join(MISSING)}: pip install -e '.[onnx]' (make venv installs it)"
)
KP_TOL, SCORE_TOL, DESC_TOL, DENSE_TOL = 1e-3, 1e-4, 1e-4, 1e-4


def export_cli(*args) -> int:
    from hybridpoint.cli.train import main

    with pytest.raises(SystemExit) as e:
        main(["export", *map(str, args)])
    return e.value.code


def example(name: str, size: int | None = None) -> np.ndarray:
    img = cv2.imread(str(EX / f"{name}.png"), cv2.IMREAD_GRAYSCALE)
    return img if size is None else cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)


def session(path):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def assert_same_keypoints(got: dict, ref: dict) -> dict:
    """Each ONNX keypoint is one torch keypoint (a bijection), within the tolerances; the errors."""
    n = len(ref["keypoints"])
    assert n > 0 and len(got["keypoints"]) == n, (len(got["keypoints"]), n)
    dist = np.linalg.norm(got["keypoints"][:, None] - ref["keypoints"][None], axis=-1)
    j = dist.argmin(1)
    assert len(set(j.tolist())) == n, "the ONNX keypoints are not the torch keypoints"
    err = {
        "keypoints": float(dist[np.arange(n), j].max()),
        "scores": float(np.abs(got["scores"] - ref["scores"][j]).max()),
        "descriptors": float(np.abs(got["descriptors"] - ref["descriptors"][j]).max()),
    }
    assert err["keypoints"] <= KP_TOL and err["scores"] <= SCORE_TOL and err["descriptors"] <= DESC_TOL, err
    assert np.all(np.diff(got["scores"]) <= 0)
    np.testing.assert_allclose(got["scores"], ref["scores"], atol=SCORE_TOL)  # by descending score
    return err


@pytest.fixture(scope="module")
def model():
    return HybridPoint.load()


@pytest.fixture(scope="module")
def dynamic_file(tmp_path_factory):
    from hybridpoint.models.aliked.export import export_onnx

    return export_onnx(tmp_path_factory.mktemp("onnx") / "hybridpoint.onnx")


@needs_onnx
@pytest.mark.soak
@pytest.mark.parametrize(
    "name,size,fisheye",
    [("fisheye", 256, True), ("fisheye", 480, True), ("perspective", None, False), ("fisheye", 256, False)],
    ids=["fisheye256-at-scale2", "fisheye480-at-scale1.5", "perspective320", "fisheye256-at-scale1"],
)
def test_dynamic_export_equals_the_torch_model(model, dynamic_file, name, size, fisheye):
    from hybridpoint.models.aliked.export import onnx_extract

    img = example(name, size)
    sess = session(dynamic_file)
    assert [i.shape for i in sess.get_inputs()] == [[1, 1, "height", "width"]]
    assert_same_keypoints(onnx_extract(sess, img, fisheye=fisheye), model.extract(img, fisheye=fisheye))
    # the dense maps, at the network's input size (512x512 for the fisheye image at scale 2)
    s = model.inference.fisheye_scale_at(*img.shape) if fisheye else model.inference.perspective_scale
    assert s == {(256, True): 2.0, (480, True): 1.5}.get((img.shape[0], fisheye), 1.0)  # the file's size rule
    x = np.ascontiguousarray(upsample(img.astype(np.float32) / np.float32(255.0), s))[None, None]
    score, fmap = sess.run(["score_map", "feature_map"], {"image": x})
    with torch.no_grad():
        f_ref, s_ref = model.net.dense(torch.from_numpy(x))
    assert score.shape == tuple(s_ref.shape) and fmap.shape == tuple(f_ref.shape)
    assert np.abs(score - s_ref.numpy()).max() <= DENSE_TOL
    assert np.abs(fmap - f_ref.numpy()).max() <= DENSE_TOL


@needs_onnx
@pytest.mark.soak
def test_metadata_holds_the_inference_rule(model, dynamic_file):
    from hybridpoint.models.aliked.export import read_metadata

    meta = read_metadata(dynamic_file)
    assert meta == read_metadata(session(dynamic_file))
    inf = model.inference
    assert meta["hybridpoint.format"] == "hybridpoint-onnx/1"
    assert meta["model"] == "aliked-n16" and meta["descriptor_dim"] == "128"
    assert meta["checkpoint"] == "hybridpoint-aliked-n16.pt" and meta["input_size"] == "dynamic"
    rule = json.loads(meta["inference"])
    assert rule["fisheye_scale"] == inf.fisheye_scale == float(meta["fisheye_scale"]) == 2.0
    assert rule["threshold"] == inf.threshold == float(meta["threshold"])
    assert rule["nms_radius"] == inf.nms_radius == int(meta["nms_radius"])
    assert rule["border"] == inf.border == int(meta["border"])
    assert rule["perspective_scale"] == inf.perspective_scale and rule["min_score"] == inf.min_score
    assert rule["max_keypoints"] == 1000
    assert rule["fisheye_scales"] == json.loads(meta["fisheye_scales"]) == [[320, 2.0], [480, 1.5], [640, 1.0]]
    assert [list(p) for p in inf.fisheye_scales] == rule["fisheye_scales"]
    assert "320 px: 2, 480 px: 1.5, 640 px: 1" in meta["inference_rule"]
    assert "(x + 0.5) / s - 0.5" in meta["inference_rule"]


@needs_onnx
@pytest.mark.soak
def test_fixed_size_export_by_the_command(model, tmp_path, capsys):
    from hybridpoint.models.aliked.export import onnx_extract, read_metadata

    out = tmp_path / "sub" / "hp-160x200.onnx"
    assert export_cli("--onnx", out, "--height", 160, "--width", 200, "--max-keypoints", 50) == 0
    assert capsys.readouterr().out.strip() == str(out)
    assert sorted(p.name for p in out.parent.iterdir()) == [out.name]  # no temporary left
    sess = session(out)
    assert [i.shape for i in sess.get_inputs()] == [[1, 1, 160, 200]]
    meta = read_metadata(out)
    assert meta["input_size"] == "160x200" and meta["max_keypoints"] == "50"
    img = np.ascontiguousarray(example("perspective")[80:240, 60:260])
    ref = model.extract(img, max_keypoints=50)
    assert len(ref["keypoints"]) == 50  # the top-K cut, not the threshold, decides here
    assert_same_keypoints(onnx_extract(sess, img), ref)
    with pytest.raises(InputError, match="160x200"):
        onnx_extract(sess, img[:100])


def test_export_help_has_an_example(capsys):
    assert export_cli("--help") == 0
    text = capsys.readouterr().out
    assert "Example" in text and "hybrid-train export --onnx" in text and "--dynamic" in text


@pytest.mark.parametrize(
    "args,message",
    [
        (["--checkpoint", "{tmp}/missing.pt"], "missing.pt: checkpoint not found"),
        (["--checkpoint", "{tmp}/notes.pt"], "notes.pt: not a readable torch checkpoint"),
        (["--height", "4", "--width", "64"], "--height: expected 8 to 4096 pixels, got 4"),
        (["--height", "64", "--width", "5000"], "--width: expected 8 to 4096 pixels, got 5000"),
        (["--height", "64"], "--height and --width: give both"),
        (["--height", "64", "--width", "64", "--dynamic"], "--dynamic: give either"),
        (["--max-keypoints", "0"], "--max-keypoints: expected a positive number"),
    ],
    ids=["missing-checkpoint", "text-checkpoint", "small", "large", "height-only", "both", "k0"],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, args, message):
    (tmp_path / "notes.pt").write_text("hello world\n")  # torch.load: a KeyError
    out = tmp_path / "out.onnx"
    assert export_cli("--onnx", out, *[a.format(tmp=tmp_path) for a in args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("hybrid-train: error: ") and message in err, err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["notes.pt"]


def test_a_paper_family_checkpoint_is_refused(tmp_path, capsys):
    HybridPoint("tiny").save(tmp_path / "tiny.pt")
    assert export_cli("--onnx", tmp_path / "out.onnx", "--checkpoint", tmp_path / "tiny.pt") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "tiny.pt: ONNX export supports the aliked family" in err, err
    assert not (tmp_path / "out.onnx").exists()
