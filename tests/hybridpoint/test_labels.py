"""Label files (design.md "Pseudo-labels"): layout, padding, refusal of a foreign shard."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from hybridpoint.io import InputError
from hybridpoint.shards import ShardSet, generate_set, read_index
from hybridpoint.training.labels import LabelReader, check_labels, pad_keypoints, read_label_info, write_labels


def test_pad_keypoints_sorts_by_score_and_pads_with_nan():
    rng = np.random.default_rng(0)
    kp = rng.random((7, 2)) * 30
    sc = rng.random(7)
    out = pad_keypoints(kp, sc, 10)
    assert out.shape == (10, 3) and out.dtype == np.float32
    order = sorted(range(7), key=lambda i: -sc[i])  # brute-force reference
    np.testing.assert_allclose(out[:7, :2], kp[order], rtol=1e-6)
    np.testing.assert_allclose(out[:7, 2], sc[order], rtol=1e-6)
    assert np.isnan(out[7:]).all()
    top = pad_keypoints(kp, sc, 3)
    np.testing.assert_allclose(top[:, 2], np.sort(sc)[::-1][:3], rtol=1e-6)


def test_write_read_round_trip_and_layout(tmp_path):
    fe = np.full((2, 4, 3), np.nan, np.float32)
    fe[0, 0] = (1.0, 2.0, 0.5)
    pv = np.full((2, 3, 4, 3), np.nan, np.float32)
    pv[1, 2, 0] = (3.0, 4.0, 0.25)
    path = write_labels(
        tmp_path / "shard-00000.h5",
        "hybrid",
        {"fisheye/keypoints": fe, "perspective/keypoints": pv},
        "ab" * 32,
        "cd" * 32,
        {"num_homographies": 3},
    )
    with h5py.File(path, "r") as f:  # the layout read with plain h5py, as other tools would
        assert f.attrs["format"] == "hybridpoint-labels" and f.attrs["kind"] == "hybrid" and f.attrs["count"] == 2
        assert f.attrs["source_sha256"] == "ab" * 32 and f.attrs["detector"] == "cd" * 32
        np.testing.assert_array_equal(f["fisheye/keypoints"][()], fe)
        assert f["perspective/keypoints"].shape == (2, 3, 4, 3) and f["perspective/keypoints"].dtype == np.float32
    info = read_label_info(path)
    assert info.config == {"num_homographies": 3} and info.count == 2
    r = LabelReader(path, "ab" * 32, "hybrid", 2)
    np.testing.assert_array_equal(r.sample(1)["perspective/keypoints"], pv[1])
    with pytest.raises(IndexError):
        r.sample(2)
    r.close()
    assert [p.name for p in tmp_path.iterdir()] == ["shard-00000.h5"]  # no temporary left behind


def test_bad_arrays_leave_nothing_behind(tmp_path):
    with pytest.raises(ValueError):
        write_labels(tmp_path / "x.h5", "images", {"keypoints": np.zeros((2, 4, 2), np.float32)}, "a", "b", {})
    with pytest.raises(InputError, match="shapes"):
        write_labels(tmp_path / "y.h5", "shapes", {"keypoints": np.zeros((2, 4, 3), np.float32)}, "a", "b", {})
    assert list(tmp_path.iterdir()) == []


def test_a_mismatched_source_sha256_is_refused(tmp_path):
    set_dir = tmp_path / "set"

    def sample(i):
        return {"image": np.full((16, 16), i, np.uint8), "source/id": f"s{i}"}

    generate_set(set_dir, "images", 4, sample, {"t": 1}, samples_per_shard=2)
    entries = read_index(set_dir)["shards"]
    labels = tmp_path / "set" / "labels" / "l"
    kp = np.zeros((2, 5, 3), np.float32)
    # shard 1's file carries shard 0's digest: labels of the wrong images
    write_labels(labels / entries[0]["name"], "images", {"keypoints": kp}, entries[0]["sha256"], "d", {})
    write_labels(labels / entries[1]["name"], "images", {"keypoints": kp}, entries[0]["sha256"], "d", {})
    check_labels(labels / entries[0]["name"], entries[0]["sha256"], "images", 2)
    with pytest.raises(InputError, match="sha256"):
        check_labels(labels / entries[1]["name"], entries[1]["sha256"])
    with pytest.raises(InputError, match="sha256"):
        LabelReader(labels / entries[1]["name"], entries[1]["sha256"], "images")
    with pytest.raises(InputError, match="2 samples"):
        check_labels(labels / entries[0]["name"], entries[0]["sha256"], "images", 3)
    # the shard reader the trainer uses refuses it too (when opened or when read)
    with pytest.raises(InputError, match="source_sha256"):
        ShardSet(set_dir, labels=labels).sample(2)
    write_labels(labels / entries[1]["name"], "images", {"keypoints": kp}, entries[1]["sha256"], "d", {})
    assert ShardSet(set_dir, labels=labels).sample(3)["labels/keypoints"].shape == (5, 3)


def test_not_a_label_file(tmp_path):
    p = tmp_path / "junk.h5"
    p.write_bytes(b"not hdf5")
    with pytest.raises(InputError, match="not a readable HDF5"):
        read_label_info(p)
    with pytest.raises(InputError, match="not found"):
        read_label_info(tmp_path / "missing.h5")
