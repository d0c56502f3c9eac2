"""pose_covariance: a first-order covariance that matches the spread of the errors on analytic scenes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from coffee.geometry import PoseCovariance, estimate_relative_pose, pose_covariance, rotation_vector
from coffee.geometry.uncertainty import rotation_exp, signed_sampson

K = np.array([[500.0, 0.0, 256.0], [0.0, 500.0, 256.0], [0.0, 0.0, 1.0]])


def _scene(rng: np.random.Generator, n: int, noise_px: float):
    """A body 4-6 units away, a small turn and a sideways step; pixel matches with Gaussian noise."""
    X = np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(4, 6, n)]
    R = rotation_exp(rng.normal(0, 0.1, 3))
    t = rng.normal(0, 1, 3)
    t *= 0.5 / np.linalg.norm(t)
    p0, p1 = X @ K.T, (X @ R.T + t) @ K.T
    p0, p1 = p0[:, :2] / p0[:, 2:], p1[:, :2] / p1[:, 2:]
    return p0 + rng.normal(0, noise_px, p0.shape), p1 + rng.normal(0, noise_px, p1.shape), R, t


def _normalised(p: np.ndarray) -> np.ndarray:
    h = np.c_[p, np.ones(len(p))] @ np.linalg.inv(K).T
    return h[:, :2] / h[:, 2:]


def test_rotation_exp_is_rodrigues():
    rng = np.random.default_rng(1)
    for w in [*rng.normal(0, 1, (5, 3)), np.zeros(3), np.array([1e-10, 0, 0])]:
        np.testing.assert_allclose(rotation_exp(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-12)


def test_signed_sampson_is_zero_on_exact_matches_and_grows_with_the_offset():
    rng = np.random.default_rng(2)
    p0, p1, R, t = _scene(rng, 30, 0.0)
    x0, x1 = _normalised(p0), _normalised(p1)
    assert np.abs(signed_sampson(x0, x1, R, t)).max() < 1e-12
    # A step of d normal to the epipolar line moves the distance by d (first order), in these units.
    r = signed_sampson(x0, x1 + np.array([0.0, 1e-3]), R, t)
    assert np.abs(r).max() <= 1e-3 + 1e-9 and np.abs(r).mean() > 1e-4


def test_rotation_errors_are_as_spread_as_the_covariance_says():
    """Over many noisy scenes the normalised squared error w^T C^-1 w follows a chi-square with three
    degrees of freedom (two for the direction), as a calibrated covariance gives, up to the first-order
    optimism of a weak baseline. Its median: 2.37 calibrated, 3.4 measured; a covariance off by a factor of
    two would put it near 1.2 or 4.7."""
    rng = np.random.default_rng(0)
    nees, nees_t = [], []
    for _ in range(80):
        p0, p1, R, t = _scene(rng, int(rng.integers(20, 200)), 0.5)
        est = estimate_relative_pose(p0, p1, K, K, refine=True, threshold_px=2.0)
        assert est.ok
        cov = est.covariance
        w = rotation_vector(R @ est.R.T)  # R_true = expm([w]x) @ R_est
        nees.append(w @ np.linalg.solve(cov.rotation, w))
        unit = t / np.linalg.norm(t)
        d = unit - est.t * np.sign(unit @ est.t)
        nees_t.append(d @ np.linalg.pinv(cov.translation) @ d)
        np.testing.assert_allclose(cov.translation @ est.t, 0.0, atol=1e-12)  # normal to the direction
        assert abs(cov.sigma * K[0, 0] - 0.5) < 0.2  # the noise level read off the residuals, in pixels
    nees, nees_t = np.asarray(nees), np.asarray(nees_t)
    assert 1.7 < np.median(nees) < 4.2, np.median(nees)
    assert 1.0 < np.median(nees_t) < 2.6, np.median(nees_t)
    assert np.mean(nees < 7.81) > 0.8 and np.mean(nees_t < 5.99) > 0.8  # inside the 95 % ellipsoids


def test_covariance_grows_with_the_noise_and_shrinks_with_the_inliers():
    rng = np.random.default_rng(3)
    p0, p1, R, t = _scene(rng, 400, 0.0)
    x0, x1 = _normalised(p0), _normalised(p1)
    noise = rng.normal(0, 1, (2, 400, 2)) / K[0, 0]
    trace = lambda k, s: np.trace(
        pose_covariance(x0[:k] + s * noise[0, :k], x1[:k] + s * noise[1, :k], R, t).rotation
    )
    assert 3.0 < trace(400, 1.0) / trace(400, 0.5) < 5.3  # variance ~ sigma^2
    assert 2.5 < trace(100, 1.0) / trace(400, 1.0) < 6.0  # variance ~ 1 / n


@pytest.mark.parametrize("case", ["five inliers", "one point", "zero translation", "nan"])
def test_undetermined_poses_get_an_infinite_covariance(case):
    rng = np.random.default_rng(4)
    p0, p1, R, t = _scene(rng, 50, 0.5)
    x0, x1 = _normalised(p0), _normalised(p1)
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
    est = estimate_relative_pose(np.zeros((3, 2)), np.zeros((3, 2)), K, K)
    assert not est.ok and isinstance(est.covariance, PoseCovariance)
    assert np.isinf(est.covariance.rotation).all()
    with pytest.raises(ValueError, match="same length"):
        pose_covariance(np.zeros((8, 2)), np.zeros((7, 2)), np.eye(3), np.array([1.0, 0, 0]))
