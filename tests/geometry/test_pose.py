"""Relative pose from matches: accuracy on synthetic asteroid scenes, agreement with OpenCV, bad inputs."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from coffee.eval.bench.pose import compare_backends, synthetic_matches
from coffee.geometry import (
    POSE_METHODS,
    RelativePoseEstimator,
    estimate_relative_pose,
    estimate_rotation,
    rotation_error,
    translation_angle_error,
)

# A close approach (3 radii, 40 deg field of view): well conditioned, so the thresholds below test the
# solvers and not the rotation/translation ambiguity of a narrow field of view (see docs/pose.md).
CLOSE = {"distance": 3.0, "focal": 1000.0, "rotation_deg": (10.0, 30.0)}


@pytest.mark.parametrize("method", POSE_METHODS)
def test_noise_free_with_half_outliers(method: str) -> None:
    for seed in range(2):
        p = synthetic_matches(200, outlier_ratio=0.5, noise_px=0.0, seed=seed, **CLOSE)
        # noise-free: a tight threshold, so that few outliers fall inside it by chance
        est = estimate_relative_pose(p["kpts0"], p["kpts1"], p["K"], p["K"], method=method, threshold_px=0.2)
        assert est.ok, est.reason
        assert rotation_error(est.R, p["R"]) < 1e-3
        assert translation_angle_error(est.t, p["t"]) < 1e-2
        assert abs(np.linalg.norm(est.t) - 1) < 1e-9
        # inliers found are true inliers (an outlier may fall on its epipolar line by chance)
        assert (est.inliers & ~p["is_inlier"]).sum() <= 3
        assert est.num_inliers >= 0.95 * p["is_inlier"].sum()


@pytest.mark.parametrize("method", POSE_METHODS)
def test_one_pixel_noise_200_matches(method: str) -> None:
    errors = []
    for seed in range(3):
        p = synthetic_matches(200, outlier_ratio=0.0, noise_px=1.0, seed=seed, **CLOSE)
        est = estimate_relative_pose(p["kpts0"], p["kpts1"], p["K"], p["K"], method=method, threshold_px=2.0)
        assert est.ok, est.reason
        errors.append(rotation_error(est.R, p["R"]))
    limit = 0.05 if method == "ransac" else 0.01  # plain RANSAC: no local optimisation, measured worst
    assert max(errors) < limit, errors


def _opencv_reference(p: dict) -> tuple[np.ndarray, np.ndarray]:
    E, mask = cv2.findEssentialMat(
        p["kpts0"], p["kpts1"], p["K"], method=cv2.RANSAC, prob=0.9999, threshold=1.0
    )
    _, R, t, _ = cv2.recoverPose(E[:3], p["kpts0"], p["kpts1"], p["K"], mask=mask)
    return R, t.ravel()


@pytest.mark.parametrize("method", POSE_METHODS)
def test_agrees_with_opencv(method: str) -> None:
    p = synthetic_matches(300, outlier_ratio=0.3, noise_px=0.5, seed=7, **CLOSE)
    R_cv, t_cv = _opencv_reference(p)
    assert rotation_error(R_cv, p["R"]) < 0.02  # the reference itself is right
    est = estimate_relative_pose(p["kpts0"], p["kpts1"], p["K"], p["K"], method=method)
    assert est.ok, est.reason
    assert rotation_error(est.R, R_cv) < 0.02
    assert translation_angle_error(est.t, t_cv) < 0.1


@pytest.mark.parametrize("refine", [False, True])
def test_torch_inputs_and_different_intrinsics(refine: bool) -> None:
    p = synthetic_matches(200, outlier_ratio=0.3, noise_px=0.0, seed=3, **CLOSE)
    # camera 1 with another focal length and principal point: re-project its points
    K1 = np.array([[800.0, 0, 400], [0, 820.0, 300], [0, 0, 1]])
    h = np.c_[p["kpts1"], np.ones(len(p["kpts1"]))] @ np.linalg.inv(p["K"]).T @ K1.T
    kpts1 = h[:, :2] / h[:, 2:]
    for method in ("magsac", "poselib"):
        est = estimate_relative_pose(
            torch.from_numpy(p["kpts0"]).float(),
            torch.from_numpy(kpts1),
            torch.from_numpy(p["K"]),
            K1,
            method=method,
            threshold_px=0.5,
            refine=refine,
        )
        assert est.ok, est.reason
        assert est.R.dtype == np.float64 and est.t.shape == (3,) and est.inliers.shape == (200,)
        assert rotation_error(est.R, p["R"]) < (1e-5 if refine else 2e-3)  # float32 kpts0
        np.testing.assert_allclose(est.T_0to1[:3, :3], est.R)


def test_refine_keeps_exact_poses_exact_and_outliers_out() -> None:
    for seed in range(2):
        p = synthetic_matches(200, outlier_ratio=0.5, noise_px=0.0, seed=seed, **CLOSE)
        est = estimate_relative_pose(p["kpts0"], p["kpts1"], p["K"], p["K"], threshold_px=0.2, refine=True)
        assert est.ok, est.reason
        assert rotation_error(est.R, p["R"]) < 1e-6
        assert translation_angle_error(est.t, p["t"]) < 1e-5
        assert abs(np.linalg.norm(est.t) - 1) < 1e-12
        assert (est.inliers & ~p["is_inlier"]).sum() <= 3
        assert est.num_inliers >= 0.95 * p["is_inlier"].sum()


def test_trials_keep_the_pose_that_explains_the_matches_best() -> None:
    from coffee.geometry.pose import _msac_cost, _normalise

    for seed in range(3):
        p = synthetic_matches(150, outlier_ratio=0.4, noise_px=0.5, seed=seed, **CLOSE)
        args = (p["kpts0"], p["kpts1"], p["K"], p["K"])
        one = estimate_relative_pose(*args, threshold_px=1.0, refine=True, trials=1)
        five = estimate_relative_pose(*args, threshold_px=1.0, refine=True, trials=5)
        assert one.ok and five.ok

        x0, x1 = _normalise(p["kpts0"], p["K"]), _normalise(p["kpts1"], p["K"])
        cost_one, cost_five = (_msac_cost(x0, x1, e.R, e.t, 1.0 / p["K"][0, 0]) for e in (one, five))
        assert cost_five <= cost_one + 1e-9  # the first trial is the single run: the best can only gain
        # Inliers come back in the matches' own order whatever order a trial ran on.
        assert (five.inliers & ~p["is_inlier"]).sum() <= 3
        assert five.num_inliers >= 0.9 * p["is_inlier"].sum()
        assert rotation_error(five.R, p["R"]) < 0.01
    for bad in (0, -1, 1.5):
        with pytest.raises(ValueError, match="trials must be a whole number"):
            estimate_relative_pose(*args, trials=bad)
        with pytest.raises(ValueError, match="trials must be a whole number"):
            RelativePoseEstimator(trials=bad)


def test_trials_recover_from_a_first_run_that_stops_on_a_wrong_pose(monkeypatch) -> None:
    import coffee.geometry.pose as pose

    p = synthetic_matches(150, outlier_ratio=0.3, noise_px=0.0, seed=1, **CLOSE)
    args = (p["kpts0"], p["kpts1"], p["K"], p["K"])
    real, calls = pose._run_backend, []
    off = Rotation.from_rotvec([0.0, 0.0, math.radians(5.0)]).as_matrix()

    def first_run_wrong(*a, **k):
        E, inl, R, t = real(*a, **k)
        calls.append(1)
        return (E, inl, off @ R, t) if len(calls) == 1 else (E, inl, R, t)  # a model 5 deg off

    for trials, wrong in ((1, True), (3, False)):
        calls.clear()
        monkeypatch.setattr(pose, "_run_backend", first_run_wrong)
        est = estimate_relative_pose(*args, threshold_px=0.5, trials=trials)
        assert est.ok and len(calls) == trials
        assert bool(rotation_error(est.R, p["R"]) > math.radians(4)) == wrong
    # A solver that fails on one order only still gives the pose of the others.
    calls.clear()

    def first_run_fails(*a, **k):
        calls.append(1)
        if len(calls) == 1:
            raise cv2.error("a failed run")
        return real(*a, **k)

    monkeypatch.setattr(pose, "_run_backend", first_run_fails)
    assert rotation_error(estimate_relative_pose(*args, threshold_px=0.5).R, p["R"]) < 1e-3
    calls.clear()
    bad = estimate_relative_pose(*args, threshold_px=0.5, trials=1)
    assert not bad.ok and bad.reason.startswith("magsac solver failed")


def test_min_inliers_turns_a_thin_pose_into_no_pose_with_its_reason() -> None:
    p = synthetic_matches(40, outlier_ratio=0.5, noise_px=0.0, seed=3, **CLOSE)
    args = (p["kpts0"], p["kpts1"], p["K"], p["K"])
    est = estimate_relative_pose(*args, threshold_px=0.2)
    assert est.ok and est.num_inliers >= 15
    n = est.num_inliers
    assert estimate_relative_pose(*args, threshold_px=0.2, min_inliers=n).ok
    thin = estimate_relative_pose(*args, threshold_px=0.2, min_inliers=n + 1)
    assert not thin.ok and thin.reason == f"too few inliers after the cheirality check: {n} < {n + 1}"
    assert RelativePoseEstimator(threshold_px=0.2, min_inliers=n + 1)(*args).reason == thin.reason
    for bad in (4, 10.5):
        with pytest.raises(ValueError, match="min_inliers must be a whole number of at least 5"):
            estimate_relative_pose(*args, min_inliers=bad)


def test_refinement_converges_and_picks_the_sign_of_t_in_front() -> None:
    from coffee.geometry.pose import _normalise, _refine

    p = synthetic_matches(150, outlier_ratio=0.2, noise_px=0.0, seed=5, **CLOSE)
    K, thr_px = p["K"], 0.5
    x0, x1 = _normalise(p["kpts0"], K), _normalise(p["kpts1"], K)
    thr = thr_px / K[0, 0]
    t = p["t"] / np.linalg.norm(p["t"])
    R_off = Rotation.from_rotvec(np.radians(2.0) * np.array([0.6, -0.8, 0.0])).as_matrix() @ p["R"]
    # From 2 degrees off, and from -t (the same epipolar geometry, every point behind the cameras).
    for R0, t0 in ((R_off, t), (p["R"], -t), (R_off, -t)):
        solver_inliers = p["is_inlier"].copy()
        solver_inliers[np.flatnonzero(solver_inliers)[:10]] = False  # the refined pose finds them again
        R, t_ref, inliers = _refine(p["kpts0"], p["kpts1"], x0, x1, K, K, R0, t0, solver_inliers, thr_px, thr)
        assert rotation_error(R, p["R"]) < 1e-6  # from 3.5e-2 rad
        assert translation_angle_error(t_ref, t) < 1e-5  # +t: the sign that puts the points in front
        np.testing.assert_array_equal(inliers, p["is_inlier"])


def test_range_gives_metric_translation() -> None:
    p = synthetic_matches(300, outlier_ratio=0.3, noise_px=0.0, seed=11, **CLOSE)
    range_m = float(np.nanmedian(p["depth0"][p["is_inlier"]]))
    est = estimate_relative_pose(p["kpts0"], p["kpts1"], p["K"], p["K"], range_m=range_m, threshold_px=0.5)
    assert est.ok, est.reason
    np.testing.assert_allclose(est.t, p["t"], rtol=0, atol=0.01 * np.linalg.norm(p["t"]))
    # scaling is linear in the range
    est2 = estimate_relative_pose(
        p["kpts0"], p["kpts1"], p["K"], p["K"], range_m=2 * range_m, threshold_px=0.5
    )
    np.testing.assert_allclose(est2.t, 2 * est.t, rtol=1e-6)


def _bad_inputs() -> dict[str, tuple]:
    p = synthetic_matches(100, outlier_ratio=0.0, noise_px=0.0, seed=1, **CLOSE)
    k0, k1, K = p["kpts0"], p["kpts1"], p["K"]
    nan0 = k0.copy()
    nan0[3, 1] = np.nan
    inf1 = k1.copy()
    inf1[0, 0] = np.inf
    same = np.tile(k0[:1], (100, 1))
    line = np.c_[np.linspace(0, 500, 100), 0.5 * np.linspace(0, 500, 100) + 3]
    return {
        "too few": (k0[:4], k1[:4], K, K, {}),
        "empty": (np.zeros((0, 2)), np.zeros((0, 2)), K, K, {}),
        "nan": (nan0, k1, K, K, {}),
        "inf": (k0, inf1, K, K, {}),
        "lengths": (k0, k1[:50], K, K, {}),
        "shape": (k0[:, :1], k1, K, K, {}),
        "identical": (same, same + 5.0, K, K, {}),
        "collinear": (line, line + 2.0, K, K, {}),
        "singular K": (k0, k1, np.zeros((3, 3)), K, {}),
        "nan K": (k0, k1, K * np.nan, K, {}),
        "bad range": (k0, k1, K, K, {"range_m": -1.0}),
        "zero weights": (k0, k1, K, K, {"weights": np.zeros(100)}),
        "weights shape": (k0, k1, K, K, {"weights": np.ones(3)}),
        "random": (
            np.random.default_rng(0).uniform(0, 1000, (50, 2)),
            np.random.default_rng(1).uniform(0, 1000, (50, 2)),
            K,
            K,
            {"max_iterations": 500},
        ),
    }


@pytest.mark.parametrize("method", POSE_METHODS)
@pytest.mark.parametrize("case", list(_bad_inputs()))
def test_bad_input_gives_reason_not_exception(method: str, case: str) -> None:
    k0, k1, K0, K1, kwargs = _bad_inputs()[case]
    est = estimate_relative_pose(k0, k1, K0, K1, method=method, **kwargs)
    if case == "random" and est.ok:
        return  # a solver may fit a few random points; it must not crash, which is what is tested here
    assert not est.ok
    assert isinstance(est.reason, str) and len(est.reason) > 5
    np.testing.assert_array_equal(est.R, np.eye(3))
    np.testing.assert_array_equal(est.t, np.zeros(3))
    assert est.inliers.dtype == bool and est.num_inliers == 0


@pytest.mark.parametrize("method", ["magsac", "poselib"])
def test_pure_rotation_is_reported(method: str) -> None:
    rng = np.random.default_rng(0)
    K = np.array([[1000.0, 0, 512], [0, 1000.0, 512], [0, 0, 1]])
    X0 = np.c_[rng.uniform(-1, 1, (200, 2)), rng.uniform(2.5, 3.5, 200)]
    R = Rotation.from_rotvec([0.0, 0.2, 0.05]).as_matrix()
    X1 = X0 @ R.T  # no translation: no parallax

    def proj(X):
        x = X @ K.T
        return x[:, :2] / x[:, 2:]

    est = estimate_relative_pose(proj(X0), proj(X1), K, K, method=method)
    assert not est.ok
    assert "parallax" in est.reason


def _rotated_scene(seed: int, t=(0.0, 0.0, 0.0), noise_px: float = 0.3, n: int = 120):
    rng = np.random.default_rng(seed)
    K = np.array([[1000.0, 0, 512], [0, 1000.0, 512], [0, 0, 1]])
    X0 = np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(2.5, 3.5, n)]
    R = Rotation.from_rotvec(rng.normal(0.0, 0.05, 3)).as_matrix()

    def proj(X):
        x = X @ K.T
        return x[:, :2] / x[:, 2:]

    return proj(X0), proj(X0 @ R.T + np.asarray(t)) + rng.normal(0.0, noise_px, (n, 2)), K, R


def test_a_pure_rotation_is_measured_with_a_covariance_as_wide_as_its_errors() -> None:
    from coffee.geometry.rotation import rotation_vector

    nees = []
    for seed in range(60):
        p0, p1, K, R = _rotated_scene(seed)
        est = estimate_rotation(p0, p1, K, K, threshold_px=1.5)
        assert est.ok and est.method == "rotation" and np.array_equal(est.t, np.zeros(3))
        assert np.degrees(rotation_error(est.R, R)) < 0.05
        w = rotation_vector(R @ est.R.T)
        nees.append(w @ np.linalg.solve(est.covariance.rotation, w))
    # Its covariance is the residuals': about as wide as the errors (chi-square, 3 dof: median 2.37).
    assert 1.0 < np.median(nees) < 4.0 and np.mean(np.asarray(nees) < 7.815) > 0.8


def test_a_rotation_with_outliers_and_one_with_parallax() -> None:
    p0, p1, K, R = _rotated_scene(1, noise_px=0.0)
    p1[:30] = np.random.default_rng(2).uniform(0, 1024, (30, 2))  # a quarter of the matches wrong
    est = estimate_rotation(p0, p1, K, K, min_inlier_ratio=0.7)
    assert est.ok and not est.inliers[:30].any() and est.inliers[30:].all()
    assert np.degrees(rotation_error(est.R, R)) < 1e-6
    assert not estimate_rotation(p0, p1, K, K).ok  # 75 % explained, under the default 90 %
    p0, p1, K, _ = _rotated_scene(3, t=(0.3, 0.0, 0.0))  # the camera moved: parallax
    est = estimate_rotation(p0, p1, K, K)
    assert not est.ok and "parallax" in est.reason
    est = estimate_rotation(p0[:3], p1[:3], K, K)
    assert not est.ok and est.reason.startswith("too few matches")
    with pytest.raises(ValueError, match="threshold_px"):
        estimate_rotation(p0, p1, K, K, threshold_px=0.0)


def test_unknown_method_raises() -> None:
    with pytest.raises(ValueError, match="unknown pose method"):
        estimate_relative_pose(np.zeros((10, 2)), np.zeros((10, 2)), np.eye(3), np.eye(3), method="nope")


def test_module_twin() -> None:
    p = synthetic_matches(150, outlier_ratio=0.3, noise_px=0.0, seed=5, **CLOSE)
    est = RelativePoseEstimator(method="poselib", threshold_px=0.5)(p["kpts0"], p["kpts1"], p["K"], p["K"])
    assert est.ok and rotation_error(est.R, p["R"]) < 1e-3


# ------------------------------------------------------------------------------------------- pose errors


def test_rotation_error_hand_cases() -> None:
    Rz = Rotation.from_rotvec([0, 0, 0.3]).as_matrix()
    assert rotation_error(Rz, np.eye(3)) == pytest.approx(0.3, abs=1e-12)
    assert rotation_error(np.eye(3), np.eye(3)) == 0.0
    near_pi = Rotation.from_rotvec([math.pi - 1e-7, 0, 0]).as_matrix()
    assert rotation_error(near_pi, np.eye(3)) == pytest.approx(math.pi - 1e-7, abs=1e-9)
    # relative, not absolute: the same offset on top of any rotation
    A = Rotation.from_rotvec([0.4, -0.2, 1.0]).as_matrix()
    assert rotation_error(Rz @ A, A) == pytest.approx(0.3, abs=1e-12)
    # batched
    batch = np.stack([Rz, np.eye(3)])
    np.testing.assert_allclose(rotation_error(batch, np.eye(3)), [0.3, 0.0], atol=1e-12)


def test_translation_error_hand_cases() -> None:
    assert translation_angle_error([1, 0, 0], [0, 1, 0]) == pytest.approx(math.pi / 2)
    assert translation_angle_error([1, 0, 0], [-2, 0, 0]) == pytest.approx(math.pi)  # sign-aware
    assert translation_angle_error([1, 1, 0], [3, 0, 0]) == pytest.approx(math.pi / 4)  # scale-free
    assert translation_angle_error([1e-9, 0, 0], [1, 1e-12, 0]) == pytest.approx(1e-12, abs=1e-15)
    assert translation_angle_error([0, 0, 0], [1, 0, 0]) == pytest.approx(math.pi / 2)


def test_errors_torch_match_numpy_and_have_finite_gradients(dtype: torch.dtype) -> None:
    rv = np.array([[0.3, -0.1, 0.2], [0.0, 0.0, 0.0], [3.0, 0.1, 0.0]])
    R = torch.tensor(Rotation.from_rotvec(rv).as_matrix(), dtype=dtype, requires_grad=True)
    err = rotation_error(R, torch.eye(3, dtype=dtype))
    np.testing.assert_allclose(err.detach().numpy(), np.linalg.norm(rv, axis=1), atol=1e-6)
    err.sum().backward()
    assert torch.isfinite(R.grad).all()  # the identity (zero angle) included
    t = torch.tensor([[1.0, 0, 0], [0, 0, 0], [1, 2, 3]], dtype=dtype, requires_grad=True)
    terr = translation_angle_error(t, torch.tensor([1.0, 0, 0], dtype=dtype))
    np.testing.assert_allclose(
        terr.detach().numpy(), translation_angle_error(t.detach().numpy(), [1.0, 0, 0]), atol=1e-6
    )
    terr.sum().backward()
    assert torch.isfinite(t.grad).all()


def test_compare_backends_runs() -> None:
    res = compare_backends(methods=("magsac", "poselib"), num_matches=(200,), outlier_ratios=(0.3,), trials=2)
    assert set(res) == {("magsac", 200, 0.3), ("poselib", 200, 0.3)}
    for s in res.values():
        assert s.failures == 0 and s.median_rot_deg < 5.0 and s.median_time_ms > 0
