"""Learning-rate schedules that torch does not ship as one scheduler, for ``model.scheduler`` targets.

A fine-tune from trained weights with a fresh optimiser loses ground in its first steps at the full rate,
before Adam's moment estimates settle; a linear warm-up lets them settle before the steps grow.
"""

from __future__ import annotations

import math

from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR

__all__ = ["warmup_cosine"]


def warmup_cosine(optimizer: Optimizer, warmup_steps: int, T_max: int, eta_min: float = 0.0) -> LambdaLR:
    """A linear warm-up to each group's learning rate, then a cosine down to ``eta_min``, held after.

    Step ``t`` (0-based, the scheduler's count) gives ``lr * (t + 1) / warmup_steps`` while
    ``t < warmup_steps``, then ``eta_min + (lr - eta_min) * (1 + cos(pi * s)) / 2`` with
    ``s = (t - warmup_steps) / (T_max - warmup_steps)``, and ``eta_min`` from ``T_max`` on (torch's
    ``CosineAnnealingLR`` would rise again). Use it with ``model.scheduler_interval: step``.

    Args:
        optimizer: its groups' ``lr`` are the peaks.
        warmup_steps: steps of the linear rise (0: none).
        T_max: step at which the cosine reaches ``eta_min``; more than ``warmup_steps``.
        eta_min: the final learning rate, below every group's peak.

    Returns:
        A ``LambdaLR`` with one factor per parameter group.
    """
    if warmup_steps < 0 or T_max <= warmup_steps:
        raise ValueError(f"need 0 <= warmup_steps < T_max, got warmup_steps={warmup_steps}, T_max={T_max}")
    peaks = [float(g["lr"]) for g in optimizer.param_groups]
    if eta_min < 0 or any(eta_min >= p for p in peaks):
        raise ValueError(f"eta_min must be in [0, lr) for every group, got {eta_min} with lr {peaks}")

    def factor(peak: float):
        floor = eta_min / peak

        def f(t: int) -> float:
            if t < warmup_steps:
                return (t + 1) / warmup_steps
            s = min((t - warmup_steps) / (T_max - warmup_steps), 1.0)
            return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * s))

        return f

    return LambdaLR(optimizer, [factor(p) for p in peaks])
