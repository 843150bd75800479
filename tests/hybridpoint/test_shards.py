"""Shard format (design.md "Shard format, version 1"): writer, driver, resume, verify, readers.

The fake generators below are the independent reference: every array read back is
compared with a fresh call of the generator for that index.
"""

from __future__ import annotations

import functools
import hashlib
import json
import shutil
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from hybridpoint import shards as S
from hybridpoint.io import InputError

# Worker processes (spawn) import this module by name: make the repository importable
# whichever way pytest was started.
_REPO = str(Path(__file__).resolve().parents[2])
if _REPO not in sys.path:
    sys.path.insert(0, _REPO)

SIZE = 24


def fake_hybrid(i: int, seed: int = 7, k: int = 3, groups: bool = False) -> dict:
    rng = np.random.default_rng([seed, i])
    f = float(rng.uniform(5, 9))
    cam = {
        "model": "equidistant",
        "width": SIZE,
        "height": SIZE,
        "fx": f,
        "fy": f,
        "cx": (SIZE - 1) / 2,
        "cy": (SIZE - 1) / 2,
        "fov_deg": 185.0,
    }
    K = np.zeros((k, 3, 3))
    K[:, 0, 0] = K[:, 1, 1] = rng.uniform(4, 8, k)
    K[:, 0, 2] = K[:, 1, 2] = 5.5
    K[:, 2, 2] = 1
    s = {
        "fisheye/image": rng.integers(0, 256, (SIZE, SIZE), dtype=np.uint8),
        "fisheye/camera": json.dumps(cam),
        "perspective/image": rng.integers(0, 256, (k, 12, 12), dtype=np.uint8),
        "perspective/K": K,
        "perspective/H": np.eye(3) + rng.normal(0, 0.05, (k, 3, 3)),
        "perspective/params": rng.uniform(-1, 1, (k, 9)),
        "source/id": f"loc{i // 2:03d}",
    }
    if groups:
        s["source/group"] = ["easy", "hard"][i % 2]
    return s


def fake_images(i: int, seed: int = 3) -> dict:
    rng = np.random.default_rng([seed, i])
    return {"image": rng.integers(0, 256, (SIZE, SIZE + 8), dtype=np.uint8), "source/id": f"photo_é{i}"}


def fake_shapes(i: int, seed: int = 5) -> dict:
    rng = np.random.default_rng([seed, i])
    n = int(rng.integers(0, 6))  # zero keypoints happens too
    kp = rng.uniform(-0.5, SIZE - 0.5, (n, 2)).astype(np.float32)
    return {"image": rng.integers(0, 256, (SIZE, SIZE), dtype=np.uint8), "keypoints": kp, "source/id": f"s{i}"}


FAKES = {"hybrid": fake_hybrid, "images": fake_images, "shapes": fake_shapes}
CONFIG = {"seed": 7, "note": "test"}


def make(tmp: Path, kind: str = "hybrid", count: int = 10, sps: int = 3, **kw) -> Path:
    S.generate_set(tmp, kind, count, kw.pop("fn", FAKES[kind]), kw.pop("config", CONFIG), sps, **kw)
    return tmp


def files(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir()) if p.name != "DATACARD.md"}


def assert_sample_equal(kind: str, got: dict, want: dict) -> None:
    for k, v in want.items():
        if kind == "shapes" and k == "keypoints":
            np.testing.assert_array_equal(got[k], v)
            assert got["num_keypoints"] == len(v)
        elif isinstance(v, str):
            assert got[k] == v, k
        else:
            assert got[k].dtype == (np.uint8 if v.dtype == np.uint8 else np.float64), k
            np.testing.assert_array_equal(got[k], v, err_msg=k)


# -- planning -----------------------------------------------------------------------------


def test_plan_and_slices():
    assert S.plan_shards(10, 4) == [(0, 4), (4, 8), (8, 10)]
    assert S.plan_shards(8, 4) == [(0, 4), (4, 8)]
    assert S.shard_name(12) == "shard-00012.h5"
    assert S.slice_shards(7, 1, 3) == [1, 4]
    covered = sorted(i for r in range(3) for i in S.slice_shards(7, r, 3))
    assert covered == list(range(7))
    with pytest.raises(InputError):
        S.plan_shards(0, 4)
    with pytest.raises(InputError):
        S.slice_shards(7, 3, 3)


