"""Shared test fixtures: where the real data lies, and small helpers."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# CI and sessions lay shared/ beside the clone; HYBRIDPOINT_SHARED overrides.
SHARED = Path(os.environ.get("HYBRIDPOINT_SHARED", REPO.parent / "shared"))
# Demo data copied into the repository (licence and card beside it).
SAMPLE_DATA = REPO / "data"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"shared data not found at {SHARED}")
    return SHARED


@pytest.fixture(scope="session")
def repo_dir() -> Path:
    return REPO
