"""The warm-up + cosine schedule against its formula, and its argument checks."""

from __future__ import annotations

import math

import pytest
import torch

from coffee.lit.schedules import warmup_cosine


def _lrs(groups: list[float], steps: int, **kwargs) -> list[list[float]]:
    params = [torch.nn.Parameter(torch.zeros(1)) for _ in groups]
    opt = torch.optim.SGD([{"params": [p], "lr": lr} for p, lr in zip(params, groups, strict=True)])
    sched = warmup_cosine(opt, **kwargs)
    out = []
    for _ in range(steps):
        out.append([g["lr"] for g in opt.param_groups])
        opt.step()
        sched.step()
    return out


def test_rises_linearly_then_follows_the_cosine_and_holds():
    lrs = _lrs([1e-4, 1e-3], 30, warmup_steps=4, T_max=20, eta_min=1e-6)
    for t, (a, b) in enumerate(lrs):
        for peak, got in ((1e-4, a), (1e-3, b)):
            if t < 4:
                want = peak * (t + 1) / 4
            else:
                s = min((t - 4) / 16, 1.0)
                want = 1e-6 + (peak - 1e-6) * 0.5 * (1 + math.cos(math.pi * s))
            assert got == pytest.approx(want, rel=1e-9)
    assert lrs[3][0] == pytest.approx(1e-4) and lrs[4][0] == pytest.approx(1e-4)  # the peak, then down
    assert all(row[0] == pytest.approx(1e-6) for row in lrs[20:])  # held, not rising as torch's cosine


def test_no_warmup_starts_at_the_peak():
    lrs = _lrs([2e-4], 3, warmup_steps=0, T_max=2, eta_min=0.0)
    assert [r[0] for r in lrs] == pytest.approx([2e-4, 1e-4, 0.0], abs=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"warmup_steps": 10, "T_max": 10}, "warmup_steps < T_max"),
        ({"warmup_steps": -1, "T_max": 10}, "warmup_steps < T_max"),
        ({"warmup_steps": 1, "T_max": 10, "eta_min": 1.0}, "eta_min"),
    ],
)
def test_bad_arguments_are_refused(kwargs, match):
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1e-3)
    with pytest.raises(ValueError, match=match):
        warmup_cosine(opt, **kwargs)
