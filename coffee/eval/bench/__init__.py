"""The benchmarks, one module each: ``python -m coffee.bench NAME [options]`` runs ``coffee.eval.bench.NAME``.

Each bench prints COFFEE beside its counterparts (OpenCV, the learned baselines) on the same frames in the
same run, and runs the shipped reference model unless told otherwise (``--checkpoint``, or the explicit
random-weights options). They share the evaluation's methods (:mod:`coffee.eval.baselines`,
:mod:`coffee.eval.learned`), data (:mod:`coffee.eval.data`), timing (:mod:`coffee.eval.timing`) and pose runs
(:mod:`coffee.eval.pose_runs`).
"""

from __future__ import annotations

import importlib
import pkgutil
import sys

__all__ = ["available", "main"]


def available() -> list[str]:
    """The benches' names: every module of this package."""
    return sorted(m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_"))


def main(argv: list[str] | None = None) -> None:
    """Run the bench named by ``argv[0]`` with the rest of ``argv`` (None: the command line)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    names = available()
    if not argv or argv[0] in {"-h", "--help"}:
        print(f"usage: python -m coffee.bench {{{','.join(names)}}} [options]")
        return
    if argv[0] not in names:
        raise SystemExit(f"unknown benchmark {argv[0]!r}; choose one of {names}")
    # By name: a bench's imports (lightning, the renderer, ...) load only when it runs.
    importlib.import_module(f"{__name__}.{argv[0]}").main(argv[1:])
