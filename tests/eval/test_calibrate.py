"""The match-rule sweep: rules through the real pose solver, pooled over several validation sets."""

from __future__ import annotations

import pytest

from coffee.data import AsteroidPairs
from coffee.eval import calibrate
from coffee.pipeline import Coffee


@pytest.fixture(scope="module")
def coffee() -> Coffee:
    return Coffee.from_pretrained().eval()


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
    loose = Coffee(coffee.model, pose_threshold_px=1e-4)  # the same matches, another pose
    e = calibrate.paired_rotation_errors([coffee, coffee, loose], samples)
    assert e.shape == (3, 2) and (e >= 0).all() and (e <= 180).all()
    assert (e[0] == e[1]).all()  # deterministic: the same model gives the same pose
    assert not (e[0] == e[2]).all()


def test_cli_compare(tiny_pairs_root, capsys, monkeypatch) -> None:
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
    monkeypatch.setattr(
        calibrate,
        "paired_rotation_errors",
        lambda cs, ss: built.extend(c.pose_refine for c in cs) or real(cs, ss),
    )
    two = ["compare", f"{tiny_pairs_root}:val", "--checkpoint", shipped, "--checkpoint", shipped]
    calibrate.main([*two, "--pose-refine", "off", "on"])
    out = capsys.readouterr().out
    assert built == [False, True]
    assert "[A] " + shipped + " (pose_refine off)" in out and "[B] " + shipped + "\n" in out
    with pytest.raises(SystemExit):  # three values for two checkpoints
        calibrate.main([*two, "--pose-refine", "on", "off", "on"])
