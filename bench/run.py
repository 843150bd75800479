"""``make bench``: every benchmark in bench/ at a size that runs in minutes, one line each.

Each script runs in its own interpreter (its full output goes to ``--logs``/NAME.log) and
ends with a ``RATIO`` line (bench/_ratio.py): a time or rate over a baseline measured in
the same run. This prints those lines as a table, with each script's wall time.

    python bench/run.py                 # what `make bench` runs (a few minutes on 2 cores)
    python bench/run.py --full          # each script's own default sizes (longer)
    python bench/run.py --only cubemap2fisheye,sample_perspectives
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

from _ratio import parse

HERE = Path(__file__).resolve().parent
REPO = HERE.parent

# script -> the arguments of the quick run (--full: none, the script's defaults)
QUICK: dict[str, list[str]] = {
    "cubemap2fisheye": ["--repeat", "10"],
    "sample_perspectives": [
        *("--images", "8", "--rounds", "2", "--reader-passes", "1", "--steps", "2"),
        *("--scaling-images", "48", "--loop-seconds", "0.3"),
    ],
    "datagen_chain": [
        *("--locations", "4", "--face-size", "540", "--shapes", "100"),
        *("--samples-per-shard", "2", "--rounds", "1", "--loop-seconds", "0.3"),
    ],
    "synthetic_shapes": ["--count", "400", "--size", "160"],
    "descriptor_loss": ["--size", "160", "--reps", "2"],
    "adaptation": ["--images", "2", "--size", "160", "--num-homographies", "20", "--repeats", "1"],
    "train_step": ["--presets", "tiny", "--size", "160", "--steps", "2"],
    "extract": ["--sizes", "320,480", "--threads", "1", "--repeat", "2"],
    "finetune_step": ["--steps", "2"],
    "match": [
        "--size",
        "320",
        "--repeat",
        "2",
        "--no-cli",
        "--presets",
        "tiny",
        "--checkpoint",
        str(REPO / "hybridpoint" / "weights" / "hybridpoint-aliked-n16.pt"),
    ],
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--full", action="store_true", help="run each script at its own default sizes")
    ap.add_argument("--only", default="", help="comma list of scripts (default: all)")
    ap.add_argument("--logs", type=Path, default=REPO / "runs" / "bench", help="folder for each script's output")
    args = ap.parse_args(argv)
    names = [n.strip() for n in args.only.split(",") if n.strip()] or list(QUICK)
    unknown = [n for n in names if n not in QUICK]
    if unknown:
        print(f"bench/run.py: error: unknown benchmark(s) {', '.join(unknown)} (known: {', '.join(QUICK)})")
        return 2
    args.logs.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    failed, rows = [], []
    t_all = time.perf_counter()
    for name in names:
        cmd = [sys.executable, str(HERE / f"{name}.py"), *([] if args.full else QUICK[name])]
        t0 = time.perf_counter()
        r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
        dt = time.perf_counter() - t0
        (args.logs / f"{name}.log").write_text(f"$ {' '.join(cmd)}\n{r.stdout}\n{r.stderr}", encoding="utf-8")
        found = [p for p in map(parse, r.stdout.splitlines()) if p is not None]
        if r.returncode != 0 or not found:
            failed.append(name)
            why = f"exit code {r.returncode}" if r.returncode else "no RATIO line"
            print(f"{name:<30} FAILED ({why}; see {args.logs / f'{name}.log'})", flush=True)
            continue
        for key, value, what in found:
            rows.append((key, value, what))
            print(f"{key:<30} {value:8.2f}  {what}  ({dt:.0f} s)", flush=True)
    took = time.perf_counter() - t_all
    print(f"{len(rows)} ratios from {len(names) - len(failed)} scripts in {took:.0f} s; logs in {args.logs}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
