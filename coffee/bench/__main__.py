"""``python -m coffee.bench NAME [options]``: one benchmark per module of this package.

Each benchmark prints COFFEE next to its OpenCV counterpart on the same frames in the same run.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys

import coffee.bench


def _available() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(coffee.bench.__path__) if not m.name.startswith("_"))


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    names = _available()
    if not argv or argv[0] in {"-h", "--help"}:
        print(f"usage: python -m coffee.bench {{{','.join(names)}}} [options]")
        return
    if argv[0] not in names:
        raise SystemExit(f"unknown benchmark {argv[0]!r}; choose one of {names}")
    importlib.import_module(f"coffee.bench.{argv[0]}").main(argv[1:])


if __name__ == "__main__":
    main()
