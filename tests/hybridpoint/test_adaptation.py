"""Homographic Adaptation: warps against OpenCV, the identity case against the plain detector,
label files of whole shard sets (images and hybrid) and their resumability."""

from __future__ import annotations

import json

import cv2
import h5py
import numpy as np
import pytest
import torch

from hybridpoint.config import merge, to_dict
from hybridpoint.geometry.cameras import Equidistant
from hybridpoint.io import InputError, sha256_file
from hybridpoint.models.paper.model import HybridPoint
from hybridpoint.models.paper.net import build_model
from hybridpoint.models.postprocess import logits_to_heatmap, select_keypoints
from hybridpoint.shards import generate_set, read_index
from hybridpoint.training.adaptation import (
    AdaptationConfig,
    HomographyRanges,
    adapt_heatmaps,
    detector_heatmap_fn,
    label_images,
    label_set,
    pixel_homography,
    sample_adaptation_homographies,
    warp_images,
)

CPU = torch.device("cpu")


def smooth_image(seed: int, size: int = 64, sigma: float = 3.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.random((size, size)).astype(np.float32), (0, 0), sigma)


def tiny_net(seed: int = 0):
    torch.manual_seed(seed)
    return build_model("tiny").eval()


def some_homography(seed: int = 3) -> np.ndarray:
    return sample_adaptation_homographies(np.random.default_rng(seed), 2, HomographyRanges(), include_identity=False)[1]


# -- warps --------------------------------------------------------------------------------


