"""The match-rule sweep: rules through the real pose solver, pooled over several validation sets."""

from __future__ import annotations

import pytest

from coffee.data import AsteroidPairs
from coffee.eval import calibrate
from coffee.geometry import PoseCheck
from coffee.pipeline import Coffee


@pytest.fixture(scope="module")
def coffee() -> Coffee:
    # Every pose the solver finds: on the 128 px tiny pairs the not-determined rule turns most poses down,
    # and these tests are about the sweeps' mechanics.
    return Coffee.from_pretrained(pose_check=PoseCheck()).eval()


def test_sweep_pools_sets_and_restores_the_rule(coffee: Coffee, tiny_pairs_root) -> None:
    val, train = AsteroidPairs(tiny_pairs_root, "val"), AsteroidPairs(tiny_pairs_root, "train")
    samples = [val[0], val[1], train[0]]
    names = ["val", "val", "train"]
    shipped = coffee.model.match_rule
    results = calibrate.sweep_match_rules(
        coffee, samples, min_scores=(0.0, 0.5), max_matches=(8, 100), min_matches=(0, 8), sets=names
    )
    assert coffee.model.match_rule == shipped
    assert len(results) == 8  # every (floor, most, least) of the grid: least <= most throughout
    assert [r.objective for r in results] == sorted(r.objective for r in results)
    for r in results:
        assert list(r.by_set) == ["val", "train"] and r.pairs == 3
        # The pooled mean is the pairs' mean, so the sets weigh by their number of pairs.
        assert r.mean_deg == pytest.approx((2 * r.by_set["val"] + r.by_set["train"]) / 3)
    # Each rule's selection is its own: capped at `most`, topped up to `least` below the floor.
    count = {tuple(r.rule.values()): r.mean_matches for r in results}
    assert count[(0.0, 8, 0)] == 8.0 < count[(0.0, 100, 0)]  # every pair has more than 8 candidates
    assert count[(0.5, 100, 0)] <= count[(0.5, 100, 8)] and count[(0.5, 100, 8)] >= 8
    with pytest.raises(ValueError, match="set names"):
        calibrate.sweep_match_rules(coffee, samples, sets=["val"])


def test_cli_pools_also_and_marks_the_models_rule(tiny_pairs_root, capsys) -> None:
    calibrate.main(
        [
            "match-rule",
            str(tiny_pairs_root),
            "--split",
            "val",
            "--also",
            f"{tiny_pairs_root}:train",
            "--top",
            "3",
        ]
    )
    out = capsys.readouterr().out
    assert "on 6 pairs" in out
    assert f"[0] {tiny_pairs_root}/val: 2 pairs" in out and f"[1] {tiny_pairs_root}/train: 4 pairs" in out
    assert out.count("<- the model's rule") == 1
    with pytest.raises(SystemExit):
        calibrate.main(["match-rule", str(tiny_pairs_root), "--also", "no-split-given"])


def test_threshold_axis_reaches_the_solver_and_is_restored(coffee: Coffee, tiny_pairs_root) -> None:
    val = AsteroidPairs(tiny_pairs_root, "val")
    samples = [val[0], val[1]]
    shipped_px = coffee.pose_threshold_px
    results = calibrate.sweep_match_rules(
        coffee, samples, min_scores=(0.0,), max_matches=(100,), min_matches=(0,), thresholds=(1e-4, 4.0)
    )
    assert coffee.pose_threshold_px == shipped_px
    by_px = {r.threshold_px: r for r in results}
    assert sorted(by_px) == [1e-4, 4.0]
    # The threshold reaches the solver: at 1e-4 px only the minimal sample is an inlier, and the pose is
    # another (here 78 against 8 degrees off).
    assert by_px[1e-4].mean_deg != pytest.approx(by_px[4.0].mean_deg, abs=1.0)
    with pytest.raises(ValueError, match="positive"):
        calibrate.sweep_match_rules(coffee, samples, thresholds=(0.0,))


