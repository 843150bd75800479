"""The whole data-generation chain on a G2D-sized job, scaled down: images/s per stage and the projected hours.

Input: a synthetic G2D capture folder made in a temporary folder from the repository's
cube maps (data/cubemaps): per location six 16:9 JPEG screenshots (F, L, B, R at yaws
psi + 0/90/180/270, U and D at pitch +-90) whose centre square is the face, upsampled to
--face-size (G2D's full-HD captures: 1080) with a little noise so that a capture costs
about what a real one costs to decode, and ``6dpose_list.txt``. Then the chain, through
the functions the commands call (in this process; with 2 workers, a spawn pool), with
--workers 1 and then 2, checking that both give the same bytes:

1. ``cubemap2fisheye --layout g2d``: L locations x R random orientations -> fisheye PNGs
   (equidistant 185 degrees, --fisheye-size, max tilt 30 as in ``pipelines.paper``);
2. ``sample-perspectives``: K views per fisheye image -> hybrid shards (--size);
3. ``synthetic-shapes`` (--shapes images; 0 skips it): the detector's pre-training set.

Baselines in the same run: the decode time of each stage's inputs in this process (the
JPEG captures; the fisheye PNGs, gray as sample-perspectives reads them), a pool's
start-up alone (2 spawned processes importing the generators: taken out of the 2-worker
times), a command's start-up (``python -m datagen.cli COMMAND --help``: interpreter and
imports, which the functions called here do not pay) and the machine's own 2-process
scaling (a pure-Python loop, bench/_machine.py, before and after the chain). OpenCV runs
one thread per process (cv2.setNumThreads(1) here; the pool workers do the same), so
--workers 1 is one core.

The projection for the paper's GTAV-Hybrid set (41,280 fisheye images, K = 5 views each,
one orientation per location as in ``pipelines.paper``) uses this model, printed with it:
a stage's time per image on one core is its 1-worker time / images; for cubemap2fisheye
at one orientation per location the decode of the location's six captures (measured
here) is charged to its one image instead of being shared by R;
- one 16-core machine: 16 processes at the per-core rate times the measured 2-worker
  efficiency (2-worker speedup / 2, pool start-up excluded; assumed to hold at 16);
- a 16-task job array: 16 machines like this one (2 cores), each running --workers 2 on
  1/16 of the images at the measured 2-worker rate, plus a command's and a pool's
  start-up per task (cubemap2fisheye has no --shard-index: a task gets its own slice of
  the pose list; sample-perspectives takes --shard-index I --num-shards 16, then
  merge-index).

Ends with RATIO lines: each stage's time (1 worker) over its input decode time, and the
chain's 2-worker speedup over the machine's. The machine may be shared: small runs (the
``make bench`` size) are noisy; the default size takes about a minute on 2 cores.

    python bench/datagen_chain.py       # 20 locations x 3 orientations -> 60 fisheye images x 5 views
    python bench/datagen_chain.py --locations 4 --face-size 540 --shapes 100   # what make bench runs
"""

from __future__ import annotations

import argparse
import hashlib
import multiprocessing as mp
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from _machine import loop_size, machine_times  # bench/_machine.py: the machine's own scaling
from _ratio import report  # bench/_ratio.py: the line make bench collects

