"""sources.json travels from the raw inputs to the data card of the shards."""

from __future__ import annotations

import json
import shutil

import pytest
from helpers import datagen_exit

from datagen.cards import parse_front_matter
from datagen.provenance import read_sources
from hybridpoint.io import InputError


def test_cubemap_sources_reach_the_hybrid_card(tmp_path, repo_dir):
    cubes = tmp_path / "cubes"
    shutil.copytree(repo_dir / "data" / "cubemaps" / "hall", cubes / "hall")
    sources = [{"name": "my captures", "licence": "CC0", "url": "https://example.org"}]
    (cubes / "sources.json").write_text(json.dumps(sources))
    assert datagen_exit("cubemap2fisheye", str(cubes), str(tmp_path / "fe"), "--layout", "faces", "--size", "96") == 0
    assert read_sources(tmp_path / "fe") == sources
    assert (
        datagen_exit("sample-perspectives", str(tmp_path / "fe"), str(tmp_path / "set"), "--k", "1", "--size", "64")
        == 0
    )
    front = parse_front_matter((tmp_path / "set" / "DATACARD.md").read_text())
    assert front["sources"] == sources and front["licence"].startswith("CC0")


def test_no_sources_means_unknown_and_malformed_is_refused(tmp_path):
    assert read_sources(tmp_path) == []
    (tmp_path / "sources.json").write_text('{"name": "not a list"}')
    with pytest.raises(InputError, match="sources.json"):
        read_sources(tmp_path)
