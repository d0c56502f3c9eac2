"""Motion of the asteroid between frames: random relative rotations, torque-free tumbling, steady spin.

Conventions: a body attitude ``R`` (3,3) maps body-frame coordinates into the inertial (world) frame;
quaternions are (w, x, y, z), scalar first. The camera and the sun are fixed in the world; only the body
moves, as in the paper (a rotation of the shape model between the frames of a pair).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from coffee.geometry.rotation import rotation_angle as _rotation_angle
from coffee.geometry.rotation import rotation_vector

__all__ = [
    "TumblingSequence",
    "angular_momentum",
    "axis_angle_matrix",
    "euler_rhs",
    "quat_to_matrix",
    "random_rotation",
    "random_rotation_between",
    "rotation_angle",
    "rotation_vector",
    "rotational_energy",
    "select_frames",
    "simulate_tumbling",
    "steady_spin",
    "tumble_state",
]


def axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' formula: the (3,3) rotation of ``angle`` radians about ``axis``."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1.0 - np.cos(angle)) * (Kx @ Kx)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation drawn uniformly from SO(3) (a normalised Gaussian quaternion)."""
    q = rng.normal(size=4)
    return quat_to_matrix(q / np.linalg.norm(q))


def random_rotation_between(rng: np.random.Generator, min_deg: float, max_deg: float) -> np.ndarray:
    """A rotation about a uniformly random axis by an angle drawn from U(min_deg, max_deg) degrees."""
    if not 0.0 <= min_deg <= max_deg <= 180.0:
        raise ValueError(f"need 0 <= min_deg <= max_deg <= 180, got {min_deg}, {max_deg}")
    axis = rng.normal(size=3)
    return axis_angle_matrix(axis, np.radians(rng.uniform(min_deg, max_deg)))


def rotation_angle(R: np.ndarray) -> float:
    """The angle (radians) of one (3,3) rotation matrix, as a float (:func:`coffee.geometry.rotation_angle`).

    It plans the manifests (``angle_deg``, and which tumbling frames are ``min_deg`` apart); the manifests
    written when this was ``arccos((tr R - 1) / 2)`` agree with it to 1e-9 (tests/data/test_motion.py).
    """
    return float(_rotation_angle(R))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z) to (..., 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )  # fmt: skip
    return R.reshape(*q.shape[:-1], 3, 3)


def euler_rhs(t: float, state: np.ndarray, inertia: np.ndarray) -> np.ndarray:
    """Time derivative of (omega (3) in the body frame, q (4) body-to-world) for a torque-free body.

    Euler's equations in principal axes, ``I w' = (I w) x w``, and the attitude kinematics
    ``q' = 0.5 q (0, w)`` (body rates, Hamilton product). ``state`` (..., 7) and ``inertia`` (..., 3)
    broadcast: a batch of bodies integrates in one call.
    """
    w = state[..., :3]
    q = state[..., 3:]
    dw = np.cross(inertia * w, w) / inertia
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    wx, wy, wz = np.moveaxis(w, -1, 0)
    dq = 0.5 * np.stack(
        [
            -qx * wx - qy * wy - qz * wz,
            qw * wx + qy * wz - qz * wy,
            qw * wy - qx * wz + qz * wx,
            qw * wz + qx * wy - qy * wx,
        ],
        axis=-1,
    )
    return np.concatenate([dw, dq], axis=-1)


def rotational_energy(omega: np.ndarray, inertia: np.ndarray) -> np.ndarray:
    """(..., 3) body rates -> (...) kinetic energy 0.5 w^T I w (principal axes)."""
    return 0.5 * np.sum(inertia * omega**2, axis=-1)


def angular_momentum(omega: np.ndarray, q: np.ndarray, inertia: np.ndarray) -> np.ndarray:
    """(..., 3) body rates and (..., 4) attitudes -> (..., 3) angular momentum in the world frame."""
    return np.einsum("...ij,...j->...i", quat_to_matrix(q), inertia * omega)


