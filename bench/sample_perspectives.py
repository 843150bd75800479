"""sample-perspectives throughput: generation vs PNG decoding, 2-worker scaling, and the reader vs training.

Measured in one run, on one input fisheye folder (made here from the shared cube maps,
or from smooth noise when they are absent):

1. decode: cv2.imread (grayscale) of every input PNG: the baseline generation is bounded by;
2. the per-sample function alone (decode, resize, K views), shard writing alone, the
   deflate (zlib level 1) of the stored arrays alone, then generation:
   ``make_hybrid_set`` (K views per fisheye image, rejection sampling, one remap per
   view, HDF5 shards with deflate) with workers = 1 and 2, in fisheye samples per second
   and as the ratio of its time to the decode time (goal <= 2 per worker). The shard
   format fixes deflate level 1 of the stored images, so decode + that deflate is a
   floor no change that keeps the bytes can go below; it is printed beside the ratio;
3. scaling: generation with workers = 1 and 2 on a larger set (``--scaling-images``,
   the same PNGs listed again) against the machine's own 2-process scaling, a plain
   CPU-bound loop in 1 and 2 processes (bench/_machine.py) timed in the same round;
   printed as (our 2-worker speedup) / (the machine's), goal >= 0.9, with the pool
   start-up (spawn + imports, timed alone) included and taken out; the RATIO line takes
   it out (a real set of thousands of images amortises it) and names the other value;
4. reader: ``HybridDataset`` samples per second (reading and decompressing every array),
   against what the tiny training config consumes: a forward + backward pass of the
   ``tiny`` model over a batch of fisheye + K views at --size (measured here on
   --device), or the samples/s given with --consumption (e.g. measured on the training
   GPU). Goal >= 20x.

The machine may be shared: the measurements run in --rounds interleaved rounds (decode,
sampler, writer, deflate, workers = 1, workers = 2, a bare pool start-up, the machine loop
and the scaling pair in each), every ratio is taken within its round and the medians are
printed, with the load average before and after. Besides wall time, CPU time is given
(this process and its reaped pool workers, all threads): the CPU-time ratio does not
depend on how busy the other cores are. OpenCV runs one thread (cv2.setNumThreads(1)),
so workers = 1 uses one core like the decode baseline. On a machine whose cores are
already busy (load average >= its CPU count) neither workers = 2 nor the machine loop can
scale: the scaling ratio then compares two numbers near 1.

\b
Example:
    OMP_NUM_THREADS=1 python bench/sample_perspectives.py --images 32 --input-size 640 --k 5 --size 320 --rounds 5
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import tempfile
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
from _machine import loop_size, machine_times  # bench/_machine.py: the machine's own scaling
from _ratio import report  # bench/_ratio.py: the line make bench collects

from datagen.perspectives import PerspectivesConfig, make_hybrid_set
from hybridpoint.geometry.cameras import fisheye_like, save_camera
from hybridpoint.geometry.homography import HomographyConfig
from hybridpoint.shards.format import GZIP_LEVEL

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


def _cpu() -> float:
    """CPU seconds of this process (all threads) and of its reaped children (pool workers)."""
    me, ch = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + ch.ru_utime + ch.ru_stime


def timed(fn) -> tuple[float, float]:
    """(wall s, CPU s) of fn()."""
    c, t = _cpu(), time.perf_counter()
    fn()
    return time.perf_counter() - t, _cpu() - c


def list_again(folder: Path, big: Path, n: int) -> None:
    """A fisheye folder of n entries that lists the PNGs of ``folder`` again (symlinks; ids fe00000..)."""
    big.mkdir()
    pngs = sorted(folder.glob("fe*.png"))
    lines = []
    for i in range(n):
        (big / f"fe{i:05d}.png").symlink_to(pngs[i % len(pngs)])
        lines.append(json.dumps({"image": f"fe{i:05d}.png", "source": f"loc{i % 9}"}))
    shutil.copy(folder / "camera.json", big / "camera.json")
    (big / "manifest.jsonl").write_text("\n".join(lines) + "\n")


def deflate_all(samples: list[dict]) -> None:
    """zlib level 1 of each sample's stored images, one buffer per shard chunk (what the HDF5 filter compresses)."""
    for s in samples:
        for name in ("fisheye/image", "perspective/image"):
            zlib.compress(np.ascontiguousarray(s[name]).tobytes(), GZIP_LEVEL)


def decode_all(folder: Path) -> None:
    for f in sorted(folder.glob("*.png")):
        cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)


def sampler_for(folder: Path, cfg: PerspectivesConfig):
    from datagen.perspectives import HybridSampler, read_fisheye_folder

    cam, entries = read_fisheye_folder(folder)
    sampler = HybridSampler(str(folder), tuple(entries), cam.to_json(), cfg)
    sampler(0)  # warm caches (valid masks)
    return sampler, len(entries)