def test_warp_images_matches_cv2_warp_perspective():
    img = smooth_image(1)
    H = some_homography()
    Hp = pixel_homography(H, 64, 64)
    ours = warp_images(torch.from_numpy(img)[None, None], torch.from_numpy(H)[None])[0, 0].numpy()
    ref = cv2.warpPerspective(img, Hp, (64, 64), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    # compare where the source position lies well inside the image (no border handling involved)
    ys, xs = np.mgrid[0:64, 0:64].astype(np.float64)
    src = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(Hp).T
    sx, sy = src[..., 0] / src[..., 2], src[..., 1] / src[..., 2]
    inside = (sx > 1) & (sx < 62) & (sy > 1) & (sy < 62)
    assert inside.mean() > 0.4
    # OpenCV interpolates with 1/32-pixel fixed-point weights: a small, bounded difference
    np.testing.assert_allclose(ours[inside], ref[inside], atol=2e-3)
    assert np.abs(ours[inside] - ref[inside]).mean() < 5e-4


def test_warp_back_through_inverse_recovers_the_heatmap_where_visible():
    heat = smooth_image(2, sigma=4.0)
    H = some_homography(5)
    t = torch.from_numpy(heat)[None, None]
    warped = warp_images(t, torch.from_numpy(H)[None])
    back = warp_images(warped, torch.from_numpy(np.linalg.inv(H))[None])[0, 0].numpy()
    Hp = pixel_homography(H, 64, 64)
    ref = cv2.warpPerspective(
        cv2.warpPerspective(heat, Hp, (64, 64)), Hp, (64, 64), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    )
    # visible: the pixel's warped position lies well inside the warped image, and the pixel
    # well inside the original (the interpolation taps' sources must exist too)
    ys, xs = np.mgrid[0:64, 0:64].astype(np.float64)
    dst = np.stack([xs, ys, np.ones_like(xs)], -1) @ Hp.T
    dx, dy = dst[..., 0] / dst[..., 2], dst[..., 1] / dst[..., 2]
    vis = (dx > 1) & (dx < 62) & (dy > 1) & (dy < 62) & (xs > 2) & (xs < 61) & (ys > 2) & (ys < 61)
    assert vis.mean() > 0.4
    np.testing.assert_allclose(back[vis], ref[vis], atol=3e-3)
    # two bilinear resamplings of a smooth map: close to the original
    np.testing.assert_allclose(back[vis], heat[vis], atol=0.03)


def test_adapt_heatmaps_with_an_equivariant_detector_returns_the_input():
    """A 'detector' that returns its input image: every warp-back equals the image, so the average does."""
    img = smooth_image(4, sigma=5.0)
    cfg = merge(AdaptationConfig(), {"chunk": 3, "border": 0})
    Hs = sample_adaptation_homographies(np.random.default_rng(0), 7, cfg.homography)
    t = torch.from_numpy(img)[None, None]
    out = adapt_heatmaps(lambda x: x[:, 0], t, torch.ones_like(t), torch.from_numpy(Hs)[None], cfg)[0].numpy()
    inner = np.zeros_like(img, bool)
    inner[3:-3, 3:-3] = True
    np.testing.assert_allclose(out[inner], img[inner], atol=0.03)
    # explicit average with OpenCV over the views that see each pixel
    acc, cnt = np.zeros_like(img), np.zeros_like(img)
    for H in Hs:
        Hp = pixel_homography(H, 64, 64)
        w = cv2.warpPerspective(img, Hp, (64, 64))
        seen = cv2.warpPerspective(np.ones_like(img), Hp, (64, 64), flags=cv2.INTER_NEAREST)
        acc += cv2.warpPerspective(w * seen, Hp, (64, 64), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        cnt += cv2.warpPerspective(seen, Hp, (64, 64), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    ref = acc / np.maximum(cnt, 1e-6)
    np.testing.assert_allclose(out[inner], ref[inner], atol=4e-3)


# -- the identity case ------------------------------------------------------------------------


def test_one_identity_homography_equals_the_plain_detector():
    net = tiny_net()
    imgs = np.stack([(smooth_image(s, sigma=1.0) * 255).astype(np.uint8) for s in (7, 8)])
    cfg = merge(
        AdaptationConfig(), {"num_homographies": 1, "include_identity": True, "threshold": 0.0, "max_keypoints": 40}
    )
    Hs = np.stack([sample_adaptation_homographies(np.random.default_rng(i), 1, cfg.homography) for i in range(2)])
    assert np.array_equal(Hs, np.broadcast_to(np.eye(3), Hs.shape))
    fn = detector_heatmap_fn(net, CPU)
    t = torch.from_numpy(imgs).float()[:, None] / 255
    ours = adapt_heatmaps(fn, t, torch.ones_like(t), torch.from_numpy(Hs), cfg)
    with torch.no_grad():
        plain = logits_to_heatmap(net(t)["logits"])
    b = cfg.border
    interior = torch.zeros_like(plain)
    interior[:, b:-b, b:-b] = 1
    torch.testing.assert_close(ours, plain * interior, atol=1e-6, rtol=0)
    labels = label_images(fn, imgs, None, Hs, cfg, CPU)
    ref = select_keypoints(plain * interior, threshold=0.0, max_keypoints=40, nms_radius=cfg.nms_radius, border=b)
    for lab, (kp, sc) in zip(labels, ref):
        n = len(kp)
        assert n > 0 and np.isnan(lab[n:]).all()
        np.testing.assert_array_equal(lab[:n, :2], kp.numpy())
        np.testing.assert_allclose(lab[:n, 2], sc.numpy(), atol=1e-6)


def test_fisheye_labels_stay_inside_the_valid_region():
    net = tiny_net(1)
    cam = Equidistant(width=64, height=64, fx=20.0, fy=20.0, cx=31.5, cy=31.5, fov_deg=180.0)
    mask = cam.valid_mask()
    assert 0.3 < mask.mean() < 0.95
    img = (smooth_image(9, sigma=1.0) * 255).astype(np.uint8) * mask
    cfg = merge(AdaptationConfig(), {"num_homographies": 4, "threshold": 0.0, "max_keypoints": 100, "border": 2})
    Hs = sample_adaptation_homographies(np.random.default_rng(0), 4, cfg.homography)[None]
    lab = label_images(detector_heatmap_fn(net, CPU), img[None], mask[None], Hs, cfg, CPU)[0]
    kp = lab[np.isfinite(lab[:, 0])]
    assert len(kp) > 5
    eroded = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8), borderValue=0).astype(bool)
    assert eroded[kp[:, 1].astype(int), kp[:, 0].astype(int)].all()


def test_homography_draws_are_seeded_and_keep_the_image_in_view():
    r = HomographyRanges()
    a = sample_adaptation_homographies(np.random.default_rng([1, 2]), 20, r)
    b = sample_adaptation_homographies(np.random.default_rng([1, 2]), 20, r)
    assert np.array_equal(a, b) and np.array_equal(a[0], np.eye(3))
    assert not np.allclose(a[1], np.eye(3))
    # the image centre stays within the translation + perspective reach of the ranges
    c = a[1:, :, 2] / a[1:, 2:, 2]
    assert np.all(np.abs(c[:, :2]) < 1.0)
    impossible = HomographyRanges(translation=5.0, scale=(4.0, 5.0), min_overlap=0.99, max_tries=5)
    with pytest.raises(InputError, match="narrow the ranges"):
        sample_adaptation_homographies(np.random.default_rng(0), 3, impossible)


# -- whole sets ------------------------------------------------------------------------------


def _image_sample(i: int) -> dict:
    return {"image": (smooth_image(100 + i, size=32, sigma=1.0) * 255).astype(np.uint8), "source/id": f"img{i}"}


def _hybrid_sample(i: int) -> dict:
    cam = Equidistant(width=32, height=32, fx=10.0, fy=10.0, cx=15.5, cy=15.5, fov_deg=180.0)
    fe = (smooth_image(200 + i, size=32, sigma=1.0) * 255).astype(np.uint8) * cam.valid_mask()
    k = 2
    views = np.stack([(smooth_image(300 + 10 * i + j, size=16, sigma=1.0) * 255).astype(np.uint8) for j in range(k)])
    K = np.array([[8.0, 0, 7.5], [0, 8.0, 7.5], [0, 0, 1]])
    return {
        "fisheye/image": fe,
        "fisheye/camera": cam.to_json(),
        "perspective/image": views,
        "perspective/K": np.stack([K] * k),
        "perspective/H": np.stack([np.eye(3)] * k),
        "perspective/params": np.full((k, 9), np.nan),
        "source/id": f"fe{i}",
    }


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "det.pt"
    HybridPoint(tiny_net(2)).save(path)
    return path


def test_label_set_images_writes_per_shard_files_and_resumes(tmp_path, checkpoint):
    set_dir = tmp_path / "images"
    generate_set(set_dir, "images", 5, _image_sample, {"test": "images"}, samples_per_shard=2)
    cfg = merge(AdaptationConfig(), {"num_homographies": 3, "threshold": 0.0, "max_keypoints": 16, "border": 2})
    out = label_set(checkpoint, set_dir, set_dir / "labels" / "r1", cfg)
    index = read_index(set_dir)
    digest = sha256_file(checkpoint)
    mtimes = []
    for e in index["shards"]:
        with h5py.File(out / e["name"], "r") as f:
            assert f["keypoints"].shape == (e["count"], 16, 3)
            assert f.attrs["source_sha256"] == e["sha256"] and f.attrs["detector"] == digest
            assert json.loads(f.attrs["config"])["num_homographies"] == 3
            kp = f["keypoints"][()]
        assert np.isfinite(kp[:, 0]).all()  # threshold 0: every image has keypoints
        mtimes.append((out / e["name"]).stat().st_mtime_ns)
    # the same labels for the first sample computed directly
    fn = detector_heatmap_fn(HybridPoint.load(checkpoint).net, CPU)
    from hybridpoint.training.adaptation import homographies_for

    direct = label_images(fn, _image_sample(0)["image"][None], None, homographies_for(0, 0, cfg)[None], cfg, CPU)[0]
    with h5py.File(out / index["shards"][0]["name"], "r") as f:
        np.testing.assert_array_equal(f["keypoints"][0], direct)
    # a rerun skips finished shards; a lost shard is redone with the same bytes
    before = sha256_file(out / index["shards"][1]["name"])
    (out / index["shards"][1]["name"]).unlink()
    label_set(checkpoint, set_dir, out, cfg)
    assert (out / index["shards"][0]["name"]).stat().st_mtime_ns == mtimes[0]
    assert sha256_file(out / index["shards"][1]["name"]) == before
    other = merge(cfg, {"num_homographies": 4})
    with pytest.raises(InputError, match="fresh folder"):
        label_set(checkpoint, set_dir, out, other)


def test_label_set_hybrid_labels_fisheye_and_every_view(tmp_path, checkpoint):
    set_dir = tmp_path / "hybrid"
    generate_set(set_dir, "hybrid", 3, _hybrid_sample, {"test": "hybrid"}, samples_per_shard=2)
    cfg = merge(AdaptationConfig(), {"num_homographies": 2, "threshold": 0.0, "max_keypoints": 8, "border": 1})
    from hybridpoint.cli.train import main

    with pytest.raises(SystemExit) as e:
        main(
            [
                "label",
                str(set_dir),
                "--checkpoint",
                str(checkpoint),
                "--name",
                "r1",
                "--num-homographies",
                "2",
                "--config",
                str(_toml(tmp_path, "threshold = 0.0\nmax_keypoints = 8\nborder = 1\n")),
            ]
        )
    assert e.value.code == 0
    out = set_dir / "labels" / "r1"
    mask = Equidistant(width=32, height=32, fx=10.0, fy=10.0, cx=15.5, cy=15.5, fov_deg=180.0).valid_mask()
    for e_ in read_index(set_dir)["shards"]:
        with h5py.File(out / e_["name"], "r") as f:
            fe, pv = f["fisheye/keypoints"][()], f["perspective/keypoints"][()]
            assert json.loads(f.attrs["config"]) == json.loads(json.dumps(to_dict(cfg)))
        assert fe.shape == (e_["count"], 8, 3) and pv.shape == (e_["count"], 2, 8, 3)
        pts = fe[np.isfinite(fe[..., 0])]
        assert len(pts) and mask[pts[:, 1].astype(int), pts[:, 0].astype(int)].all()
        assert np.isfinite(pv[..., 0]).any(axis=-1).all()
    with pytest.raises(SystemExit) as e:
        main(["label", str(tmp_path / "nope"), "--checkpoint", str(checkpoint)])
    assert e.value.code == 2


def _toml(tmp_path, text: str):
    p = tmp_path / "adapt.toml"
    p.write_text(text)
    return p


def test_label_set_refuses_shapes_sets(tmp_path, checkpoint):
    set_dir = tmp_path / "shapes"

    def sample(i):
        return {
            "image": np.zeros((16, 16), np.uint8),
            "keypoints": np.zeros((1, 2), np.float32),
            "source/id": str(i),
        }

    generate_set(set_dir, "shapes", 2, sample, {"t": 0}, samples_per_shard=2)
    with pytest.raises(InputError, match="shapes"):
        label_set(checkpoint, set_dir, tmp_path / "l", AdaptationConfig())


def test_erosion_matches_opencv_and_the_box_shortcut():
    from hybridpoint.training.adaptation import _erode, _grid, _inside_box

    rng = np.random.default_rng(0)
    m = (cv2.GaussianBlur(rng.random((40, 48)), (0, 0), 3) > 0.5).astype(np.float32)
    ours = _erode(torch.from_numpy(m)[None, None], 3)[0, 0].numpy()
    ref = cv2.erode(m, np.ones((7, 7), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    np.testing.assert_array_equal(ours, ref)
    # for the identity warp, the analytic box equals the eroded all-ones mask
    grid = _grid(torch.eye(3)[None], 40, 48)
    box = _inside_box(grid, 3)[0, 0].numpy()
    np.testing.assert_array_equal(
        box,
        cv2.erode(
            np.ones((40, 48), np.float32), np.ones((7, 7), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0
        ),
    )
