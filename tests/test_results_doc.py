"""docs/results.md is the page of docs/results.json (pipelines.shipped_report), and the JSON
names the shipped weights: its ``shipped`` record's sha256 is that of
hybridpoint/weights/hybridpoint-aliked-n16.pt (or of that file without the size rule
pipelines.size_rule added after the test), and its label is a row of the test tables."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "docs" / "results.json"
WEIGHTS = REPO / "hybridpoint" / "weights" / "hybridpoint-aliked-n16.pt"


def test_the_summary_names_the_shipped_file():
    summary = json.loads(RESULTS.read_text())
    shipped = summary["shipped"]
    assert shipped["file"] == str(WEIGHTS.relative_to(REPO))
    data = WEIGHTS.read_bytes()
    if hashlib.sha256(data).hexdigest() != shipped["sha256"]:
        # the tested file with the size rule added (pipelines.size_rule --install): without its
        # rule and record it is, byte for byte, the file the test scored
        from hybridpoint.models import read_checkpoint
        from hybridpoint.models.checkpoint import checkpoint_bytes
        from pipelines.size_rule import without_size_rule

        ck = read_checkpoint(WEIGHTS)
        assert ck["size_rule"]["base_sha256"] == shipped["sha256"]
        assert hashlib.sha256(checkpoint_bytes(without_size_rule(ck))).hexdigest() == shipped["sha256"]
        assert [list(p) for p in ck["inference"]["fisheye_scales"]] == ck["size_rule"]["rule"]
    assert shipped["label"] in summary["all"]  # the test rows of what ships
    assert summary["headline"]["ours"] in summary["all"]


def test_the_page_is_the_summary_s():
    from pipelines.shipped_report import main

    assert main(["--check"]) == 0