# -- round trip ---------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["hybrid", "images", "shapes"])
def test_roundtrip_every_array(tmp_path, kind):
    d = make(tmp_path / kind, kind, count=10, sps=4)
    idx = S.read_index(d)
    assert idx["count"] == 10 and [e["count"] for e in idx["shards"]] == [4, 4, 2]
    ss = S.ShardSet(d)
    assert len(ss) == 10 and ss.kind == kind and ss.config == CONFIG
    for i in range(10):
        got = ss.sample(i)
        assert got["index"] == i
        assert_sample_equal(kind, got, FAKES[kind](i))
    assert S.verify_set(d) == []


def test_groups_roundtrip(tmp_path):
    fn = functools.partial(fake_hybrid, groups=True)
    d = make(tmp_path / "g", fn=fn, count=5, sps=2)
    ds = S.HybridDataset(d, rank=0, world_size=1)
    assert [ds[i]["source/group"] for i in range(5)] == ["easy", "hard", "easy", "hard", "easy"]
    assert S.HybridDataset.camera(ds[3]).to_dict() == json.loads(fake_hybrid(3)["fisheye/camera"])
    assert S.verify_set(d) == []


def test_outside_reader_plain_h5py(tmp_path):
    """Open a shard as a tool outside the project would, by design.md's names only."""
    d = make(tmp_path / "s", count=5, sps=5)
    index = json.loads((d / "index.json").read_text())
    assert index["format"] == "hybridpoint-shards" and index["version"] == 1 and index["kind"] == "hybrid"
    assert set(index) >= {"format", "version", "kind", "count", "shards", "config", "created_by"}
    entry = index["shards"][0]
    path = d / entry["name"]
    assert hashlib.sha256(path.read_bytes()).hexdigest() == entry["sha256"]
    assert path.stat().st_size == entry["bytes"]
    with h5py.File(path, "r") as f:
        assert f.attrs["format"] == "hybridpoint-shard" and f.attrs["version"] == 1
        assert f.attrs["kind"] == "hybrid" and f.attrs["count"] == 5
        assert json.loads(f.attrs["config"]) == CONFIG
        k = 3
        shapes = {
            "fisheye/image": (5, SIZE, SIZE),
            "fisheye/camera": (5,),
            "perspective/image": (5, k, 12, 12),
            "perspective/K": (5, k, 3, 3),
            "perspective/H": (5, k, 3, 3),
            "perspective/params": (5, k, 9),
            "source/id": (5,),
        }
        for name, shape in shapes.items():
            ds = f[name]
            assert ds.shape == shape, name
            assert ds.chunks == (1,) + shape[1:], name
            assert ds.compression == "gzip", name
        assert f["fisheye/image"].dtype == np.uint8 and f["perspective/image"].dtype == np.uint8
        for name in ("perspective/K", "perspective/H", "perspective/params"):
            assert f[name].dtype == np.float64
        assert h5py.check_string_dtype(f["source/id"].dtype).encoding == "utf-8"
        raw = f["fisheye/camera"][2]
        assert isinstance(raw, bytes) and json.loads(raw.decode("utf-8")) == json.loads(
            fake_hybrid(2)["fisheye/camera"]
        )
        np.testing.assert_array_equal(f["perspective/H"][4], fake_hybrid(4)["perspective/H"])


def test_shapes_padding_in_file(tmp_path):
    d = make(tmp_path / "sh", "shapes", count=6, sps=6)
    n = [len(fake_shapes(i)["keypoints"]) for i in range(6)]
    with h5py.File(d / "shard-00000.h5", "r") as f:
        kp, num = f["keypoints"][()], f["num_keypoints"][()]
    assert kp.dtype == np.float32 and num.dtype == np.int32
    assert kp.shape == (6, max(n), 2) and list(num) == n
    for i in range(6):
        assert np.isnan(kp[i, n[i] :]).all() and np.isfinite(kp[i, : n[i]]).all()


