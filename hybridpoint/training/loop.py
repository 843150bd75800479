"""The training loop: one for every objective (``cells``: the paper's cell objective;
``finetune``: the hybrid fine-tuning objective).

What the loop does, whatever the objective:

- One code path from a laptop to a cluster: a single process, or torchrun (DDP over
  gloo on CPUs, nccl on GPUs; ``setup_distributed``). The objective's forward module is
  wrapped in DDP when there are several ranks; rank 0 writes the run folder.
- Exact resume: ``<run>/checkpoint.pt`` holds the model, the optimiser, the schedule's
  state, the step and the global RNG states (``checkpoint``); the objective's data
  and every random draw are functions of (seed, step), so a resumed run continues at the
  exact step and reproduces the uninterrupted run.
- The non-finite guard: a loss part that is NaN or infinite on any rank stops the run
  on every rank (``NonFiniteLoss``) before the optimiser steps; the last good checkpoint
  is kept.
- Metrics: one ``metrics.jsonl`` row every ``log_every`` steps (the mean of each loss
  part since the last row, averaged over the ranks, the rate, and the objective's timing
  columns), and at the last step and at a stop.
- SIGTERM / SIGINT (``hybridpoint.interrupt``) finish the step in progress, write a
  checkpoint at it and stop (under torchrun every rank stops at the same step: the stop
  is agreed on in the all-reduce each step already does, and rank 0 writes the
  checkpoint before any rank leaves). A run killed outright resumes from its last
  checkpoint (written atomically; the temporaries of a killed write are removed on resume).

An objective (a subclass of ``Objective``) says what is trained and how: it builds the
model, its optimiser and schedule (``build``), the module the loop calls (``forward``),
the batches from a step on (``batches``), the loss of one batch (``losses``) and what a
checkpoint holds besides the loop's state (``checkpoint``).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from tqdm import tqdm

from .. import interrupt
from ..config import to_dict
from ..io import InputError, atomic_path, remove_temps, write_json_atomic
from .checkpoint import read_checkpoint, rng_state, set_rng_state, write_checkpoint


class NonFiniteLoss(RuntimeError):
    """The loss became NaN or infinite; training stopped and the last good checkpoint was kept."""


# -- distributed setup --------------------------------------------------------------------


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device_pref: str) -> tuple[DistInfo, torch.device]:
    """Read torchrun's RANK / WORLD_SIZE / LOCAL_RANK; start the process group when world_size > 1."""
    ws = int(os.environ.get("WORLD_SIZE", "1"))
    info = DistInfo(int(os.environ.get("RANK", "0")), ws, int(os.environ.get("LOCAL_RANK", "0")))
    use_cuda = device_pref == "cuda" or (device_pref == "auto" and torch.cuda.is_available())
    if device_pref == "cuda" and not torch.cuda.is_available():
        raise InputError("config: device is cuda but no GPU is available")
    device = torch.device(f"cuda:{info.local_rank}" if use_cuda else "cpu")
    if use_cuda:
        torch.cuda.set_device(device)
    if ws > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if use_cuda else "gloo")
    return info, device


def all_reduce(t: torch.Tensor, dist_info: DistInfo, op=None) -> torch.Tensor:
    if dist_info.world_size > 1:
        torch.distributed.all_reduce(t, op=op or torch.distributed.ReduceOp.SUM)
    return t


def seed_everything(seed: int, rank: int) -> None:
    """Per-rank seeds of the global generators, derived from the config seed."""
    s = np.random.SeedSequence([seed, rank]).generate_state(2)
    random.seed(int(s[0]))
    np.random.seed(int(s[1]))
    # the model's random init must be the same on every rank (DDP also broadcasts it)
    torch.manual_seed(seed)


# -- metrics ----------------------------------------------------------------------------------


def truncate_metrics(path: Path, keep_until: int) -> None:
    """Drop rows after step ``keep_until`` (written by a run that died after its last checkpoint)."""
    if not path.exists():
        return
    rows = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
    kept = [ln for ln in rows if json.loads(ln)["step"] <= keep_until]
    if len(kept) != len(rows) or keep_until == 0:
        with atomic_path(path) as tmp:
            tmp.write_text("".join(ln + "\n" for ln in kept) if keep_until else "", encoding="utf-8")


