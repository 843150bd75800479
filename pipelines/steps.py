"""Pipeline steps: each runs one project command and returns the path it wrote.

A step is skipped when its output is already complete (a shard set's index.json, a
run's final checkpoint, a fisheye folder's manifest), so an interrupted pipeline
resumes where it stopped. Every command is printed as a user would type it, so a
recipe doubles as documentation of the command line.

A pipeline runs under ``cli`` (``hybridpoint.clikit.run_cli``): SIGTERM or SIGINT
to the pipeline is passed on to the step's command, which stops cleanly (its own resume
line is left out); the pipeline waits for it, prints one line ``pipeline: stopped by
SIGTERM in '<step>'; resume with: python -m pipelines.<name> ...`` and exits 143 / 130.
A step's command stopped by a signal of its own stops the pipeline the same way.
"""

from __future__ import annotations

import contextlib
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from hybridpoint.clikit import run_cli
from hybridpoint.interrupt import Interrupted, stop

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


def cli(command) -> None:
    """Run a pipeline's click command: errors and stops as every command of the project
    reports them (see the module docstring)."""
    run_cli(command, "pipeline", resume=pipeline_command())


def pipeline_command() -> str:
    """``python -m pipelines.<name> ARGS``: the pipeline as it was started (a rerun resumes)."""
    main = sys.modules.get("__main__")
    name = getattr(getattr(main, "__spec__", None), "name", None) or Path(sys.argv[0]).stem
    return shlex.join(["python", "-m", name, *sys.argv[1:]])


def run(tool: str, *args, log: Path | None = None, argv: list[str] | None = None) -> None:
    """Run ``tool args...`` (``argv`` replaces the tool's entry point); a failure stops the
    pipeline with the tool's exit code, a stop (SIGTERM / SIGINT) stops it cleanly."""
    args = [str(a) for a in args]
    print(f"\n$ {tool} {shlex.join(args)}", flush=True)
    t0 = time.perf_counter()
    step = f"{tool} {args[0] if args else ''}".strip()
    # the step's own resume line is left out: the pipeline prints the one to use
    proc = subprocess.Popen((argv or ENTRY[tool]) + args, env={**os.environ, "HYBRIDPOINT_NO_RESUME_LINE": "1"})
    try:
        rc = proc.wait()
    except Interrupted as e:  # passed on (Ctrl-C reached it already: a second one is ignored), then waited for
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(e.signum)
        proc.wait()
        raise e.annotate(where=f"in '{step}'") from None
    if rc in (128 + signal.SIGTERM, 128 + signal.SIGINT, -signal.SIGTERM, -signal.SIGINT):
        stop(abs(rc) % 128, where=f"in '{step}'")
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
    """A folder of symlinks to the chosen locations of a cube-map tree: location folders (the
    faces layouts) or panorama files (the equirect layout)."""
    dst.mkdir(parents=True, exist_ok=True)
    for name in names:
        if not (src / name).exists():
            print(f"pipeline: {src / name}: no such cube-map location or panorama", file=sys.stderr)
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
