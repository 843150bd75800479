"""sample-perspectives throughput: generation vs PNG decoding, and the reader vs training.

Measured in one run, on one input fisheye folder (made here from the shared cube maps,
or from smooth noise when they are absent):

1. decode: cv2.imread (grayscale) of every input PNG: the baseline generation is bounded by;
2. the per-sample function alone (decode, resize, K views), then generation: ``make_hybrid_set`` (K views per fisheye image, rejection sampling,
   one remap per view, HDF5 shards with deflate) with workers = 1 and 2, in fisheye
   samples per second and as the ratio of its time to the decode time (goal <= 2 per worker);
3. reader: ``HybridDataset`` samples per second (reading and decompressing every array),
   against what the tiny training config consumes: a forward + backward pass of the
   ``tiny`` model over a batch of fisheye + K views (measured here on --device), or the
   samples/s given with --consumption (e.g. measured on the training GPU). Goal >= 20x.

\b
Example:
    OMP_NUM_THREADS=1 python bench/sample_perspectives.py --images 32 --input-size 640 --k 5 --size 320
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from datagen.perspectives import PerspectivesConfig, make_hybrid_set
from hybridpoint.geometry.cameras import fisheye_like, save_camera
from hybridpoint.geometry.homography import HomographyConfig

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("HYBRIDPOINT_SHARED", REPO.parent / "shared"))


def make_input(folder: Path, n: int, size: int) -> None:
    """n fisheye PNGs (equidistant, 185 degrees) + camera.json + manifest.jsonl."""
    cam = fisheye_like("equidistant", size, 185.0)
    cubes = sorted((SHARED / "data" / "cubemaps").glob("*/F.png"))
    rng = np.random.default_rng(0)
    lines = []
    for i in range(n):
        if cubes:
            from datagen.cubemap import convert, cube_environment, rotation_from_ypr

            d = cubes[i % len(cubes)].parent
            env = cube_environment({f: cv2.imread(str(d / f"{f}.png")) for f in "FRBLUD"})
            img = convert(env, cam, rotation_from_ypr(37.0 * i, 0.0, 0.0))
            src = d.name
        else:
            img = cv2.GaussianBlur(rng.integers(0, 256, (size, size, 3), dtype=np.uint8), (0, 0), 2)
            img[~cam.valid_mask()] = 0
            src = f"noise{i % 9}"
        cv2.imwrite(str(folder / f"fe{i:05d}.png"), img)
        lines.append(json.dumps({"image": f"fe{i:05d}.png", "source": src}))
    save_camera(cam, folder / "camera.json")
    (folder / "manifest.jsonl").write_text("\n".join(lines) + "\n")


def time_decode(folder: Path, reps: int) -> float:
    files = sorted(folder.glob("*.png"))
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        for f in files:
            cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        best = min(best, time.perf_counter() - t)
    return best


def time_sampler(folder: Path, cfg: PerspectivesConfig) -> float:
    """The per-sample function alone (decode + K views), without writing shards."""
    from datagen.perspectives import HybridSampler, read_fisheye_folder

    cam, entries = read_fisheye_folder(folder)
    sampler = HybridSampler(str(folder), tuple(entries), cam.to_json(), cfg)
    sampler(0)  # warm caches (valid masks)
    t = time.perf_counter()
    for i in range(len(entries)):
        sampler(i)
    return time.perf_counter() - t


def time_generate(folder: Path, out: Path, cfg: PerspectivesConfig, sps: int, workers: int) -> float:
    if out.exists():
        shutil.rmtree(out)
    t = time.perf_counter()
    make_hybrid_set(folder, out, cfg, samples_per_shard=sps, workers=workers)
    return time.perf_counter() - t


def time_reader(set_dir: Path, passes: int) -> tuple[float, int]:
    from hybridpoint.shards import HybridDataset

    ds = HybridDataset(set_dir, rank=0, world_size=1)
    ds[0]  # opens the file (digests were checked on construction)
    t = time.perf_counter()
    n = 0
    for _ in range(passes):
        for i in range(len(ds)):
            s = ds[i]
            n += 1
            assert s["perspective/image"].ndim == 3
    return time.perf_counter() - t, n


def consumption(k: int, size: int, batch: int, device: str, reps: int) -> float:
    """Samples (fisheye + k views) per second that a tiny-model training step consumes."""
    import torch

    from hybridpoint.models import build_model

    dev = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else ("cpu" if device == "auto" else device))
    net = build_model("tiny").to(dev)
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    x = torch.rand(batch * (k + 1), 1, size, size, device=dev)

    def step():
        out = net(x)
        loss = out["logits"].float().logsumexp(1).mean() + out["descriptors"].float().square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(reps):
        step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
    return batch * reps / (time.perf_counter() - t)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=32, help="input fisheye images")
    ap.add_argument("--input-size", type=int, default=640, help="input fisheye PNG size (pixels)")
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--size", type=int, default=320, help="stored fisheye and view size")
    ap.add_argument("--samples-per-shard", type=int, default=8)
    ap.add_argument("--reader-passes", type=int, default=2)
    ap.add_argument("--consumption", type=float, default=None, help="samples/s the training consumes (skip measuring)")
    ap.add_argument("--batch", type=int, default=2, help="batch of the consumption measurement (paper: 16)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--steps", type=int, default=3, help="training steps timed")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "fe").mkdir()
        make_input(tmp / "fe", args.images, args.input_size)
        cfg = PerspectivesConfig(k=args.k, size=(args.size, args.size), homography=HomographyConfig(size=(args.size, args.size)))
        t_dec = time_decode(tmp / "fe", 3)
        print(f"input: {args.images} fisheye PNGs {args.input_size}x{args.input_size}; K = {args.k}; stored {args.size}x{args.size}")
        print(f"decode PNGs alone        : {args.images / t_dec:8.1f} images/s")
        t_s = time_sampler(tmp / "fe", cfg)
        print(f"sample function alone    : {args.images / t_s:8.1f} samples/s (decode + resize + K views, no shards)"
              f"   time / decode time = {t_s / t_dec:5.2f}")
        for w in (1, 2):
            t = time_generate(tmp / "fe", tmp / f"set{w}", cfg, args.samples_per_shard, w)
            print(f"generate, workers = {w}    : {args.images / t:8.1f} samples/s (K = {args.k})   "
                  f"time / decode time = {t / t_dec:5.2f}  (per worker: {t * w / t_dec:5.2f}; goal <= 2)")
        t_read, n = time_reader(tmp / "set1", args.reader_passes)
        rate = n / t_read
        if args.consumption is None:
            used = consumption(args.k, args.size, args.batch, args.device, args.steps)
            how = f"tiny model fwd+bwd, batch {args.batch}, device {args.device}"
        else:
            used, how = args.consumption, "given with --consumption"
        print(f"reader (HybridDataset)   : {rate:8.1f} samples/s")
        print(f"training consumes        : {used:8.1f} samples/s ({how})")
        print(f"reader / consumption     : {rate / used:8.1f}x  (goal >= 20)")


if __name__ == "__main__":
    main()
