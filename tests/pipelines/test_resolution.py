"""pipelines.resolution: a shipped-pipeline set made again at another fisheye size keeps its
renders and its view draws (only the fisheye's stored size changes)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from hybridpoint.io import read_image
from hybridpoint.shards import ShardSet, verify_set
from pipelines import steps
from pipelines.resolution import page, resized_set
from pipelines.shipped_report import trim

REPO = Path(__file__).resolve().parents[2]


def test_a_set_made_again_at_another_size_keeps_its_views(tmp_path):
    cubes = steps.link_locations(REPO / "data" / "cubemaps", ["park"], tmp_path / "cubes")
    fe = steps.cubemap2fisheye(
        cubes, tmp_path / "fe-val-x", *("--model", "equidistant", "--fov", 185, "--size", 160, "--rotations", 2)
    )
    src = steps.shard_set("sample-perspectives", fe, tmp_path / "h-val-x", "--k", 3, "--size", 64, "--seed", 9)
    out = resized_set(src, tmp_path / "r96" / "h-val-x", 96, log=None)
    assert verify_set(out) == []
    a, b = ShardSet(src), ShardSet(out)
    assert len(a) == len(b) == 2
    same_views = 0
    for i in range(len(a)):
        sa, sb = a.sample(i), b.sample(i)
        png = fe / json.loads((fe / "manifest.jsonl").read_text().splitlines()[i])["image"]
        # the fisheye: the same render, resized by OpenCV's area filter to the new size
        ref = cv2.resize(read_image(png, grayscale=True), (96, 96), interpolation=cv2.INTER_AREA)
        np.testing.assert_array_equal(sb["fisheye/image"], ref)
        assert json.loads(sb["fisheye/camera"])["width"] == 96
        assert sb["perspective/image"].shape == sa["perspective/image"].shape == (3, 64, 64)
        for k in range(3):  # the same draw: the same K and H, the view rendered again to rounding
            if np.array_equal(sa["perspective/H"][k], sb["perspective/H"][k]):
                same_views += 1
                np.testing.assert_array_equal(sa["perspective/K"][k], sb["perspective/K"][k])
                # the taps are computed in stored fisheye pixels, then mapped to the source
                # render: float rounding moves a few of them, by at most one grey level here
                d = np.abs(sa["perspective/image"][k].astype(int) - sb["perspective/image"][k].astype(int))
                assert d.max() <= 1 and d.mean() < 0.01
    assert same_views >= 5  # of 6: a draw near the fisheye's border may be redrawn at the other size
    assert json.loads((out / "index.json").read_text())["config"]["perspectives"]["seed"] == 9


def test_the_page_names_its_size_and_repository_relative_checkpoints():
    inside = REPO / "hybridpoint" / "weights" / "hybridpoint-aliked-n16.pt"
    summary = {"checkpoints": {str(inside): "ab" * 32, "/elsewhere/run/checkpoint.pt": "cd" * 32}}
    got = trim(summary)
    assert set(got["checkpoints"]) == {"hybridpoint/weights/hybridpoint-aliked-n16.pt", "/elsewhere/run/checkpoint.pt"}
    committed = json.loads((REPO / "docs" / "results.json").read_text())  # a whole summary of the protocol
    text = page(committed, 480)
    assert text.startswith("# Results at 480 px fisheye images") and "--size 480" in text
    assert "## Headline" in text
