"""Benchmark: synthetic-shapes images per second with 1 and 2 worker processes, in one run.

Makes the same set twice (shards written, index and data card included, so this is
the whole command's cost) and prints both rates and their ratio, and whether the two
sets have the same bytes (they must).

    .venv/bin/python bench/synthetic_shapes.py --count 600
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from _ratio import report  # bench/_ratio.py: the line make bench collects

from datagen.shapes import ShapesConfig, make_shapes_set


def _rate(out: Path, cfg: ShapesConfig, count: int, per_shard: int, workers: int) -> float:
    t = time.perf_counter()
    make_shapes_set(out, cfg, count, samples_per_shard=per_shard, workers=workers)
    return count / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=600, help="images per run")
    ap.add_argument("--size", type=int, default=320, help="image side (paper: 320)")
    ap.add_argument("--samples-per-shard", type=int, default=50, help="small shards so 2 workers share the work")
    args = ap.parse_args()
    cfg = ShapesConfig(width=args.size, height=args.size)
    with tempfile.TemporaryDirectory() as tmp:
        one, two = Path(tmp) / "w1", Path(tmp) / "w2"
        r1 = _rate(one, cfg, args.count, args.samples_per_shard, 1)
        r2 = _rate(two, cfg, args.count, args.samples_per_shard, 2)
        same = all((one / p.name).read_bytes() == p.read_bytes() for p in sorted(two.iterdir()))
    print(f"synthetic-shapes {args.size}x{args.size}, {args.count} images")
    print(f"  1 worker : {r1:8.1f} images/s")
    print(f"  2 workers: {r2:8.1f} images/s")
    print(f"  ratio 2/1: {r2 / r1:.2f}x   (same bytes: {same})")
    report("synthetic-shapes", r2 / r1, f"images/s with 2 workers over 1 (same bytes: {same})")


if __name__ == "__main__":
    main()
