"""python -m coffee.bench tradeoff: a method's point from its per-pair results, and the chart."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from coffee.eval.bench import tradeoff
from coffee.eval.bench.tradeoff import COFFEE_VARIANTS, TradeoffRow, main, plot_speed_accuracy
from coffee.eval.pose_runs import MethodRun


def _run(errors_deg: list[float], ok: list[bool]) -> MethodRun:
    run = MethodRun("m")
    for e, found in zip(errors_deg, ok):
        R_gt = Rotation.from_rotvec([0.0, 0.0, np.radians(10.0)]).as_matrix()
        R = Rotation.from_rotvec([0.0, 0.0, np.radians(10.0 + e)]).as_matrix()
        run.add(found, R, R_gt, 0.1, 50, "" if found else "too few matches (3, need 5)")
    return run


def test_a_row_counts_good_wrong_and_missing_poses():
    # Four found poses (1, 2, 12, 0.5 deg off) and one without: its error is the identity's, 10 deg.
    row = TradeoffRow.of("m", "classical", 80.0, _run([1, 2, 12, 0.5, 0], [True, True, True, True, False]))
    assert row.pairs == 5 and row.ms_per_frame == 80.0
    assert row.good_rate == pytest.approx(3 / 5) and row.wrong_rate == pytest.approx(1 / 5)
    assert row.no_pose_rate == pytest.approx(1 / 5)
    assert row.median_deg == pytest.approx(2.0, abs=1e-6)


def test_the_chart_is_written(tmp_path):
    rows = [
        TradeoffRow.of("COFFEE", "COFFEE", 300.0, _run([0.5, 1.0], [True, True])),
        TradeoffRow.of("SIFT", "classical", 90.0, _run([2.0, 20.0], [True, True])),
        TradeoffRow.of("DISK+LightGlue (cpu)", "learned", 2500.0, _run([1.0, 3.0], [True, False])),
    ]
    path = plot_speed_accuracy(rows, tmp_path / "chart.png", "test")
    assert path.is_file() and path.stat().st_size > 10_000


def test_unknown_variants_and_sets_are_refused():
    assert set(COFFEE_VARIANTS) >= {"COFFEE", "COFFEE onnx"}
    with pytest.raises(SystemExit, match="unknown COFFEE variants"):
        main(["/tmp/x:val", "--coffee", "COFFEE,turbo"])
    with pytest.raises(SystemExit, match="ROOT:SPLIT"):
        main(["nosplit", "--coffee", "COFFEE", "--no-learned"])


def test_the_reduced_precision_variants_run_where_the_cpu_has_them(monkeypatch):
    monkeypatch.setattr(tradeoff, "cpu_multiplies_bfloat16", lambda: False)
    monkeypatch.setattr(tradeoff, "cpu_multiplies_int8", lambda: False)
    names = tradeoff.default_variants()
    assert "COFFEE onnx" in names and not {"COFFEE bf16", "COFFEE int8"} & set(names)
    monkeypatch.setattr(tradeoff, "cpu_multiplies_int8", lambda: True)
    names = tradeoff.default_variants()
    assert {"COFFEE int8", "COFFEE fast int8"} <= set(names) and "COFFEE bf16" not in names
    monkeypatch.setattr(tradeoff, "cpu_multiplies_bfloat16", lambda: True)
    assert {"COFFEE bf16", "COFFEE fast bf16", "COFFEE onnx"} <= set(tradeoff.default_variants())