def test_write_shard_has_no_timestamps(tmp_path):
    import time

    cols = S.stack_samples("hybrid", [fake_hybrid(i) for i in range(2)])
    a = S.write_shard(tmp_path / "a.h5", "hybrid", cols, CONFIG)
    time.sleep(1.1)  # HDF5 object times have one-second resolution
    b = S.write_shard(tmp_path / "b.h5", "hybrid", cols, CONFIG)
    assert a["sha256"] == b["sha256"] == hashlib.sha256((tmp_path / "b.h5").read_bytes()).hexdigest()
    assert a["name"] == "a.h5" and a["count"] == 2 and a["bytes"] == (tmp_path / "a.h5").stat().st_size
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.h5", "b.h5"]  # no temporaries left


def test_write_shard_rejects_bad_columns(tmp_path):
    cols = S.stack_samples("images", [fake_images(0), fake_images(1)])
    bad = dict(cols, image=cols["image"].astype(np.float32))
    with pytest.raises(ValueError, match="uint8"):
        S.write_shard(tmp_path / "a.h5", "images", bad, {})
    with pytest.raises(ValueError, match="missing"):
        S.write_shard(tmp_path / "a.h5", "images", {"image": cols["image"]}, {})
    with pytest.raises(ValueError, match="unknown"):
        S.stack_samples("images", [dict(fake_images(0), extra=1)])
    assert list(tmp_path.iterdir()) == []  # nothing half-written


# -- determinism, slicing, resume ----------------------------------------------------------------


def test_same_bytes_workers_and_job_array(tmp_path):
    from datagen.cards import write_card

    one = make(tmp_path / "w1", count=11, sps=2, workers=1, card_writer=write_card)
    two = make(tmp_path / "w2", count=11, sps=2, workers=2, card_writer=write_card)
    arr = tmp_path / "arr"
    for i in (1, 0):
        part = S.generate_set(
            arr, "hybrid", 11, fake_hybrid, CONFIG, 2, shard_index=i, num_shards=2, card_writer=write_card
        )
        assert part["format"] == "hybridpoint-shards-part" and [e["name"] for e in part["shards"]] == [
            S.shard_name(j) for j in range(i, 6, 2)
        ]
    assert not (arr / "index.json").exists()
    assert sorted(p.name for p in arr.glob("shard-*.h5")) == [S.shard_name(i) for i in range(6)]
    S.merge_index(arr, card_writer=write_card)
    ref = files(one)
    assert len(ref) == 7  # 6 shards + index.json
    assert files(two) == ref
    assert files(arr) == ref  # part files removed after the merge
    card = (one / "DATACARD.md").read_bytes()
    assert (two / "DATACARD.md").read_bytes() == card == (arr / "DATACARD.md").read_bytes()


_CALLS: list[int] = []


def counting_hybrid(i: int) -> dict:
    _CALLS.append(i)
    return fake_hybrid(i)


def test_resume_after_interruption(tmp_path):
    d = make(tmp_path / "r", count=10, sps=3)
    ref = files(d)
    (d / "shard-00001.h5").unlink()
    (d / "index.json").unlink()
    leftover = d / ".shard-00001.abcd1234.tmp.h5"
    leftover.write_bytes(b"half a shard")
    _CALLS.clear()
    make(d, count=10, sps=3, fn=counting_hybrid)
    assert _CALLS == [3, 4, 5]  # only the missing shard was made again
    assert not leftover.exists()
    assert files(d) == ref


def test_rerun_complete_set_is_noop_and_other_config_refused(tmp_path):
    d = make(tmp_path / "c", count=4, sps=2)
    ref = files(d)
    _CALLS.clear()
    make(d, count=4, sps=2, fn=counting_hybrid)
    assert _CALLS == [] and files(d) == ref
    with pytest.raises(InputError, match="different set"):
        make(d, count=4, sps=2, config={"seed": 8})
    (d / "index.json").unlink()
    with pytest.raises(InputError, match="different config"):
        make(d, count=4, sps=2, config={"seed": 8})


