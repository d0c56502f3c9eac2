"""The generator's whole-sequence splits: ``spin`` (a whole turn) and ``tumble`` (torque-free), with their
true spin state in the manifest."""

from __future__ import annotations

import json

import numpy as np
import pytest

from coffee.data.generate import SPIN_TILT_DEG, GenerateOptions, plan_split
from coffee.data.motion import angular_momentum, rotation_vector, simulate_tumbling, tumble_state


def _plan(split, num_pairs, seed=0, **options):
    return plan_split(split, num_pairs, 64, seed, GenerateOptions(progress=False, **options))


def test_a_whole_turn_ends_where_it_began_about_its_axis():
    m = _plan("spin", 36, step_deg=10.0)
    spin, frames = m["tumbling"], m["frames"]
    axis = np.asarray(spin["axis_camera"])
    assert len(frames) == 37 and spin["rate_rad_per_frame"] == pytest.approx(np.radians(10.0))
    R = [np.asarray(f["R"]) for f in frames]
    assert np.allclose(R[36], R[0], atol=1e-12)
    for k in range(36):
        assert np.allclose(rotation_vector(R[k + 1] @ R[k].T), np.radians(10.0) * axis, atol=1e-12)
    assert np.degrees(np.arccos(-axis[1])) == pytest.approx(SPIN_TILT_DEG)  # tipped from the image's up
    assert all(f["sun"] == frames[0]["sun"] and f["t"] == frames[0]["t"] for f in frames)
    assert json.dumps(m, sort_keys=True) == json.dumps(_plan("spin", 36, step_deg=10.0), sort_keys=True)
    assert _plan("spin", 36, seed=1, step_deg=10.0)["tumbling"]["axis_camera"] != spin["axis_camera"]


@pytest.mark.parametrize("frames", [5, 100])
def test_a_tumble_of_any_length_carries_its_true_spin_state(frames):
    m = _plan("tumble", frames - 1, step_deg=10.0)
    tumble = m["tumbling"]
    assert tumble["kind"] == "torque-free tumble" and len(m["frames"]) == frames
    times = np.asarray([f["time_s"] for f in m["frames"]])
    assert np.allclose(np.diff(times), tumble["dt_s"])
    B = np.asarray([f["R"] for f in m["frames"]])
    w = np.asarray(tumble["omega_camera"])
    # The camera-frame rate times the step is the attitude's change over one frame, to first order.
    step = np.asarray([rotation_vector(B[k + 1] @ B[k].T) for k in range(frames - 1)])
    assert np.degrees(np.linalg.norm(step - 0.5 * (w[1:] + w[:-1]), axis=1)).max() < 0.05
    assert m["pairs"][0]["angle_deg"] == pytest.approx(10.0, abs=0.01)
    # The angular momentum is fixed in the camera frame and the manifest's is it.
    L = np.asarray(tumble["momentum_direction_camera"])
    R_cw = np.asarray(tumble["R_camera_from_world"])
    inertia = np.asarray(tumble["inertia"])
    omega = np.asarray(tumble["omega_body"])
    for k in (0, frames - 1):
        q_world = R_cw.T @ B[k]  # body to world
        Lk = R_cw @ q_world @ (inertia * omega[k])
        assert np.allclose(Lk / np.linalg.norm(Lk), L, atol=1e-8)


def test_tumble_state_matches_the_integrator_and_checks_its_input():
    state = tumble_state(20, 12.0, period_s=30.0)
    seq = simulate_tumbling(state["dt_s"] * 19, 20, spin_rate=2 * np.pi / 30.0)
    assert np.allclose(state["body_to_camera"], seq.rotations)
    L = angular_momentum(seq.omega[0], seq.quat[0], seq.inertia)
    assert np.allclose(state["momentum_direction_camera"], L / np.linalg.norm(L))
    with pytest.raises(ValueError, match="num_frames >= 2"):
        tumble_state(1, 10.0)
    with pytest.raises(ValueError, match="step_deg > 0"):
        tumble_state(5, 0.0)
