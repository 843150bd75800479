"""docs/results.md is the page of docs/results.json (pipelines.shipped_report), and the JSON
names the shipped weights: its ``shipped`` record's sha256 is that of
hybridpoint/weights/hybridpoint-aliked-n16.pt, and its label is a row of the test tables."""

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
    assert shipped["sha256"] == hashlib.sha256(WEIGHTS.read_bytes()).hexdigest()
    assert shipped["label"] in summary["all"]  # the test rows of what ships
    assert summary["headline"]["ours"] in summary["all"]


def test_the_page_is_the_summary_s():
    from pipelines.shipped_report import main

    assert main(["--check"]) == 0
