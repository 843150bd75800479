"""DDP over 2 CPU processes (torchrun, gloo), joint stage: identical weights on both ranks, disjoint data."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import torch

from hybridpoint.geometry.cameras import Equidistant
from hybridpoint.shards import generate_set, read_index
from hybridpoint.training.labels import write_labels

SCRIPT = textwrap.dedent("""
    import os, sys, torch
    from hybridpoint.config import merge
    from hybridpoint.training.cells import TrainConfig, run_training
    shards, out = sys.argv[1], sys.argv[2]
    cfg = merge(TrainConfig(), {"stage": "joint", "model": "tiny", "steps": 3, "log_every": 1, "checkpoint_every": 3,
                                "seed": 4, "log_sample_ids": True,
                                "data": {"shards": [shards], "labels": [shards + "/labels/l"], "batch_size": 2,
                                         "workers": 0}})
    run = run_training(cfg, out)
    torch.save(run.model.state_dict(), os.path.join(out, "weights.rank%d.pt" % run.dist.rank))
    torch.distributed.destroy_process_group()
""")
CAMERA = Equidistant(width=32, height=32, fx=10.0, fy=10.0, cx=15.5, cy=15.5, fov_deg=180.0)


def sample(i: int) -> dict:
    rng = np.random.default_rng([21, i])
    K = np.array([[8.0, 0, 7.5], [0, 8.0, 7.5], [0, 0, 1]])
    return {
        "fisheye/image": rng.integers(0, 255, (32, 32), dtype=np.uint8),
        "fisheye/camera": CAMERA.to_json(),
        "perspective/image": rng.integers(0, 255, (2, 16, 16), dtype=np.uint8),
        "perspective/K": np.stack([K, K]),
        "perspective/H": np.stack([np.eye(3)] * 2),
        "perspective/params": np.full((2, 9), np.nan),
        "source/id": f"s{i}",
    }


def write_random_labels(set_dir) -> None:
    for e in read_index(set_dir)["shards"]:
        rng = np.random.default_rng(len(e["name"]))
        fe = np.concatenate([rng.random((e["count"], 6, 2)) * 31, np.ones((e["count"], 6, 1))], -1)
        pv = np.concatenate([rng.random((e["count"], 2, 6, 2)) * 15, np.ones((e["count"], 2, 6, 1))], -1)
        write_labels(
            set_dir / "labels" / "l" / e["name"],
            "hybrid",
            {"fisheye/keypoints": fe, "perspective/keypoints": pv},
            e["sha256"],
            "test",
            {},
        )


def test_two_cpu_processes_train_in_lockstep_on_disjoint_shards(tmp_path):
    shards = tmp_path / "hybrid"
    generate_set(shards, "hybrid", 16, sample, {"test": "ddp"}, samples_per_shard=4)  # 4 shards: 2 per rank
    write_random_labels(shards)
    script = tmp_path / "ddp_run.py"
    script.write_text(SCRIPT)
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        str(script),
        str(shards),
        str(out),
    ]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-3000:]
    w0 = torch.load(out / "weights.rank0.pt")
    w1 = torch.load(out / "weights.rank1.pt")
    assert w0.keys() == w1.keys() and all(torch.equal(w0[k], w1[k]) for k in w0)
    # trained: the weights differ from a fresh model of the same seed
    from hybridpoint.models.paper.net import build_model

    torch.manual_seed(4)
    fresh = build_model("tiny").state_dict()
    assert not all(torch.equal(fresh[k], w0[k]) for k in fresh if fresh[k].is_floating_point())
    ids = {}
    for r in (0, 1):
        rows = [json.loads(x) for x in (out / f"samples.rank{r}.jsonl").read_text().splitlines()]
        assert [row["step"] for row in rows] == [1, 2, 3]
        ids[r] = {i for row in rows for i in row["ids"]}
    # shard i (samples 4i..4i+3) belongs to rank i % 2
    assert ids[0] <= set(range(0, 4)) | set(range(8, 12)) and len(ids[0]) == 6
    assert ids[1] <= set(range(4, 8)) | set(range(12, 16)) and len(ids[1]) == 6
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 3 and all(np.isfinite(r["des"]) for r in rows)


FINETUNE_SCRIPT = textwrap.dedent("""
    import json, os, sys, torch
    from hybridpoint.models.aliked.model import InferenceConfig
    from hybridpoint.training import loop
    from hybridpoint.training.finetune import FinetuneConfig, FinetuneObjective
    shards, init, out = sys.argv[1], sys.argv[2], sys.argv[3]
    torch.set_num_threads(1)
    cfg = FinetuneConfig(variant="aliked-t16", init=init, shards=[shards], steps=2, num_points=40,
                         fisheye_negatives=40, warmup=1, log_every=1, checkpoint_every=2,
                         inference=InferenceConfig(fisheye_scale=1.5, threshold=0.0))
    objective = FinetuneObjective(cfg)
    seen = []
    batches = objective.batches
    def logged(run):  # the samples each rank trains on
        for sample, rng in batches(run):
            seen.append(sample["source/id"] if "source/id" in sample else str(sample["fisheye/image"].sum()))
            yield sample, rng
    objective.batches = logged
    run = loop.run(objective, out, progress=False)
    torch.save(run.model.state_dict(), os.path.join(out, "weights.rank%d.pt" % run.dist.rank))
    with open(os.path.join(out, "seen.rank%d.json" % run.dist.rank), "w") as f:
        json.dump(seen, f)
    torch.distributed.destroy_process_group()
""")


def test_fine_tuning_runs_in_the_same_loop_over_two_cpu_processes(tmp_path):
    """The fine-tuning objective under torchrun (gloo): the loop's DDP keeps the ranks' students
    equal, each rank trains on its own samples, rank 0 writes the checkpoint and the metrics."""
    import functools
    import importlib.util
    from pathlib import Path

    from hybridpoint.models.aliked.net import AlikedNet

    spec = importlib.util.spec_from_file_location("_eval_sets", Path(__file__).parent / "eval" / "test_evaluate.py")
    ev = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ev)
    shards = tmp_path / "hybrid"
    make = functools.partial(ev.make_sample, real=False)
    generate_set(shards, "hybrid", 4, make, {"test": "ddp"}, samples_per_shard=2)
    torch.manual_seed(0)
    init = tmp_path / "init.pth"
    torch.save(AlikedNet("aliked-t16").state_dict(), init)
    script = tmp_path / "ddp_finetune.py"
    script.write_text(FINETUNE_SCRIPT)
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(script)]
    res = subprocess.run([*cmd, str(shards), str(init), str(out)], env=env, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-3000:]
    w0, w1 = torch.load(out / "weights.rank0.pt"), torch.load(out / "weights.rank1.pt")
    assert w0.keys() == w1.keys() and all(torch.equal(w0[k], w1[k]) for k in w0)
    start = torch.load(init)
    assert not all(torch.equal(start[k], w0[k]) for k in start if start[k].is_floating_point())
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 2 and all(torch.equal(ckpt["model"][k], w0[k]) for k in w0)
    # step s: rank r trains on sample number 2 s + r of the permutation, so the 4 samples once each
    seen = [json.loads((out / f"seen.rank{r}.json").read_text()) for r in (0, 1)]
    assert len(seen[0]) == len(seen[1]) == 2 and len(set(seen[0]) | set(seen[1])) == 4
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2] and all(np.isfinite(r["desc"]) for r in rows)
