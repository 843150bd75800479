"""Training step throughput per model preset: samples/s, s/step, data-wait fraction, MFU.

Runs the real training path (``hybridpoint.training.cells.train``: shard reader, DataLoader
workers, photometric augmentation, loss, backward, Adam) on a small synthetic set at
320x320 (paper size) for a few steps per preset, and reads ``metrics.jsonl``:
``--stage detector`` (default) on ``shapes`` images, ``--stage joint`` on a hybrid set
(fisheye + K views per sample, random pseudo-labels, descriptor correspondences
computed in the loader workers). The first step (warm-up: allocator, autotuning) is left
out of the averages.

Model FLOP utilisation (MFU): model FLOPs per step = 3 x forward FLOPs (forward +
backward ~ 2 x forward) x batch, the forward FLOPs from ``hybridpoint.models.paper.info``
(convolutions only); divided by the step time, and by the matmul FLOP/s measured in
this same run (a square fp32 matmul on CPU, bf16 on GPU when amp is on). The printed
ratio is that utilisation: achieved model FLOP/s over the matmul baseline.

\b
Example (CPU, a few steps; the paper preset takes seconds per step here):
    OMP_NUM_THREADS=2 python bench/train_step.py --steps 3 --batch-size 2
    OMP_NUM_THREADS=2 python bench/train_step.py --stage joint --presets tiny small --batch-size 1 --steps 2
    python bench/train_step.py --device cuda --amp --channels-last --batch-size 16 --steps 20
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from _ratio import report  # bench/_ratio.py: the line make bench collects

from hybridpoint.config import merge
from hybridpoint.models.paper.info import model_summary
from hybridpoint.shards import generate_set
from hybridpoint.training.cells import TrainConfig, train

PRESETS = ("tiny", "small", "paper", "superpoint")


def rectangles(index: int, size: int = 320) -> dict:
    """A shapes sample: grey rectangles and their corners (enough structure for a realistic loss)."""
    rng = np.random.default_rng([0, index])
    img = np.full((size, size), 40, np.uint8)
    kps = []
    for _ in range(6):
        x0, y0 = rng.integers(4, size // 2, 2)
        x1, y1 = x0 + rng.integers(16, size // 2 - 8, 2)
        img[y0 : y1 + 1, x0 : x1 + 1] = rng.integers(110, 250)
        kps += [(x0, y0), (x1, y0), (x0, y1), (x1, y1)]
    return {"image": img, "keypoints": np.array(kps, np.float32), "source/id": f"bench{index}"}


def hybrid(index: int, size: int, k: int) -> dict:
    """A hybrid sample: a 185-degree equidistant fisheye of rectangles and K views rendered from it."""
    from hybridpoint.geometry.cameras import Equidistant
    from hybridpoint.geometry.homography import HomographyConfig, sample_view
    from hybridpoint.geometry.warp import render_perspective

    f = size / 2 / np.radians(92.5)
    cam = Equidistant(width=size, height=size, fx=f, fy=f, cx=(size - 1) / 2, cy=(size - 1) / 2, fov_deg=185.0)
    fe = rectangles(index, size)["image"] * cam.valid_mask()
    rng = np.random.default_rng([1, index])
    views = HomographyConfig(size=(size, size), trans_x=(-0.5, 0.5), trans_y=(-0.5, 0.5))
    Ks, Hs = zip(*[sample_view(rng, cam, views)[:2] for _ in range(k)])
    return {
        "fisheye/image": fe,
        "fisheye/camera": cam.to_json(),
        "perspective/image": np.stack([render_perspective(fe, cam, K, H, (size, size)) for K, H in zip(Ks, Hs)]),
        "perspective/K": np.stack(Ks),
        "perspective/H": np.stack(Hs),
        "perspective/params": np.full((k, 9), np.nan),
        "source/id": f"bench{index}",
    }


def random_labels(set_dir: Path, size: int, k: int, m: int = 256) -> Path:
    """Pseudo-label files with m random keypoints per image (the loss cost depends on counts, not values)."""
    from hybridpoint.shards import read_index
    from hybridpoint.training.labels import write_labels

    out = set_dir / "labels" / "bench"
    rng = np.random.default_rng(0)

    def kp(*shape):
        return np.concatenate([rng.random(shape + (2,)) * (size - 1), np.ones(shape + (1,))], -1)

    for e in read_index(set_dir)["shards"]:
        n = e["count"]
        write_labels(
            out / e["name"],
            "hybrid",
            {"fisheye/keypoints": kp(n, m), "perspective/keypoints": kp(n, k, m)},
            e["sha256"],
            "bench",
            {},
        )
    return out


def matmul_flops(device: torch.device, bf16: bool, n: int = 2048, reps: int = 5) -> float:
    """FLOP/s of an n x n matmul on ``device`` (2 n^3 per product)."""
    dt = torch.bfloat16 if bf16 else torch.float32
    a = torch.randn(n, n, device=device, dtype=dt)
    b = torch.randn(n, n, device=device, dtype=dt)
    a @ b
    if device.type == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    if device.type == "cuda":
        torch.cuda.synchronize()
    return 2 * n**3 * reps / (time.perf_counter() - t)


def bench_preset(preset: str, set_dir: Path, labels: Path | None, args, work: Path) -> dict:
    cfg = merge(
        TrainConfig(),
        {
            "stage": args.stage,
            "model": preset,
            "steps": args.steps + 1,
            "log_every": 1,
            "checkpoint_every": 10**9,
            "device": args.device,
            "amp": "bf16" if args.amp else "none",
            "channels_last": args.channels_last,
            "compile": args.compile,
            "data": {
                "shards": [str(set_dir)],
                "labels": [str(labels)] if labels else [],
                "batch_size": args.batch_size,
                "workers": args.workers,
            },
        },
    )
    run_dir = work / preset
    train(cfg, run_dir)
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()][1:]  # drop warm-up
    s_step = float(np.mean([r["s_per_step"] for r in rows]))
    wait = float(np.mean([r["data_wait_fraction"] for r in rows]))
    images = args.batch_size * (1 + args.views if args.stage == "joint" else 1)
    flops = 3 * model_summary(preset, args.size)["flops"]["total"] * images
    return {
        "preset": preset,
        "s_per_step": s_step,
        "samples_per_s": args.batch_size / s_step,
        "data_wait_fraction": wait,
        "model_tflop_per_step": flops / 1e12,
        "model_flop_per_s": flops / s_step,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=list(PRESETS), choices=PRESETS)
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--size", type=int, default=320)
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--steps", type=int, default=3, help="timed steps per preset (after one warm-up step)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--amp", action="store_true", help="bf16 autocast (GPU)")
    ap.add_argument("--channels-last", action="store_true")
    ap.add_argument("--compile", action="store_true")
    ap.add_argument(
        "--stage",
        default="detector",
        choices=["detector", "joint"],
        help="detector: shapes images; joint: fisheye + K views per sample (L_det + gamma L_des)",
    )
    ap.add_argument("--views", type=int, default=5, help="K views per fisheye image (joint stage)")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args()
    device = torch.device(args.device)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        n = args.batch_size * (args.steps + 2) * 2
        labels = None
        if args.stage == "joint":
            generate_set(
                work / "set",
                "hybrid",
                n,
                lambda i: hybrid(i, args.size, args.views),
                {"bench": args.size},
                samples_per_shard=max(1, n // 4),
            )
            labels = random_labels(work / "set", args.size, args.views)
        else:
            generate_set(
                work / "set",
                "shapes",
                n,
                lambda i: rectangles(i, args.size),
                {"bench": args.size},
                samples_per_shard=max(1, n // 4),
            )
        peak = matmul_flops(device, args.amp and device.type == "cuda")
        results = [bench_preset(p, work / "set", labels, args, work) for p in args.presets]
    print(
        f"{args.stage} stage, device {device} ({torch.get_num_threads()} threads), {args.size}x{args.size}, "
        f"batch {args.batch_size}, "
        f"{args.steps} timed steps, matmul baseline {peak / 1e9:.1f} GFLOP/s",
        file=sys.stderr,
    )
    print(
        f"{'preset':<11} {'s/step':>8} {'samples/s':>10} {'data wait':>10} {'TFLOP/step':>11} {'GFLOP/s':>9} {'MFU':>7}"
    )
    for r in results:
        r["mfu"] = r["model_flop_per_s"] / peak
        print(
            f"{r['preset']:<11} {r['s_per_step']:8.3f} {r['samples_per_s']:10.2f} {r['data_wait_fraction']:10.1%} "
            f"{r['model_tflop_per_step']:11.4f} {r['model_flop_per_s'] / 1e9:9.1f} {r['mfu']:7.1%}"
        )
    if args.json:
        args.json.write_text(json.dumps({"matmul_flop_per_s": peak, "results": results}, indent=2))
    for r in results:
        report(f"train-step-{r['preset']}", r["mfu"], "model FLOP/s over a plain matmul's FLOP/s (MFU)")


if __name__ == "__main__":
    main()
