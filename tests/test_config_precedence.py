"""One config path for every command (issue 10): dataclass defaults, then --config FILE,
then only the flags the user gave (hybridpoint.config.resolve).

Per command that takes --config: a file sets values, the command line gives some of them
again (one of them equal to the dataclass default, which still counts as given), and the
config the command records in its output shows the flag's value where a flag was given
and the file's value where none was. kitti360's case is in tests/datagen/test_kitti360.py
(it needs that file's fake KITTI-360 tree).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers import datagen_exit

REPO = Path(__file__).resolve().parents[1]


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def cli_exit(main, *args) -> int:
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    return e.value.code


@pytest.fixture(scope="module")
def fisheye(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("precedence") / "fe"
    code = datagen_exit(
        "cubemap2fisheye", REPO / "data" / "cubemaps" / "hall", out, "--layout", "faces", "--size", "48", "--fov", "185"
    )
    assert code == 0
    return out


@pytest.fixture(scope="module")
def hybrid(fisheye, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("precedence") / "hybrid"
    assert datagen_exit("sample-perspectives", fisheye, out, "--k", "2", "--size", "32") == 0
    return out


@pytest.fixture(scope="module")
def shapes(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("precedence") / "shapes"
    assert datagen_exit("synthetic-shapes", out, "--count", "4", "--size", "64") == 0
    return out


def test_cubemap2fisheye(tmp_path):
    cfg_file = write(tmp_path / "c.toml", "seed = 11\nrotations = 1\nmax_tilt_deg = 30.0\nmax_roll_deg = 10.0\n")
    out = tmp_path / "fe"
    code = datagen_exit(
        "cubemap2fisheye",
        REPO / "data" / "cubemaps" / "hall",
        out,
        "--layout",
        "faces",
        "--size",
        "32",
        "--config",
        cfg_file,
        "--seed",
        "2",
        "--max-roll",
        "0",  # the default value, given: beats the file's 10
    )
    assert code == 0
    cfg = json.loads((out / "cubemap2fisheye.json").read_text())["config"]
    assert (cfg["seed"], cfg["max_roll_deg"]) == (2, 0.0)  # the flags
    assert (cfg["rotations"], cfg["max_tilt_deg"]) == (1, 30.0)  # the file: no flag given
    assert cfg["png_compression"] == 3  # the default: neither


def test_sample_perspectives(fisheye, tmp_path):
    cfg_file = write(
        tmp_path / "p.toml",
        "k = 4\nseed = 9\nmax_images = 1\nsize = [40, 40]\n[homography]\nsize = [40, 40]\nmax_tries = 300\n",
    )
    out = tmp_path / "h"
    code = datagen_exit(
        "sample-perspectives", fisheye, out, "--config", cfg_file, "--k", "2", "--size", "32", "--seed", "0"
    )
    assert code == 0
    cfg = json.loads((out / "index.json").read_text())["config"]["perspectives"]
    assert (cfg["k"], cfg["seed"], cfg["size"], cfg["homography"]["size"]) == (2, 0, [32, 32], [32, 32])
    assert (cfg["max_images"], cfg["homography"]["max_tries"]) == (1, 300)


def test_synthetic_shapes(tmp_path):
    cfg_file = write(tmp_path / "s.toml", "seed = 4\nwidth = 40\nheight = 40\nmin_contrast = 45\nclean = true\n")
    out = tmp_path / "s"
    code = datagen_exit("synthetic-shapes", out, "--count", "2", "--config", cfg_file, "--seed", "0", "--size", "32")
    assert code == 0
    cfg = json.loads((out / "index.json").read_text())["config"]["shapes"]
    assert (cfg["seed"], cfg["width"], cfg["height"]) == (0, 32, 32)
    assert (cfg["min_contrast"], cfg["clean"]) == (45, True)


def test_hybrid_train(shapes, tmp_path):
    from hybridpoint.cli.train import main

    cfg_file = write(
        tmp_path / "t.toml",
        'model = "tiny"\nsteps = 5\nseed = 3\nlog_every = 1\ndevice = "cpu"\n[data]\nbatch_size = 2\nworkers = 0\n',
    )
    out = tmp_path / "run"
    assert cli_exit(main, "--shards", shapes, "--config", cfg_file, "--steps", "1", "--seed", "0", "--out", out) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert (cfg["steps"], cfg["seed"], cfg["data"]["shards"]) == (1, 0, [str(shapes)])
    assert (cfg["model"], cfg["data"]["batch_size"], cfg["data"]["workers"]) == ("tiny", 2, 0)


def test_hybrid_train_label(hybrid, tmp_path):
    from hybridpoint.cli.train import main
    from hybridpoint.models import HybridPoint, build_model
    from hybridpoint.training.labels import label_path, read_label_info

    ckpt = tmp_path / "det.pt"
    HybridPoint(build_model("tiny").eval()).save(ckpt)
    cfg_file = write(tmp_path / "a.toml", 'num_homographies = 5\nseed = 7\nimages_per_batch = 1\ndevice = "cpu"\n')
    out = tmp_path / "labels"
    args = ("label", hybrid, "--checkpoint", ckpt, "--out", out, "--config", cfg_file)
    assert cli_exit(main, *args, "--num-homographies", "2", "--seed", "0") == 0
    shard = json.loads((hybrid / "index.json").read_text())["shards"][0]["name"]
    cfg = read_label_info(label_path(out, shard)).config
    assert (cfg["num_homographies"], cfg["seed"]) == (2, 0)
    assert (cfg["images_per_batch"], cfg["device"]) == (1, "cpu")


def test_hybrid_train_finetune(hybrid, tmp_path, monkeypatch):
    import hybridpoint.training.finetune as ft
    from hybridpoint.cli.train import main

    seen = {}

    def fake_finetune(cfg, out, resume=False):  # the config the command resolved, not a training run
        seen["cfg"] = cfg
        return Path(out) / "checkpoint.pt"

    monkeypatch.setattr(ft, "finetune", fake_finetune)
    cfg_file = write(tmp_path / "f.toml", 'steps = 50\nlr = 0.001\nseed = 3\nvariant = "aliked-t16"\n')
    args = ("finetune", "--shards", hybrid, "--config", cfg_file, "--out", tmp_path / "ft")
    assert cli_exit(main, *args, "--steps", "2", "--seed", "0") == 0
    cfg = seen["cfg"]
    assert (cfg.steps, cfg.seed, cfg.shards) == (2, 0, [str(hybrid)])
    assert (cfg.lr, cfg.variant) == (0.001, "aliked-t16")


def test_hybrid_eval(hybrid, tmp_path):
    from hybridpoint.cli.evaluate import main

    cfg_file = write(tmp_path / "e.toml", "max_fisheye = 50\nlimit = 1\nfigures = 0\n[method]\nbatch_size = 2\n")
    out = tmp_path / "eval"
    args = (hybrid, "--methods", "sift", "--config", cfg_file, "--out", out)
    assert cli_exit(main, *args, "--max-fisheye", "20", "--batch-size", "8") == 0
    cfg = json.loads((out / "results.json").read_text())["config"]
    assert (cfg["max_fisheye"], cfg["method"]["batch_size"], cfg["methods"]) == (20, 8, "sift")
    assert (cfg["limit"], cfg["figures"]) == (1, 0)


def test_unknown_file_keys_and_bad_values_are_refused_after_the_merge(tmp_path, capsys):
    out = tmp_path / "s"
    bad = write(tmp_path / "bad.toml", "sed = 4\n")
    assert datagen_exit("synthetic-shapes", out, "--count", "2", "--config", bad) == 2
    assert "bad.toml: unknown key 'sed'" in capsys.readouterr().err
    # validation runs on the merged config: a bad value in the file that a flag replaces is fine
    fixed = write(tmp_path / "fixed.toml", "width = 8\nheight = 8\n")
    assert datagen_exit("synthetic-shapes", out, "--count", "2", "--config", fixed, "--size", "32") == 0
    assert not any(out.glob("*.tmp*"))
    # a value of the file that fails is reported with the file's name
    assert datagen_exit("synthetic-shapes", tmp_path / "s2", "--count", "2", "--config", fixed) == 2
    assert "fixed.toml: --size: images must be at least 32x32, got 8x8" in capsys.readouterr().err