def test_cli_grid_and_thresholds(tiny_pairs_root, capsys) -> None:
    rule = Coffee.from_pretrained().model.match_rule
    calibrate.main(
        ["match-rule", str(tiny_pairs_root), "--min-scores", str(rule.min_score), "--max-matches",
         str(rule.max_matches), "--min-matches", str(rule.min_matches), "--thresholds", "1", "2"]
    )  # fmt: skip
    out = capsys.readouterr().out
    assert out.startswith("2 rules on 2 pairs")
    assert out.count("<- the model's rule") == 1  # its rule at its own 1 px, not at 2 px


def test_paired_test_counts_and_ranks() -> None:
    first = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    better, worse, p = calibrate.paired_test(first, [0.5, 1.5, 2.5, 3.5, 4.5, 5.5])
    assert (better, worse) == (6, 0) and p == pytest.approx(2 / 64)  # exact: all six signs one way
    assert calibrate.paired_test(first, first) == (0, 0, 1.0)
    better, worse, p = calibrate.paired_test(first, [2.0, 1.0, 4.0, 3.0, 6.0, 5.0])
    assert (better, worse) == (3, 3) and p > 0.5


def test_paired_errors_follow_the_pipeline(coffee: Coffee, tiny_pairs_root) -> None:
    val = AsteroidPairs(tiny_pairs_root, "val")
    samples = [val[0], val[1]]
    loose = Coffee(
        coffee.model, pose_threshold_px=1e-4, pose_check=PoseCheck()
    )  # the same matches, another pose
    e = calibrate.paired_rotation_errors([coffee, coffee, loose], samples)
    assert e.shape == (3, 2) and (e >= 0).all() and (e <= 180).all()
    assert (e[0] == e[1]).all()  # deterministic: the same model gives the same pose
    assert not (e[0] == e[2]).all()


def test_cli_compare(tiny_pairs_root, tmp_path, capsys, monkeypatch) -> None:
    from pathlib import Path

    import coffee

    shipped = str(Path(coffee.__file__).parent / "weights" / "coffee-reference.pt")
    calibrate.main(["compare", f"{tiny_pairs_root}:val", "--checkpoint", shipped, "--checkpoint", shipped])
    out = capsys.readouterr().out
    assert out.startswith("2 models on 2 pairs")
    pooled = next(line for line in out.splitlines() if line.startswith("pooled"))
    assert pooled.split()[-2:] == ["0/0", "1.000"]  # a model against itself never differs
    with pytest.raises(SystemExit):
        calibrate.main(["compare", f"{tiny_pairs_root}:val", "--checkpoint", shipped])
    # The same weights with the polish off (on by default): labelled, each pipeline built with its setting.
    built = []
    real = calibrate.paired_rotation_errors

    def record(setting) -> None:
        """From now on, note ``setting(pipeline)`` of each pipeline compare builds (the list emptied)."""
        built.clear()
        monkeypatch.setattr(
            calibrate, "paired_rotation_errors", lambda cs, ss: built.extend(map(setting, cs)) or real(cs, ss)
        )

    record(lambda c: (c.pose_refine, c.pose_trials))
    two = ["compare", f"{tiny_pairs_root}:val", "--checkpoint", shipped, "--checkpoint", shipped]
    calibrate.main([*two, "--pose-refine", "off", "on"])
    out = capsys.readouterr().out
    assert built == [(False, 3), (True, 3)]
    assert "[A] " + shipped + " (pose_refine off)" in out and "[B] " + shipped + "\n" in out
    built.clear()
    calibrate.main([*two, "--pose-trials", "1", "3"])
    out = capsys.readouterr().out
    assert built == [(True, 1), (True, 3)] and "[A] " + shipped + " (pose_trials 1)" in out
    calibrate.main([*two, "--pose-min-inliers", "10", "5"])
    assert "[A] " + shipped + " (pose_min_inliers 10)" in capsys.readouterr().out
    record(lambda c: c.retry_matches)
    calibrate.main([*two, "--retry-matches", "0", "80"])
    out = capsys.readouterr().out
    assert (
        built == [0, 80] and "[A] " + shipped + " (retry_matches 0)" in out and "[B] " + shipped + "\n" in out
    )
    record(lambda c: c.refiner is None)
    calibrate.main([*two, "--refiner", "none", "auto"])
    out = capsys.readouterr().out
    assert (
        built == [True, False]
        and "[A] " + shipped + " (refiner none)" in out
        and "[B] " + shipped + "\n" in out
    )
    record(lambda c: c.runtime)
    calibrate.main([*two, "--runtime", "torch", "bf16"])
    out = capsys.readouterr().out
    assert built == ["torch", "bf16"] and "[B] " + shipped + " (runtime bf16)" in out
    with pytest.raises(SystemExit):
        calibrate.main([*two, "--runtime", "fp8"])
    with pytest.raises(FileNotFoundError):
        calibrate.main([*two, "--refiner", str(tmp_path / "missing.pt")])
    with pytest.raises(SystemExit):  # three values for two checkpoints
        calibrate.main([*two, "--pose-refine", "on", "off", "on"])
    with pytest.raises(SystemExit):
        calibrate.main([*two, "--pose-trials", "1", "2", "3"])


