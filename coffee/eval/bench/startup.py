"""``python -m coffee.bench startup``: how long a fresh process takes to import torch, load the shipped
model and answer ``python -m coffee.pose --help``.

Each command runs ``--runs`` times in a fresh interpreter (the commands take turns, so that a change of a
shared machine's load reaches all alike); the table gives the minimum and median wall seconds and each
command's extra over ``import torch``. The target: the shipped model loads within 1 s of ``import torch``.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

__all__ = ["COMMANDS", "TARGET_S", "main", "time_commands"]

# label -> the interpreter's arguments; the first is the reference the others are read against.
COMMANDS: dict[str, list[str]] = {
    "import torch": ["-c", "import torch"],
    "Coffee.from_pretrained()": ["-c", "from coffee import Coffee; Coffee.from_pretrained()"],
    "python -m coffee.pose --help": ["-m", "coffee.pose", "--help"],
}
TARGET_S = 1.0  # the shipped model's load over import torch


def time_commands(commands: dict[str, list[str]], runs: int) -> dict[str, list[float]]:
    """Wall seconds of each command in a fresh ``sys.executable`` process, ``runs`` times, in turns.

    Raises:
        RuntimeError: a command failed (its stderr in the message).
    """
    seconds: dict[str, list[float]] = {label: [] for label in commands}
    for _ in range(runs):
        for label, args in commands.items():
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, *args], capture_output=True, text=True, check=False)
            seconds[label].append(time.perf_counter() - t0)
            if proc.returncode != 0:
                raise RuntimeError(f"{label!r} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    return seconds


def main(argv: list[str] | None = None) -> dict[str, list[float]]:
    """Time the commands, print the table and the target's verdict, return every run's seconds."""
    p = argparse.ArgumentParser(prog="python -m coffee.bench startup", description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=5, help="fresh processes per command")
    args = p.parse_args(argv)
    if args.runs < 1:
        raise SystemExit("--runs must be at least 1")
    seconds = time_commands(COMMANDS, args.runs)
    reference = next(iter(seconds))
    base = statistics.median(seconds[reference])
    width = max(map(len, seconds))
    print(f"start-up of fresh processes ({args.runs} runs each, {sys.executable}); seconds")
    print(f"{'command':<{width}} {'min':>7} {'median':>7} {'+ over ' + reference:>20}")
    for label, runs in seconds.items():
        median = statistics.median(runs)
        print(f"{label:<{width}} {min(runs):>7.3f} {median:>7.3f} {median - base:>20.3f}")
    extra = statistics.median(seconds["Coffee.from_pretrained()"]) - base
    verdict = "yes" if extra <= TARGET_S else "no"
    print(f"target: the shipped model loads within {TARGET_S:g} s of {reference}: {verdict} ({extra:.3f} s)")
    return seconds


if __name__ == "__main__":
    main()
