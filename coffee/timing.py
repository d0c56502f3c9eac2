"""Seconds per stage: the one mechanism the pipeline and the benches time their stages with.

```python
timings: dict[str, float] = {}
with stage(timings, "match"):
    ...
with stage(None, "pose"):  # no dict: nothing is timed, nothing costs
    ...
```

A stage entered again adds to its total, so a second look's matching counts under ``"match"`` with the
first look's. :class:`Laps` times stages that follow one another without a ``with`` block each.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager

__all__ = ["Laps", "stage", "total"]


def _now(cuda: bool) -> float:
    """The clock, after the GPU's queued kernels when ``cuda`` (so that a time holds its own stage's work)."""
    if cuda:
        import torch  # only on a GPU: the timing module itself stays free of torch

        torch.cuda.synchronize()
    return time.perf_counter()


@contextmanager
def stage(timings: dict[str, float] | None, name: str, cuda: bool = False) -> Iterator[None]:
    """Add the wall-clock seconds of the ``with`` block to ``timings[name]`` (nothing when ``timings`` is
    None). The time is added when the block raises too: a failed stage still cost it. With ``cuda`` the
    clock is read after the GPU's queued work on entry and on exit, so that the block's kernels count in it
    and earlier ones do not."""
    if timings is None:
        yield
        return
    t0 = _now(cuda)
    try:
        yield
    finally:
        timings[name] = timings.get(name, 0.0) + _now(cuda) - t0


def total(timings: Mapping[str, float]) -> float:
    """The sum of the stages (any ``"total"`` entry left out)."""
    return float(sum(v for k, v in timings.items() if k != "total"))


class Laps:
    """Consecutive stages: each :meth:`lap` adds the time since the last one to ``timings[name]``.

    Nothing is timed when ``timings`` is None. With ``cuda``, each lap first waits for the GPU, so that a
    lap holds its own stage's kernels and not the ones still queued before it.
    """

    def __init__(self, timings: dict[str, float] | None, cuda: bool = False) -> None:
        self.timings, self.cuda = timings, cuda
        self.t = _now(cuda) if timings is not None else 0.0

    def lap(self, name: str) -> None:
        if self.timings is not None:
            t = _now(self.cuda)
            self.timings[name] = self.timings.get(name, 0.0) + t - self.t
            self.t = t
