"""The learning-rate schedule (training/schedule.py): warm-up, constant or cosine, and how each objective applies it."""

from __future__ import annotations

import math

import pytest
import torch

from hybridpoint.training.schedule import LambdaSchedule, Schedule, StepSchedule


def test_warm_up_then_cosine_to_the_floor():
    s = Schedule(1e-3, total=10, warmup=2, kind="cosine", min_ratio=0.1)
    assert [s.factor(i) for i in range(2)] == [0.5, 1.0]
    assert s.factor(2) == pytest.approx(1.0) and s.factor(10) == pytest.approx(0.1)
    f = [s.factor(i) for i in range(2, 11)]
    assert all(a >= b for a, b in zip(f, f[1:]))
    assert Schedule(1e-3, total=10).factor(7) == 1.0 and Schedule(1e-3, total=10, warmup=4).factor(1) == 0.5


def test_rate_is_the_fine_tuning_formula_exactly():
    """rate(step): what fine-tuning runs have always set (lr * (s + 1) / warmup, then lr/2 (1 + cos))."""
    lr, warmup, steps = 3e-4, 3, 20
    for step in range(steps + 2):
        if step < warmup:
            old = lr * (step + 1) / warmup
        else:
            t = (step - warmup) / max(steps - warmup, 1)
            old = lr * 0.5 * (1 + math.cos(math.pi * min(t, 1.0)))
        assert Schedule(lr, steps, warmup, "cosine").rate(step) == old


def test_lambda_and_step_schedules_set_the_rate_of_each_step():
    s = Schedule(2e-3, total=6, warmup=2, kind="cosine")
    p = torch.nn.Parameter(torch.zeros(1))
    a, b = torch.optim.SGD([p], lr=2e-3), torch.optim.SGD([p], lr=2e-3)
    la, sb = LambdaSchedule(a, s), StepSchedule(b, s)
    for step in range(6):
        la.before(step)
        sb.before(step)
        assert a.param_groups[0]["lr"] == 2e-3 * s.factor(step)
        assert b.param_groups[0]["lr"] == s.rate(step) == pytest.approx(2e-3 * s.factor(step), rel=1e-15)
        a.step()
        b.step()
        la.after()
        sb.after()
    assert la.state_dict()["last_epoch"] == 6 and sb.state_dict() is None
