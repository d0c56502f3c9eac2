"""The pipeline benchmark runs end to end on a tiny rendered split and prints COFFEE beside SIFT."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from coffee.bench import pipeline as P


def test_peak_memory_sees_an_allocation():
    with P.PeakMemory(torch.device("cpu")) as mem:
        block = np.ones(64 * 2**20 // 8)  # 64 MiB, touched
        block += 1
    assert mem.peak_mib > 30, mem.peak_mib


def test_report_ratios():
    a, b = P.StageTimes("SIFT"), P.StageTimes("X")
    for s, v in (("detector", 0.02), ("pose", 0.02)):
        a.add(s, v)
        b.add(s, v / 2)
    text = P.report([a, b])
    assert a.frame_ms == pytest.approx(40.0) and b.frame_ms == pytest.approx(20.0)
    assert "2.00x" in text and "1.00x" in text


@pytest.mark.slow
def test_bench_pipeline_main(capsys):
    pytest.importorskip("coffee.pipeline")
    P.main(["--size", "96", "--pairs", "1", "--repeats", "1", "--max-keypoints", "128", "--device", "cpu"])
    out = capsys.readouterr().out
    for name in ("COFFEE (cpu)", "SIFT", "ORB", "AKAZE", "fps vs SIFT", "random weights", "target (CPU"):
        assert name in out, name
