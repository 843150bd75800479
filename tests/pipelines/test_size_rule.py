"""pipelines.size_rule: the protocol's rule at the checkpoint's threshold, worked by hand on
made-up calibration rows; the installed file less its rule is the file it was; its command
line (the run on real sets is in test_pipelines.py's shipped-recipe soak test)."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from hybridpoint.io import InputError
from hybridpoint.models import HybridPoint, read_checkpoint
from hybridpoint.models.aliked.model import HybridAliked, InferenceConfig
from hybridpoint.models.aliked.net import AlikedNet
from hybridpoint.models.checkpoint import checkpoint_bytes
from pipelines import size_rule

REPO = Path(__file__).resolve().parents[2]


def row(scale, threshold, mms, correct):
    return {"variant": f"ours@{scale:g}", "scale": scale, "threshold": threshold, "mms@3": mms, "correct@3": correct}


def calibration(rows, floor):
    return {"methods": {"ours": {"table": rows}}, "reference": {"floor": floor}}


def test_the_scale_is_the_protocol_rule_on_the_rows_at_the_threshold():
    rows = [
        row(1.0, 0.1, 0.30, 50.0),
        row(1.5, 0.1, 0.41, 45.0),
        row(2.0, 0.1, 0.45, 20.0),  # the best MMS@3 at 0.1, but under the floor
        row(1.0, 0.2, 0.60, 90.0),  # another threshold: never read
        row(1.5, None, 0.70, 99.0),
    ]
    pick = size_rule.choose_scale(calibration(rows, floor=30.0), "ours", 0.1)
    assert pick["chosen"]["scale"] == 1.5 and len(pick["rows"]) == 3
    # none reaches the floor: the most correct matches
    assert size_rule.choose_scale(calibration(rows, floor=80.0), "ours", 0.1)["chosen"]["scale"] == 1.0
    # a tie on MMS@3: the smaller scale
    tie = [row(2.0, 0.1, 0.4, 40.0), row(1.5, 0.1, 0.4, 40.0)]
    assert size_rule.choose_scale(calibration(tie, floor=10.0), "ours", 0.1)["chosen"]["scale"] == 1.5
    with pytest.raises(InputError, match="not on the calibration's grid"):  # one line, exit 2
        size_rule.choose_scale(calibration(rows, floor=1.0), "ours", 0.15)


def test_the_checkpoint_threshold_is_its_calibrated_one():
    assert size_rule.checkpoint_threshold({"min_score": 0.1, "threshold": 0.001}) == 0.1
    assert size_rule.checkpoint_threshold({"min_score": 0.0, "threshold": 0.2}) == 0.2


@pytest.mark.parametrize("old_format", [False, True], ids=["with-empty-points", "before-the-field"])
def test_without_the_rule_the_file_is_the_file_it_was(tmp_path, old_format):
    """An install's additions taken away give the original bytes, for a file written with the
    (empty) ``fisheye_scales`` field and for one written before it (as the tested shipped
    file was); the shipped file's record names the file before its rule."""
    torch.manual_seed(0)
    path = tmp_path / "m.pt"
    HybridAliked(AlikedNet("aliked-t16"), InferenceConfig(fisheye_scale=2.0, min_score=0.1)).save(path)
    base = read_checkpoint(path)
    if old_format:
        base["inference"] = {k: v for k, v in base["inference"].items() if k != "fisheye_scales"}
    before = checkpoint_bytes(base)
    ck = size_rule.with_size_rule(base, {"rule": [[320, 2.0], [640, 1.0]]})
    assert ck["inference"]["fisheye_scales"] == ((320, 2.0), (640, 1.0)) and checkpoint_bytes(ck) != before
    (tmp_path / "r.pt").write_bytes(checkpoint_bytes(ck))
    loaded = HybridPoint.load(tmp_path / "r.pt")
    assert loaded.inference.fisheye_scale_at(500, 500) == 1.0 and loaded.inference.fisheye_scale_at(300, 1) == 2.0
    assert checkpoint_bytes(size_rule.without_size_rule(read_checkpoint(tmp_path / "r.pt"))) == before
    assert size_rule.without_size_rule(base) is base  # no rule: itself
    shipped = read_checkpoint(REPO / "hybridpoint" / "weights" / "hybridpoint-aliked-n16.pt")
    if "size_rule" in shipped:
        base_sha = hashlib.sha256(checkpoint_bytes(size_rule.without_size_rule(shipped))).hexdigest()
        assert shipped["size_rule"]["base_sha256"] == base_sha
        assert HybridPoint.load().inference.fisheye_scales == tuple(tuple(p) for p in shipped["size_rule"]["rule"])


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "pipelines.size_rule", *map(str, args)], cwd=REPO, capture_output=True, text=True
    )


def test_help_has_an_example_and_bad_input_is_one_line_exit_2(tmp_path):
    r = _cli("--help")
    assert r.returncode == 0 and "python -m pipelines.size_rule --out runs/shipped" in r.stdout
    r = _cli("--out", tmp_path)  # no validation sets
    assert r.returncode == 2 and "no h-val-* sets" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = _cli("--out", tmp_path, "--sizes", "320,abc")
    assert r.returncode == 2 and "--sizes" in r.stderr
