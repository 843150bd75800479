"""Synthetic shapes: labels on the drawn geometry (OpenCV corner responses), format, determinism."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from helpers import datagen_exit

from datagen.shapes import PRIMITIVES, ShapesConfig, draw_sample, make_sample, make_shapes_set

CORNERED = ("lines", "polygon", "multiple_polygons", "star", "checkerboard", "stripes", "cube")
BORDER = 6  # Shi-Tomasi sees the image border (reflected) as structure: leave it out of the checks


def corner_response(img: np.ndarray) -> np.ndarray:
    """Shi-Tomasi (min eigenvalue, 5x5) divided by the squared local contrast: ~0 on edges."""
    f = img.astype(np.float32)
    r = cv2.cornerMinEigenVal(f, 5, 3)
    k = np.ones((7, 7), np.uint8)
    contrast = cv2.dilate(f, k) - cv2.erode(f, k)
    return r / np.maximum(contrast, 10.0) ** 2


def _inner(p, w, h):
    return BORDER <= p[0] <= w - 1 - BORDER and BORDER <= p[1] <= h - 1 - BORDER


@pytest.mark.parametrize("primitive", CORNERED)
def test_labels_sit_on_corners_and_no_corner_is_unlabelled(primitive):
    """Clean images: every label on a strong corner response, every strong response near a label.

    Thresholds: on clean images straight (anti-aliased) edges stay below 0.005 and the
    weakest allowed corner (30 degrees from straight, contrast 40) is above 0.015.
    """
    cfg = ShapesConfig(clean=True, primitives=(primitive,)).validate()
    labelled = 0
    for i in range(10):
        img, kps, prim = draw_sample(cfg, i)
        assert prim == primitive
        r = corner_response(img)
        h, w = img.shape
        for x, y in kps:
            if not _inner((x, y), w, h):
                continue
            xi, yi = int(round(x)), int(round(y))
            assert r[yi - 2 : yi + 3, xi - 2 : xi + 3].max() > 0.01, (
                f"{primitive} #{i}: no corner at label ({x:.2f}, {y:.2f})"
            )
            labelled += 1
        peaks = np.argwhere((r == cv2.dilate(r, np.ones((7, 7), np.uint8))) & (r > 0.008))
        for y, x in peaks:
            if not _inner((x, y), w, h):
                continue
            d = np.hypot(kps[:, 0] - x, kps[:, 1] - y).min() if len(kps) else np.inf
            # 8 px: a star's thick branches make their own inner corners a few px from the centre
            assert d <= 8, f"{primitive} #{i}: unlabelled corner at ({x}, {y}), response {r[y, x]:.3f}"
    assert labelled >= 10


def test_labels_sit_on_corners_on_textured_images():
    cfg = ShapesConfig(primitives=CORNERED).validate()
    for i in range(28):
        img, kps, prim = draw_sample(cfg, i)
        r = corner_response(img)
        for x, y in kps:
            if _inner((x, y), *img.shape[::-1]):
                xi, yi = int(round(x)), int(round(y))
                assert r[yi - 2 : yi + 3, xi - 2 : xi + 3].max() > 0.004, f"{prim} #{i} ({x:.1f}, {y:.1f})"


def test_polygon_vertices_are_subpixel_exact():
    """Area and centroid of the drawn polygon (from its pixels) = shoelace of the labels.

    A slip in the pixel convention moves the centroid by 0.375 px (supersample 4) or more.
    """
    cfg = ShapesConfig(clean=True, primitives=("polygon",)).validate()
    checked = 0
    for i in range(12):
        img, kps, _ = draw_sample(cfg, i)
        f = img.astype(np.float64)
        bg = np.median(np.concatenate([f[0], f[-1], f[:, 0], f[:, -1]]))
        fg = f.ravel()[np.argmax(np.abs(f.ravel() - bg))]
        cover = (f - bg) / (fg - bg)
        if np.abs(np.concatenate([cover[0], cover[-1], cover[:, 0], cover[:, -1]])).max() > 0:
            continue  # touches the border: some vertices are outside and dropped
        ys, xs = np.mgrid[: img.shape[0], : img.shape[1]]
        area = cover.sum()
        cx, cy = (cover * xs).sum() / area, (cover * ys).sum() / area
        x, y = kps[:, 0].astype(np.float64), kps[:, 1].astype(np.float64)
        x1, y1 = np.roll(x, -1), np.roll(y, -1)
        cross = x * y1 - x1 * y
        a = cross.sum() / 2
        gx, gy = ((x + x1) * cross).sum() / (6 * a), ((y + y1) * cross).sum() / (6 * a)
        perimeter = np.hypot(x1 - x, y1 - y).sum()
        assert abs(area - abs(a)) < 0.1 * perimeter  # edges within 0.1 px of where the labels put them
        assert abs(cx - gx) < 0.15 and abs(cy - gy) < 0.15, (i, cx - gx, cy - gy)
        checked += 1
    assert checked >= 3


def test_cube_labels_seven_visible_vertices_and_no_keypoints_where_none():
    cfg = ShapesConfig(clean=True, primitives=("cube", "ellipses", "gaussian_noise")).validate()
    sevens = 0
    for i in range(12):
        img, kps, prim = draw_sample(cfg, i)
        if prim == "cube":
            assert len(kps) <= 7  # the hidden vertex is never labelled
            sevens += len(kps) == 7
        else:
            assert len(kps) == 0
        assert img.shape == (320, 320) and img.dtype == np.uint8
    assert sevens >= 3


def test_samples_are_deterministic_and_independent_of_order():
    cfg = ShapesConfig(width=96, height=80).validate()
    a = [make_sample(cfg, i) for i in range(9)]
    b = [make_sample(cfg, i) for i in reversed(range(9))][::-1]
    for s, t in zip(a, b):
        assert np.array_equal(s["image"], t["image"]) and np.array_equal(s["keypoints"], t["keypoints"])
        assert s["source/id"] == t["source/id"]
    assert [s["source/id"].split("/")[0] for s in a] == list(PRIMITIVES)
    other = make_sample(ShapesConfig(width=96, height=80, seed=1), 1)
    assert not np.array_equal(other["image"], a[1]["image"])
    for s in a:
        k = s["keypoints"]
        assert s["image"].shape == (80, 96) and k.dtype == np.float32 and s["num_keypoints"] == len(k)
        assert np.all((k[:, 0] >= 0) & (k[:, 0] <= 95) & (k[:, 1] >= 0) & (k[:, 1] <= 79))


def _set_bytes(d):
    return {p.name: p.read_bytes() for p in sorted(d.iterdir()) if p.is_file()}


def test_shapes_set_format_and_same_bytes_for_1_and_2_workers(tmp_path):
    import h5py

    from hybridpoint.shards import merge_index, verify_set

    cfg = ShapesConfig(width=64, height=64).validate()
    one, two, sliced = tmp_path / "one", tmp_path / "two", tmp_path / "sliced"
    index = make_shapes_set(one, cfg, 23, samples_per_shard=10, workers=1)
    make_shapes_set(two, cfg, 23, samples_per_shard=10, workers=2)
    assert _set_bytes(one) == _set_bytes(two)
    for s in range(2):
        make_shapes_set(sliced, cfg, 23, samples_per_shard=10, shard_index=s, num_shards=2)
    merge_index(sliced)
    whole = {k: v for k, v in _set_bytes(one).items() if k != "DATACARD.md"}
    assert {k: v for k, v in _set_bytes(sliced).items() if k != "DATACARD.md"} == whole  # a job array of 2, merged
    assert verify_set(one) == []
    assert index["kind"] == "shapes" and index["count"] == 23 and [e["count"] for e in index["shards"]] == [10, 10, 3]
    with h5py.File(one / "shard-00001.h5", "r") as f:
        assert f.attrs["kind"] == "shapes" and int(f.attrs["count"]) == 10
        img, kp, n = f["image"][()], f["keypoints"][()], f["num_keypoints"][()]
        ids = [s.decode() for s in f["source/id"][()]]
        assert img.shape == (10, 64, 64) and img.dtype == np.uint8
        assert kp.dtype == np.float32 and kp.ndim == 3 and kp.shape[2] == 2 and n.dtype == np.int32
        assert ids == [f"{PRIMITIVES[i % 9]}/0/{i}" for i in range(10, 20)]
        for j in range(10):
            want = make_sample(cfg, 10 + j)
            assert np.array_equal(img[j], want["image"])
            assert n[j] == len(want["keypoints"]) and np.array_equal(kp[j, : n[j]], want["keypoints"])
            assert np.isnan(kp[j, n[j] :]).all()
    assert json.loads((one / "index.json").read_text())["config"]["shapes"]["width"] == 64


def test_cli(tmp_path, capsys):
    out = tmp_path / "s"
    assert (
        datagen_exit(
            "synthetic-shapes", str(out), "--count", "4", "--size", "64x48", "--primitives", "cube,star", "--seed", "3"
        )
        == 0
    )
    assert (out / "index.json").is_file() and (out / "DATACARD.md").is_file()
    idx = json.loads((out / "index.json").read_text())
    assert idx["count"] == 4 and idx["config"]["shapes"]["primitives"] == ["cube", "star"]
    assert datagen_exit("synthetic-shapes", str(tmp_path / "bad"), "--count", "4", "--primitives", "circle") == 2
    assert "unknown ['circle']" in capsys.readouterr().err and not (tmp_path / "bad").exists()
    assert datagen_exit("synthetic-shapes", "--help") == 0
    assert "Example" in capsys.readouterr().out
