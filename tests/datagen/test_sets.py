"""`hybrid-datagen verify` / `merge-index` and the data cards (datagen/cards.py, data_cards/)."""

from __future__ import annotations

import functools
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from datagen.cards import parse_front_matter, set_statistics, write_card
from datagen.cli import main
from hybridpoint import shards as S

_REPO = str(Path(__file__).resolve().parents[2])
if _REPO not in sys.path:  # spawn workers import this module by name
    sys.path.insert(0, _REPO)

PARAM_LO = np.array([-0.3, 0.8, 0.8, -0.1, -0.1, -0.05, -0.05, -0.2, -0.2])
PARAM_HI = -PARAM_LO + np.array([0, 2.2, 2.2, 0, 0, 0, 0, 0, 0])  # a +-0.3, s in [0.8, 1.4] ...


def fake_hybrid(i: int, seed: int = 11, real_every: int = 0) -> dict:
    rng = np.random.default_rng([seed, i])
    model = "equidistant" if i % 3 else "pinhole"
    cam = {"model": model, "width": 16, "height": 16, "fx": 6.0, "fy": 6.0, "cx": 7.5, "cy": 7.5}
    if model == "equidistant":
        cam["fov_deg"] = 190.0
    k = 2
    params = rng.uniform(PARAM_LO, PARAM_HI, (k, 9))
    if real_every and i % real_every == 0:
        params[0] = np.nan
    K = np.tile(np.diag([rng.uniform(4, 6), 5.0, 1.0]), (k, 1, 1))
    return {
        "fisheye/image": rng.integers(0, 256, (16, 16), dtype=np.uint8),
        "fisheye/camera": json.dumps(cam),
        "perspective/image": rng.integers(0, 256, (k, 8, 8), dtype=np.uint8),
        "perspective/K": K,
        "perspective/H": np.tile(np.eye(3), (k, 1, 1)),
        "perspective/params": params,
        "source/id": f"loc{i % 4}",
    }


def fake_shapes(i: int, seed: int = 2) -> dict:
    rng = np.random.default_rng([seed, i])
    n = int(rng.integers(1, 9))
    return {
        "image": rng.integers(0, 256, (16, 16), dtype=np.uint8),
        "keypoints": rng.uniform(0, 15, (n, 2)).astype(np.float32),
        "source/id": f"s{i}",
    }


CONFIG = {"seed": 11, "k": 2}
FACTS = {
    "name": "test set",
    "sources": [{"name": "unit test", "licence": "MIT", "url": "https://example.org"}],
    "splits": {"split": "train", "by": "source location"},
}


def cli(argv, capsys) -> tuple[int, str]:
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in argv])
    out = capsys.readouterr()
    return e.value.code, out.out + out.err


