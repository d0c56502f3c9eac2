"""``python -m coffee.bench NAME``: the command of the benchmarks, which live in :mod:`coffee.eval.bench`."""

from coffee.eval.bench import main

__all__ = ["main"]
