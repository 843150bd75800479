"""The learning-rate schedule of every training run: linear warm-up, then constant or cosine.

``Schedule`` is the one formula; the objectives differ only in how the loop applies it,
each the way its runs always have (so runs reproduce bit for bit, and their checkpoints
resume):

- ``LambdaSchedule`` (the cell objective, ``hybrid-train train``): a ``LambdaLR`` over
  ``Schedule.factor``, stepped after every optimiser step; its state is the checkpoint's
  ``scheduler`` entry.
- ``StepSchedule`` (the fine-tuning objective, ``hybrid-train finetune``): every group's
  rate set to ``Schedule.rate(step)`` before the step; no state but the step.

The two agree but for rounding in the warm-up: ``LambdaLR`` multiplies the base rate by
the factor ``(s + 1) / warmup``, ``Schedule.rate`` divides ``lr * (s + 1)`` by ``warmup``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Schedule:
    lr: float  # the peak rate
    total: int  # optimiser steps of the run
    warmup: int = 0  # linear warm-up from lr / warmup to lr over these steps
    kind: str = "constant"  # "constant" or "cosine" (decay to min_ratio * lr at the last step)
    min_ratio: float = 0.0

    def factor(self, step: int) -> float:
        """The rate of (0-based) step ``step`` as a fraction of ``lr``."""
        if self.warmup and step < self.warmup:
            return (step + 1) / self.warmup
        if self.kind == "cosine":
            t = min(1.0, (step - self.warmup) / max(1, self.total - self.warmup))
            return self.min_ratio + (1 - self.min_ratio) * 0.5 * (1 + math.cos(math.pi * t))
        return 1.0

    def rate(self, step: int) -> float:
        """The rate of step ``step`` (``lr * factor(step)``, the warm-up rounded as fine-tuning runs have)."""
        if step < self.warmup:
            return self.lr * (step + 1) / self.warmup
        return self.lr * self.factor(step)


class LambdaSchedule:
    """``Schedule.factor`` as a ``LambdaLR``: stepped after each optimiser step, its state checkpointed."""

    def __init__(self, opt: torch.optim.Optimizer, schedule: Schedule):
        def factor(step: int) -> float:  # a function, not a bound method: LambdaLR checkpoints no state of it
            return schedule.factor(step)

        self.sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)

    def before(self, step: int) -> None:
        pass

    def after(self) -> None:
        self.sched.step()

    def state_dict(self) -> dict | None:
        return self.sched.state_dict()

    def load_state_dict(self, state: dict | None, step: int) -> None:
        self.sched.load_state_dict(state)


class StepSchedule:
    """``Schedule.rate(step)`` written into every parameter group before step ``step``; stateless."""

    def __init__(self, opt: torch.optim.Optimizer, schedule: Schedule):
        self.opt, self.schedule = opt, schedule

    def before(self, step: int) -> None:
        for g in self.opt.param_groups:
            g["lr"] = self.schedule.rate(step)

    def after(self) -> None:
        pass

    def state_dict(self) -> dict | None:
        return None

    def load_state_dict(self, state: dict | None, step: int) -> None:
        pass
