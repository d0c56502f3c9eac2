"""Motion: relative rotations, torque-free tumbling (conservation laws, Dzhanibekov flips), frame spacing."""

from __future__ import annotations

import numpy as np
import pytest

from coffee.data.motion import (
    APOPHIS_INERTIA,
    angular_momentum,
    axis_angle_matrix,
    random_rotation,
    random_rotation_between,
    rotation_angle,
    rotation_vector,
    rotational_energy,
    select_frames,
    simulate_tumbling,
    steady_spin,
)


def test_random_rotation_angles_in_range():
    rng = np.random.default_rng(0)
    angles = [np.degrees(rotation_angle(random_rotation_between(rng, 5.0, 30.0))) for _ in range(300)]
    assert min(angles) >= 5.0 - 1e-6 and max(angles) <= 30.0 + 1e-6
    R = random_rotation_between(rng, 5.0, 30.0)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
    with pytest.raises(ValueError):
        random_rotation_between(rng, 30.0, 5.0)


def test_axis_angle_matches_rotation_angle():
    assert np.isclose(rotation_angle(axis_angle_matrix([1.0, 2.0, 3.0], 0.7)), 0.7)


@pytest.fixture(scope="module")
def tumble():
    return simulate_tumbling(duration=600.0, num_samples=6001, perturbation=0.05)


def test_tumbling_conserves_energy_and_angular_momentum(tumble):
    E = rotational_energy(tumble.omega, tumble.inertia)
    L = angular_momentum(tumble.omega, tumble.quat, tumble.inertia)
    assert np.abs(E / E[0] - 1.0).max() < 1e-8
    assert np.abs(L - L[0]).max() / np.linalg.norm(L[0]) < 1e-8
    assert np.abs(np.linalg.norm(tumble.quat, axis=1) - 1.0).max() < 1e-12


def test_tumbling_is_a_real_tumble_with_flips(tumble):
    # Near the intermediate axis the spin about it flips sign again and again (Dzhanibekov effect).
    wy = tumble.omega[:, 1]
    flips = int(np.sum(np.sign(wy[1:]) != np.sign(wy[:-1])))
    assert flips >= 2
    # Not a steady spin: the body-frame rate vector wanders far from its start.
    w = tumble.omega / np.linalg.norm(tumble.omega, axis=1, keepdims=True)
    assert (w @ w[0]).min() < 0.0


def test_frames_are_more_than_ten_degrees_apart(tumble):
    idx = select_frames(tumble.rotations, 12.0, 40)
    Rs = tumble.rotations[idx]
    steps = [np.degrees(rotation_angle(Rs[k].T @ Rs[k + 1])) for k in range(len(Rs) - 1)]
    assert min(steps) > 10.0 and max(steps) < 20.0
    with pytest.raises(ValueError, match="integrate for longer"):
        select_frames(tumble.rotations[:50], 12.0, 40)


def test_bad_inertia_raises():
    with pytest.raises(ValueError, match="increasing"):
        simulate_tumbling(10.0, 11, inertia=(1.3, 1.0, 1.4))
    with pytest.raises(ValueError, match="triangle"):
        simulate_tumbling(10.0, 11, inertia=(1.0, 1.1, 3.0))
    assert APOPHIS_INERTIA[0] < APOPHIS_INERTIA[1] < APOPHIS_INERTIA[2]


def test_rotation_vector_inverts_axis_angle():
    rng = np.random.default_rng(3)
    for angle in (1e-9, 1e-3, 0.7, 3.0):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        assert np.allclose(rotation_vector(axis_angle_matrix(axis, angle)), angle * axis, atol=1e-12)
    stack = np.stack([axis_angle_matrix([0, 0, 1], 0.5), np.eye(3)])
    assert np.allclose(rotation_vector(stack), [[0, 0, 0.5], [0, 0, 0]], atol=1e-12)


def test_steady_spin_turns_by_the_step_about_the_axis():
    axis, R0 = np.array([0.0, -0.94, -0.34]), random_rotation(np.random.default_rng(0))
    Rs = steady_spin(axis, 12.0, 5, R0)
    assert Rs.shape == (5, 3, 3) and np.allclose(Rs[0], R0)
    for k in range(4):
        step = rotation_vector(Rs[k + 1] @ Rs[k].T)  # the relative rotation of each successive pair
        assert np.allclose(step, np.radians(12.0) * axis / np.linalg.norm(axis), atol=1e-12)
    back = steady_spin(axis, -12.0, 2)
    assert np.allclose(rotation_vector(back[1]), -np.radians(12.0) * axis / np.linalg.norm(axis))
    with pytest.raises(ValueError, match="non-zero"):
        steady_spin(np.zeros(3), 12.0, 3)
    with pytest.raises(ValueError, match="at least one frame"):
        steady_spin(axis, 12.0, 0)


def _arccos_angle(R: np.ndarray) -> float:
    """``rotation_angle`` as it was before it called coffee.geometry (the manifests' ``angle_deg``)."""
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def test_rotation_angle_agrees_with_the_arccos_it_replaced():
    rng = np.random.default_rng(0)
    Rs = [random_rotation(rng) for _ in range(500)]
    Rs += [random_rotation_between(rng, 0.5, 179.5) for _ in range(500)]
    np.testing.assert_allclose([rotation_angle(R) for R in Rs], [_arccos_angle(R) for R in Rs], atol=1e-9)


@pytest.mark.parametrize("split", ["train", "benchmark", "bias"])
def test_planned_manifests_do_not_move(split, monkeypatch):
    """A split planned with the one home of the angle is the one the arccos formula planned: the same
    frames (the tumbling frames picked ``min_deg`` apart included), ``angle_deg`` within 1e-9."""
    from coffee.data import generate, motion

    def plan():
        return generate.plan_split(split, 6, 64, 0, generate.GenerateOptions())

    new = plan()
    monkeypatch.setattr(motion, "rotation_angle", _arccos_angle)
    old = plan()
    angles = [[p.pop("angle_deg") for p in m["pairs"]] for m in (new, old)]
    np.testing.assert_allclose(angles[0], angles[1], atol=1e-9)
    assert new == old
