"""``python -m coffee.bench relative_pose`` on a split on disk: COFFEE's user path beside SIFT + MAGSAC."""

from __future__ import annotations

import json

import pytest

from coffee.eval import pose_runs
from coffee.eval.bench import relative_pose as R


def test_relative_pose_bench_on_a_tiny_split(tmp_path, capsys):
    from coffee.data import make_tiny_split

    make_tiny_split(tmp_path / "data", "test", num_pairs=2, image_size=128, seed=4)
    assert R.split_camera(tmp_path / "data", "test").size == 128
    out = R.main(
        ["--data", str(tmp_path / "data"), "--compare-working-scale", "--json", str(tmp_path / "r.json")]
    )
    text = capsys.readouterr().out
    for needle in ("COFFEE", "SIFT + MAGSAC", "128px", "COFFEE without its working scale", "MatchRule("):
        assert needle in text, needle
    assert out["COFFEE"]["pairs"] == 2 and len(out["SIFT"]["rotation_error_deg"]) == 2
    assert json.loads((tmp_path / "r.json").read_text())["COFFEE"]["pairs"] == 2


def test_oracle_keeps_only_the_matches_the_truth_allows(tmp_path):
    from coffee.data import AsteroidPairs, make_tiny_split
    from coffee.pipeline import Coffee

    make_tiny_split(tmp_path / "data", "test", num_pairs=2, image_size=128, seed=4)
    samples = [AsteroidPairs(tmp_path / "data", "test")[i] for i in range(2)]
    coffee = Coffee.from_pretrained()
    none = pose_runs.run_coffee_oracle(coffee, samples, 0.0)
    assert none.matches == [0, 0] and not any(none.ok)
    assert all("too few matches" in reason for reason in none.reasons.elements())
    wide = pose_runs.run_coffee_oracle(coffee, samples, 1e6)  # every match whose partner the depth can see
    for s, kept in zip(samples, wide.matches):
        f0 = coffee.extract(s["image0"], s["K0"], s["sun0"])
        f1 = coffee.extract(s["image1"], s["K1"], s["sun1"])
        assert 0 < kept <= len(coffee.match(f0, f1))


def test_ceiling_hands_the_solver_every_ground_truth_match(tmp_path):

    from coffee.data import AsteroidPairs, make_tiny_split
    from coffee.geometry import PoseCheck
    from coffee.geometry.working_frame import WorkingFrameSampler
    from coffee.matching import ground_truth_matches
    from coffee.model import REFERENCE_WORKING_SCALE
    from coffee.pipeline import Coffee

    make_tiny_split(tmp_path / "data", "test", num_pairs=2, image_size=128, seed=4)
    samples = [AsteroidPairs(tmp_path / "data", "test")[i] for i in range(2)]
    # Every pose the solver finds: 13-32 true matches on 128 px frames are few enough for the not-determined
    # rule to turn a pose down, and this test is about what the solver is handed.
    coffee = Coffee.from_pretrained(pose_check=PoseCheck())
    # At the reference data's scale and its 1 px spacing (the shipped frame is twice as fine, its keypoints
    # 2 px apart): enough 1 px matches on 128 px frames.
    coffee.model.working = WorkingFrameSampler(REFERENCE_WORKING_SCALE)
    coffee.detector.nms_radius = 1
    run, ranks = pose_runs.run_coffee_ceiling(coffee, samples)
    assert len(ranks) == sum(run.matches) and (ranks >= 0).all()
    for s, count in zip(samples, run.matches):
        f0, f1 = (coffee.extract(s[f"image{i}"], s[f"K{i}"], s[f"sun{i}"]) for i in (0, 1))
        scale = 0.5 * float(f0.frame.scale[0] + f1.frame.scale[0])  # 128 px frames work at 256 px
        assert scale > 1.2
        gt = ground_truth_matches(
            *(f.valid_keypoints()[None] for f in (f0, f1)),
            *(s[k][None].double() for k in ("depth0", "depth1", "K0", "K1", "T_0to1")),
            threshold=1.0 / scale,  # 1 px of the working frame
        )
        assert count == int((gt.matches0 >= 0).sum()) > 5
    assert all(run.ok)  # the truth's own matches always give the solver a pose


def test_coffee_polishes_its_poses_and_pose_refine_polishes_sifts_too(tmp_path, refine_calls, capsys):
    """COFFEE's solver polishes as ``Coffee`` ships (``pose_refine``); SIFT's only with ``--pose-refine``."""
    from coffee.data import make_tiny_split

    make_tiny_split(tmp_path / "data", "test", num_pairs=2, image_size=128, seed=4)
    R.main(["--data", str(tmp_path / "data")])
    n = len(refine_calls)
    assert n >= 4 and any(refine_calls) and not all(refine_calls)  # COFFEE's on, SIFT's off
    assert "COFFEE's poses polished" in capsys.readouterr().out
    refine_calls.clear()
    R.main(["--data", str(tmp_path / "data"), "--pose-refine"])
    assert refine_calls == [True] * n
    assert "COFFEE's and SIFT's poses polished" in capsys.readouterr().out


def test_oracle_in_the_frames_pixels_is_the_working_threshold_rescaled(tmp_path):
    from coffee.data import AsteroidPairs, make_tiny_split
    from coffee.pipeline import Coffee

    make_tiny_split(tmp_path / "data", "test", num_pairs=2, image_size=128, seed=4)
    samples = [AsteroidPairs(tmp_path / "data", "test")[i] for i in range(2)]
    coffee = Coffee.from_pretrained()
    for s in samples:
        f0 = coffee.extract(s["image0"], s["K0"], s["sun0"])
        f1 = coffee.extract(s["image1"], s["K1"], s["sun1"])
        scale = 0.5 * float(f0.frame.scale[0] + f1.frame.scale[0])  # working px per frame px
        assert scale != pytest.approx(1.0)  # the tiny frames are resampled: the units differ
        for px in (0.5, 1.5):
            frame = pose_runs.run_coffee_oracle(coffee, [s], px, frame_pixels=True)
            assert frame.matches == pose_runs.run_coffee_oracle(coffee, [s], px * scale).matches
