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
