"""Training: overfitting a handful of samples, exact resume, NaN stop, data order, config and CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hybridpoint.config import merge
from hybridpoint.geometry.cameras import Equidistant
from hybridpoint.geometry.homography import HomographyConfig, sample_view
from hybridpoint.geometry.mapping import fisheye_to_perspective
from hybridpoint.geometry.warp import render_perspective
from hybridpoint.io import InputError
from hybridpoint.models.extractor import read_checkpoint
from hybridpoint.shards import generate_set, read_index
from hybridpoint.training.cells import EpochBatchSampler, TrainConfig, run_training, train
from hybridpoint.training.labels import pad_keypoints, write_labels
from hybridpoint.training.loop import NonFiniteLoss

CAMERA = Equidistant(width=64, height=64, fx=64 / np.pi, fy=64 / np.pi, cx=31.5, cy=31.5, fov_deg=180.0)
VIEWS = HomographyConfig(
    size=(32, 32),
    fov_deg=(60.0, 80.0),
    trans_x=(-0.3, 0.3),
    trans_y=(-0.3, 0.3),
    shear_x=(-0.1, 0.1),
    shear_y=(-0.1, 0.1),
)


def rectangles(rng, size: int, n: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A grey image with n filled rectangles and their corners (x, y) as keypoints."""
    img = np.full((size, size), 40, np.uint8)
    kps = []
    for _ in range(n):
        x0, y0 = rng.integers(2, size // 2, 2)
        x1, y1 = x0 + rng.integers(6, size // 2 - 2, 2)
        img[y0 : y1 + 1, x0 : x1 + 1] = rng.integers(110, 250)
        kps += [(x0, y0), (x1, y0), (x0, y1), (x1, y1)]
    return img, np.array(kps, np.float32)


def shapes_sample(i: int) -> dict:
    img, kps = rectangles(np.random.default_rng([11, i]), 32)
    return {"image": img, "keypoints": kps, "source/id": f"rect{i}"}


def hybrid_sample(i: int, k: int = 2) -> dict:
    rng = np.random.default_rng([12, i])
    fe, _ = rectangles(rng, 64, 5)
    fe = fe * CAMERA.valid_mask()
    Ks, Hs = zip(*[sample_view(rng, CAMERA, VIEWS)[:2] for _ in range(k)])
    views = np.stack([render_perspective(fe, CAMERA, K, H, VIEWS.size) for K, H in zip(Ks, Hs)])
    return {
        "fisheye/image": fe,
        "fisheye/camera": CAMERA.to_json(),
        "perspective/image": views,
        "perspective/K": np.stack(Ks),
        "perspective/H": np.stack(Hs),
        "perspective/params": np.full((k, 9), np.nan),
        "source/id": f"fe{i}",
    }


def write_hybrid_labels(set_dir, labels_dir, m: int = 64) -> None:
    """Labels: the fisheye rectangle corners, mapped into each view by the hybrid homography."""
    from hybridpoint.shards import ShardSet

    s = ShardSet(set_dir)
    start = 0
    for e in read_index(set_dir)["shards"]:
        fe_rows, pv_rows = [], []
        for i in range(start, start + e["count"]):
            smp = s.sample(i)
            _, kps = rectangles(np.random.default_rng([12, i]), 64, 5)
            kps = kps[CAMERA.valid_mask()[kps[:, 1].astype(int), kps[:, 0].astype(int)]]
            fe_rows.append(pad_keypoints(kps, np.ones(len(kps)), m))
            views = []
            for K, H in zip(smp["perspective/K"], smp["perspective/H"]):
                x2, ok = fisheye_to_perspective(kps, CAMERA, K, H, VIEWS.size)
                views.append(pad_keypoints(np.round(x2[ok]), np.ones(ok.sum()), m))
            pv_rows.append(np.stack(views))
        write_labels(
            labels_dir / e["name"],
            "hybrid",
            {"fisheye/keypoints": np.stack(fe_rows), "perspective/keypoints": np.stack(pv_rows)},
            e["sha256"],
            "test",
            {},
        )
        start += e["count"]


@pytest.fixture(scope="module")
def shapes_set(tmp_path_factory):
    d = tmp_path_factory.mktemp("shapes") / "set"
    generate_set(d, "shapes", 16, shapes_sample, {"test": "shapes"}, samples_per_shard=4)
    return d


@pytest.fixture(scope="module")
def hybrid_set(tmp_path_factory):
    d = tmp_path_factory.mktemp("hybrid") / "set"
    generate_set(d, "hybrid", 4, hybrid_sample, {"test": "hybrid"}, samples_per_shard=2)
    write_hybrid_labels(d, d / "labels" / "l")
    return d


def config(shards, labels=(), **over) -> TrainConfig:
    base = {
        "model": "tiny",
        "steps": 8,
        "log_every": 1,
        "checkpoint_every": 4,
        "seed": 3,
        "data": {"shards": [str(s) for s in shards], "labels": [str(x) for x in labels], "batch_size": 2, "workers": 0},
    }
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            base[k] = {**base[k], **v}
        else:
            base[k] = v
    return merge(TrainConfig(), base)


def metrics(run_dir) -> list[dict]:
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]


# -- learning -----------------------------------------------------------------------------


def test_tiny_model_overfits_a_handful_of_hybrid_samples(hybrid_set, tmp_path):
    cfg = config(
        [hybrid_set],
        [hybrid_set / "labels" / "l"],
        stage="joint",
        steps=40,
        log_every=5,
        checkpoint_every=40,
        optim={"lr": 3e-3},
        loss={"gamma": 1.0},
        data={"augment": {"enabled": False}},
    )
    train(cfg, tmp_path / "run")
    rows = metrics(tmp_path / "run")
    first, last = rows[0], rows[-1]
    assert set(first) >= {
        "step",
        "loss",
        "det",
        "des",
        "det_fisheye",
        "det_perspective",
        "lr",
        "samples_per_s",
        "s_per_step",
        "data_wait_fraction",
    }
    assert first["det"] / last["det"] > 3, (first, last)
    assert first["des"] / last["des"] > 3, (first, last)
    assert 0 <= last["data_wait_fraction"] <= 1
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["loss"]["gamma"] == 1.0 and saved["stage"] == "joint"


# -- resume ---------------------------------------------------------------------------------


def _weights(path) -> dict:
    return read_checkpoint(path)["model"]


def test_resume_reproduces_the_uninterrupted_run_exactly(shapes_set, tmp_path):
    cfg = config([shapes_set], optim={"schedule": "cosine", "warmup_steps": 2})
    train(cfg, tmp_path / "full")
    # interrupted after 4 steps (loaded by 2 workers), then resumed in-process
    part = merge(cfg, {"data": {"workers": 2}})
    train(part, tmp_path / "split", stop_at=4)
    assert read_checkpoint(tmp_path / "split" / "checkpoint.pt")["data_position"] == {"step": 4, "epoch": 0, "batch": 4}
    with open(tmp_path / "split" / "metrics.jsonl", "a") as f:  # a row from a run that died after its checkpoint
        f.write(json.dumps({"step": 5, "loss": -1.0}) + "\n")
    train(cfg, tmp_path / "split", resume=True)
    a, b = metrics(tmp_path / "full"), metrics(tmp_path / "split")
    assert [r["step"] for r in b] == list(range(1, 9))
    assert [r["loss"] for r in a] == [r["loss"] for r in b]
    assert [r["lr"] for r in a] == [r["lr"] for r in b]
    wa, wb = _weights(tmp_path / "full" / "checkpoint.pt"), _weights(tmp_path / "split" / "checkpoint.pt")
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    # not trivially equal: training moved the weights
    init = run_training(merge(cfg, {"steps": 1}), tmp_path / "one").model.state_dict()
    assert not all(torch.equal(init[k], wa[k]) for k in wa if wa[k].is_floating_point())


def test_a_fresh_run_refuses_a_folder_with_a_checkpoint(shapes_set, tmp_path):
    cfg = config([shapes_set], steps=1)
    train(cfg, tmp_path / "r")
    with pytest.raises(InputError, match="--resume"):
        train(cfg, tmp_path / "r")


def test_sampler_resumes_at_the_exact_batch_and_permutes_each_epoch():
    full = EpochBatchSampler(10, 3, seed=5, rank=1)
    it = iter(full)
    batches = [next(it) for _ in range(9)]  # 3 epochs of 3 batches (one sample dropped per epoch)
    for start in (0, 2, 4, 7):
        it = iter(EpochBatchSampler(10, 3, seed=5, rank=1, start_step=start))
        assert [next(it) for _ in range(9 - start)] == batches[start:]
    for e in range(3):
        ids = [i for b in batches[3 * e : 3 * e + 3] for ep, i in b if ep == e]
        assert len(set(ids)) == 9 and set(ids) <= set(range(10))
        assert all(ep == e for b in batches[3 * e : 3 * e + 3] for ep, _ in b)
    assert [i for _, i in batches[0]] != [i for _, i in batches[3]]
    with pytest.raises(InputError, match="fewer than one batch"):
        EpochBatchSampler(2, 3, seed=0)


# -- failures ---------------------------------------------------------------------------------


def test_a_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(shapes_set, tmp_path, monkeypatch):
    import hybridpoint.training.cells as T

    real = T.compute_losses
    calls = {"n": 0}

    def poisoned(*args, **kwargs):
        calls["n"] += 1
        out = real(*args, **kwargs)
        if calls["n"] == 6:
            out["loss"] = out["loss"] * float("inf")
        return out

    monkeypatch.setattr(T, "compute_losses", poisoned)
    cfg = config([shapes_set], steps=10, checkpoint_every=4)
    with pytest.raises(NonFiniteLoss, match="step 6"):
        train(cfg, tmp_path / "r")
    assert read_checkpoint(tmp_path / "r" / "checkpoint.pt")["step"] == 4
    # the command line: one clear line and a non-zero exit code
    from hybridpoint.cli.train import main

    calls["n"] = 0
    with pytest.raises(SystemExit) as e:
        main(
            [
                "--shards",
                str(shapes_set),
                "--stage",
                "detector",
                "--model",
                "tiny",
                "--steps",
                "10",
                "--batch-size",
                "2",
                "--workers",
                "0",
                "--out",
                str(tmp_path / "cli"),
            ]
        )
    assert e.value.code == 3


def test_cli_trains_by_default_and_rejects_unknown_config_keys(shapes_set, tmp_path, capsys):
    from hybridpoint.cli.train import main

    bad = tmp_path / "bad.toml"
    bad.write_text("steps = 2\n[optim]\nlearning_rate = 0.1\n")
    with pytest.raises(SystemExit) as e:
        main(["--shards", str(shapes_set), "--config", str(bad), "--out", str(tmp_path / "x")])
    assert e.value.code == 2 and "unknown key 'learning_rate'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    good = tmp_path / "good.toml"
    good.write_text("model = 'tiny'\nsteps = 3\nlog_every = 1\n[data]\nbatch_size = 2\nworkers = 0\n")
    with pytest.raises(SystemExit) as e:
        main(["--shards", str(shapes_set), "--stage", "detector", "--config", str(good), "--out", str(tmp_path / "y")])
    assert e.value.code == 0
    saved = json.loads((tmp_path / "y" / "config.json").read_text())
    assert saved["steps"] == 3 and saved["data"]["shards"] == [str(shapes_set)] and saved["data"]["batch_size"] == 2
    assert len(metrics(tmp_path / "y")) == 3
    # resume with more steps: the saved config is the base
    with pytest.raises(SystemExit) as e:
        main(["--out", str(tmp_path / "y"), "--resume", "--steps", "5"])
    assert e.value.code == 0 and [r["step"] for r in metrics(tmp_path / "y")] == [1, 2, 3, 4, 5]


def test_images_sets_need_labels_and_joint_needs_hybrid(shapes_set, tmp_path):
    with pytest.raises(InputError, match="joint stage"):
        train(config([shapes_set], stage="joint"), tmp_path / "a")
    with pytest.raises(InputError, match="stage"):
        train(config([shapes_set], stage="magic"), tmp_path / "b")


def test_model_info_counts_parameters(capsys):
    from hybridpoint.cli.train import main
    from hybridpoint.models.paper.net import build_model

    with pytest.raises(SystemExit) as e:
        main(["model-info", "--preset", "tiny", "--json"])
    assert e.value.code == 0
    info = json.loads(capsys.readouterr().out)[0]
    assert info["parameters"]["total"] == sum(p.numel() for p in build_model("tiny").parameters())


def test_every_shipped_config_loads(repo_dir):
    from hybridpoint.config import from_file
    from hybridpoint.training.adaptation import AdaptationConfig

    paths = sorted((repo_dir / "configs").glob("*.toml"))
    assert len(paths) >= 5
    from datagen.perspectives import PerspectivesConfig
    from hybridpoint.training.finetune import FinetuneConfig

    for p in paths:
        base = (
            AdaptationConfig()
            if "adaptation" in p.name
            else PerspectivesConfig()
            if "views" in p.name
            else FinetuneConfig()
            if "finetune" in p.name
            else TrainConfig()
        )
        cfg = from_file(base, p)
        if "paper" in p.name and isinstance(cfg, TrainConfig):
            assert cfg.optim.lr == 1e-3 and cfg.loss.gamma == 0.001 and cfg.loss.tau == 0.15
        if p.name == "paper-adaptation.toml":
            assert cfg.num_homographies == 100


def test_the_paper_chain_train_label_train(shapes_set, hybrid_set, tmp_path):
    """MagicPoint on shapes -> Homographic Adaptation of an images set -> detector round on its labels."""
    import cv2

    from hybridpoint.training.adaptation import AdaptationConfig, label_set

    det0 = train(config([shapes_set], steps=2), tmp_path / "det0")
    images = tmp_path / "images"

    def photo(i):
        return {
            "image": cv2.GaussianBlur(np.random.default_rng(i).integers(0, 255, (32, 32), dtype=np.uint8), (0, 0), 1.0),
            "source/id": f"p{i}",
        }

    generate_set(images, "images", 4, photo, {"t": "photos"}, samples_per_shard=2)
    labels = label_set(
        det0,
        images,
        images / "labels" / "round1",
        merge(AdaptationConfig(), {"num_homographies": 2, "threshold": 0.0, "max_keypoints": 16}),
    )
    det1 = train(config([images], [labels], steps=2, init=str(det0)), tmp_path / "det1")
    assert [r["step"] for r in metrics(tmp_path / "det1")] == [1, 2]
    # the round started from det0's weights, not from a fresh model
    w0, w1 = _weights(det0), _weights(det1)
    params = [k for k in w0 if "running_" not in k and "num_batches" not in k]
    # Adam moves each parameter by at most ~lr per step
    assert max(float((w0[k] - w1[k]).abs().max()) for k in params) < 3e-3
    assert any(not torch.equal(w0[k], w1[k]) for k in params)
    # a detector round on the labelled hybrid set: L_det = L(I) + mean_k L(I'_k)
    train(config([hybrid_set], [hybrid_set / "labels" / "l"], steps=2, init=str(det1)), tmp_path / "det2")
    row = metrics(tmp_path / "det2")[-1]
    assert row["det"] == pytest.approx(row["det_fisheye"] + row["det_perspective"]) and "des" not in row


def test_augmentation_is_photometric_seeded_and_bounded():
    from hybridpoint.training.augment import AugmentConfig, augment

    img = np.zeros((32, 32), np.float32)
    img[10, 20] = 1.0
    cfg = AugmentConfig(blur_prob=1.0, brightness_prob=1.0, noise_prob=0.0)
    a = augment(img, np.random.default_rng([1, 2]), cfg)
    b = augment(img, np.random.default_rng([1, 2]), cfg)
    assert np.array_equal(a, b) and a.dtype == np.float32 and a.min() >= 0 and a.max() <= 1
    assert np.unravel_index(np.argmax(a), a.shape) == (10, 20)  # nothing moves
    # brightness alone: out = clip(gain * img + delta), gain and delta within their ranges
    bright = AugmentConfig(blur_prob=0.0, brightness_prob=1.0, noise_prob=0.0)
    ramp = np.tile(np.linspace(0.2, 0.8, 32, dtype=np.float32), (32, 1))
    out = augment(ramp, np.random.default_rng(5), bright)
    gain, delta = np.polyfit(ramp.ravel(), out.ravel(), 1)
    assert bright.contrast[0] <= gain <= bright.contrast[1] and abs(delta) <= bright.brightness_delta
    np.testing.assert_allclose(out, np.clip(gain * ramp + delta, 0, 1), atol=1e-5)
    # noise alone: zero-mean, its spread within the configured range
    noisy = augment(
        np.full((64, 64), 0.5, np.float32),
        np.random.default_rng(6),
        AugmentConfig(blur_prob=0.0, brightness_prob=0.0, noise_prob=1.0, noise_sigma=(0.02, 0.03)),
    )
    assert abs(noisy.mean() - 0.5) < 0.005 and 0.018 < noisy.std() < 0.032
    assert augment(ramp, np.random.default_rng(0), AugmentConfig(enabled=False)) is ramp
