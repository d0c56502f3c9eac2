"""Spin fits: a known axis and rate, the angular velocity, Euler's equations on a simulated tumble."""

from __future__ import annotations

import numpy as np
import pytest

from coffee.data.motion import random_rotation, steady_spin, tumble_state
from coffee.geometry.uncertainty import rotation_exp
from coffee.sequence import angular_velocities, fit_spin, fit_torque_free, spin_rotations


def _noisy(R, sigma_deg, seed):
    rng = np.random.default_rng(seed)
    out = np.stack([rotation_exp(rng.normal(0.0, np.radians(sigma_deg), 3)) @ r for r in R])
    out[0] = np.eye(3)
    return out


def _angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


@pytest.mark.parametrize("step", [10.0, -7.0])
def test_spin_fit_recovers_axis_and_rate_with_honest_uncertainty(step):
    axis = np.array([0.3, -0.9, 0.25])
    axis /= np.linalg.norm(axis)
    R = _noisy(steady_spin(axis, step, 37), 0.1, seed=1)
    fit = fit_spin(R)
    sign = np.sign(step)
    assert _angle_deg(fit.axis, sign * axis) < 0.1
    assert abs(fit.rate - np.radians(abs(step))) / np.radians(abs(step)) < 1e-3
    assert 0.0 < np.degrees(fit.axis_std_rad) < 0.1 and 0.0 < fit.rate_std < 1e-3
    # The truth is within a few sigma of the fit.
    assert _angle_deg(fit.axis, sign * axis) < 5 * np.degrees(fit.axis_std_rad) + 1e-3
    assert np.allclose(spin_rotations(fit.axis, fit.rate, 3)[0], np.eye(3))


def _drifting(axis, rho, sigma_deg, seed, n=37):
    """A 10-degree spin whose attitudes' errors drift: an AR(1) walk (lag-one correlation ``rho``), as a
    graph's attitudes drift together between loop closures."""
    rng = np.random.default_rng(seed)
    R, e = steady_spin(axis, 10.0, n), np.zeros(3)
    for k in range(1, n):
        e = rho * e + np.sqrt(1 - rho**2) * rng.normal(0.0, np.radians(sigma_deg), 3)
        R[k] = rotation_exp(e) @ R[k]
    return R


def test_spin_fit_widens_its_axis_uncertainty_for_errors_that_drift(monkeypatch):
    import coffee.sequence.spin as spin

    def z_scores():  # the axis error in units of the reported 1-sigma, over random axes
        out = []
        for seed in range(40):
            axis = np.random.default_rng(100 + seed).normal(size=3)
            axis /= np.linalg.norm(axis)
            fit = fit_spin(_drifting(axis, 0.9, 0.3, seed))
            out.append(np.radians(_angle_deg(fit.axis, axis)) / fit.axis_std_rad)
        return np.asarray(out)

    z = z_scores()
    assert np.median(z) < 2.5  # a 2-D Gaussian's median is 1.18 sigma
    monkeypatch.setattr(spin, "_MAX_CORRELATION", 0.0)  # the errors read as independent
    assert np.median(z_scores()) > 2 * np.median(z)


def test_the_residuals_correlation_counts_successive_frames_only():
    from coffee.sequence.spin import _MAX_CORRELATION, _correlation

    rng = np.random.default_rng(0)
    white = rng.normal(size=(2000, 3))
    walk = np.zeros_like(white)
    for k in range(1, len(walk)):
        walk[k] = 0.8 * walk[k - 1] + white[k]
    frames = np.arange(2000)
    assert abs(_correlation(white, frames)) < 0.05
    assert abs(_correlation(walk, frames) - 0.8) < 0.05
    assert _correlation(walk, 2 * frames) == 0.0  # no two frames in succession
    assert _correlation(np.cumsum(white, axis=0), frames) == _MAX_CORRELATION  # a random walk: capped
    assert _correlation(walk * np.resize([1.0, -1.0], (2000, 1)), frames) == 0.0  # alternating: negative


def test_spin_fit_skips_frames_without_attitude_and_raises_on_too_few():
    axis = np.array([0.0, 1.0, 0.0])
    R = _noisy(steady_spin(axis, 12.0, 20), 0.05, seed=2)
    ok = np.ones(20, bool)
    ok[[4, 9, 10]] = False
    R[ok == 0] = random_rotation(np.random.default_rng(0))  # garbage where there is no attitude
    fit = fit_spin(R, ok)
    assert _angle_deg(fit.axis, axis) < 0.2 and fit.num_frames == 17
    with pytest.raises(ValueError, match="at least 3"):
        fit_spin(R[:2])
    with pytest.raises(ValueError, match=r"\(N,3,3\)"):
        fit_spin(np.eye(3))


def test_angular_velocity_of_a_uniform_spin():
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    w = angular_velocities(steady_spin(axis, 8.0, 10))
    assert np.allclose(w, np.radians(8.0) * axis, atol=1e-12)
    ok = np.ones(10, bool)
    ok[5] = False
    w = angular_velocities(steady_spin(axis, 8.0, 10), ok)
    assert np.isnan(w[5]).all() and np.allclose(w[4], np.radians(8.0) * axis)


@pytest.mark.parametrize("perturbation", [0.05, 0.3])
def test_euler_fit_recovers_inertia_ratios_and_momentum(perturbation):
    state = tumble_state(100, 10.0, perturbation=perturbation, R_camera_from_world=random_rotation(
        np.random.default_rng(3)))  # fmt: skip
    B = state["body_to_camera"]
    R = _noisy(B @ B[0].T, 0.1, seed=4)
    fit = fit_torque_free(R)
    inertia = np.asarray(state["inertia"])
    assert _angle_deg(fit.momentum_direction, np.asarray(state["momentum_direction_camera"])) < 0.2
    assert np.allclose(fit.inertia_ratios, inertia[:2] / inertia[2], atol=0.02)
    assert fit.residual_rms_deg < 0.3 and 0 < np.degrees(fit.momentum_std_rad) < 1.0
    w_true = np.asarray(state["omega_camera"])
    assert np.degrees(np.linalg.norm(fit.angular_velocity - w_true, axis=1)).max() < 0.1


def test_euler_fit_refuses_a_motion_that_does_not_determine_the_moments():
    with pytest.raises(ValueError, match="at least 8"):
        fit_torque_free(steady_spin([0, 0, 1.0], 10.0, 5))
