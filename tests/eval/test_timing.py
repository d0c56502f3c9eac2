"""The evaluation's timing: stage clocks, peak memory, rounds."""

from __future__ import annotations

import mmap

import pytest
import torch

from coffee.eval import timing as T


def test_peak_memory_sees_an_allocation():
    # Fresh pages from the kernel, every one written: resident whatever the allocator held before.
    size = 64 * 2**20
    with T.PeakMemory(torch.device("cpu")) as mem:
        block = mmap.mmap(-1, size)
        block.write(b"\x01" * size)
    block.close()
    assert 60 < mem.peak_mib < 200, mem.peak_mib


def test_run_rounds_takes_turns_and_merges():
    calls = []

    def bench(name: str):
        def run() -> T.StageTimes:
            calls.append(name)
            rec = T.StageTimes(name, peak_mib=float(len(calls)))
            rec.add("pose", 0.001 * len(calls))
            return rec

        return run

    a, _ = T.run_rounds([bench("a"), bench("b")], rounds=2)
    assert calls == ["a", "b", "a", "b"]
    assert a.stages["pose"] == pytest.approx([0.001, 0.003]) and a.peak_mib == 3.0


def test_stage_times_add_frame_and_detect_describe_sum():
    rec = T.StageTimes("X")
    rec.add_frame({"resample": 0.001, "detector": 0.002, "descriptor": 0.003, "pose": 0.004}, 10, 5)
    assert rec.ms(T.DETECT_DESCRIBE) == pytest.approx(6.0) and rec.frame_ms == pytest.approx(10.0)
    assert rec.keypoints == [10] and rec.matches == [5] and rec.ms("matcher") != rec.ms("matcher")  # nan
