"""The not-determined rule (coffee.geometry.determinacy) and the covariance model
(PoseCovariance.inflated)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from coffee.eval.bench.pose import synthetic_matches
from coffee.geometry import PoseCheck, determine_pose, estimate_relative_pose, pose_agreement
from coffee.geometry.rotation import rotation_angle

CHECK = PoseCheck(min_inlier_ratio=0.75, resamples=16, min_agreement=0.6)


def _solve(m: dict):
    pose = estimate_relative_pose(m["kpts0"], m["kpts1"], m["K"], m["K"], threshold_px=1.0, refine=True)
    assert pose.ok
    return pose


def _determine(m: dict, check: PoseCheck = CHECK):
    pose = _solve(m)
    return determine_pose(pose, m["kpts0"], m["kpts1"], m["K"], m["K"], 1.0, check, refine=True)


def test_a_pose_resting_on_many_clean_matches_is_determined_and_agrees_with_its_resamples():
    m = synthetic_matches(200, outlier_ratio=0.0, noise_px=0.5, distance=3.0, focal=1000.0, seed=3)
    pose, agreement = _determine(m)
    assert pose.ok and pose.reason == ""
    assert agreement >= 0.9
    assert math.degrees(rotation_angle(pose.R @ m["R"].T)) < 1.0


def test_a_pose_explaining_too_few_of_the_matches_is_not_determined():
    m = synthetic_matches(200, outlier_ratio=0.5, noise_px=0.5, distance=3.0, focal=1000.0, seed=4)
    pose, agreement = _determine(m)
    assert not pose.ok and pose.reason.startswith("not determined, low inlier ratio: the pose explains")
    assert np.isnan(agreement)  # the cheaper test decided first
    assert not pose.inliers.any() and len(pose.inliers) == 200
    # Without the ratio test the same pose passes: the matches' inliers determine it.
    kept, agreement = _determine(m, PoseCheck(resamples=16, min_agreement=0.6))
    assert kept.ok and agreement >= 0.6


def test_random_matches_give_a_pose_their_resamples_do_not_find_again():
    # Twenty matches with no geometry behind them: the solver still returns the pose of its best sample,
    # and resamples of the matches land elsewhere.
    rng = np.random.default_rng(5)
    K = np.array([[500.0, 0, 256], [0, 500.0, 256], [0, 0, 1]])
    rejected = 0
    for _ in range(30):
        if rejected == 3:
            break
        p0, p1 = rng.uniform(0, 512, (20, 2)), rng.uniform(0, 512, (20, 2))
        pose = estimate_relative_pose(p0, p1, K, K, threshold_px=1.0, refine=True)
        if not pose.ok:
            continue
        agreement = pose_agreement(pose, p0, p1, K, K, 1.0, resamples=16, refine=True)
        out, _ = determine_pose(pose, p0, p1, K, K, 1.0, PoseCheck(resamples=16, min_agreement=0.6))
        assert agreement < 0.6 and not out.ok and out.reason.startswith("not determined, ambiguous:")
        rejected += 1
    assert rejected >= 3


def test_the_agreement_is_reproducible_and_nan_when_not_measured():
    m = synthetic_matches(60, outlier_ratio=0.2, noise_px=1.0, distance=3.0, focal=1000.0, seed=6)
    pose = _solve(m)
    args = (pose, m["kpts0"], m["kpts1"], m["K"], m["K"], 1.0)
    assert pose_agreement(*args, resamples=8, seed=1) == pose_agreement(*args, resamples=8, seed=1)
    assert np.isnan(pose_agreement(*args, resamples=0))
    with pytest.raises(ValueError, match="same length"):
        pose_agreement(pose, m["kpts0"], m["kpts1"][:-1], m["K"], m["K"], 1.0, resamples=4)


def test_a_large_covariance_is_not_determined():
    m = synthetic_matches(100, outlier_ratio=0.0, noise_px=0.5, distance=3.0, focal=1000.0, seed=7)
    pose, _ = _determine(m, PoseCheck(max_rotation_std_deg=1e-6))
    assert not pose.ok and pose.reason.startswith("not determined, large covariance:")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"min_inlier_ratio": 1.5}, "min_inlier_ratio is a fraction"),
        ({"min_agreement": -0.1, "resamples": 4}, "min_agreement is a fraction"),
        ({"min_agreement": 0.5}, "needs resamples > 0"),
        ({"agreement_deg": 0.0}, "agreement_deg must be positive"),
        ({"max_rotation_std_deg": 0.0}, "max_rotation_std_deg must be positive"),
        ({"resamples": -1}, "resamples"),
    ],
)
def test_bad_checks_raise_a_clear_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PoseCheck(**kwargs)


def test_the_inflated_covariance_is_scaled_plus_a_floor_normal_to_the_direction():
    m = synthetic_matches(80, outlier_ratio=0.0, noise_px=0.5, distance=3.0, focal=1000.0, seed=8)
    pose = _solve(m)
    cov, floor = pose.covariance, math.radians(0.5)
    wide = cov.inflated(2.0, floor, pose.t)
    np.testing.assert_allclose(wide.rotation, 4.0 * cov.rotation + floor**2 * np.eye(3), rtol=1e-12)
    # The direction's floor lies in the plane normal to t: t stays a null direction of its covariance.
    assert abs(pose.t @ wide.translation @ pose.t) < 1e-12 * np.abs(wide.translation).max()
    assert np.linalg.matrix_rank(wide.translation, tol=1e-3 * floor**2) == 2
    assert np.trace(wide.translation) == pytest.approx(4.0 * np.trace(cov.translation) + 2 * floor**2)


def test_a_resample_within_the_pose_covariance_agrees_too():
    # A narrow field of view: rotation and translation trade off, and resamples scatter along that direction.
    m = synthetic_matches(40, outlier_ratio=0.0, noise_px=2.0, distance=10.0, focal=3000.0, seed=9)
    pose = _solve(m)
    args = (pose, m["kpts0"], m["kpts1"], m["K"], m["K"], 1.0)
    by_angle = pose_agreement(*args, resamples=12, agreement_deg=0.01)
    pose.covariance = pose.covariance.inflated(1.0, math.radians(10.0), pose.t)  # 10 deg on every axis
    by_covariance = pose_agreement(*args, resamples=12, agreement_deg=0.01, agreement_chi2=11.34)
    assert by_angle < 0.5 and by_covariance > by_angle
    with pytest.raises(ValueError, match="agreement_chi2 must be non-negative"):
        PoseCheck(agreement_chi2=-1.0)


def test_deciding_early_gives_the_full_runs_verdict_with_fewer_solves(monkeypatch):
    import coffee.geometry.determinacy as D

    calls = []
    solve = D.estimate_relative_pose
    monkeypatch.setattr(D, "estimate_relative_pose", lambda *a, **k: calls.append(1) or solve(*a, **k))
    rng = np.random.default_rng(8)
    K = np.array([[500.0, 0, 256], [0, 500.0, 256], [0, 0, 1]])
    cases = [synthetic_matches(80, outlier_ratio=r, noise_px=1.0, distance=3.0, focal=1000.0, seed=s)
             for s, r in ((9, 0.0), (10, 0.3), (11, 0.6))]  # fmt: skip
    cases += [{"kpts0": rng.uniform(0, 512, (20, 2)), "kpts1": rng.uniform(0, 512, (20, 2)), "K": K}]
    saved = 0
    for m in cases:
        pose = estimate_relative_pose(m["kpts0"], m["kpts1"], m["K"], m["K"], threshold_px=1.0)
        if not pose.ok:
            continue
        args = (pose, m["kpts0"], m["kpts1"], m["K"], m["K"], 1.0)
        calls.clear()
        full = pose_agreement(*args, resamples=16)
        assert len(calls) == 16
        calls.clear()
        early = pose_agreement(*args, resamples=16, decide_at=0.6)
        assert (early >= 0.6) == (full >= 0.6)
        assert len(calls) <= 16 and (full < 1.0 or len(calls) == 10)  # a clear pose: 10 of 16 decide it
        saved += 16 - len(calls)
    assert saved >= 6