def test_verify_exit_codes(tmp_path, capsys):
    d = tmp_path / "set"
    S.generate_set(d, "hybrid", 6, fake_hybrid, CONFIG, 2)
    code, out = cli(["verify", d], capsys)
    assert code == 0 and "ok (6 hybrid samples, 3 shards)" in out
    shard = d / "shard-00002.h5"
    b = bytearray(shard.read_bytes())
    b[len(b) // 3] ^= 0x55
    shard.write_bytes(bytes(b))
    code, out = cli(["verify", d], capsys)
    assert code == 1 and "shard-00002.h5: corrupt" in out and "shard-00001" not in out
    code, out = cli(["verify", tmp_path / "nowhere"], capsys)
    assert code == 2 and out.strip() == f"hybrid-datagen: error: {tmp_path / 'nowhere'}: not a folder"
    (tmp_path / "empty").mkdir()
    code, out = cli(["verify", tmp_path / "empty"], capsys)
    assert code == 1 and "index.json: missing" in out


def test_merge_index_cli(tmp_path, capsys):
    d = tmp_path / "arr"
    S.generate_set(d, "hybrid", 7, fake_hybrid, CONFIG, 2, shard_index=0, num_shards=3, card_facts=FACTS)
    code, out = cli(["merge-index", d], capsys)
    assert code == 2 and "slices [1, 2] of 3 have not finished" in out
    assert not (d / "index.json").exists() and not (d / "DATACARD.md").exists()
    for i in (1, 2):
        S.generate_set(d, "hybrid", 7, fake_hybrid, CONFIG, 2, shard_index=i, num_shards=3, card_facts=FACTS)
    (d / "shard-00003.h5").unlink()
    code, out = cli(["merge-index", d], capsys)
    assert code == 2 and "shard-00003.h5: missing; rerun slice 0 of 3" in out
    S.generate_set(d, "hybrid", 7, fake_hybrid, CONFIG, 2, shard_index=0, num_shards=3, card_facts=FACTS)
    code, out = cli(["merge-index", d], capsys)
    assert code == 0 and "7 hybrid samples in 4 shards" in out
    assert sorted(p.name for p in d.iterdir()) == ["DATACARD.md", "index.json"] + [S.shard_name(i) for i in range(4)]
    fm = parse_front_matter((d / "DATACARD.md").read_text())
    assert fm["dataset_name"] == "test set" and fm["sources"] == FACTS["sources"]  # facts survive the job array
    # the same set made by one process has the same card and index
    one = tmp_path / "one"
    S.generate_set(one, "hybrid", 7, fake_hybrid, CONFIG, 2, card_writer=write_card, card_facts=FACTS)
    assert (one / "DATACARD.md").read_bytes() == (d / "DATACARD.md").read_bytes()
    assert (one / "index.json").read_bytes() == (d / "index.json").read_bytes()


def test_card_facts_match_independent_statistics(tmp_path):
    d = tmp_path / "card"
    fn = functools.partial(fake_hybrid, real_every=4)
    S.generate_set(d, "hybrid", 9, fn, CONFIG, 4, card_writer=write_card, card_facts=FACTS)
    text = (d / "DATACARD.md").read_text()
    fm = parse_front_matter(text)
    samples = [fn(i) for i in range(9)]
    params = np.concatenate([s["perspective/params"] for s in samples])
    real = np.isnan(params).all(1)
    for j, name in enumerate(S.PARAM_NAMES):
        assert fm["parameter_ranges"][name] == [params[~real, j].min(), params[~real, j].max()]
        assert PARAM_LO[j] <= fm["parameter_ranges"][name][0] <= fm["parameter_ranges"][name][1] <= PARAM_HI[j]
    assert fm["real_rig_views"] == 3 and fm["synthetic_views"] == 15  # i = 0, 4, 8 have one real view
    assert fm["camera_models"] == {"equidistant": 6, "pinhole": 3}
    focal = np.concatenate([np.r_[s["perspective/K"][:, 0, 0], s["perspective/K"][:, 1, 1]] for s in samples])
    assert fm["focal_range"] == [focal.min(), focal.max()]
    raw_index = (d / "index.json").read_bytes()
    assert fm["index_sha256"] == hashlib.sha256(raw_index).hexdigest()
    canon = json.dumps(CONFIG, sort_keys=True, separators=(",", ":")).encode()
    assert fm["config_sha256"] == hashlib.sha256(canon).hexdigest()
    assert fm["count"] == 9 and fm["num_shards"] == 3 and fm["views_per_sample"] == 2
    assert fm["image_size"] == [16, 16] and fm["perspective_size"] == [8, 8] and fm["colour"] is False
    assert fm["bytes"] == sum(p.stat().st_size for p in d.glob("shard-*.h5"))
    assert fm["distinct_sources"] == 4 and fm["seeds"] == 11 and fm["licence"] is None
    assert fm["generator"].startswith("hybridpoint ")
    for section in (
        "## Summary",
        "## Intended uses",
        "## Out-of-scope uses",
        "## Structure",
        "## How it was made",
        "## Limitations",
        "## Citation",
    ):
        assert section in text
    assert "licence MIT" in text


def test_shapes_card_keypoint_counts(tmp_path):
    d = tmp_path / "shapes"
    S.generate_set(d, "shapes", 7, fake_shapes, {"seed": 2}, 3, card_writer=write_card)
    fm = parse_front_matter((d / "DATACARD.md").read_text())
    n = np.array([len(fake_shapes(i)["keypoints"]) for i in range(7)])
    assert fm["keypoints_per_image"] == {"min": int(n.min()), "mean": round(float(n.mean()), 3), "max": int(n.max())}
    assert "parameter_ranges" not in fm
    assert set_statistics(d, S.read_index(d))["count"] == 7


def test_unknown_card_fact_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="unknown keys"):
        S.generate_set(
            tmp_path / "x", "shapes", 2, fake_shapes, {}, 2, card_writer=write_card, card_facts={"licnce": "MIT"}
        )
    assert not (tmp_path / "x" / "index.json").exists()


TEMPLATE_KEYS = [
    "dataset_name",
    "format",
    "kind",
    "generator",
    "config_sha256",
    "index_sha256",
    "count",
    "image_size",
    "seeds",
    "licence",
    "sources",
]


@pytest.mark.parametrize(
    "name, count, kind",
    [("gtav-hybrid", 41280, "hybrid"), ("kitti360-hybrid", 16000, "hybrid"), ("synthetic-shapes", 2400000, "shapes")],
)
def test_hand_written_cards(repo_dir, name, count, kind):
    text = (repo_dir / "data_cards" / f"{name}.md").read_text()
    fm = parse_front_matter(text)
    assert all(k in fm for k in TEMPLATE_KEYS), sorted(set(TEMPLATE_KEYS) - set(fm))
    assert fm["count"] == count and fm["kind"] == kind
    assert fm["image_size"] == [320, 320]
    if kind == "hybrid":  # grayscale: paper section 6.1; the shapes' colour is not stated
        assert fm["views_per_sample"] == 5 and fm["colour"] is False
    assert "## Known and unknown" in text and "## Citation" in text
    template = parse_front_matter((repo_dir / "data_cards" / "TEMPLATE.md").read_text())
    assert set(fm) <= set(template)  # hand cards use the template's keys only


def test_paper_numbers_in_hand_cards(repo_dir):
    gtav = parse_front_matter((repo_dir / "data_cards" / "gtav-hybrid.md").read_text())
    assert gtav["splits"]["train"] == 30000 and gtav["splits"]["test"] == 600
    assert gtav["splits"]["train"] + gtav["splits"]["test"] + gtav["splits"]["unused"] == 41280
    kitti = parse_front_matter((repo_dir / "data_cards" / "kitti360-hybrid.md").read_text())
    assert kitti["splits"]["train"] + kitti["splits"]["held_out"] == 16000 and kitti["splits"]["test"] == 600
    assert kitti["licence"].startswith("CC BY-NC-SA 3.0")
    shapes = parse_front_matter((repo_dir / "data_cards" / "synthetic-shapes.md").read_text())
    assert shapes["count"] == 150_000 * 16
