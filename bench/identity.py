"""Before/after check of a refactor (issue 20's bar): the same fixed-seed commands run by an
earlier commit's code and by this checkout's, one CPU thread each, and their outputs compared.

Not a speed benchmark: it prints what matched and ends with one ``RATIO`` line (the share of
the compared outputs that are bit-identical). Compared:

- data generation: ``synthetic-shapes``, ``cubemap2fisheye`` (one Open3D location, 2
  orientations) and ``sample-perspectives --k 2``: every shard's sha256 (index.json) and
  every fisheye PNG's bytes;
- ``hybrid-train train`` (the tiny preset, detector stage, 3 steps) on the shapes set: every
  weight and optimiser tensor of checkpoint.pt, bit for bit;
- ``hybrid-train finetune`` (ALIKED-n16, 2 steps) on the hybrid set: the same, and where they
  differ, the largest absolute difference (the fast path of issue 22 evaluates the feature map
  only where the descriptor head reads it, an intended change at rounding level).

    python bench/identity.py --before ae3b747   # the one loop, models/, the imports: 5 of 5 identical
    python bench/identity.py --before edf3ca1   # also issue 22's fast path: the finetune differs
                                                # (max |diff| 3.9e-7 after 2 steps); the rest identical

About 30 s on 2 cores. It needs the repository's history (not a shallow clone), so ``make
bench`` leaves it out.

The earlier code runs from a temporary ``git worktree`` of REV with this checkout's
interpreter (its modules found first on ``PYTHONPATH``); the worktree is removed at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import torch
from _ratio import report

REPO = Path(__file__).resolve().parent.parent
CLI = {
    "hybrid-datagen": "datagen.cli",
    "hybrid-train": "hybridpoint.cli.train",
}


def run(tree: Path, prog: str, *args, cwd: Path) -> None:
    """``prog args`` with the modules of ``tree`` (checked: the imported module's file)."""
    code = (
        "import sys, importlib; "
        f"m = importlib.import_module({CLI[prog]!r}); "
        f"assert m.__file__.startswith({str(tree)!r}), m.__file__; "
        f"sys.argv = [{prog!r}, *sys.argv[1:]]; m.main()"
    )
    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    subprocess.run([sys.executable, "-c", code, *map(str, args)], cwd=cwd, env=env, check=True)


def produce(tree: Path, out: Path) -> None:
    """The fixed-seed chain, run by the code of ``tree`` into ``out``."""
    out.mkdir(parents=True)
    run(tree, "hybrid-datagen", "synthetic-shapes", out / "shapes", "--count", 16, "--size", 64,
        "--samples-per-shard", 8, "--seed", 3, "--workers", 1, cwd=out)  # fmt: skip
    cubes = out / "cubes"
    cubes.mkdir()
    (cubes / "park").symlink_to(REPO / "data" / "cubemaps" / "park")
    run(tree, "hybrid-datagen", "cubemap2fisheye", cubes, out / "fe", "--layout", "faces", "--model",
        "equidistant", "--fov", 185, "--size", 160, "--rotations", 2, "--max-tilt", 30, "--seed", 5,
        "--workers", 1, cwd=out)  # fmt: skip
    run(tree, "hybrid-datagen", "sample-perspectives", out / "fe", out / "hybrid", "--k", 2,
        "--size", 96, "--seed", 7, "--workers", 1, cwd=out)  # fmt: skip
    run(tree, "hybrid-train", "train", "--shards", out / "shapes", "--stage", "detector", "--model",
        "tiny", "--steps", 3, "--batch-size", 4, "--workers", 0, "--seed", 0, "--device", "cpu",
        "--out", out / "train", cwd=out)  # fmt: skip
    run(tree, "hybrid-train", "finetune", "--shards", out / "hybrid", "--steps", 2, "--seed", 0,
        "--threads", 1, "--out", out / "finetune", cwd=out)  # fmt: skip


def shard_digests(set_dir: Path) -> dict[str, str]:
    return {e["name"]: e["sha256"] for e in json.loads((set_dir / "index.json").read_text())["shards"]}


def tensors(ckpt: Path) -> dict[str, torch.Tensor]:
    """Every tensor of a checkpoint's weights and optimiser state, by a flat name."""
    c = torch.load(ckpt, map_location="cpu", weights_only=False)
    flat: dict[str, torch.Tensor] = {}

    def walk(prefix: str, x) -> None:
        if isinstance(x, torch.Tensor):
            flat[prefix] = x
        elif isinstance(x, dict):
            for k, v in x.items():
                walk(f"{prefix}/{k}", v)
        elif isinstance(x, (list, tuple)):
            for i, v in enumerate(x):
                walk(f"{prefix}/{i}", v)

    walk("model", c["model"])
    walk("optimizer", c.get("optimizer", {}))
    return flat


def compare(a: Path, b: Path) -> list[tuple[str, bool, str]]:
    rows = []
    for s in ("shapes", "hybrid"):
        da, db = shard_digests(a / s), shard_digests(b / s)
        rows.append((f"{s} shards ({len(da)})", da == db, ""))
    pngs = sorted(p.relative_to(a) for p in (a / "fe").rglob("*.png"))
    same = bool(pngs) and all((a / p).read_bytes() == (b / p).read_bytes() for p in pngs)
    rows.append((f"fisheye PNGs ({len(pngs)})", same, ""))
    for run_dir in ("train", "finetune"):
        ta, tb = tensors(a / run_dir / "checkpoint.pt"), tensors(b / run_dir / "checkpoint.pt")
        if ta.keys() != tb.keys():
            rows.append((f"{run_dir} checkpoint", False, "different tensor names"))
            continue
        diff = max(((ta[k].double() - tb[k].double()).abs().max().item() for k in ta if ta[k].numel()), default=0.0)
        equal = all(torch.equal(ta[k], tb[k]) for k in ta)
        rows.append((f"{run_dir} checkpoint ({len(ta)} tensors)", equal, "" if equal else f"max |diff| {diff:.3g}"))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--before",
        default="ae3b747",
        help="the earlier commit (default: ae3b747, before issue 20's training loop, models/ move and import work)",
    )
    ap.add_argument("--keep", type=Path, help="keep both output trees under this folder")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="hp-identity-"))
    old = work / "before-tree"
    try:
        subprocess.run(["git", "-C", REPO, "worktree", "add", "--detach", "-q", old, args.before], check=True)
        produce(old, work / "before")
        produce(REPO, work / "after")
        rows = compare(work / "before", work / "after")
        print(f"\n{args.before} against this checkout (one thread):")
        for name, equal, note in rows:
            print(f"  {name:<34} {'identical' if equal else 'DIFFERENT'} {note}")
        if args.keep:
            for side in ("before", "after"):
                shutil.copytree(work / side, args.keep / side, symlinks=True, dirs_exist_ok=True)
        n = sum(e for _, e, _ in rows)
        report("identical_outputs", n / len(rows), f"outputs bit-identical to {args.before}'s ({n} of {len(rows)})")
    finally:
        subprocess.run(["git", "-C", REPO, "worktree", "remove", "--force", old], check=False)
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
