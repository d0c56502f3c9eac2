"""Each metric against small cases computed by hand (numbers in the comments)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from coffee.matching import metrics as M


def _eye_G(n: int = 3) -> np.ndarray:
    return np.eye(n, dtype=bool)


def test_precision_recall_f1_hand_case():
    G = _eye_G(3)
    G[0, 1] = True  # 4 positives
    # (0,0) hit, (1,2) miss, (2,2) hit -> TP 2 of |M| 3, of |G| 4
    p, r, f1 = M.precision_recall_f1(G, [(0, 0), (1, 2), (2, 2)])
    assert p == pytest.approx(2 / 3)
    assert r == pytest.approx(0.5)
    assert f1 == pytest.approx(2 * (2 / 3) * 0.5 / (2 / 3 + 0.5))


def test_precision_recall_duplicates_and_empty():
    G = _eye_G(2)
    assert M.precision_recall_f1(G, [(0, 0), (0, 0)]) == pytest.approx((1.0, 0.5, 2 / 3))
    assert M.precision_recall_f1(G, np.zeros((0, 2), int)) == (0.0, 0.0, 0.0)
    assert M.precision_recall_f1(np.zeros((2, 2), bool), [(0, 1)]) == (0.0, 0.0, 0.0)


def test_precision_recall_accepts_torch():
    G = torch.eye(3, dtype=torch.bool)
    p, r, _ = M.precision_recall_f1(G, torch.tensor([[0, 0], [1, 1]]))
    assert (p, r) == pytest.approx((1.0, 2 / 3))


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="outside G"):
        M.match_correctness(_eye_G(2), [(0, 2)])
    with pytest.raises(ValueError, match="NaN"):
        M.precision_at_k([True], [float("nan")], 1)
    with pytest.raises(ValueError, match="one entry per match"):
        M._check_matches([(0, 0)], [0.1, 0.2])
    with pytest.raises(ValueError, match="positive"):
        M.precision_at_k([True], [1.0], 0)
    with pytest.raises(ValueError, match="non-decreasing"):
        M.average_precision([1.0, 1.0], [0.5, 0.2])


def test_precision_at_k_hand_case():
    correct = [False, True, False]
    scores = [0.1, 0.9, 0.5]
    assert M.precision_at_k(correct, scores, 1) == (1.0, 1)
    assert M.precision_at_k(correct, scores, 2) == (0.5, 2)
    p, n = M.precision_at_k(correct, scores, 5)  # fewer than K: over the 3 there are
    assert (p, n) == (pytest.approx(1 / 3), 3)
    assert M.precision_at_k([], [], 3) == (0.0, 0)


def test_counts_to_precision_recall_f1_pool_before_dividing():
    # Pair A: 1 correct of 1 match, 4 positives; pair B: 0 of 3, 1 positive. Pooled: 1/4, 1/5, not the
    # mean of the pairs' (1 + 0)/2 and (1/4 + 0)/2.
    p, r, f1 = M.precision_recall_f1_from_counts(1 + 0, 1 + 3, 4 + 1)
    assert (p, r) == (0.25, 0.2) and f1 == pytest.approx(2 * 0.25 * 0.2 / 0.45)
    assert M.precision_recall_f1_from_counts(0, 0, 0) == (0.0, 0.0, 0.0)  # no matches, no ground truth
    assert M.precision_recall_f1_from_counts(torch.tensor(3.0), torch.tensor(4.0), 6) == (0.75, 0.5, 0.6)


def test_f1_score_scalars_and_arrays_agree():
    assert M.f1_score(0.0, 0.0) == 0.0 and isinstance(M.f1_score(0.5, 0.5), float)
    p, r = np.array([0.0, 0.5, 1.0, 0.2]), np.array([0.0, 0.25, 1.0, 0.9])
    np.testing.assert_array_equal(M.f1_score(p, r), [M.f1_score(a, b) for a, b in zip(p, r)])


def test_pooled_precision_at_k_sums_hits_and_selections():
    correct = [np.array([True, False, True]), np.array([False]), np.zeros(0, bool)]
    scores = [np.array([0.9, 0.8, 0.1]), np.array([0.5]), np.zeros(0)]
    assert [M.top_k_hits(c, s, 2) for c, s in zip(correct, scores)] == [(1, 2), (0, 1), (0, 0)]
    assert M.pooled_precision_at_k(correct, scores, 2) == 1 / 3  # (1 + 0) / (2 + 1), not mean(1/2, 0)
    assert M.pooled_precision_at_k(correct, scores, 3) == 2 / 4
    assert M.pooled_precision_at_k([], [], 3) == 0.0
    with pytest.raises(ValueError):
        M.pooled_precision_at_k(correct, scores[:2], 3)  # one score array short


def test_pr_curve_hand_case():
    # sweep: t=.9 P=1 R=.2 | t=.8 P=.5 R=.2 | t=.7 P=2/3 R=.4 | t=.6 P=.75 R=.6
    curve = M.pr_curve(np.array([1, 0, 1, 1], bool), np.array([0.9, 0.8, 0.7, 0.6]), 5)
    np.testing.assert_allclose(curve.precision, [1.0, 0.5, 2 / 3, 0.75])
    np.testing.assert_allclose(curve.recall, [0.2, 0.2, 0.4, 0.6])
    np.testing.assert_allclose(curve.thresholds, [0.9, 0.8, 0.7, 0.6])
    # AP = .2*1 + 0*.5 + .2*2/3 + .2*.75
    assert curve.auc == pytest.approx(0.2 + 0.2 * 2 / 3 + 0.15)
    assert curve.best_f1 == pytest.approx(2 * 0.75 * 0.6 / 1.35)
    assert curve.best_threshold == pytest.approx(0.6)


def test_pr_curve_ties_are_one_threshold():
    curve = M.pr_curve(np.array([1, 0], bool), np.array([0.5, 0.5]), 2)
    np.testing.assert_allclose(curve.precision, [0.5])
    np.testing.assert_allclose(curve.recall, [0.5])
    assert curve.auc == pytest.approx(0.25)


def test_pr_curve_pools_pairs():
    # pair A: one correct match at .9, 1 positive; pair B: one wrong at .8, 3 positives.
    # pooled: t=.9 P=1 R=1/4; t=.8 P=1/2 R=1/4 -> AP = 1/4 ; mean of per-pair APs would be (1 + 0)/2.
    curve = M.pr_curve([np.array([True]), np.array([False])], [np.array([0.9]), np.array([0.8])], [1, 3])
    np.testing.assert_allclose(curve.precision, [1.0, 0.5])
    np.testing.assert_allclose(curve.recall, [0.25, 0.25])
    assert curve.auc == pytest.approx(0.25)
    assert curve.num_positives == 4


def test_pr_curve_perfect_and_empty():
    curve = M.pr_curve(np.ones(4, bool), np.arange(4.0), 4)
    assert curve.auc == pytest.approx(1.0)
    assert curve.best_f1 == pytest.approx(1.0)
    empty = M.pr_curve([], [], 0)
    assert empty.auc == 0.0 and empty.best_f1 == 0.0 and math.isnan(empty.best_threshold)


def test_pr_curve_matches_precision_recall_at_each_threshold():
    rng = np.random.default_rng(0)
    G = rng.random((20, 25)) < 0.1
    matches = np.stack([rng.integers(0, 20, 40), rng.integers(0, 25, 40)], 1)
    matches = np.unique(matches, axis=0)
    scores = rng.random(len(matches))
    curve = M.pr_curve(M.match_correctness(G, matches), scores, int(G.sum()))
    for t, p, r in zip(curve.thresholds, curve.precision, curve.recall):
        p_ref, r_ref, _ = M.precision_recall_f1(G, matches[scores >= t])
        assert (p, r) == pytest.approx((p_ref, r_ref))


def _scene(h: int = 100, w: int = 100):
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    depth = np.full((1, h, w), 2.0, np.float32)
    depth[0, :, 80:] = 0.0  # no surface on the right
    T = np.eye(4)
    T[0, 3] = 0.1  # 100 px * 0.1 m / 2 m = 5 px to the right
    return K, depth, T


def test_reprojection_and_pixel_error_hand_case():
    K, depth, T = _scene()
    kpts0 = np.array([[10.0, 20.0], [90.0, 20.0]])
    xy, valid = M.reproject_keypoints(kpts0, depth, K, K, T)
    np.testing.assert_allclose(xy[0], [15.0, 20.0])
    assert valid.tolist() == [True, False] and np.isnan(xy[1]).all()
    kpts1 = np.array([[15.0, 20.0], [18.0, 24.0]])
    err = M.pixel_errors(kpts0, kpts1, [(0, 0), (0, 1), (1, 0)], depth, K, K, T)
    np.testing.assert_allclose(err[:2], [0.0, 5.0])  # (3, 4) -> 5
    assert np.isnan(err[2])


def test_reprojection_against_opencv():
    rng = np.random.default_rng(1)
    K, depth, _ = _scene()
    rvec, tvec = np.array([0.05, -0.1, 0.02]), np.array([0.1, -0.05, 0.2])
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec
    kpts0 = rng.uniform(0, 79, (30, 2))
    xy, valid = M.reproject_keypoints(kpts0, depth, K, K, T)
    # the depth is read at the nearest pixel: lift rounded pixels' depth at the exact position
    X0 = np.c_[kpts0, np.ones(30)] @ np.linalg.inv(K).T * 2.0
    ref, _ = cv2.projectPoints(X0, rvec, tvec, K, None)
    assert valid.all()
    np.testing.assert_allclose(xy, ref[:, 0], atol=1e-6)


def test_median_pixel_error_curve_hand_case():
    errors = [np.array([1.0, 2.0, 3.0, 100.0])]
    scores = [np.array([4.0, 3.0, 2.0, 1.0])]
    np.testing.assert_allclose(
        M.median_pixel_error_curve(errors, scores, [1, 2, 3, 4, 10]), [1, 1.5, 2, 2.5, 2.5]
    )
    # pooled over pairs, nan errors ignored: n=1 takes {1, nan} -> 1; n=2 takes {1, 2, nan, 7} -> 2
    errors.append(np.array([np.nan, 7.0]))
    scores.append(np.array([9.0, 8.0]))
    np.testing.assert_allclose(M.median_pixel_error_curve(errors, scores, [1, 2]), [1.0, 2.0])


def test_rotation_error_hand_case_and_opencv():
    """The metrics' rotation error is coffee.geometry's (one function), against OpenCV's Rodrigues."""
    from coffee.geometry import rotation_error

    assert M.rotation_error is rotation_error
    c, s = math.cos(0.3), math.sin(0.3)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    assert M.rotation_error(Rz, np.eye(3)) == pytest.approx(0.3)
    assert M.rotation_error(np.eye(3), np.eye(3)) == pytest.approx(0.0, abs=1e-7)
    rng = np.random.default_rng(2)
    for _ in range(5):
        r1, r2 = rng.normal(size=3), rng.normal(size=3) * 0.5
        R1, R2 = cv2.Rodrigues(r1)[0], cv2.Rodrigues(r2)[0]
        ref = np.linalg.norm(cv2.Rodrigues(R1.T @ R2)[0])
        assert M.rotation_error(R1, R2) == pytest.approx(ref, abs=1e-6)