def test_confidence_sweep_ranks_as_the_pipeline_and_writes_the_refiner(tiny_pairs_root, tmp_path, capsys):
    import copy
    import json
    import shutil

    from coffee.matching import metrics
    from coffee.weights import default_refiner, load_refiner

    shipped = Coffee.from_pretrained()
    val = AsteroidPairs(tiny_pairs_root, "val")
    samples = [val[0], val[1]]
    results = calibrate.sweep_confidence_scales(shipped, samples, [0.5, 2.0], ["val", "val"])
    assert [r.scale for r in results] == [None, 0.5, 2.0]
    assert shipped.refiner.confidence_scale == load_refiner(default_refiner()).confidence_scale  # untouched
    # Each row is the evaluation's pooled P@100 and best F1 of Coffee.match under that scale.
    for r in results:
        refiner = copy.deepcopy(shipped.refiner)
        refiner.confidence_scale = r.scale
        c = Coffee(shipped.model, refiner=refiner)
        correct, scores, positives = [], [], []
        for s in samples:
            f0, f1 = c.extract(s["image0"], s["K0"], s["sun0"]), c.extract(s["image1"], s["K1"], s["sun1"])
            m = c.match(f0, f1, second_look=False)
            G = metrics.ground_truth_matrix(s, m.keypoints0, m.keypoints1, 1.0)
            correct.append(metrics.match_correctness(G, m.pairs))
            scores.append(m.scores)
            positives.append(int(G.sum()))
        assert r.precision_at_100 == pytest.approx(metrics.pooled_precision_at_k(correct, scores, 100))
        assert r.best_f1 == pytest.approx(metrics.pr_curve(correct, scores, positives).best_f1)
        assert r.by_set["val"] == pytest.approx((r.precision_at_100, r.best_f1))
    with pytest.raises(ValueError, match="positive"):
        calibrate.sweep_confidence_scales(shipped, samples, [0.0], ["val", "val"])
    with pytest.raises(ValueError, match="no match refiner"):
        calibrate.sweep_confidence_scales(Coffee(shipped.model), samples, [1.0], ["val", "val"])
    # The CLI writes the best scale into the refiner file it swept, with the sweep in its provenance.
    mine = tmp_path / "refiner.pt"
    shutil.copy(default_refiner(), mine)
    calibrate.main(["refiner-confidence", f"{tiny_pairs_root}:val", "--refiner", str(mine), "--write"])
    out = capsys.readouterr().out
    assert out.count("<- best") == 1 and "wrote confidence_scale=" in out
    meta = json.loads(mine.with_suffix(".json").read_text())
    assert load_refiner(mine).confidence_scale == meta["confidence_scale"]["value"]
    assert len(meta["confidence_scale"]["sweep"]) == 1 + len(calibrate.CONFIDENCE_SCALES)