@dataclass
class TumblingSequence:
    """A sampled torque-free tumble.

    Attributes:
        times: (T,) seconds.
        omega: (T,3) body-frame angular velocity, rad/s.
        quat: (T,4) body-to-world attitude quaternions (w, x, y, z).
        inertia: (3,) principal moments (any unit; only ratios matter).
    """

    times: np.ndarray
    omega: np.ndarray
    quat: np.ndarray
    inertia: np.ndarray

    @property
    def rotations(self) -> np.ndarray:
        """(T,3,3) body-to-world rotation matrices."""
        return quat_to_matrix(self.quat)


# Principal moments of the Apophis radar shape model (Brozovic et al. 2018) at uniform density, computed
# with trimesh from ../shared/data/shapes/apophis.obj and normalised by the smallest: 1 : 1.297 : 1.369.
# (Pravec et al. 2014 found Apophis in a short-axis-mode tumble, consistent with distinct moments.)
APOPHIS_INERTIA = (1.0, 1.297, 1.369)


def simulate_tumbling(
    duration: float,
    num_samples: int,
    inertia: tuple[float, float, float] = APOPHIS_INERTIA,
    spin_rate: float = 2.0 * np.pi / 30.0,
    perturbation: float = 0.05,
    q0: np.ndarray | None = None,
    rtol: float = 1e-11,
    atol: float = 1e-12,
) -> TumblingSequence:
    """Integrate a torque-free tumble that starts near the intermediate axis (Dzhanibekov flips).

    Args:
        duration: seconds to integrate.
        num_samples: samples on a uniform time grid over [0, duration] (dense output of the integrator).
        inertia: principal moments I1 < I2 < I3 (the body frame is the principal frame).
        spin_rate: |omega| at t = 0, rad/s (default one turn per 30 s).
        perturbation: the initial rate is ``spin_rate * normalise((e, 1, e))`` about the axes: a small
            ``e`` means a long quiet spin about the unstable intermediate axis between flips.
        q0: initial attitude (4,), identity by default.
        rtol, atol: DOP853 tolerances (energy and momentum are conserved to ~1e-10 relative).

    Returns:
        ``TumblingSequence`` with unit quaternions.
    """
    moments = np.asarray(inertia, dtype=np.float64)
    if moments.shape != (3,) or not (np.all(moments > 0) and moments[0] < moments[1] < moments[2]):
        raise ValueError(f"inertia must be 3 increasing positive principal moments, got {inertia}")
    if not (moments[0] + moments[1] >= moments[2]):
        raise ValueError(f"inertia {inertia} violates the triangle inequality of a rigid body")
    w0 = np.array([perturbation, 1.0, perturbation])
    w0 = spin_rate * w0 / np.linalg.norm(w0)
    q_init = np.array([1.0, 0.0, 0.0, 0.0]) if q0 is None else np.asarray(q0, dtype=np.float64)
    q_init = q_init / np.linalg.norm(q_init)
    times = np.linspace(0.0, duration, num_samples)
    sol = solve_ivp(
        euler_rhs,
        (0.0, duration),
        np.concatenate([w0, q_init]),
        method="DOP853",
        t_eval=times,
        rtol=rtol,
        atol=atol,
        args=(moments,),
    )
    if not sol.success:
        raise RuntimeError(f"tumbling integration failed: {sol.message}")
    omega = sol.y[:3].T
    quat = sol.y[3:].T
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    return TumblingSequence(times=times, omega=omega, quat=quat, inertia=moments)


def steady_spin(
    axis: np.ndarray, step_deg: float, num_frames: int, R0: np.ndarray | None = None
) -> np.ndarray:
    """Attitudes of a body spinning at a constant rate about a fixed axis, sampled once per frame.

    Kinematics only (torque-free only where ``axis`` is a principal axis of the largest or smallest moment):
    the simplest motion whose every relative rotation is known. Frame ``k`` is turned by ``k * step_deg``
    about ``axis`` from ``R0``, so each successive pair differs by exactly ``step_deg`` about ``axis``.

    Args:
        axis: (3,) spin axis in the frame ``R0`` maps into (any length but zero).
        step_deg: rotation between successive frames, degrees (a negative step spins the other way).
        num_frames: frames to return (>= 1).
        R0: (3,3) attitude of frame 0, identity by default.

    Returns:
        (num_frames, 3, 3) attitudes ``Rot(axis, k * step) @ R0``.

    Raises:
        ValueError: for a zero axis or fewer than one frame.
    """
    a = np.asarray(axis, dtype=np.float64)
    if a.shape != (3,) or not np.linalg.norm(a) > 0.0:
        raise ValueError(f"the spin axis must be a non-zero 3-vector, got {axis}")
    if num_frames < 1:
        raise ValueError(f"need at least one frame, got {num_frames}")
    start = np.eye(3) if R0 is None else np.asarray(R0, dtype=np.float64)
    step = np.radians(step_deg)
    return np.stack([axis_angle_matrix(a, k * step) @ start for k in range(num_frames)])