class MetricsLog:
    """metrics.jsonl rows (rank 0), plus TensorBoard when the package is installed and asked for."""

    def __init__(self, run_dir: Path, resume_step: int, tensorboard: bool, enabled: bool):
        self.path = run_dir / "metrics.jsonl"
        self.enabled, self.writer = enabled, None
        if not enabled:
            return
        truncate_metrics(self.path, resume_step)
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter  # optional: tensorboard

                self.writer = SummaryWriter(str(run_dir / "tensorboard"))
            except ImportError:
                print(
                    "hybrid-train: note: tensorboard is not installed; logging to metrics.jsonl only", file=sys.stderr
                )

    def write(self, row: dict) -> None:
        if not self.enabled:
            return
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps(row) + "\n")
        if self.writer is not None:
            for k, v in row.items():
                if k != "step" and isinstance(v, (int, float)):
                    self.writer.add_scalar(k, v, row["step"])

    def close(self):
        if self.writer is not None:
            self.writer.close()


# -- objectives -------------------------------------------------------------------------------


@dataclass
class TrainRun:
    """What the loop carries: the model, the module it calls, the optimiser and the bookkeeping."""

    cfg: object  # the objective's config
    dist: DistInfo
    device: torch.device
    model: nn.Module  # the network itself (what checkpoints hold)
    net: nn.Module | None  # what the objective's losses call: its forward module, maybe DDP- and compile-wrapped
    opt: torch.optim.Optimizer
    sched: object  # a schedule.LambdaSchedule or schedule.StepSchedule
    run_dir: Path
    step: int = 0
    stop_signal: int = 0  # a stop every rank agreed on (SIGTERM / SIGINT), 0 = none


class Objective:
    """What a run trains and on what; the loop does the rest. Subclasses set the attributes
    and implement the methods that raise NotImplementedError."""

    name = "train"  # the progress bar's label
    timing: tuple[str, ...] = ("samples_per_s", "s_per_step", "data_wait_fraction")  # timing columns of a row
    samples_per_step = 1  # samples per step and rank (for samples_per_s)
    grad_clip = 0.0  # max gradient norm of the model's parameters, 0 = off
    find_unused_parameters = False  # DDP: parameters that some steps leave without gradients
    compile = False  # torch.compile the forward module
    tensorboard = False
    log_sample_ids = False  # write the sample ids of every batch to samples.rank<r>.jsonl

    def __init__(self, cfg, device: str = "cpu"):
        self.cfg, self.device = cfg, device  # cfg has seed, steps, log_every and checkpoint_every

    def build(self, dist: DistInfo, device: torch.device, run_dir: Path) -> TrainRun:
        """The run at step 0: its model on ``device``, the optimiser and the schedule (``net`` None)."""
        raise NotImplementedError

    def check(self, path: Path, ckpt: dict, model: nn.Module) -> None:
        """InputError if the checkpoint to resume holds another network than ``build`` made."""
        have = getattr(model, "config", None)
        if have is not None and ckpt["model_config"] != have.to_dict():
            raise InputError(f"{path}: holds another network than the run's config builds; resume with its config")

    def forward(self, run: TrainRun) -> nn.Module:
        """The module ``losses`` calls (the loop wraps it in DDP under torchrun)."""
        raise NotImplementedError

    def open_data(self, run: TrainRun) -> None:
        """Open and check the inputs (before the run folder is written)."""

    def batches(self, run: TrainRun) -> Iterator:
        """The batches of steps ``run.step``, ``run.step + 1``, ... (endless)."""
        raise NotImplementedError

    def losses(self, run: TrainRun, batch) -> tuple[torch.Tensor, dict]:
        """(the loss to minimise, its named parts: 0-dim tensors or floats, ``loss`` among them)."""
        raise NotImplementedError

    def checkpoint(self, run: TrainRun, state: dict) -> dict:
        """The checkpoint dict: the model family's, with the loop's ``state`` and the objective's keys."""
        raise NotImplementedError

    def config_json(self) -> dict:
        """What ``<run>/config.json`` holds."""

        return to_dict(self.cfg)

    def sample_ids(self, batch) -> list:
        return []

    def postfix(self, row: dict) -> dict:
        """What the progress bar shows of a metrics row."""
        return {"loss": f"{row['loss']:.4g}"}


# -- the loop -----------------------------------------------------------------------------------


