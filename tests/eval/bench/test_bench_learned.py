"""``python -m coffee.bench learned``: the learned baselines timed like the pipeline benchmark's methods."""

from __future__ import annotations

import pytest

from coffee.eval.bench import learned as BL
from coffee.eval.bench.pipeline import bench_method
from coffee.eval.learned import LearnedMethod
from tests.eval.scene import scene_pair


def test_bench_method_times_every_stage():
    # Random DISK weights where the package is missing: timing does not depend on them.
    method = LearnedMethod("disk", "mnn", max_keypoints=128, allow_random=True)
    rec = bench_method(method, [scene_pair(96, seed) for seed in range(2)], pose_k=50, repeats=1)
    assert set(rec.stages) == {"detect+describe", "matcher", "pose"} and rec.name == "DISK+MNN (cpu)"
    assert all(len(v) == 2 and min(v) >= 0 for v in rec.stages.values())
    assert rec.frame_ms == pytest.approx(sum(rec.ms(s) for s in rec.stages)) and rec.frame_ms > 0
    assert len(rec.keypoints) == 2 and 0 < max(rec.keypoints) <= 128
    unavailable = LearnedMethod("dedode", "mnn")
    with pytest.raises(ValueError, match="unavailable"):
        bench_method(unavailable, [scene_pair(96)])


@pytest.mark.slow
def test_bench_learned_main(capsys):
    BL.main(["--size", "96", "--pairs", "1", "--repeats", "1", "--max-keypoints", "128", "--methods", "disk"])
    out = capsys.readouterr().out
    assert "COFFEE (cpu)" in out and "SIFT" in out and "fps vs SIFT" in out
    assert "DISK+LightGlue" in out  # its row, or why it is unavailable
