"""Smoke test of ``python -m coffee.bench detector`` at a tiny size (synthetic frame, no rendering)."""

from __future__ import annotations

import pytest
import torch

from coffee.bench import detector


def test_bench_detector_prints_both_and_ratio(capsys: pytest.CaptureFixture[str]) -> None:
    threads = torch.get_num_threads()
    try:
        detector.main(["--sizes", "96", "--repeats", "1", "--synthetic", "--threads", "1"])
    finally:
        torch.set_num_threads(threads)
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if line.strip().startswith("96"))
    fields = row.split()
    assert fields[1] == "synthetic" and int(fields[3]) > 0 and int(fields[5]) >= 0
    assert float(fields[6]) > 0


def test_synthetic_frame_has_shadows() -> None:
    image, K, sun = detector.synthetic_frame(128)
    assert image.shape == (128, 128) and image.min() >= 0 and image.max() <= 1
    assert (image < 0.1).mean() > 0.01 and abs((sun**2).sum() - 1) < 1e-9 and K.shape == (3, 3)
