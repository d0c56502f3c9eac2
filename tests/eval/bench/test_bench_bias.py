"""The bias benchmark: the signed rotation error against analytic cases, its summary, and a tiny run."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from coffee.data.motion import axis_angle_matrix
from coffee.eval.bench import bias as B
from coffee.eval.pose_runs import MethodRun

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
    assert s["mean_matches"] == pytest.approx((3 * 50 + 2) / 4)  # a failed pair's matches count too
    assert np.isnan(B.signed_errors(run)[3])
    table = B.format_table([run, MethodRun("SIFT")])
    assert "too few matches x1" in table and "SIFT + MAGSAC" in table and "n/a" in table


def _spin_run(name: str, errors_deg: list[float | None]) -> MethodRun:
    """A run of 10 degree spins about y, estimated with the given signed errors (None: no pose)."""
    a, theta = np.array([0.0, 1.0, 0.0]), math.radians(10.0)
    run = MethodRun(name)
    for e in errors_deg:
        R = np.eye(3) if e is None else axis_angle_matrix(a, theta + math.radians(e))
        run.add(e is not None, R, axis_angle_matrix(a, theta), 0.1, 50, "" if e is not None else "too few")
    return run


def test_pooled_bias_is_taken_sequence_by_sequence():
    # Sequence biases: COFFEE -1, -3, +1 (its second sequence has a failure, left out of that bias);
    # SIFT -2, -2, -5.
    sequences = [
        [_spin_run("COFFEE", [-1.0, -1.0]), _spin_run("SIFT", [-2.0, -2.0])],
        [_spin_run("COFFEE", [-3.0, None]), _spin_run("SIFT", [-1.0, -3.0])],
        [_spin_run("COFFEE", [0.0, 2.0]), _spin_run("SIFT", [-5.0, -5.0])],
    ]
    pooled = B.pool_sequences(sequences)
    coffee, sift = pooled["runs"]
    assert len(coffee.ok) == len(sift.ok) == 6 and coffee.reasons["too few"] == 1
    # Every pair in one run: COFFEE's pair-level bias weighs the sequences by their poses.
    assert B.bias_summary(coffee)["bias_deg"] == pytest.approx((-1 - 1 - 3 + 0 + 2) / 5)
    m = pooled["methods"]
    assert m["COFFEE"]["sequence_bias_deg"] == pytest.approx([-1.0, -3.0, 1.0])
    assert m["COFFEE"]["sequence_mean_deg"] == pytest.approx(-1.0)
    assert m["COFFEE"]["sequence_stderr_deg"] == pytest.approx(2.0 / math.sqrt(3))  # std 2 over 3
    assert m["SIFT"]["sequence_mean_deg"] == pytest.approx(-3.0)
    d = pooled["difference"]
    assert d["sequence_deg"] == pytest.approx([1.0, -1.0, 6.0]) and d["mean_deg"] == pytest.approx(2.0)
    assert d["smaller"] == 2  # |-1| < |-2| and |1| < |-5|, not |-3| < |-2|
    text = B.format_pooled(pooled)
    assert "every pair of the 3 sequences" in text and "smaller in magnitude on 2 of 3" in text
    with pytest.raises(ValueError, match="same methods"):
        B.pool_sequences([sequences[0], sequences[1][:1]])
    with pytest.raises(ValueError, match="runs of one method"):
        B.pool_sequences([sequences[0], sequences[1][::-1]])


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
    # COFFEE polishes its poses as it ships; --pose-refine polishes SIFT's too.
    assert any(refine_calls) and not all(refine_calls)  # the runs above: COFFEE's only
    refine_calls.clear()
    capsys.readouterr()
    B.main([*TINY, "--root", str(tmp_path / "cache"), "--pose-refine"])
    assert "COFFEE's and SIFT's poses polished on their inliers" in capsys.readouterr().out
    assert refine_calls and all(refine_calls)


def test_bench_bias_pools_several_seeds(tmp_path, capsys):
    out = tmp_path / "bias.json"
    page = tmp_path / "bias.md"
    argv = [*TINY, "--root", str(tmp_path / "cache"), "--seed", "0", "3", "--json", str(out)]
    res = B.main([*argv, "--markdown", str(page)])
    text = capsys.readouterr().out
    assert (
        "seed 0," in text and "seed 3," in text and "2 sequences of 3 pairs" in text and "seeds 0 3" in text
    )
    # The page's included table is the pooled one; each sequence's follows it.
    md = page.read_text()
    included = md.split("[start:bias-table]")[1].split("[end:bias-table]")[0]
    assert "every pair of the 2 sequences" in included and "seed 3," not in included
    assert "## Each sequence" in md and "seed 3," in md.split("## Each sequence")[1]
    assert [s["seed"] for s in res["sequences"]] == [0, 3]
    one = B.main([*TINY, "--root", str(tmp_path / "cache"), "--seed", "3"])
    assert res["sequences"][1]["SIFT"]["signed_error_deg"] == one["SIFT"]["signed_error_deg"]
    for method in ("COFFEE", "SIFT"):
        assert res[method]["pairs"] == 6 and len(res[method]["sequence_bias_deg"]) == 2
    # Each sequence's bias in the pooled numbers is that sequence's own, as a run of it alone gives.
    np.testing.assert_allclose(res["SIFT"]["sequence_bias_deg"][1], one["SIFT"]["bias_deg"])
    saved = json.loads(out.read_text())
    assert saved["difference"]["sequence_deg"] == pytest.approx(
        [a - b for a, b in zip(res["COFFEE"]["sequence_bias_deg"], res["SIFT"]["sequence_bias_deg"])],
        nan_ok=True,
    )


def test_bench_bias_bounds_are_rows_beside_the_methods(tmp_path, capsys):
    argv = [*TINY, "--root", str(tmp_path / "cache"), "--seed", "0", "3", "--oracle", "0", "2", "--ceiling"]
    res = B.main(argv)
    text = capsys.readouterr().out
    bounds = [
        "COFFEE, matches within 0 px",
        "SIFT, matches within 0 px",
        "COFFEE, matches within 2 px",
        "SIFT, matches within 2 px",
        "COFFEE's keypoints, ground-truth matches",
    ]
    for name in bounds:
        assert name in text and res[name]["pairs"] == 6, name
    assert "matcher for this detector. Bounds, not methods" in text
    # No match is within 0 px of the truth: no pose, for the reason the solver gives.
    for name in bounds[:2]:
        assert res[name]["no_pose"] == 6 and "too few matches" in res[name]["reasons"]
    # A bound keeps a subset of the matches its method selects.
    for seq in res["sequences"]:
        for method in ("COFFEE", "SIFT"):
            kept, full = seq[f"{method}, matches within 2 px"]["matches"], seq[method]["matches"]
            assert all(k <= f for k, f in zip(kept, full)) and sum(kept) < sum(full)
    # The difference is still COFFEE's bias minus SIFT's, the two as users run them.
    assert res["difference"]["sequence_deg"] == pytest.approx(
        [a - b for a, b in zip(res["COFFEE"]["sequence_bias_deg"], res["SIFT"]["sequence_bias_deg"])],
        nan_ok=True,
    )
