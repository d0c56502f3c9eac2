"""Smoke test of ``python -m coffee.bench detector`` at a tiny size (synthetic frame, no rendering)."""

from __future__ import annotations

import pytest
import torch

from coffee.eval.bench import detector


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


def test_bench_detector_compares_filters(capsys: pytest.CaptureFixture[str]) -> None:
    """``--filters own kornia kornia-blur kornia-diff``: one row per variant, timed against the first, and
    the same keypoints as the detector's own filters (kornia's give the same values, up to rounding)."""
    threads = torch.get_num_threads()
    names = ["own", "kornia", "kornia-blur", "kornia-diff"]
    try:
        detector.main(
            ["--sizes", "96", "--repeats", "1", "--synthetic", "--threads", "1", "--filters", *names]
        )
    finally:
        torch.set_num_threads(threads)
    rows = {f[1]: f for f in (line.split() for line in capsys.readouterr().out.splitlines()) if len(f) == 6}
    assert set(names) <= set(rows)
    assert float(rows["own"][3]) == 1.0
    for name in names:
        assert float(rows[name][2]) > 0 and int(rows[name][4]) > 0
        # The same keypoints, up to float32 rounding: kornia 0.9.2's blur moves them by 4e-6 px here.
        assert float(rows[name][5]) < 1e-4, rows[name]


def test_filters_patch_and_restore() -> None:
    import coffee.feature.shadow as shadow

    own = shadow._gaussian_blur, shadow._differences
    with detector.filters("kornia-blur"):
        assert shadow._gaussian_blur is detector.kornia_blur and shadow._differences is own[1]
    with detector.filters("kornia"):
        assert shadow._differences is detector.kornia_differences
    assert (shadow._gaussian_blur, shadow._differences) == own
    with pytest.raises(ValueError, match="filters"), detector.filters("sobel"):
        pass
