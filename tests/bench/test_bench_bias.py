"""The bias benchmark: the signed rotation error against analytic cases, its summary, and a tiny run."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from coffee.bench import bias as B
from coffee.bench.cameras import MethodRun
from coffee.data.motion import axis_angle_matrix

TINY = ["--frames", "4", "--size", "80", "--spp", "1", "--subdivisions", "4", "--quiet"]


@pytest.mark.parametrize("eps_deg", [-3.0, -0.5, 0.0, 0.25, 4.0])
@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_signed_error_is_the_extra_turn_about_the_true_axis(eps_deg, direction):
    # Whichever way the body turns, an estimate that turned further is positive, one that turned less is
    # negative, by exactly the extra angle.
    a = direction * np.array([0.3, -0.9, 0.2])
    theta = math.radians(12.0)
    R_gt = axis_angle_matrix(a, theta)
    R_est = axis_angle_matrix(a, theta + math.radians(eps_deg))
    assert math.degrees(B.signed_rotation_error(R_est, R_gt)) == pytest.approx(eps_deg, abs=1e-9)


def test_error_off_the_axis_does_not_count_and_no_motion_is_minus_theta():
    a, theta = np.array([0.0, 1.0, 0.0]), math.radians(12.0)
    R_gt = axis_angle_matrix(a, theta)
    tilt = axis_angle_matrix(np.array([1.0, 0.0, 0.3]), math.radians(5.0))  # an axis normal to a
    assert B.signed_rotation_error(tilt @ R_gt, R_gt) == pytest.approx(0.0, abs=1e-12)
    assert B.signed_rotation_error(R_gt @ tilt, R_gt) == pytest.approx(0.0, abs=1e-12)  # either side
    assert B.signed_rotation_error(np.eye(3), R_gt) == pytest.approx(-theta, abs=1e-12)
    # Small error about a mixed axis: its projection onto a, to first order.
    w = math.radians(1.0) * np.array([0.6, 0.8, 0.0])
    R_est = axis_angle_matrix(w, np.linalg.norm(w)) @ R_gt
    assert B.signed_rotation_error(R_est, R_gt) == pytest.approx(0.8 * math.radians(1.0), rel=1e-9)


def test_signed_error_rejects_bad_input():
    with pytest.raises(ValueError, match="too small"):
        B.signed_rotation_error(np.eye(3), np.eye(3))
    with pytest.raises(ValueError, match=r"\(3,3\)"):
        B.signed_rotation_error(np.eye(4), np.eye(3))


def test_summary_counts_failures_apart_from_the_bias():
    a, theta = np.array([0.0, 1.0, 0.0]), math.radians(10.0)
    R_gt = axis_angle_matrix(a, theta)
    run = MethodRun("X")
    for eps in (-2.0, -1.0, 0.0):
        run.add(True, axis_angle_matrix(a, theta + math.radians(eps)), R_gt, 0.1, 50, "")
    run.add(False, np.eye(3), R_gt, 0.1, 2, "too few matches (2, need 5)")
    s = B.bias_summary(run)
    assert s["pairs"] == 4 and s["no_pose"] == 1 and s["good"] == 3
    assert s["bias_deg"] == pytest.approx(-1.0) and s["stderr_deg"] == pytest.approx(1.0 / math.sqrt(3))
    assert s["bias_rad"] == pytest.approx(math.radians(-1.0)) and s["median_deg"] == pytest.approx(-1.0)
    assert s["mean_abs_deg"] == pytest.approx(1.0) and s["geodesic_mean_deg"] == pytest.approx(1.0)
    assert s["bias_no_pose_identity_deg"] == pytest.approx((-3.0 - 10.0) / 4)  # the failure at -theta
    assert np.isnan(B.signed_errors(run)[3])
    table = B.format_table([run, MethodRun("SIFT")])
    assert "too few matches x1" in table and "SIFT + MAGSAC" in table and "n/a" in table


def test_bench_bias_end_to_end(tmp_path, capsys, refine_calls):
    out = tmp_path / "out"
    out.mkdir()
    argv = [*TINY, "--root", str(tmp_path / "cache"), "--plot", str(out / "bias.png")]
    argv += ["--json", str(out / "bias.json"), "--markdown", str(out / "bias.md")]
    res = B.main(argv)
    text = capsys.readouterr().out
    for name in ("bias benchmark: 3 pairs", "COFFEE", "SIFT + MAGSAC", "bias rad", "no pose"):
        assert name in text, name
    for method in ("COFFEE", "SIFT"):
        r = res[method]
        assert (
            r["pairs"] == 3
            and len(r["signed_error_deg"]) == 3
            and r["true_angle_deg"] == pytest.approx([12.0] * 3)
        )
        assert r["no_pose"] == sum(not ok for ok in r["ok"]) == sum(r["reasons"].values())
        assert [e is None for e in r["signed_error_deg"]] == [not ok for ok in r["ok"]]
    assert (out / "bias.png").stat().st_size > 0 and json.loads((out / "bias.json").read_text())["SIFT"]
    page = (out / "bias.md").read_text()
    assert "python -m coffee.bench bias --frames 4" in page and "(bias.png)" in page
    assert "[start:bias-table]" in page and "[end:bias-table]" in page
    # The renders are cached: a rerun renders nothing and measures the same frames.
    from coffee.data.generate import generate_split

    again = B.main([*TINY, "--root", str(tmp_path / "cache")])
    assert generate_split.last_stats["pairs"] == 0
    assert again["SIFT"]["signed_error_deg"] == res["SIFT"]["signed_error_deg"]
    # --pose-refine reaches COFFEE's solver and SIFT's alike.
    assert refine_calls and not any(refine_calls)  # the runs above: off by default
    refine_calls.clear()
    capsys.readouterr()
    B.main([*TINY, "--root", str(tmp_path / "cache"), "--pose-refine"])
    assert "poses polished on their inliers" in capsys.readouterr().out
    assert refine_calls and all(refine_calls)
