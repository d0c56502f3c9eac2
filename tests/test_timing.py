"""coffee.timing: the one mechanism stages are timed with."""

from __future__ import annotations

import time

import pytest

from coffee.timing import Laps, stage, total


def test_stage_adds_the_block_sums_repeats_and_counts_a_failed_one():
    timings: dict[str, float] = {}
    with stage(timings, "a"):
        time.sleep(0.01)
    with pytest.raises(RuntimeError), stage(timings, "a"):
        time.sleep(0.01)
        raise RuntimeError
    with stage(timings, "b"):
        pass
    assert set(timings) == {"a", "b"} and timings["a"] >= 0.02 and timings["b"] < 0.01
    timings["total"] = 123.0
    assert total(timings) == pytest.approx(timings["a"] + timings["b"])


def test_no_dict_times_nothing():
    with stage(None, "a"):
        pass
    laps = Laps(None)
    laps.lap("a")
    assert laps.timings is None


def test_laps_split_consecutive_stages():
    timings: dict[str, float] = {}
    laps = Laps(timings)
    time.sleep(0.01)
    laps.lap("first")
    laps.lap("second")
    time.sleep(0.01)
    laps.lap("first")
    assert timings["first"] >= 0.02 and timings["second"] < 0.01