def test_pose_check_outcome_and_coverage_count_what_the_rule_keeps() -> None:
    import math

    import numpy as np

    small = (np.eye(3) * math.radians(1.0) ** 2).tolist()
    w_in, w_out = [math.radians(0.5), 0.0, 0.0], [math.radians(20.0), 0.0, 0.0]
    rows = [
        calibrate.CheckedPose("a", True, 0.5, 0.95, 0.9, w_in, small),  # right, firm
        calibrate.CheckedPose("a", True, 20.0, 0.95, 0.2, w_out, small),  # wrong, ambiguous
        calibrate.CheckedPose("b", True, 20.0, 0.5, 0.9, w_out, small),  # wrong, low ratio
        calibrate.CheckedPose("b", False, 15.0, 0.0, float("nan"), w_out, small),  # no pose
    ]
    kept, wrong, none = calibrate.check_outcome(rows, 0.0, 0.0)
    assert kept.tolist() == [True, True, True, False] and (wrong, none) == (0.5, 0.25)
    kept, wrong, none = calibrate.check_outcome(rows, 0.75, 0.6)
    assert kept.tolist() == [True, False, False, False] and (wrong, none) == (0.0, 0.75)
    # 0.5 deg inside a 1 deg covariance's 95 % bound, 20 deg outside; a 20 deg floor covers both.
    assert calibrate.coverage(rows[:2], 1.0, 0.0) == 0.5
    assert calibrate.coverage(rows[:2], 1.0, 20.0) == 1.0


def test_the_covariance_kept_is_the_likeliest_of_those_calibrated_on_every_set() -> None:
    import math

    import numpy as np

    # Errors drawn from 2.5^2 times each pose's own covariance, which varies 30-fold from pose to pose:
    # a constant floor can cover them too, but only the scaled covariance is likely.
    rng = np.random.default_rng(0)
    rows = []
    for i in range(400):
        sd = math.radians(rng.uniform(0.05, 1.5))
        C = np.diag([sd**2, (0.7 * sd) ** 2, (0.2 * sd) ** 2])
        w = rng.multivariate_normal(np.zeros(3), 2.5**2 * C)
        rows.append(
            calibrate.CheckedPose(
                "ab"[i % 2], True, math.degrees(np.linalg.norm(w)), 1.0, 1.0, w.tolist(), C.tolist()
            )
        )
    assert calibrate.gaussian_nll(rows, 2.5, 0.0) < calibrate.gaussian_nll(rows, 1.0, 4.0)
    scale, floor, held = calibrate.choose_covariance(rows, ["a", "b"])
    assert held and scale == 2.5 and floor <= 0.1
    assert 0.90 <= calibrate.coverage(rows, scale, floor) <= 0.98
    # A wrong pose let through (30 deg off, a 0.05 deg covariance) costs every model the same capped amount:
    # uncapped, it alone would pull the choice to a 1.5 deg floor.
    tight = (np.eye(3) * math.radians(0.05) ** 2).tolist()
    wrong = calibrate.CheckedPose("a", True, 30.0, 1.0, 1.0, [math.radians(30.0), 0.0, 0.0], tight)
    assert calibrate.choose_covariance([*rows, wrong], ["a", "b"])[:2] == (scale, floor)
    # Errors no model of the grid covers (100 times the covariance): the nearest, flagged as not calibrated.
    wild = [
        calibrate.CheckedPose(r.set, True, 0.0, 1.0, 1.0, (100 * np.asarray(r.w)).tolist(), r.covariance)
        for r in rows
    ]
    assert calibrate.choose_covariance(wild, ["a", "b"])[2] is False


def test_the_wrong_rate_a_rule_is_held_to_counts_the_pairs_it_was_measured_on() -> None:
    # None wrong of 128 pairs is within the 0.5 % bar, none of 64 is not yet evidence of it, one of 256 is
    # over it.
    assert calibrate.wrong_rate(0, 128) <= calibrate.WRONG_BAR < calibrate.wrong_rate(0, 64)
    assert calibrate.wrong_rate(0, 256) < calibrate.WRONG_BAR < calibrate.wrong_rate(1, 256)


def test_pose_check_prints_the_kept_rule_and_the_models_asked_for(tiny_pairs_root, capsys) -> None:
    calibrate.main(["pose-check", f"{tiny_pairs_root}:val", "--pairs", "2", "--resamples", "4",
                    "--compare", "1", "0.75"])  # fmt: skip
    out = capsys.readouterr().out
    assert "kept: PoseCheck(" in out and "kept: covariance_scale=" in out
    assert "scale 1, floor 0.75 deg (asked)" in out and "(kept)" in out
