"""Shared test fixtures: where the real data lies, and small helpers."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# The real fixtures the tests read, all inside the repository: the cube maps and
# calibrations in data/ (what users and the demo get too, licences beside them) and the
# few test-only files in tests/data/. ``shared_dir`` lays them out as one tree
# (data/cubemaps, data/calib, data/orientation), the layout the tests were written
# against; HYBRIDPOINT_SHARED points it at another tree of that layout instead.
SAMPLE_DATA = REPO / "data"
TEST_DATA = REPO / "tests" / "data"


@pytest.fixture(scope="session")
def shared_dir(tmp_path_factory) -> Path:
    if os.environ.get("HYBRIDPOINT_SHARED"):
        return Path(os.environ["HYBRIDPOINT_SHARED"])
    root = tmp_path_factory.mktemp("fixtures")
    (root / "data").mkdir()
    for name, src in (
        ("cubemaps", SAMPLE_DATA / "cubemaps"),
        ("calib", SAMPLE_DATA / "calib"),
        ("orientation", TEST_DATA / "orientation"),
    ):
        os.symlink(src, root / "data" / name)
    return root


@pytest.fixture(scope="session")
def repo_dir() -> Path:
    return REPO
