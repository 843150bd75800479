"""HybridPoint: extract on images of any size, budgets/threshold/NMS, batching, save/load."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybridpoint.io import InputError
from hybridpoint.models import HybridPoint, build_model, checkpoint_dict


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    m = HybridPoint("tiny")
    # randomise BN statistics so that outputs depend on every weight (not only the init)
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.running_mean.normal_(0, 0.1)
                mod.running_var.uniform_(0.5, 1.5)
    return m.eval()


def _checkerboard(h: int, w: int, sq: int = 8) -> np.ndarray:
    yy, xx = np.mgrid[:h, :w]
    return (((yy // sq + xx // sq) % 2) * 200 + 30).astype(np.uint8)


def _min_chebyshev(kp):
    d = np.abs(kp[:, None] - kp[None]).max(-1).astype(float)
    np.fill_diagonal(d, np.inf)
    return d.min()


def test_extract_properties(model):
    img = _checkerboard(61, 77)
    r = model.extract(img, max_keypoints=40, nms_radius=3, threshold=0.0, border=4)
    assert isinstance(r, dict)  # one image: one dict (a list of images: a list of dicts)
    kp, sc, de = r["keypoints"], r["scores"], r["descriptors"]
    assert (
        kp.dtype == np.float32
        and de.dtype == np.float32
        and kp.shape == (40, 2)
        and sc.shape == (40,)
        and de.shape == (40, 64)
    )
    assert np.all(sc[:-1] >= sc[1:])
    assert _min_chebyshev(kp) > 3
    assert kp[:, 0].min() >= 4 and kp[:, 0].max() <= 77 - 5 and kp[:, 1].min() >= 4 and kp[:, 1].max() <= 61 - 5
    np.testing.assert_allclose(np.linalg.norm(de, axis=1), 1, atol=1e-5)
    # a threshold above every score gives nothing, with the right shapes
    none = model.extract(img, threshold=0.999)
    assert none["keypoints"].shape == (0, 2) and none["descriptors"].shape == (0, 64)


def test_extract_scores_are_the_heatmap(model):
    img = _checkerboard(48, 64)
    r = model.extract(img, max_keypoints=None, nms_radius=0, threshold=0.0, border=0)
    assert len(r["scores"]) == 48 * 64
    with torch.no_grad():
        logits = model(torch.from_numpy(img.astype(np.float32) / 255)[None, None])["logits"]
    prob = torch.softmax(logits, 1)[0, :64]  # (64, 6, 8)
    for (x, y), s in zip(r["keypoints"][:50].astype(int), r["scores"][:50]):
        assert s == pytest.approx(float(prob[(y % 8) * 8 + x % 8, y // 8, x // 8]), rel=1e-5)


def test_batching_and_inputs_agree(model):
    rng = np.random.default_rng(0)
    imgs = [
        (rng.random((40, 56)) * 255).astype(np.uint8),
        _checkerboard(33, 45),
        (rng.random((40, 56)) * 255).astype(np.uint8),
    ]
    kw = dict(max_keypoints=30, nms_radius=2, threshold=0.0)
    together = model.extract(imgs, batch_size=2, **kw)
    alone = [model.extract(im, **kw) for im in imgs]
    as_tensor = model.extract(torch.from_numpy(np.stack([imgs[0], imgs[2]]).astype(np.float32) / 255)[:, None], **kw)
    for a, b in zip(together, alone):
        np.testing.assert_array_equal(a["keypoints"], b["keypoints"])
        np.testing.assert_allclose(a["descriptors"], b["descriptors"], atol=1e-5)
    for a, b in zip(as_tensor, [alone[0], alone[2]]):
        np.testing.assert_array_equal(a["keypoints"], b["keypoints"])
    # image 1 is 33x45: keypoints stay inside it
    k1 = together[1]["keypoints"]
    assert k1[:, 0].max() <= 45 - 5 and k1[:, 1].max() <= 33 - 5
    t = model.extract(imgs[0], as_tensors=True, **kw)
    assert isinstance(t["keypoints"], torch.Tensor)


def test_valid_mask_restricts_detections(model):
    img = _checkerboard(64, 64)
    mask = np.zeros((64, 64), bool)
    mask[:, 32:] = True
    kp = model.extract(img, threshold=0.0, valid_masks=[mask])["keypoints"]
    assert len(kp) > 0 and kp[:, 0].min() >= 32
    with pytest.raises(InputError, match="valid_masks"):
        model.extract(img, valid_masks=[mask[:10]])


def test_save_load_round_trip(tmp_path, model):
    img = _checkerboard(48, 48)
    path = tmp_path / "m.pt"
    model.save(path)
    model.save(tmp_path / "sub" / "another-name.pt")  # the same bytes, whatever the file's (temporary) name
    assert (tmp_path / "sub" / "another-name.pt").read_bytes() == path.read_bytes()
    loaded = HybridPoint.load(path)
    assert loaded.config == model.config and not loaded.training
    a, b = model.extract(img, threshold=0.0), loaded.extract(img, threshold=0.0)
    np.testing.assert_array_equal(a["keypoints"], b["keypoints"])
    np.testing.assert_array_equal(a["descriptors"], b["descriptors"])
    # a full training checkpoint with a DDP-wrapped state dict and extra keys also loads
    net = model.net
    ckpt = checkpoint_dict(net, optimizer={"lr": 1e-3}, step=7, rng=torch.get_rng_state())
    ckpt["model"] = {"module." + k: v for k, v in ckpt["model"].items()}
    torch.save(ckpt, tmp_path / "train.pt")
    c = HybridPoint.load(tmp_path / "train.pt").extract(img, threshold=0.0)
    np.testing.assert_array_equal(a["keypoints"], c["keypoints"])


def test_load_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        HybridPoint.load(tmp_path / "nope.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="junk.pt"):
        HybridPoint.load(tmp_path / "junk.pt")
    torch.save({"model": {}}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="not a hybridpoint checkpoint"):
        HybridPoint.load(tmp_path / "other.pt")
    ckpt = checkpoint_dict(build_model("tiny"))
    ckpt["model_config"]["descriptor_dim"] = 32
    torch.save(ckpt, tmp_path / "mismatch.pt")
    with pytest.raises(InputError, match="do not match"):
        HybridPoint.load(tmp_path / "mismatch.pt")
    with pytest.raises(InputError, match="grayscale"):
        HybridPoint("tiny").extract(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        HybridPoint("tiny").extract(np.full((8, 8), 255.0, np.float32))


def test_inference_copy_folds_batch_norm_and_follows_weight_changes():
    from hybridpoint.models.paper.model import fold_batch_norm

    torch.manual_seed(1)
    m = HybridPoint("tiny").eval()
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.running_mean.normal_(0, 0.2)
                mod.running_var.uniform_(0.3, 2.0)
                mod.weight.uniform_(0.5, 1.5)
                mod.bias.normal_(0, 0.1)
    x = torch.rand(2, 1, 32, 40)
    import copy

    folded = fold_batch_norm(copy.deepcopy(m.net))
    assert not any(isinstance(mod, torch.nn.BatchNorm2d) for mod in folded.modules())
    with torch.no_grad():
        ref, got = m.net(x), folded(x)
    for k in ("logits", "descriptors"):
        torch.testing.assert_close(got[k], ref[k], rtol=1e-4, atol=1e-5)
    img = _checkerboard(40, 48)
    kw = dict(max_keypoints=None, nms_radius=0, threshold=0.0, border=0)
    before = m.extract(img, **kw)
    with torch.no_grad():  # an in-place update, as an optimiser step does
        m.net.detector.out.bias[:64] += torch.linspace(-2, 2, 64)
    after = m.extract(img, **kw)
    with torch.no_grad():
        prob = torch.softmax(m(torch.from_numpy(img.astype(np.float32) / 255)[None, None])["logits"], 1)[0, :64]
    assert not np.allclose(before["scores"], after["scores"])
    for (px, py), s in zip(after["keypoints"][:40].astype(int), after["scores"][:40]):
        assert s == pytest.approx(float(prob[(py % 8) * 8 + px % 8, py // 8, px // 8]), rel=1e-4)
    # the user's module itself is untouched: still has its batch norms, still contiguous
    assert any(isinstance(mod, torch.nn.BatchNorm2d) for mod in m.net.modules())
    assert all(p.is_contiguous() for p in m.net.parameters())