def select_frames(rotations: np.ndarray, min_deg: float, num_frames: int) -> np.ndarray:
    """Greedily pick frames so that each one is rotated by more than ``min_deg`` from the previous.

    Args:
        rotations: (T,3,3) finely sampled attitudes (fine enough that one step is well under min_deg).
        min_deg: the smallest rotation between successive chosen frames.
        num_frames: how many frames to pick.

    Returns:
        (num_frames,) indices into ``rotations``.

    Raises:
        ValueError: when the sequence is too short for ``num_frames`` frames.
    """
    chosen = [0]
    thr = np.radians(min_deg)
    for i in range(1, len(rotations)):
        if len(chosen) == num_frames:
            break
        if rotation_angle(rotations[chosen[-1]].T @ rotations[i]) > thr:
            chosen.append(i)
    if len(chosen) < num_frames:
        raise ValueError(
            f"the tumbling sequence gives only {len(chosen)} frames {min_deg} deg apart; "
            f"{num_frames} requested: integrate for longer"
        )
    return np.asarray(chosen)


def tumble_state(
    num_frames: int,
    step_deg: float,
    period_s: float = 30.0,
    perturbation: float = 0.05,
    inertia: tuple[float, float, float] = APOPHIS_INERTIA,
    R_camera_from_world: np.ndarray | None = None,
) -> dict:
    """A torque-free tumble sampled at a uniform time step, with its true spin state in a fixed camera.

    The step is the time in which the initial rate turns the body by ``step_deg``; the camera and the sun
    stay put in the world, so the camera frame of every frame is that of frame 0 and the angular momentum
    is a constant vector in it.

    Args:
        num_frames: frames (>= 2).
        step_deg: rotation between successive frames at the initial rate, degrees (> 0).
        period_s, perturbation, inertia: of :func:`simulate_tumbling` (``spin_rate = 2 pi / period_s``).
        R_camera_from_world: (3,3) world-to-camera rotation, identity by default.

    Returns:
        A JSON-ready dict: ``inertia`` (3,), ``dt_s``, ``times_s`` (T,), ``omega_body`` (T,3) rad/s,
        ``omega_camera`` (T,3) rad/frame (the camera-frame angular velocity times the step),
        ``momentum_direction_camera`` (3,) unit, ``spin_rate_rad_s``, ``perturbation``,
        ``R_camera_from_world``; and ``body_to_camera`` (T,3,3) as an array (the frames' attitudes).
    """
    if num_frames < 2 or not step_deg > 0:
        raise ValueError(f"need num_frames >= 2 and step_deg > 0, got {num_frames}, {step_deg}")
    R_cw = np.eye(3) if R_camera_from_world is None else np.asarray(R_camera_from_world, np.float64)
    rate = 2.0 * np.pi / period_s
    dt = np.radians(step_deg) / rate
    seq = simulate_tumbling(dt * (num_frames - 1), num_frames, inertia, rate, perturbation)
    Rs = R_cw @ seq.rotations
    omega_cam = np.einsum("tij,tj->ti", Rs, seq.omega) * dt
    L = R_cw @ angular_momentum(seq.omega[0], seq.quat[0], seq.inertia)
    return {
        "kind": "torque-free tumble",
        "inertia": seq.inertia.tolist(),
        "spin_rate_rad_s": rate,
        "perturbation": perturbation,
        "step_deg": step_deg,
        "dt_s": dt,
        "times_s": seq.times.tolist(),
        "omega_body": seq.omega.tolist(),
        "omega_camera": omega_cam.tolist(),
        "momentum_direction_camera": (L / np.linalg.norm(L)).tolist(),
        "R_camera_from_world": R_cw.tolist(),
        "body_to_camera": Rs,
    }