def _prepare(objective: Objective, run_dir: Path, resume: bool) -> TrainRun:
    dist_info, device = setup_distributed(objective.device)
    seed_everything(objective.cfg.seed, dist_info.rank)
    run = objective.build(dist_info, device, run_dir)
    ckpt_path = run_dir / "checkpoint.pt"
    if dist_info.main:  # what a killed run was writing (never loaded: it has no final name)
        remove_temps(run_dir, ["checkpoint.pt", "metrics.jsonl", "config.json"])
    if resume and ckpt_path.exists():
        ckpt = read_checkpoint(ckpt_path)
        objective.check(ckpt_path, ckpt, run.model)
        run.model.load_state_dict(ckpt["model"])
        run.opt.load_state_dict(ckpt["optimizer"])
        run.step = int(ckpt["step"])
        run.sched.load_state_dict(ckpt.get("scheduler"), run.step)
        if "rng" in ckpt:
            set_rng_state(ckpt["rng"])
    fwd = objective.forward(run)
    if dist_info.world_size > 1:
        ids = [device.index] if device.type == "cuda" else None
        fwd = nn.parallel.DistributedDataParallel(
            fwd, device_ids=ids, find_unused_parameters=objective.find_unused_parameters
        )
    if objective.compile:
        fwd = torch.compile(fwd)
    run.net = fwd
    return run


def _values(parts: dict) -> dict[str, float]:
    """The parts as floats, in sorted order (the tensors fetched from the device in one go)."""
    keys = sorted(parts)
    tensors = [k for k in keys if torch.is_tensor(parts[k])]
    out = {k: float(parts[k]) for k in keys if not torch.is_tensor(parts[k])}
    if tensors:
        out.update(zip(tensors, torch.stack([parts[k].detach().float() for k in tensors]).tolist()))
    return {k: out[k] for k in keys}


def _train_step(run: TrainRun, objective: Objective, batch) -> dict[str, float]:
    """One optimiser step; NonFiniteLoss (on every rank) if any rank's loss is not finite."""
    loss, parts = objective.losses(run, batch)
    values = _values(parts)
    bad = float(not all(math.isfinite(v) for v in values.values()))
    if run.dist.world_size > 1:  # one all-reduce: any rank's non-finite loss, any rank's stop signal
        flags = torch.tensor([bad, float(interrupt.requested() or 0)], device=run.device)
        flags = all_reduce(flags, run.dist, torch.distributed.ReduceOp.MAX).tolist()
        run.stop_signal = int(flags[1])
        bad = flags[0]
    if bad > 0:
        ckpt = run.run_dir / "checkpoint.pt"
        kept = f"last good checkpoint: {ckpt}" if ckpt.exists() else "no checkpoint had been written yet"
        raise NonFiniteLoss(
            f"loss is not finite at step {run.step + 1} "
            f"({', '.join(f'{k}={v:.4g}' for k, v in values.items())}); "
            f"stopped, {kept}"
        )
    run.opt.zero_grad(set_to_none=True)
    loss.backward()
    if objective.grad_clip > 0:
        nn.utils.clip_grad_norm_(run.model.parameters(), objective.grad_clip)
    run.opt.step()
    run.sched.after()
    return values


def _log_row(run: TrainRun, objective: Objective, sums: dict, n: int, times: dict, lr: float) -> dict:
    # on the device: nccl reduces GPU tensors only
    t = torch.tensor([sums[k] for k in sorted(sums)], dtype=torch.float64, device=run.device)
    t = all_reduce(t, run.dist) / run.dist.world_size
    row = {"step": run.step, **{k: v / n for k, v in zip(sorted(sums), t.tolist())}, "lr": lr}
    elapsed, wait = times["window"], times["wait"]
    timing = {
        "samples_per_s": n * objective.samples_per_step * run.dist.world_size / max(elapsed, 1e-9),
        "s_per_step": elapsed / n,
        "data_wait_fraction": wait / max(elapsed, 1e-9),
        "elapsed_s": round(times["run"], 1),  # since this process started the loop
    }
    return {**row, **{k: timing[k] for k in objective.timing}}


def _save(run: TrainRun, objective: Objective) -> None:
    if run.dist.main:
        state = {"optimizer": run.opt.state_dict()}
        sched = run.sched.state_dict()
        if sched is not None:
            state["scheduler"] = sched
        state.update(step=run.step, rng=rng_state())
        write_checkpoint(run.run_dir / "checkpoint.pt", objective.checkpoint(run, state))