def test_worker_error_propagates(tmp_path):
    with pytest.raises(ValueError, match="uint8"):
        make(tmp_path / "e", "images", count=4, sps=2, workers=2, fn=bad_images)
    assert not (tmp_path / "e").exists()  # nothing left behind


def bad_images(i: int) -> dict:
    return {"image": np.zeros((4, 4), np.float32), "source/id": "x"}


# -- verify -----------------------------------------------------------------------------------


def _flip(path: Path, offset: int) -> None:
    b = bytearray(path.read_bytes())
    b[offset] ^= 0xFF
    path.write_bytes(bytes(b))


def test_verify_names_corrupt_and_truncated_shards(tmp_path):
    d = make(tmp_path / "v", count=10, sps=3)
    s1, s2 = d / "shard-00001.h5", d / "shard-00002.h5"
    _flip(s1, s1.stat().st_size // 2)
    s2.write_bytes(s2.read_bytes()[:-100])
    problems = S.verify_set(d)
    assert len(problems) == 2
    assert "shard-00001.h5" in problems[0] and "corrupt" in problems[0]
    assert "shard-00002.h5" in problems[1] and "truncated" in problems[1]
    (d / "shard-00003.h5").unlink()
    assert any("shard-00003.h5: missing" in p for p in S.verify_set(d))


def singular_hybrid(i: int) -> dict:
    s = fake_hybrid(i)
    if i == 1:
        s["perspective/H"][2] = np.array([[1, 2, 3], [2, 4, 6], [0, 0, 1.0]])  # rank 2
    if i == 2:
        cam = json.loads(s["fisheye/camera"])
        cam["width"] = SIZE * 2
        s["fisheye/camera"] = json.dumps(cam)
    return s


def outside_shapes(i: int) -> dict:
    s = fake_shapes(i)
    s["keypoints"] = np.array([[3.0, 4.0], [SIZE + 1.0, 2.0]], np.float32)
    return s


def test_verify_value_sanity(tmp_path):
    d = make(tmp_path / "h", count=4, sps=4, fn=singular_hybrid)
    problems = S.verify_set(d)
    assert any("perspective/H[1]: singular" in p for p in problems), problems
    assert any("fisheye/camera[2]" in p and "48x24" in p for p in problems), problems
    d = make(tmp_path / "k", "shapes", count=2, sps=2, fn=outside_shapes)
    assert any("keypoints: points outside" in p for p in S.verify_set(d))


def mixed_size_images(i: int) -> dict:
    s = fake_images(i)
    if i >= 2:
        s["image"] = s["image"][:, :-4]
    return s


def test_verify_layout_differs_between_shards(tmp_path):
    d = make(tmp_path / "m", "images", count=4, sps=2, fn=mixed_size_images)
    problems = S.verify_set(d)
    assert len(problems) == 1 and "shard-00001.h5: dataset shapes" in problems[0] and "shard-00000.h5" in problems[0]


def test_verify_schema_problems(tmp_path):
    d = make(tmp_path / "s", "images", count=2, sps=2)
    path = d / "shard-00000.h5"
    with h5py.File(path, "a") as f:  # an unchunked extra dataset, then fix up the index
        f.create_dataset("extra", data=np.zeros(2))
    idx = json.loads((d / "index.json").read_text())
    idx["shards"][0].update(bytes=path.stat().st_size, sha256=hashlib.sha256(path.read_bytes()).hexdigest())
    (d / "index.json").write_text(json.dumps(idx))
    assert S.verify_set(d) == [f"{path}: unexpected dataset extra"]


# -- readers ----------------------------------------------------------------------------------


def test_shardset_refuses_bad_sets(tmp_path):
    d = make(tmp_path / "b", count=6, sps=2)
    with pytest.raises(InputError, match="ImageDataset reads 'images' sets"):
        S.ImageDataset(d, rank=0, world_size=1)
    idx = json.loads((d / "index.json").read_text())
    bad = dict(idx, count=7)
    (d / "index.json").write_text(json.dumps(bad))
    with pytest.raises(InputError, match="sum of the shard counts"):
        S.ShardSet(d)
    bad = json.loads(json.dumps(idx))
    bad["shards"][1]["sha256"] = "0" * 64
    (d / "index.json").write_text(json.dumps(bad))
    with pytest.raises(InputError, match="shard-00001.h5: sha256"):
        S.ShardSet(d)
    with pytest.raises(InputError, match="shard-00001.h5: sha256"):
        S.HybridDataset(d, rank=0, world_size=1)
    lazy = S.ShardSet(d, digests="lazy")  # opens, refuses at the first read of that shard
    lazy.sample(0)
    with pytest.raises(InputError, match="shard-00001.h5: sha256"):
        lazy.sample(2)
    assert S.ShardSet(d, digests="size").sample(2)["index"] == 2
    (d / "index.json").unlink()
    with pytest.raises(InputError, match="index.json: missing"):
        S.ShardSet(d)


def test_rank_split_disjoint_and_covering(tmp_path):
    d = make(tmp_path / "rk", count=10, sps=3)  # shards of 3, 3, 3, 1
    seen = []
    lens = []
    for r in range(3):
        ds = S.HybridDataset(d, rank=r, world_size=3)
        lens.append(len(ds))
        seen += [ds[i]["index"] for i in range(len(ds))]
        for i in range(len(ds)):
            assert_sample_equal("hybrid", ds[i], fake_hybrid(ds[i]["index"]))
    assert lens == [4, 3, 3]
    assert sorted(seen) == list(range(10))
    assert [len(S.HybridDataset(d, rank=r, world_size=3, equal_length=True)) for r in range(3)] == [3, 3, 3]
    with pytest.raises(InputError, match="too few"):
        S.HybridDataset(d, rank=0, world_size=5)


def test_dataloader_workers_open_lazily(tmp_path):
    import torch

    d = make(tmp_path / "dl", "shapes", count=8, sps=2)
    ds = S.ShapesDataset(d, rank=0, world_size=1)
    ds[0]  # the parent holds an open handle now; workers must not use it
    loader = torch.utils.data.DataLoader(
        ds, batch_size=None, num_workers=2, collate_fn=_identity, multiprocessing_context="fork"
    )
    got = sorted((s["index"], s["source/id"]) for s in loader)
    assert got == [(i, f"s{i}") for i in range(8)]


def _identity(x):
    return x


def _write_labels(d: Path, out: Path, break_shard: int | None = None) -> None:
    idx = S.read_index(d)
    out.mkdir(parents=True)
    for j, e in enumerate(idx["shards"]):
        n = e["count"]
        kp = np.full((n, 4, 3), np.nan, np.float32)
        kp[:, 0] = [[j, 1.0, 0.5]]
        with h5py.File(out / e["name"], "w") as f:
            f.attrs["source_sha256"] = "f" * 64 if j == break_shard else e["sha256"]
            f.attrs["detector"] = "abc"
            f["fisheye/keypoints"] = kp
            f["perspective/keypoints"] = np.zeros((n, 3, 4, 3), np.float32)


def test_labels_joined_and_stale_labels_refused(tmp_path):
    d = make(tmp_path / "lb", count=5, sps=2)
    _write_labels(d, d / "labels" / "ha1")
    ds = S.HybridDataset(d, rank=0, world_size=1, labels="ha1")
    s = ds[3]  # shard 1
    assert s["labels/fisheye/keypoints"].shape == (4, 3)
    np.testing.assert_array_equal(s["labels/fisheye/keypoints"][0], [1, 1, 0.5])
    assert np.isnan(s["labels/fisheye/keypoints"][1:]).all()
    assert s["labels/perspective/keypoints"].shape == (3, 4, 3)
    _write_labels(d, tmp_path / "stale", break_shard=2)
    with pytest.raises(InputError, match="shard-00002.h5: source_sha256"):
        S.HybridDataset(d, rank=0, world_size=1, labels=tmp_path / "stale")
    # rank 1 of 2 reads only shard 1, whose labels are fine
    assert len(S.HybridDataset(d, rank=1, world_size=2, labels=tmp_path / "stale")) == 2
    shutil.rmtree(tmp_path / "stale")
    with pytest.raises(InputError, match="not found"):
        S.HybridDataset(d, rank=0, world_size=1, labels=tmp_path / "stale")


def test_import_does_not_import_torch():
    import subprocess

    code = "import sys, hybridpoint.shards; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=_REPO)
    assert out.stdout.strip() == "False"


# -- the kind registry ----------------------------------------------------------------------------


def test_registry_is_consistent():
    from hybridpoint.shards.verify import VALUE_CHECKS

    assert S.KINDS == ("hybrid", "images", "shapes") == tuple(S.SHARD_KINDS)
    for name, kind in S.SHARD_KINDS.items():
        assert kind.name == name
        cols = kind.all_columns
        assert kind.image in kind.columns and cols[kind.image].dtype == "uint8"
        assert "source/id" in kind.columns
        assert kind.views is None or kind.views in kind.columns
        for n, c in cols.items():
            assert c.dtype in ("uint8", "float64", "float32", "int32", "str"), n
            assert c.check is None or c.check in VALUE_CHECKS, n
            assert c.per_view is None or kind.views is not None, n
            assert c.ragged is None or cols[c.ragged.count].dtype == "int32", n
        assert S.schema(name) == {n: (c.dtype, c.ranks) for n, c in kind.columns.items()}
        cls = getattr(S, kind.dataset)
        assert cls.kind == name and cls.__module__ == "hybridpoint.shards.datasets"
        assert kind.mixin is None or issubclass(cls, kind.mixin)
    with pytest.raises(ValueError, match="unknown shard kind"):
        S.schema("nope")


def fake_pairs(i: int) -> dict:
    rng = np.random.default_rng([9, i])
    return {
        "left/image": rng.integers(0, 256, (SIZE, SIZE), dtype=np.uint8),
        "right/image": rng.integers(0, 256, (2, SIZE, SIZE), dtype=np.uint8),
        "right/H": np.eye(3) + rng.normal(0, 0.05, (2, 3, 3)),
        "corners": rng.uniform(0, SIZE - 1, (i % 3, 2)),
        "num_corners": i % 3,
        "source/id": f"p{i}",
    }


def test_a_new_kind_is_one_registry_entry(tmp_path, monkeypatch):
    """Writer, driver, verify and ShardSet work for a kind that exists only as an entry of SHARD_KINDS."""
    from hybridpoint.shards.format import Column, Ragged, ShardKind

    image = Column("uint8", (2, 3))
    toy = ShardKind(
        name="pairs",
        columns={
            "left/image": image,
            "right/image": Column("uint8", (3, 4)),
            "right/H": Column("float64", (3,), per_view=(3, 3), check="invertible"),
            "corners": Column("float32", (2,), ragged=Ragged(count="num_corners", item=(2,)), check="points"),
            "num_corners": Column("int32", (0,)),
            "source/id": Column("str", (0,), check="nonempty"),
        },
        image="left/image",
        views="right/image",
        dataset="PairsDataset",
        doc="``pairs`` sets: a test kind.",
    )
    monkeypatch.setitem(S.SHARD_KINDS, "pairs", toy)
    d = tmp_path / "p"
    S.generate_set(d, "pairs", 5, fake_pairs, CONFIG, 2)
    assert S.verify_set(d) == []
    ss = S.ShardSet(d, kind="pairs")
    for i in range(5):
        got, want = ss.sample(i), fake_pairs(i)
        np.testing.assert_array_equal(got["right/image"], want["right/image"])
        np.testing.assert_array_equal(got["right/H"], want["right/H"])
        np.testing.assert_array_equal(got["corners"], want["corners"].astype(np.float32))
        assert got["num_corners"] == i % 3 and got["source/id"] == f"p{i}"
    bad = dict(S.stack_samples("pairs", [fake_pairs(0)]), **{"right/H": np.zeros((1, 3, 3, 3))})
    with pytest.raises(ValueError, match=r"right/H: expected \(N, 2, 3, 3\)"):
        S.write_shard(tmp_path / "x.h5", "pairs", bad, {})