def write_all(samples: list[dict], out: Path, sps: int) -> None:
    """write_shard alone (stacking + HDF5 + deflate + sha256) on samples made beforehand."""
    from hybridpoint.shards import stack_samples, write_shard

    out.mkdir(exist_ok=True)
    for i in range(0, len(samples), sps):
        write_shard(
            out / f"shard-{i // sps:05d}.h5", "hybrid", stack_samples("hybrid", samples[i : i + sps]), {"bench": 1}
        )


def generate(folder: Path, out: Path, cfg: PerspectivesConfig, sps: int, workers: int) -> None:
    if out.exists():
        shutil.rmtree(out)
    make_hybrid_set(folder, out, cfg, samples_per_shard=sps, workers=workers)


def _warm(_) -> int:
    """What a generate_set worker imports before its first sample (spawn start method)."""
    import h5py  # noqa: F401

    import datagen.perspectives  # noqa: F401
    import hybridpoint.shards  # noqa: F401

    return os.getpid()


def pool_startup(workers: int) -> None:
    """Start a spawn pool of ``workers``, import the generator in each, shut it down."""
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(workers) as pool:
        pool.map(_warm, range(workers), chunksize=1)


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

    dev = torch.device(
        "cuda" if device == "auto" and torch.cuda.is_available() else ("cpu" if device == "auto" else device)
    )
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
    times = []
    for _ in range(reps):
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    return batch / statistics.median(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=32, help="input fisheye images")
    ap.add_argument("--input-size", type=int, default=640, help="input fisheye PNG size (pixels)")
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--size", type=int, default=320, help="stored fisheye and view size")
    ap.add_argument("--samples-per-shard", type=int, default=8)
    ap.add_argument(
        "--scaling-images", type=int, default=96, help="fisheye images of the set timed with workers = 1 and 2"
    )
    ap.add_argument("--loop-seconds", type=float, default=0.5, help="length of one machine-scaling loop")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved measurement rounds (medians printed)")
    ap.add_argument("--reader-passes", type=int, default=2)
    ap.add_argument("--consumption", type=float, default=None, help="samples/s the training consumes (skip measuring)")
    ap.add_argument("--batch", type=int, default=1, help="samples (fisheye + K views) per training step measured")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--steps", type=int, default=5, help="training steps timed (median)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    n = args.images

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "fe").mkdir()
        make_input(tmp / "fe", n, args.input_size)
        cfg = PerspectivesConfig(
            k=args.k, size=(args.size, args.size), homography=HomographyConfig(size=(args.size, args.size))
        )
        list_again(tmp / "fe", tmp / "fe-big", args.scaling_images)
        sampler, _ = sampler_for(tmp / "fe", cfg)
        samples = [sampler(i) for i in range(n)]
        spin_n = loop_size(args.loop_seconds)
        spin = {}

        def machine():
            spin["t1"], spin["t2"] = machine_times(spin_n, 2)

        load0 = os.getloadavg()
        print(
            f"input: {n} fisheye PNGs {args.input_size}x{args.input_size}; K = {args.k}; "
            f"stored {args.size}x{args.size}; "
            f"{os.cpu_count()} CPUs, load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}"
        )
        stages = {
            "decode": lambda: decode_all(tmp / "fe"),
            "sampler": lambda: [sampler(i) for i in range(n)],
            "writer": lambda: write_all(samples, tmp / "w", args.samples_per_shard),
            "deflate": lambda: deflate_all(samples),
            "workers1": lambda: generate(tmp / "fe", tmp / "set1", cfg, args.samples_per_shard, 1),
            "workers2": lambda: generate(tmp / "fe", tmp / "set2", cfg, args.samples_per_shard, 2),
            "startup2": lambda: pool_startup(2),
            "machine": machine,
            "scale1": lambda: generate(tmp / "fe-big", tmp / "big1", cfg, args.samples_per_shard, 1),
            "scale2": lambda: generate(tmp / "fe-big", tmp / "big2", cfg, args.samples_per_shard, 2),
        }
        wall = {k: [] for k in stages}
        cpu = {k: [] for k in stages}
        loops = {"t1": [], "t2": []}
        for _ in range(args.rounds):
            for k, fn in stages.items():
                w, c = timed(fn)
                wall[k].append(w)
                cpu[k].append(c)
            loops["t1"].append(spin["t1"])
            loops["t2"].append(spin["t2"])
        med = statistics.median

        def ratio(k, of):
            return med([a / b for a, b in zip(of[k], of["decode"])])

        print(
            f"decode PNGs alone        : {n / med(wall['decode']):8.1f} images/s  "
            f"({1e3 * med(wall['decode']) / n:.2f} ms/image, "
            f"CPU {1e3 * med(cpu['decode']) / n:.2f} ms)"
        )
        for k, label in (
            ("sampler", "sample function alone    "),
            ("writer", "write shards alone       "),
            ("deflate", "  of it: deflate alone   "),
        ):
            print(
                f"{label}: {n / med(wall[k]):8.1f} samples/s ({1e3 * med(wall[k]) / n:.2f} ms/sample)   "
                f"time / decode time = {ratio(k, wall):5.2f}  (CPU {ratio(k, cpu):5.2f})"
            )
        for w in (1, 2):
            k = f"workers{w}"
            print(
                f"generate, workers = {w}    : {n / med(wall[k]):8.1f} samples/s (K = {args.k})   "
                f"time / decode time = {ratio(k, wall):5.2f}  (per worker: {w * ratio(k, wall):5.2f}; "
                f"CPU {ratio(k, cpu):5.2f}; goal <= 2)"
            )
        floor = med([(d + z) / d for d, z in zip(cpu["decode"], cpu["deflate"])])
        print(
            f"  floor: decode + deflate of the stored images (level {GZIP_LEVEL}, fixed by the shard format) = "
            f"{floor:5.2f} x decode (CPU): no change that keeps the bytes goes below it"
        )
        st = med(wall["startup2"])
        net = med([(a - b) / d for a, b, d in zip(wall["workers2"], wall["startup2"], wall["decode"])])
        net_cpu = med([(a - b) / d for a, b, d in zip(cpu["workers2"], cpu["startup2"], cpu["decode"])])
        print(
            f"  workers = 2 less the pool start-up ({st:.2f} s, spawn + imports, measured alone): "
            f"time / decode time = {net:5.2f}  (per worker: {2 * net:5.2f}; CPU {net_cpu:5.2f})"
        )
        m = args.scaling_images
        machine_x = [a / b for a, b in zip(loops["t1"], loops["t2"])]
        ours_x = [a / b for a, b in zip(wall["scale1"], wall["scale2"])]
        ours_net = [a / max(b - c, 1e-9) for a, b, c in zip(wall["scale1"], wall["scale2"], wall["startup2"])]
        scaling = med([o / x for o, x in zip(ours_x, machine_x)])
        scaling_net = med([o / x for o, x in zip(ours_net, machine_x)])
        print(
            f"scaling, {m} images ({-(-m // args.samples_per_shard)} shards): "
            f"workers = 1 {m / med(wall['scale1']):6.1f}, "
            f"workers = 2 {m / med(wall['scale2']):6.1f} samples/s: speedup {med(ours_x):4.2f}x "
            f"({med(ours_net):4.2f}x less the pool start-up)"
        )
        print(
            f"  machine: a pure-Python loop of {med(loops['t1']) / 2:.2f} s in 1 process twice vs in 2 processes: "
            f"{med(machine_x):4.2f}x (process start-up excluded)"
        )
        print(
            f"  our 2-worker speedup / the machine's = {scaling:5.2f} ({scaling_net:5.2f} less the pool start-up; "
            f"goal >= 0.9)"
        )
        load1 = os.getloadavg()
        print(
            f"(medians of {args.rounds} interleaved rounds; "
            f"load average now {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f})"
        )
        t_read, nr = time_reader(tmp / "set1", args.reader_passes)
        rate = nr / t_read
        if args.consumption is None:
            used = consumption(args.k, args.size, args.batch, args.device, args.steps)
            how = (
                f"tiny model fwd+bwd, batch {args.batch} x (1 + {args.k}) images {args.size}x{args.size}, "
                f"device {args.device}, median of {args.steps} steps"
            )
        else:
            used, how = args.consumption, "given with --consumption"
        print(f"reader (HybridDataset)   : {rate:8.1f} samples/s")
        print(f"training consumes        : {used:8.1f} samples/s ({how})")
        print(f"reader / consumption     : {rate / used:8.1f}x  (goal >= 20)")
        report(
            "sample-perspectives",
            ratio("workers1", wall),
            f"generation time over PNG decode time, {args.input_size} px inputs, 1 worker",
            "<= 2",
        )
        report(
            "sample-perspectives-scaling",
            scaling_net,
            f"2-worker speedup over the machine's 2-process speedup (a CPU loop), {m} images, pool start-up "
            f"({st:.2f} s) taken out (with it: {scaling:.2f})",
            ">= 0.9",
        )
        report("shard-reader", rate / used, "reader samples/s over a training step's consumption", ">= 20")


if __name__ == "__main__":
    main()