REPO = Path(__file__).resolve().parents[1]
CUBES = REPO / "data" / "cubemaps"
PAPER_IMAGES = 41_280  # GTAV-Hybrid's fisheye images (paper sec. 6.1)
PAPER_K = 5
ONE_THREAD = {"OPENCV_FOR_THREADS_NUM": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def _face_sets() -> list[dict[str, np.ndarray]]:
    out = []
    for d in sorted(p.parent for p in CUBES.glob("*/F.png")):
        out.append({f: cv2.imread(str(d / f"{f}.png"), cv2.IMREAD_COLOR) for f in "FRBLUD"})
    if not out:
        raise SystemExit(f"datagen_chain: no cube maps under {CUBES}")
    return out


def make_g2d(root: Path, locations: int, face: int, seed: int = 0) -> list[Path]:
    """dataset/images/<idx>.jpg + dataset/6dpose_list.txt of ``locations`` locations; returns the capture paths."""
    rng = np.random.default_rng(seed)
    sets = _face_sets()
    ds = root / "dataset"
    (ds / "images").mkdir(parents=True)
    width = int(round(face * 16 / 9))
    side = (width - face) // 2
    rows, paths = [], []
    for li in range(locations):
        faces = sets[li % len(sets)]
        psi = float(rng.uniform(0, 360))
        pos = (100.0 * li, 50.0 * (li % 7), 10.0)
        caps = [("F", 0.0, psi), ("L", 0.0, psi + 90), ("B", 0.0, psi + 180), ("R", 0.0, psi + 270)]
        caps += [("U", 90.0, psi), ("D", -90.0, psi)]
        for f, pitch, yaw in caps:
            sq = cv2.resize(faces[f], (face, face), interpolation=cv2.INTER_CUBIC)
            noise = rng.normal(0, 3, sq.shape)
            sq = np.clip(sq + noise, 0, 255).astype(np.uint8)
            shot = np.empty((face, width, 3), np.uint8)
            shot[:, side : side + face] = sq
            shot[:, :side] = cv2.resize(sq[:, : face // 4], (side, face))  # scene beside the square
            shot[:, side + face :] = cv2.resize(sq[:, -face // 4 :], (width - side - face, face))
            idx = len(paths)
            path = ds / "images" / f"{idx}.jpg"
            cv2.imwrite(str(path), shot, [cv2.IMWRITE_JPEG_QUALITY, 95])
            rows.append(f"{idx}.jpg {pos[0]:.3f} {pos[1]:.3f} {pos[2]:.3f} {pitch:.3f} 0.000 {yaw % 360:.3f}")
            paths.append(path)
    (ds / "6dpose_list.txt").write_text("\n".join(rows) + "\n")
    return paths


def decode(paths: list[Path], flag: int) -> float:
    t = time.perf_counter()
    for p in paths:
        cv2.imread(str(p), flag)
    return time.perf_counter() - t


def command_startup(name: str) -> float:
    """Wall seconds of ``python -m datagen.cli NAME --help``: a fresh interpreter importing the command."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "datagen.cli", name, "--help"], cwd=REPO, env=env, capture_output=True)
    return time.perf_counter() - t


def _warm(_) -> int:
    """What a generator's pool worker imports before its first unit of work (spawn start method)."""
    import h5py  # noqa: F401

    import datagen.cubemap  # noqa: F401
    import datagen.perspectives  # noqa: F401
    import datagen.shapes  # noqa: F401
    import hybridpoint.shards  # noqa: F401

    return os.getpid()


def pool_startup(workers: int = 2) -> float:
    """Seconds to start a spawn pool of ``workers``, import the generators in each and shut it down."""
    t = time.perf_counter()
    with mp.get_context("spawn").Pool(workers) as pool:
        pool.map(_warm, range(workers), chunksize=1)
    return time.perf_counter() - t


def timed(fn, *args, **kwargs) -> float:
    t = time.perf_counter()
    fn(*args, **kwargs)
    return time.perf_counter() - t


def digest(folder: Path, pattern: str) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.glob(pattern)):
        h.update(p.name.encode() + p.read_bytes())
    return h.hexdigest()


def hours(seconds: float) -> str:
    return f"{seconds / 3600:.2f} h ({seconds / 60:.0f} min)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--locations", type=int, default=20, help="G2D locations (six captures each)")
    ap.add_argument("--rotations", type=int, default=3, help="fisheye images per location (random orientations)")
    ap.add_argument("--face-size", type=int, default=1080, help="cube face = capture height (G2D full HD: 1080)")
    ap.add_argument("--fisheye-size", type=int, default=640, help="fisheye images (pipelines.paper: 640)")
    ap.add_argument("--k", type=int, default=PAPER_K, help="views per fisheye image (paper: 5)")
    ap.add_argument("--size", type=int, default=320, help="stored fisheye and view size (paper: 320)")
    ap.add_argument("--samples-per-shard", type=int, default=8, help="small shards so that 2 workers share the set")
    ap.add_argument("--shapes", type=int, default=400, help="synthetic-shapes images (0: skip the stage)")
    ap.add_argument("--shapes-size", type=int, default=320, help="synthetic-shapes image side (paper: 320)")
    ap.add_argument("--rounds", type=int, default=2, help="interleaved measurement rounds (medians printed)")
    ap.add_argument("--loop-seconds", type=float, default=0.5, help="length of one machine-scaling loop")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    L, R = args.locations, args.rotations
    n = L * R
    if L < 2 or (args.shapes and args.shapes < 2):
        sys.exit("datagen_chain: --locations and --shapes (unless 0) must be >= 2 (the cost per unit is a difference)")
    if 2 * args.samples_per_shard > L * R // 2:
        print("datagen_chain: note: fewer than 2 shards per worker in the half sample-perspectives run", flush=True)
    load0 = os.getloadavg()
    from datagen.cubemap import CubemapConfig, cubemap2fisheye
    from datagen.perspectives import PerspectivesConfig, make_hybrid_set
    from datagen.shapes import ShapesConfig, make_shapes_set
    from hybridpoint.geometry.cameras import fisheye_like
    from hybridpoint.geometry.homography import HomographyConfig

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t = time.perf_counter()
        captures = make_g2d(tmp / "g2d", L, args.face_size)
        made = time.perf_counter() - t
        print(
            f"input: {L} G2D-like locations x 6 JPEG captures {int(round(args.face_size * 16 / 9))}x{args.face_size} "
            f"(made in {made:.1f} s); {R} orientations per location -> {n} fisheye images "
            f"{args.fisheye_size}^2 -> K = {args.k} views {args.size}^2 each; "
            f"{os.cpu_count()} CPUs, load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}",
            flush=True,
        )
        spin_n = loop_size(args.loop_seconds)
        start = {c: command_startup(c) for c in ("cubemap2fisheye", "sample-perspectives", "synthetic-shapes")}
        camera = fisheye_like("equidistant", args.fisheye_size, 185.0)
        ccfg = CubemapConfig(layout="g2d", rotations=R, max_tilt_deg=30.0, seed=0)
        ds = tmp / "g2d" / "dataset"
        sz = (args.size, args.size)
        pcfg = PerspectivesConfig(k=args.k, size=sz, homography=HomographyConfig(size=sz))
        scfg = ShapesConfig(width=args.shapes_size, height=args.shapes_size)
        rounds: list[dict] = []
        for _ in range(args.rounds):  # interleaved: every ratio is taken within its round
            m: dict = {}
            m["machine"] = machine_times(spin_n, 2)
            m["pool"] = pool_startup(2)
            m["decode captures"] = decode(captures, cv2.IMREAD_COLOR)
            for w in (1, 2):
                shutil.rmtree(tmp / f"fe{w}", ignore_errors=True)
                m["cubemap2fisheye", w] = timed(cubemap2fisheye, ds, tmp / f"fe{w}", camera, ccfg, workers=w)
            fisheye = sorted((tmp / "fe1" / "images").glob("*.png"))
            assert len(fisheye) == n, (len(fisheye), n)
            m["decode fisheye"] = decode(fisheye, cv2.IMREAD_GRAYSCALE)
            for w in (1, 2):
                shutil.rmtree(tmp / f"hy{w}", ignore_errors=True)
                m["sample-perspectives", w] = timed(
                    make_hybrid_set, tmp / "fe1", tmp / f"hy{w}", pcfg, args.samples_per_shard, workers=w
                )
            for w in (1, 2) if args.shapes else ():
                shutil.rmtree(tmp / f"sh{w}", ignore_errors=True)
                m["synthetic-shapes", w] = timed(
                    make_shapes_set, tmp / f"sh{w}", scfg, args.shapes, args.samples_per_shard, workers=w
                )
            rounds.append(m)
        same = {"cubemap2fisheye": digest(tmp / "fe1" / "images", "*.png") == digest(tmp / "fe2" / "images", "*.png")}
        same["sample-perspectives"] = digest(tmp / "hy1", "shard-*.h5") == digest(tmp / "hy2", "shard-*.h5")
        if args.shapes:
            same["synthetic-shapes"] = digest(tmp / "sh1", "shard-*.h5") == digest(tmp / "sh2", "shard-*.h5")
    load1 = os.getloadavg()
    med = statistics.median
    machine = med([a / b for a, b in (m["machine"] for m in rounds)])
    pool = med([m["pool"] for m in rounds])
    d_cap = med([m["decode captures"] for m in rounds])
    d_fe = med([m["decode fisheye"] for m in rounds])

    chain = ["cubemap2fisheye", "sample-perspectives"]
    images = {"cubemap2fisheye": n, "sample-perspectives": n, "synthetic-shapes": args.shapes}
    inputs = {"cubemap2fisheye": d_cap, "sample-perspectives": d_fe}  # medians, for the printout
    stages = [s for s in images if (s, 1) in rounds[0]]
    # (stage, workers) -> s per image (2 workers: less the pool start-up of the round); stage -> 2-worker speedup
    per, speed, over = {}, {}, {}
    for s in stages:
        per[s, 1] = med([m[s, 1] for m in rounds]) / images[s]
        per[s, 2] = med([max(m[s, 2] - m["pool"], 1e-9) for m in rounds]) / images[s]
        speed[s] = med([m[s, 1] / max(m[s, 2] - m["pool"], 1e-9) for m in rounds])
        if s in inputs:
            key = "decode captures" if s == "cubemap2fisheye" else "decode fisheye"
            over[s] = med([m[s, 1] / m[key] for m in rounds])
    both = [
        sum(m[s, 1] for s in chain)
        / sum(max(m[s, 2] - m["pool"], 1e-9) for s in chain)
        / (m["machine"][0] / m["machine"][1])
        for m in rounds
    ]
    print(
        "start-up: a command (interpreter + imports, not paid here) "
        + ", ".join(f"{s} {start[s]:.2f} s" for s in stages)
        + f"; a pool of 2 (spawn + imports, taken out of the 2-worker times) {pool:.2f} s"
    )
    print(
        f"decode of the inputs in this process: {len(captures)} captures {1e3 * d_cap / len(captures):.1f} ms each "
        f"({1e3 * 6 * d_cap / len(captures):.0f} ms per location), {n} fisheye PNGs {1e3 * d_fe / n:.1f} ms each"
    )
    print("stage                  images  workers=1 img/s  workers=2 img/s  2w speedup  time/decode(1w)  same bytes")
    for s in stages:
        o = f"{over[s]:15.2f}" if s in over else f"{'-':>15}"
        print(f"{s:<22} {images[s]:6d} {1 / per[s, 1]:16.1f} {1 / per[s, 2]:16.1f} {speed[s]:10.2f}x {o}  {same[s]}")
    print(
        f"(medians of {args.rounds} interleaved rounds; machine: {machine:.2f}x for 2 processes of a CPU loop "
        f"({', '.join(f'{a / b:.2f}x' for a, b in (m['machine'] for m in rounds))}); "
        f"load average now {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f})"
    )

    # -- projection --------------------------------------------------------------------
    loc_decode = 6 * d_cap / len(captures)  # the six captures of one location, decoded once per location
    extra = {"cubemap2fisheye": loc_decode - loc_decode / R, "sample-perspectives": 0.0}  # at 1 orientation
    print(
        f"\nprojection for the paper's GTAV-Hybrid: {PAPER_IMAGES:,} fisheye images (1 orientation per location: "
        f"{PAPER_IMAGES:,} locations, {6 * PAPER_IMAGES:,} captures), K = {PAPER_K} -> {PAPER_K * PAPER_IMAGES:,} views"
    )
    print(
        "  model: per image on one core = the cost per image above (cubemap2fisheye: + the six captures' decode, "
        f"{1e3 * loc_decode:.0f} ms, no longer shared by {R} images);\n"
        "  16-core machine = 16 processes at the per-core rate x the measured 2-worker efficiency (speedup / 2), "
        "assumed to hold at 16;\n"
        "  16-task job array = 16 two-core machines like this one, each --workers 2 at the measured 2-worker rate "
        "on 1/16 of the images, + a command's and a pool's start-up per task;\n"
        f"  (this machine's own 2-process efficiency in the same rounds: {machine / 2:.2f}; well below 1 means the "
        "machine was busy and the 16-core hours are pessimistic)"
    )
    print("  stage                 per image, 1 core   2w efficiency      16-core machine    16-task job array")
    total16 = total_arr = 0.0
    for s in chain:
        t1 = per[s, 1] + extra[s]
        t2 = per[s, 2] + extra[s] / speed[s]
        eff = speed[s] / 2
        t16 = PAPER_IMAGES * t1 / (16 * eff)
        tarr = PAPER_IMAGES / 16 * t2 + start[s] + pool
        total16 += t16
        total_arr += tarr
        print(f"  {s:<21} {1e3 * t1:14.1f} ms {eff:15.2f} {hours(t16):>20} {hours(tarr):>20}")
    print(f"  {'chain (one after the other)':<37} {'':15} {hours(total16):>20} {hours(total_arr):>20}")
    if "synthetic-shapes" in stages:
        from pipelines.paper import paper_sizes

        ns, s = paper_sizes()["shapes"], "synthetic-shapes"
        eff = speed[s] / 2
        print(
            f"  synthetic-shapes, the paper's {ns:,} images {args.shapes_size}^2: {1e3 * per[s, 1]:.1f} ms per image "
            f"on one core, 2w efficiency {eff:.2f}: 16-core machine {hours(ns * per[s, 1] / (16 * eff))}, "
            f"16-task job array {hours(ns / 16 * per[s, 2] + start[s] + pool)}"
        )
    for s in chain:
        report(
            f"datagen-chain-{s}",
            over[s],
            f"{s} time (1 worker) over the decode time of its inputs, {args.fisheye_size} px fisheye",
        )
    report(
        "datagen-chain-scaling",
        med(both),
        "cubemap2fisheye + sample-perspectives 2-worker speedup over the machine's 2-process speedup "
        "(pool start-up excluded)",
        ">= 0.9",
    )


if __name__ == "__main__":
    main()
