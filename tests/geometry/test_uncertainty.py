"""pose_covariance: a first-order covariance as wide as the errors on synthetic asteroid scenes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from coffee.eval.bench.pose import synthetic_matches
from coffee.eval.bench.uncertainty import CHI2_MEDIAN, GEOMETRIES, covariance_calibration
from coffee.geometry import PoseCovariance, estimate_relative_pose, pose_covariance
from coffee.geometry.uncertainty import rotation_exp, signed_sampson


def _scene(seed: int, n: int, noise_px: float):
    """Pixel matches of a synthetic asteroid (no outliers), its camera, and the true pose."""
    m = synthetic_matches(n, outlier_ratio=0.0, noise_px=noise_px, distance=3.0, focal=1000.0, seed=seed)
    return m["kpts0"], m["kpts1"], m["K"], m["R"], m["t"]


def _normalised(p: np.ndarray, K: np.ndarray) -> np.ndarray:
    h = np.c_[p, np.ones(len(p))] @ np.linalg.inv(K).T
    return h[:, :2] / h[:, 2:]


def test_rotation_exp_is_rodrigues():
    rng = np.random.default_rng(1)
    for w in [*rng.normal(0, 1, (5, 3)), np.zeros(3), np.array([1e-10, 0, 0])]:
        np.testing.assert_allclose(rotation_exp(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-12)


def test_signed_sampson_is_zero_on_exact_matches_and_grows_with_the_offset():
    p0, p1, K, R, t = _scene(2, 30, 0.0)
    x0, x1 = _normalised(p0, K), _normalised(p1, K)
    assert np.abs(signed_sampson(x0, x1, R, t)).max() < 1e-12
    # A step of d normal to the epipolar line moves the distance by d (first order), in these units.
    r = signed_sampson(x0, x1 + np.array([0.0, 1e-3]), R, t)
    assert np.abs(r).max() <= 1e-3 + 1e-9 and np.abs(r).mean() > 1e-4


@pytest.mark.parametrize("geometry", sorted(GEOMETRIES))
def test_rotation_errors_are_as_spread_as_the_covariance_says(geometry):
    """Over many noisy scenes the normalised squared error e^T C^-1 e follows a chi-square with three
    degrees of freedom (two for the direction), as a calibrated covariance gives: its median near the
    chi-square's, 95 % of the errors inside the 95 % ellipsoid. A covariance off by a factor of two would
    halve or double the median and leave 80 % or 99.9 % inside."""
    cal = covariance_calibration(80, 0.5, **GEOMETRIES[geometry])
    row = cal.row()
    assert row["poses"] == 80
    assert 0.7 < row["rotation median"] / CHI2_MEDIAN["rotation"] < 1.4, row
    assert 0.7 < row["direction median"] / CHI2_MEDIAN["direction"] < 1.4, row
    assert 0.88 < row["rotation in 95 %"] < 0.995 and 0.88 < row["direction in 95 %"] < 0.995, row
    assert abs(row["sigma px"] - 0.5) < 0.05  # the noise level read off the residuals, in pixels


def test_the_direction_covariance_is_normal_to_the_direction():
    p0, p1, K, _, _ = _scene(5, 100, 0.5)
    est = estimate_relative_pose(p0, p1, K, K, refine=True, threshold_px=2.0)
    assert est.ok
    np.testing.assert_allclose(est.covariance.translation @ est.t, 0.0, atol=1e-12)
    assert np.linalg.matrix_rank(est.covariance.translation, tol=1e-18) == 2


def test_covariance_grows_with_the_noise_and_shrinks_with_the_inliers():
    rng = np.random.default_rng(3)
    p0, p1, K, R, t = _scene(3, 400, 0.0)
    x0, x1 = _normalised(p0, K), _normalised(p1, K)
    noise = rng.normal(0, 1, (2, 400, 2)) / K[0, 0]

    def trace(k: int, s: float) -> float:
        return np.trace(pose_covariance(x0[:k] + s * noise[0, :k], x1[:k] + s * noise[1, :k], R, t).rotation)

    assert 3.0 < trace(400, 1.0) / trace(400, 0.5) < 5.3  # variance ~ sigma^2
    assert 2.5 < trace(100, 1.0) / trace(400, 1.0) < 6.0  # variance ~ 1 / n


@pytest.mark.parametrize("case", ["five inliers", "one point", "zero translation", "nan"])
def test_undetermined_poses_get_an_infinite_covariance(case):
    p0, p1, K, R, t = _scene(4, 50, 0.5)
    x0, x1 = _normalised(p0, K), _normalised(p1, K)
    if case == "five inliers":
        x0, x1 = x0[:5], x1[:5]
    elif case == "one point":
        x0, x1 = np.repeat(x0[:1], 50, 0), np.repeat(x1[:1], 50, 0)
    elif case == "zero translation":
        t = np.zeros(3)
    else:
        R = np.full((3, 3), np.nan)
    cov = pose_covariance(x0, x1, R, t)
    assert np.isinf(cov.rotation).all() and np.isinf(cov.translation).all()
    assert cov.rotation_std_rad == np.inf


def test_no_pose_has_an_infinite_covariance_and_bad_shapes_raise():
    K = np.array([[500.0, 0.0, 256.0], [0.0, 500.0, 256.0], [0.0, 0.0, 1.0]])
    est = estimate_relative_pose(np.zeros((3, 2)), np.zeros((3, 2)), K, K)
    assert not est.ok and isinstance(est.covariance, PoseCovariance)
    assert np.isinf(est.covariance.rotation).all()
    with pytest.raises(ValueError, match="same length"):
        pose_covariance(np.zeros((8, 2)), np.zeros((7, 2)), np.eye(3), np.array([1.0, 0, 0]))
