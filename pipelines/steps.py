"""Pipeline steps: each runs one project command and returns the path it wrote.

A step is skipped when its output is already complete (a shard set's index.json, a
run's final checkpoint, a fisheye folder's manifest), so an interrupted pipeline
resumes where it stopped. Every command is printed as a user would type it, so a
recipe doubles as documentation of the command line.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

ENTRY = {
    "hybrid-datagen": [sys.executable, "-m", "datagen.cli"],
    "hybrid-train": [sys.executable, "-m", "hybridpoint.cli.train"],
    "hybrid-eval": [sys.executable, "-m", "hybridpoint.cli.evaluate"],
    "hybrid-match": [sys.executable, "-m", "hybridpoint.cli.match"],
}


def torchrun(nproc: int) -> list[str]:
    """``torchrun --nproc_per_node N -m hybridpoint.cli.train train`` (``hybrid-train train`` on N processes)."""
    return [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        f"--nproc_per_node={nproc}",
        "-m",
        "hybridpoint.cli.train",
        "train",
    ]


def run(tool: str, *args, log: Path | None = None, argv: list[str] | None = None) -> None:
    """Run ``tool args...`` (``argv`` replaces the tool's entry point); a failure stops the
    pipeline with the tool's exit code."""
    args = [str(a) for a in args]
    print(f"\n$ {tool} {shlex.join(args)}", flush=True)
    t0 = time.perf_counter()
    rc = subprocess.call((argv or ENTRY[tool]) + args)
    if rc != 0:
        print(f"pipeline: '{tool} {args[0] if args else ''}' failed with exit code {rc}", file=sys.stderr)
        sys.exit(rc)
    if log is not None:
        with open(log, "a", encoding="utf-8") as f:
            f.write(json.dumps({"tool": tool, "args": args, "seconds": round(time.perf_counter() - t0, 2)}) + "\n")


def done(marker: Path, what: str) -> bool:
    if marker.exists():
        print(f"\n# {what}: {marker} exists, skipped", flush=True)
        return True
    return False


def link_locations(src: Path, names: list[str], dst: Path) -> Path:
    """A folder of symlinks to the chosen location folders of a cube-map tree."""
    dst.mkdir(parents=True, exist_ok=True)
    for name in names:
        if not (src / name).is_dir():
            print(f"pipeline: {src / name}: no such cube-map location", file=sys.stderr)
            sys.exit(2)
        link = dst / name
        if not link.exists():
            os.symlink((src / name).resolve(), link)
    if (src / "sources.json").is_file() and not (dst / "sources.json").exists():
        shutil.copyfile(src / "sources.json", dst / "sources.json")  # provenance for the data cards
    return dst


def cubemap2fisheye(cubes: Path, out: Path, *opts, layout: str = "faces", log=None) -> Path:
    if not done(out / "manifest.jsonl", "fisheye folder"):
        run("hybrid-datagen", "cubemap2fisheye", cubes, out, "--layout", layout, *opts, log=log)
    return out


def shard_set(cmd: str, inp: Path | None, out: Path, *opts, log=None) -> Path:
    if not done(out / "index.json", f"{cmd} set"):
        args = [cmd] + ([inp] if inp is not None else []) + [out, *opts]
        run("hybrid-datagen", *args, log=log)
    return out


def train(out: Path, *opts, log=None, nproc: int = 1, command: str = "train") -> Path:
    """A training run (``hybrid-train COMMAND``: train, or finetune); resumed from its
    checkpoint if an earlier pipeline run stopped in it. ``nproc`` > 1 runs it under
    torchrun (DDP; ``train`` only)."""
    ckpt = out / "checkpoint.pt"
    final = out / "final.json"
    if done(final, f"{command} run"):
        return ckpt
    resume = ["--resume"] if ckpt.exists() else []
    if nproc > 1:
        run(
            f"torchrun --nproc_per_node {nproc} -m hybridpoint.cli.train train",
            "--out",
            out,
            *(resume or opts),
            log=log,
            argv=torchrun(nproc),
        )
    else:
        run("hybrid-train", command, "--out", out, *(resume or opts), log=log)
    final.write_text(json.dumps({"checkpoint": str(ckpt)}) + "\n")
    return ckpt


def label(set_dir: Path, ckpt: Path, name: str, *opts, log=None) -> Path:
    out = set_dir / "labels" / name
    if not done(out / "complete.json", f"labels {name}"):
        run("hybrid-train", "label", set_dir, "--checkpoint", ckpt, "--out", out, *opts, log=log)
        (out / "complete.json").write_text(json.dumps({"checkpoint": str(ckpt)}) + "\n")
    return out


def evaluate(set_dir: Path, out: Path, methods: str, *opts, log=None) -> Path:
    if not done(out / "results.json", "evaluation"):
        run("hybrid-eval", set_dir, "--methods", methods, "--out", out, *opts, log=log)
    return out
