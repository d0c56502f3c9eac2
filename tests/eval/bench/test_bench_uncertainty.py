"""``python -m coffee.bench uncertainty`` prints the covariance's calibration for both geometries."""

from __future__ import annotations

from coffee.eval.bench import main


def test_bench_uncertainty_prints_a_row_per_geometry(capsys):
    main(["uncertainty", "--scenes", "12", "--noise-px", "1.0"])
    out = capsys.readouterr().out.splitlines()
    rows = {line.split()[0]: [float(v) for v in line.split()[1:]] for line in out[2:]}
    assert set(rows) == {"approach", "close"}, out
    for poses, rot_median, rot_in, dir_median, dir_in, sigma in rows.values():
        assert poses == 12 and rot_median > 0 and dir_median > 0 and 0 <= rot_in <= 1 and 0 <= dir_in <= 1
        assert abs(sigma - 1.0) < 0.25  # the added noise, read off the residuals


def test_bench_uncertainty_on_rendered_sets_prints_both_methods_and_the_plot(tmp_path, capsys):
    from coffee.data import make_tiny_split

    make_tiny_split(tmp_path, "val", num_pairs=2, image_size=128, seed=3)
    plot = tmp_path / "reliability.png"
    main(["uncertainty", "--sets", f"{tmp_path}:val", "--plot", str(plot)])
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.startswith(f"{tmp_path}:val")]
    assert [r[1] for r in rows] == ["COFFEE", "SIFT", "SIFT+check"], out
    for r in rows:
        assert int(r[2]) == 2 and 0 <= int(r[3]) <= 2  # pairs, poses
        assert len(r) == 2 + 6 + 5  # label, six figures, five bounds of the trade-off
    # COFFEE's not-determined rule on SIFT's poses only ever turns poses down.
    assert int(rows[2][3]) <= int(rows[1][3])
    assert plot.stat().st_size > 1000


def test_tradeoff_turns_uncertain_poses_into_no_pose():
    import numpy as np

    from coffee.eval.bench.uncertainty import run_calibration, tradeoff
    from coffee.eval.pose_runs import MethodRun

    run = MethodRun("X")
    tight, loose = np.eye(3) * np.radians(0.1) ** 2, np.eye(3) * np.radians(3.0) ** 2
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg about z
    run.add(True, np.eye(3), np.eye(3), 0.1, 50, "", tight)  # right, certain
    run.add(True, np.eye(3), turn, 0.1, 50, "", loose)  # 90 deg off, uncertain
    run.add(True, np.eye(3), turn, 0.1, 50, "", tight)  # 90 deg off, certain: no bound catches it
    run.add(False, np.eye(3), np.eye(3), 0.1, 2, "too few matches (2, need 5)")
    assert tradeoff(run, 1.0) == (0.5, 0.25)  # the uncertain one goes
    assert tradeoff(run, 5.0) == (0.25, 0.5)
    row = run_calibration(run)
    assert row["poses"] == 3 and row["wrong"] == 0.5 and row["in 95 %"] == 1 / 3


def test_the_direction_bound_reads_the_translation_covariance_of_the_poses_that_give_one():
    import numpy as np

    from coffee.eval.bench.uncertainty import run_calibration
    from coffee.eval.pose_runs import MethodRun

    run = MethodRun("X")
    truth = np.array([1.0, 0.0, 0.0])
    off = np.array([np.cos(0.01), np.sin(0.01), 0.0])  # 0.01 rad from the truth, in the x-y plane
    normal = np.diag([0.0, 1.0, 1.0])  # the direction's covariance lies in the plane normal to it
    rot = np.eye(3) * 1e-4
    run.add(True, np.eye(3), np.eye(3), 0.1, 50, "", rot, -off, 0.005**2 * normal, t_gt=2 * truth)  # 2 sigma
    run.add(True, np.eye(3), np.eye(3), 0.1, 50, "", rot, off, 0.002**2 * normal, t_gt=truth)  # 5 sigma
    run.add(True, np.eye(3), np.eye(3), 0.1, 50, "", rot)  # no direction given: not counted
    run.add(False, np.eye(3), np.eye(3), 0.1, 2, "too few matches (2, need 5)", None, off, normal, t_gt=truth)
    nees = run.nees_direction()
    # The sign of t is the truth's side, the length of t_gt does not count: (0.01 / sigma)^2 each.
    np.testing.assert_allclose(nees, [4.0, 25.0], rtol=1e-3)
    assert run_calibration(run)["dir 95 %"] == 0.5  # 4 inside chi-square(2)'s 5.99, 25 outside
