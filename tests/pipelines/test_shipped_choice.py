"""What ships (pipelines.shipped): the best on validation of the candidates and the untrained
start; --checkpoint LABEL=PATH; the installed file holds the calibrated rule (scale, floor
threshold, min_score) and gives the keypoints the calibration scored: the start's published
weights at the floor threshold, filtered by score in numpy (a second way to the same set)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import click
import cv2
import numpy as np
import pytest
import torch

from pipelines import shipped

EX = Path(__file__).resolve().parents[2] / "data" / "examples"


def entry(mms, qualified=True, **kw):
    return {
        "mms@3": mms,
        "correct@3": 50.0,
        "qualified": qualified,
        "variant": "x",
        "scale": 2.0,
        "threshold": 0.1,
        "rect": False,
        **kw,
    }


def test_the_start_ships_when_it_is_best_on_validation():
    chosen = {"ours": entry(0.40), "start": entry(0.45), "sift": entry(0.9)}
    assert shipped.choose_shipped(chosen, ["ours"]) == "start"  # peers other than the start never ship
    chosen["ours"] = entry(0.46)
    assert shipped.choose_shipped(chosen, ["ours"]) == "ours"
    # a point with too few correct matches ranks below every one that qualified
    chosen["ours"] = entry(0.9, qualified=False)
    assert shipped.choose_shipped(chosen, ["ours"]) == "start"
    assert shipped.choose_shipped({"ours": entry(0.1)}, ["ours"]) == "ours"  # no start calibrated


def test_checkpoint_labels():
    assert shipped.parse_checkpoints(("a.pt",)) == {"ours": Path("a.pt")}
    assert shipped.parse_checkpoints(("ours=a.pt", "distill=runs/b.pt")) == {
        "ours": Path("a.pt"),
        "distill": Path("runs/b.pt"),
    }
    for bad in (("a.pt", "b.pt"), ("start=a.pt",), ("=a.pt",), ("a b=a.pt",)):
        with pytest.raises(click.UsageError, match="--checkpoint"):
            shipped.parse_checkpoints(bad)


def test_installing_the_start_gives_the_calibrated_keypoints(tmp_path):
    from hybridpoint.eval.base import ALIKED_FLOOR
    from hybridpoint.models import HybridPoint
    from hybridpoint.models.aliked.model import HybridAliked

    cal = tmp_path / "calibration.json"
    cal.write_text(json.dumps({"methods": {"start": entry(0.3, variant="start@1.5", scale=1.5, threshold=0.15)}}))
    dest = shipped.install_model(None, cal, "start", dest=tmp_path / "w" / "model.pt")
    assert sorted(p.name for p in dest.parent.iterdir()) == ["model.pt"]  # no temporary left
    again = shipped.install_model(None, cal, "start", dest=tmp_path / "again" / "other-name.pt")
    assert again.read_bytes() == dest.read_bytes()  # a rerun writes the same bytes, whatever the file's name
    model = HybridPoint.load(dest)
    inf = model.inference
    assert (inf.fisheye_scale, inf.threshold, inf.min_score) == (1.5, ALIKED_FLOOR, 0.15)
    d = torch.load(dest, map_location="cpu", weights_only=True)
    assert d["calibration"]["calibration_sha256"] == hashlib.sha256(cal.read_bytes()).hexdigest()
    published = HybridAliked.published()
    for k, v in published.net.state_dict().items():  # the untrained weights, bit for bit
        assert torch.equal(v, model.net.state_dict()[k]), k

    img = cv2.resize(
        cv2.imread(str(EX / "fisheye.png"), cv2.IMREAD_GRAYSCALE), (160, 160), interpolation=cv2.INTER_AREA
    )
    got = model.extract(img, fisheye=True, max_keypoints=None)
    published.inference = type(inf)(fisheye_scale=1.5)
    floor = published.extract(img, fisheye=True, max_keypoints=None, threshold=ALIKED_FLOOR)
    keep = floor["scores"] >= np.float32(0.15)
    assert 10 < keep.sum() < len(keep)  # the filter removes some points and keeps some
    np.testing.assert_array_equal(got["keypoints"], floor["keypoints"][keep])
    np.testing.assert_allclose(got["descriptors"], floor["descriptors"][keep], atol=1e-6)


def test_a_rectified_choice_is_not_installed(tmp_path):
    cal = tmp_path / "calibration.json"
    cal.write_text(json.dumps({"methods": {"start": entry(0.3, rect=True)}}))
    with pytest.raises(click.ClickException, match="rectified views"):
        shipped.install_model(None, cal, "start", dest=tmp_path / "model.pt")
    assert not (tmp_path / "model.pt").exists()