def _loop(run: TrainRun, objective: Objective, metrics: MetricsLog, stop_at: int, progress: bool | None) -> None:

    cfg = run.cfg
    ids_path = run.run_dir / f"samples.rank{run.dist.rank}.jsonl"
    # the sample-id log stays open for the whole loop (one line per step); None when not logging
    with open(ids_path, "a", encoding="utf-8") if objective.log_sample_ids else contextlib.nullcontext() as ids_file:
        bar = tqdm(
            total=cfg.steps,
            initial=run.step,
            desc=objective.name,
            unit="step",
            file=sys.stderr,
            disable=True if not run.dist.main else None if progress is None else not progress,
        )
        sums, n, wait, t0 = {}, 0, 0.0, time.perf_counter()
        start = time.time()
        it = iter(objective.batches(run))
        try:
            while run.step < stop_at:
                tw = time.perf_counter()
                batch = next(it)
                wait += time.perf_counter() - tw
                if ids_file is not None:
                    ids_file.write(json.dumps({"step": run.step + 1, "ids": objective.sample_ids(batch)}) + "\n")
                run.sched.before(run.step)
                lr = run.opt.param_groups[0]["lr"]
                vals = _train_step(run, objective, batch)
                run.step += 1
                bar.update(1)
                for k, v in vals.items():
                    sums[k] = sums.get(k, 0.0) + v
                n += 1
                # a stop: the step is done; checkpoint it (one process: at the step a signal came in;
                # several: at the step whose all-reduce saw one on any rank)
                stop = run.stop_signal if run.dist.world_size > 1 else interrupt.requested() or 0
                if run.step % cfg.log_every == 0 or run.step == stop_at or stop:
                    times = {"window": time.perf_counter() - t0, "wait": wait, "run": time.time() - start}
                    row = _log_row(run, objective, sums, n, times, lr)
                    metrics.write(row)
                    bar.set_postfix(objective.postfix(row))
                    sums, n, wait, t0 = {}, 0, 0.0, time.perf_counter()
                if run.step % cfg.checkpoint_every == 0 or run.step == stop_at or stop:
                    _save(run, objective)
                if stop:
                    if run.dist.world_size > 1:
                        torch.distributed.barrier()  # rank 0's checkpoint is complete before any rank leaves
                    interrupt.stop(stop, where=f"at step {run.step}")
        finally:
            bar.close()


def run(
    objective: Objective,
    run_dir: str | Path,
    resume: bool = False,
    stop_at: int | None = None,
    progress: bool | None = None,
) -> TrainRun:
    """Train ``objective`` into ``run_dir`` (checkpoint.pt, config.json, metrics.jsonl); return the finished run.

    Args:
        resume: continue from ``<run_dir>/checkpoint.pt`` (model, optimiser, schedule, RNG
            states, step) if it exists.
        stop_at: stop after this step as if interrupted (a job's time slice); a later
            ``resume=True`` run continues exactly where it stopped.
        progress: the progress bar on rank 0: None = when stderr is a terminal.

    Raises:
        NonFiniteLoss: the loss became NaN/inf; the last good checkpoint is kept.
    """
    run_dir = Path(run_dir)
    cfg = objective.cfg
    tr = _prepare(objective, run_dir, resume)
    stop_at = cfg.steps if stop_at is None else min(stop_at, cfg.steps)
    objective.open_data(tr)  # every input checked before the run folder is written
    run_dir.mkdir(parents=True, exist_ok=True)  # by every rank: each may write its samples.rank<r>.jsonl there
    if tr.dist.main:
        write_json_atomic(run_dir / "config.json", objective.config_json())
    metrics = MetricsLog(run_dir, tr.step, objective.tensorboard, tr.dist.main)
    # SIGTERM / SIGINT from here on end the step in progress (the loop stops at its end); one
    # that comes after the last step's check is raised when the block ends, after the collectives
    with interrupt.deferred():
        try:
            if tr.step < stop_at:
                _loop(tr, objective, metrics, stop_at, progress)
        finally:
            metrics.close()
        if tr.dist.world_size > 1:
            # DDP broadcasts rank 0's buffers (batch-norm statistics) at every forward, so rank 0's
            # are the run's; after the last step every rank takes them (and rank 0's checkpoint is
            # complete before anyone returns)
            for b in tr.model.buffers():
                torch.distributed.broadcast(b, 0)
            torch.distributed.barrier()
    return tr
