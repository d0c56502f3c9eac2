"""``python -m coffee.bench startup``: fresh processes timed, each command's row and the target's verdict."""

from __future__ import annotations

import re

import pytest

from coffee.eval.bench import startup


@pytest.mark.slow
def test_bench_startup_prints_every_command_and_the_difference(capsys):
    seconds = startup.main(["--runs", "1"])
    out = capsys.readouterr().out
    assert list(seconds) == list(startup.COMMANDS) and all(len(v) == 1 for v in seconds.values())
    for label in startup.COMMANDS:
        row = next(line for line in out.splitlines() if line.startswith(label))
        lo, median, extra = (float(x) for x in row[len(label) :].split())
        assert 0 < lo <= median and extra == pytest.approx(median - seconds["import torch"][0], abs=2e-3)
    verdict = next(line for line in out.splitlines() if line.startswith("target:"))
    answer, extra = re.search(r": (yes|no) \((-?[\d.]+) s\)$", verdict).groups()
    assert answer == ("yes" if float(extra) <= startup.TARGET_S else "no")


def test_a_failing_command_says_so():
    with pytest.raises(RuntimeError, match="boom"):
        startup.time_commands({"boom": ["-c", "raise SystemExit('boom')"]}, runs=1)
