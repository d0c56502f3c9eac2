"""The pipeline benchmark runs end to end on a tiny rendered split and prints COFFEE beside SIFT and, with
their packages installed, beside the learned pipelines."""

from __future__ import annotations

import pytest
import torch

from coffee.eval import timing as T
from coffee.eval.bench import pipeline as P


@pytest.fixture(scope="module")
def tiny_frames(tmp_path_factory) -> list[dict]:
    from coffee.data import AsteroidPairs, make_tiny_split

    root = tmp_path_factory.mktemp("pipeline")
    make_tiny_split(root, "test", num_pairs=1, image_size=96, seed=3)
    return [AsteroidPairs(root, "test")[0]]


def test_report_ratios():
    a, b = T.StageTimes("SIFT"), T.StageTimes("X")
    for s, v in (("detector", 0.02), ("pose", 0.02)):
        a.add(s, v)
        b.add(s, v / 2)
    text = P.report([a, b])
    assert a.frame_ms == pytest.approx(40.0) and b.frame_ms == pytest.approx(20.0)
    assert "2.00x" in text and "1.00x" in text


def test_report_ratio_to_coffee_on_the_same_device():
    coffee, sift = T.StageTimes("COFFEE (cpu)"), T.StageTimes("SIFT")
    deep, gpu = T.StageTimes("DISK (cpu)"), T.StageTimes("DISK (cuda)", device="cuda")
    for stage, v in (("resample", 0.001), ("detector", 0.002), ("descriptor", 0.002), ("pose", 0.005)):
        coffee.add(stage, v)
    for rec, v in ((sift, 0.02), (deep, 0.1), (gpu, 0.1)):
        rec.add(T.DETECT_DESCRIBE if rec is not sift else "detector", v)
    assert coffee.ms(T.DETECT_DESCRIBE) == pytest.approx(5.0)  # the sum of its parts
    rows = P.report([coffee, sift, deep, gpu]).splitlines()[-4:]  # the pipeline table, no notes
    lines = {"".join(ln.split()[:2]): ln for ln in rows}
    # ms/frame 10 (COFFEE), 20 (SIFT), 100 (DISK): COFFEE 2x SIFT's speed and 10x DISK's on the CPU; no
    # COFFEE on the GPU, so no ratio there.
    assert lines["COFFEE(cpu)"].split()[-4:-2] == ["2.00x", "1.00x"]
    assert lines["DISK(cpu)"].split()[-3] == "10.00x" and lines["DISK(cuda)"].split()[-3] == "nanx"


@pytest.mark.slow
def test_bench_pipeline_main_times_the_shipped_model(capsys):
    P.main(["--size", "96", "--pairs", "1", "--repeats", "1", "--max-keypoints", "128", "--no-learned"])
    out = capsys.readouterr().out
    for name in ("COFFEE (cpu)", "SIFT", "ORB", "AKAZE", "fps vs SIFT", "COFFEE faster by", "target (CPU"):
        assert name in out, name
    assert "weights: the shipped reference" in out and "random weights" not in out and "LightGlue" not in out
    assert "runtime onnx" in out  # as it ships: ONNX Runtime for the shipped weights on a CPU


@pytest.mark.slow
def test_bench_pipeline_times_both_runtimes(capsys):
    """``--runtime torch onnx``: a row for each, the first the COFFEE row the ratios and targets read."""
    args = ["--size", "96", "--pairs", "1", "--repeats", "1", "--methods", "sift", "--no-learned"]
    P.main([*args, "--runtime", "torch", "onnx"])
    out = capsys.readouterr().out
    assert "COFFEE (cpu)" in out and "COFFEE onnx (cpu)" in out
    assert "runtime torch" in out and "runtime onnx" in out  # each row's note says which ran
    assert "target (CPU" in out
    for runtime in ("onnx", "int8", "bf16"):
        with pytest.raises(SystemExit, match="drop --random-weights"):
            P.main([*args, "--runtime", runtime, "--random-weights"])


def test_bench_coffee_with_random_weights_only_when_asked(tiny_frames):
    small = {"matcher": {"descriptor_dim": 32, "n_layers": 1, "num_heads": 1}}
    rec = P.bench_coffee(tiny_frames, torch.device("cpu"), model_config=small, pose_k=50)
    assert rec.note.startswith("random weights") and rec.name == "COFFEE (cpu)"
    assert set(rec.stages) == {"resample", "detector", "descriptor", "matcher", "pose"}
    assert all(len(v) == 1 and min(v) >= 0 for v in rec.stages.values())
    assert len(rec.keypoints) == len(rec.matches) == 1 and rec.keypoints[0] > 0


def _keypoints_column(out: str) -> dict[str, int]:
    lines = out.splitlines()
    table = lines[next(i for i, ln in enumerate(lines) if ln.startswith("pipeline")) + 1 :]
    return {ln.split()[0]: int(ln.split()[-2]) for ln in table if ln.endswith(tuple("0123456789"))}


@pytest.mark.slow
def test_bench_pipeline_keeps_coffees_own_keypoint_budget(capsys):
    """``--max-keypoints`` caps the baselines; COFFEE runs at its weights' budget as ``relative_pose`` does,
    unless ``--coffee-max-keypoints`` sets one."""
    args = ["--size", "96", "--pairs", "1", "--repeats", "1", "--methods", "sift", "--no-learned"]
    P.main([*args, "--max-keypoints", "8"])
    kept = _keypoints_column(capsys.readouterr().out)
    assert kept["SIFT"] <= 8 < kept["COFFEE"], kept
    P.main([*args, "--max-keypoints", "8", "--coffee-max-keypoints", "8"])
    capped = _keypoints_column(capsys.readouterr().out)
    assert capped["COFFEE"] <= 8, capped


@pytest.mark.slow
def test_bench_pipeline_learned_rows(capsys, learned_packages):
    args = ["--size", "96", "--pairs", "1", "--repeats", "1", "--max-keypoints", "128", "--methods", "sift"]
    P.main([*args, "--device", "cpu"])
    out = capsys.readouterr().out
    lines = out.splitlines()
    table = lines[next(i for i, ln in enumerate(lines) if ln.startswith("pipeline")) + 1 :]
    rows = {ln.split()[0]: ln.split() for ln in table if ln.endswith(tuple("0123456789")) and "(cpu)" in ln}
    for name in ("COFFEE", "DISK+LightGlue", "ALIKED+LightGlue", "XFeat+LighterGlue"):
        assert name in rows, (name, out)
        assert float(rows[name][-3].rstrip("x")) > 0  # COFFEE faster by, a measured ratio
    assert "an order of magnitude faster than deep learning pipelines" in out