def test_metrics_is_a_leaf_without_opencv():
    """Validation imports the metrics: they pull in neither OpenCV nor anything of the evaluation."""
    import subprocess
    import sys

    code = (
        "import sys, coffee.matching.metrics\n"
        "bad = [m for m in sys.modules if m == 'cv2' or m.startswith('coffee.eval')]\n"
        "print(bad)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_reprojection_is_the_ground_truths():
    """One depth reprojection: the metrics' is coffee.matching.ground_truth.reproject, bilinear depth."""
    from coffee.matching.ground_truth import reproject

    K, depth, T = _scene()
    kpts0 = np.array([[10.3, 20.6], [40.5, 70.2], [79.4, 3.0]])  # the last straddles the surface's edge
    xy, valid = M.reproject_keypoints(kpts0, depth, K, K, T)
    t = torch.from_numpy
    ref, _, ok = reproject(t(kpts0)[None], t(depth).double()[None], t(K)[None], t(K)[None], t(T)[None])
    assert valid.tolist() == ok[0].tolist() == [True, True, False]
    np.testing.assert_allclose(xy[:2], ref[0, :2].numpy())


def test_rotation_error_stats_and_fps():
    mean, std = M.rotation_error_stats([0.1, 0.3])
    assert (mean, std) == pytest.approx((0.2, 0.1))
    assert all(math.isnan(v) for v in M.rotation_error_stats([]))
    assert M.fps([0.01, 0.03]) == pytest.approx(50.0)
    assert math.isnan(M.fps([]))
