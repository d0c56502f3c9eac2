"""A body's spin state from its attitudes along a sequence: a principal-axis spin, or a torque-free tumble.

Attitudes are a sequence's ``R_i`` (N,3,3), camera 0 into camera ``i`` (``R_0 = I``): with the camera and
the sun fixed and the body turning about its centre, ``R_i`` is the body's turn since frame 0 in the camera
frame. Time is counted in frames, rates in radians a frame.

- :func:`fit_spin`: a uniform spin about a fixed axis, ``R_i = expm(i * rate * [axis]x)``: its axis and rate
  with their standard deviations (the paper's case, a principal-axis rotator).
- :func:`angular_velocities`: the angular velocity at each frame, in the camera frame.
- :func:`fit_torque_free`: Euler's equations of a rigid body without torque fitted to the attitudes: its
  principal moments' ratios, its principal axes, and the direction of its angular momentum, constant in the
  camera frame. Beyond the paper.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from coffee.data.motion import euler_rhs, quat_to_matrix
from coffee.geometry.rotation import rotation_vector
from coffee.geometry.uncertainty import rotation_exp

__all__ = ["SpinFit", "TumbleFit", "angular_velocities", "fit_spin", "fit_torque_free", "spin_rotations"]


def _check_rotations(
    rotations: np.ndarray, ok: np.ndarray | None, need: int
) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(rotations, np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"rotations must be (N,3,3), got {R.shape}")
    good = np.ones(len(R), bool) if ok is None else np.asarray(ok, bool)
    if good.shape != (len(R),):
        raise ValueError(f"ok must be ({len(R)},), got {good.shape}")
    if good.sum() < need:
        raise ValueError(f"need at least {need} frames with an attitude, got {int(good.sum())}")
    return R, good


def _whiteners(covariances: np.ndarray | None, n: int) -> np.ndarray:
    """(n,3,3) ``W`` with ``W^T W = C^-1`` per frame (identity where unknown, zero where C is infinite)."""
    W = np.tile(np.eye(3), (n, 1, 1))
    if covariances is None:
        return W
    C = np.asarray(covariances, np.float64)
    finite = np.isfinite(C).all(axis=(1, 2))
    scale = np.median([np.trace(c) / 3 for c, f in zip(C, finite) if f and np.trace(c) > 0] or [1.0])
    for k in range(n):
        if not finite[k]:
            W[k] = 0.0
        elif np.trace(C[k]) > 0:  # frame 0's zero covariance (the gauge) keeps unit weight
            W[k] = np.linalg.cholesky(np.linalg.inv(C[k] / scale)).T
    return W


def spin_rotations(axis: np.ndarray, rate: float, num_frames: int) -> np.ndarray:
    """(num_frames,3,3) ``expm(i * rate * [axis]x)``: a uniform spin's attitudes (``axis`` unit)."""
    a = np.asarray(axis, np.float64)
    return np.stack([rotation_exp(i * rate * a) for i in range(num_frames)])


@dataclass
class SpinFit:
    """A uniform spin fitted to attitudes (:func:`fit_spin`).

    Attributes:
        axis: (3,) unit spin axis in the camera frame of frame 0 (the rate is positive about it).
        rate: radians a frame.
        axis_std_rad: the axis's 1-sigma angular error along its worst direction.
        rate_std: the rate's 1-sigma error, radians a frame.
        residual_rms_deg: RMS angle between the attitudes and the fitted spin's.
        num_frames: the frames fitted.
    """

    axis: np.ndarray
    rate: float
    axis_std_rad: float
    rate_std: float
    residual_rms_deg: float
    num_frames: int


def fit_spin(
    rotations: np.ndarray, ok: np.ndarray | None = None, covariances: np.ndarray | None = None
) -> SpinFit:
    """A uniform spin ``R_i = expm(i * omega)`` fitted to attitudes by weighted least squares on ``omega``.

    Started from the median step ``log(R_{i+1} R_i^T)`` over successive frames, the residual of frame ``i``
    is ``log(expm(i [omega]x) R_i^T)``, whitened by its covariance when given. The covariance of ``omega`` is
    ``s^2 (J^T J)^-1`` with ``s^2`` the residuals' own variance, times ``(1 + rho) / (1 - rho)`` when the
    residuals of successive frames correlate (``rho``, their lag-one autocorrelation, :func:`_correlation`):
    a graph's attitudes drift together between its loop closures, and read as independent they would make
    the axis look several times surer than it is.

    Args:
        rotations: (N,3,3) attitudes, ``R_0 = I``.
        ok: (N,) the frames to use (default all).
        covariances: (N,3,3) each attitude's error covariance (rad^2; a graph's marginals), or None.

    Returns:
        A :class:`SpinFit`.

    Raises:
        ValueError: bad shapes, fewer than 3 frames, or no successive pair to start from.
    """
    R, good = _check_rotations(rotations, ok, 3)
    idx = np.flatnonzero(good)
    steps = [rotation_vector(R[k + 1] @ R[k].T) for k in range(len(R) - 1) if good[k] and good[k + 1]]
    if not steps:
        raise ValueError("no two successive frames have an attitude: the spin cannot be started")
    omega0 = np.median(np.asarray(steps), axis=0)
    W = _whiteners(None if covariances is None else np.asarray(covariances)[idx], len(idx))

    def residuals(omega: np.ndarray) -> np.ndarray:
        r = [rotation_vector(rotation_exp(k * omega) @ R[k].T) for k in idx]
        return np.einsum("nij,nj->ni", W, np.asarray(r)).ravel()

    sol = least_squares(residuals, omega0, method="lm", x_scale=np.full(3, 0.01))
    omega = sol.x
    rate = float(np.linalg.norm(omega))
    axis = omega / rate if rate > 0 else np.array([0.0, 0.0, 1.0])
    s2 = _residual_variance(sol.fun, idx, 3)
    try:
        cov = s2 * np.linalg.inv(sol.jac.T @ sol.jac)
    except np.linalg.LinAlgError:
        cov = np.full((3, 3), np.inf)
    P = np.eye(3) - np.outer(axis, axis)
    axis_cov = P @ cov @ P / max(rate, 1e-12) ** 2
    fitted = spin_rotations(axis, rate, len(R))
    err = [np.linalg.norm(rotation_vector(fitted[k] @ R[k].T)) for k in idx]
    return SpinFit(
        axis=axis,
        rate=rate,
        axis_std_rad=float(np.sqrt(max(np.linalg.eigvalsh(axis_cov).max(), 0.0))),
        rate_std=float(np.sqrt(max(axis @ cov @ axis, 0.0))),
        residual_rms_deg=float(np.degrees(np.sqrt(np.mean(np.square(err))))),
        num_frames=len(idx),
    )


# The largest lag-one autocorrelation fit_spin counts: (1 + rho) / (1 - rho) is then 39 (6.2x the sd).
_MAX_CORRELATION = 0.95


def _correlation(residuals: np.ndarray, frames: np.ndarray) -> float:
    """Lag-one autocorrelation of (M,3) residual vectors of frames ``frames`` (M,), over the successive
    ones, clipped to [0, :data:`_MAX_CORRELATION`] (0 with fewer than two successive frames)."""
    pairs = [(a, a + 1) for a in range(len(frames) - 1) if frames[a + 1] == frames[a] + 1]
    energy = float((residuals**2).sum())
    if not pairs or energy <= 0:
        return 0.0
    rho = sum(float(residuals[a] @ residuals[b]) for a, b in pairs) / energy
    return float(np.clip(rho, 0.0, _MAX_CORRELATION))


def _residual_variance(residuals: np.ndarray, frames: np.ndarray, num_params: int) -> float:
    """The noise variance of a fit's whitened residuals (3 a frame, of frames ``frames``) with
    ``num_params`` parameters, widened by ``(1 + rho) / (1 - rho)`` for their lag-one autocorrelation
    (:func:`_correlation`)."""
    rho = _correlation(residuals.reshape(-1, 3), frames)
    return float(residuals @ residuals) / max(residuals.size - num_params, 1) * (1.0 + rho) / (1.0 - rho)


def angular_velocities(rotations: np.ndarray, ok: np.ndarray | None = None) -> np.ndarray:
    """(N,3) angular velocity at each frame in the camera frame, radians a frame (NaN where unknown).

    Central differences ``log(R_{i+1} R_{i-1}^T) / 2`` inside, one-sided ``log(R_{i+1} R_i^T)`` or
    ``log(R_i R_{i-1}^T)`` at the ends and next to a frame without an attitude.
    """
    R, good = _check_rotations(rotations, ok, 2)
    N = len(R)
    out = np.full((N, 3), np.nan)
    for k in range(N):
        if not good[k]:
            continue
        prev, nxt = k > 0 and good[k - 1], k + 1 < N and good[k + 1]
        if prev and nxt:
            out[k] = rotation_vector(R[k + 1] @ R[k - 1].T) / 2.0
        elif nxt:
            out[k] = rotation_vector(R[k + 1] @ R[k].T)
        elif prev:
            out[k] = rotation_vector(R[k] @ R[k - 1].T)
    return out


@dataclass
class TumbleFit:
    """A torque-free rigid body fitted to attitudes (:func:`fit_torque_free`). Beyond the paper.

    Attributes:
        inertia_ratios: (2,) ``I1 / I3`` and ``I2 / I3`` of the principal moments ``I1 <= I2 <= I3``.
        principal_axes: (3,3) columns: the body's principal axes (of ``I1``, ``I2``, ``I3``) at frame 0, in
            the camera frame.
        omega_body: (3,) angular velocity at frame 0 in those axes, radians a frame.
        momentum_direction: (3,) unit angular momentum in the camera frame (constant without torque).
        momentum_std_rad: its 1-sigma angular error along the worst direction (first order).
        angular_velocity: (N,3) the fitted motion's angular velocity at each frame, camera frame, rad/frame.
        residual_rms_deg: RMS angle between the attitudes and the fitted motion's.
        linear_momentum_direction: (3,) the direction of the linear start (:func:`fit_torque_free`).
    """

    inertia_ratios: np.ndarray
    principal_axes: np.ndarray
    omega_body: np.ndarray
    momentum_direction: np.ndarray
    momentum_std_rad: float
    angular_velocity: np.ndarray
    residual_rms_deg: float
    linear_momentum_direction: np.ndarray


def _linear_tumble(R: np.ndarray, omega: np.ndarray, good: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The inertia tensor ``J`` (3,3) in frame 0's body-fixed axes and ``L`` (3,) in the camera frame from
    ``J v_i = R_i^T L`` (``v_i = R_i^T omega_i``), a homogeneous linear system in (J, L)."""
    rows = []
    sym = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    for k in np.flatnonzero(good & np.isfinite(omega).all(axis=1)):
        v = R[k].T @ omega[k]
        A = np.zeros((3, 9))
        for c, (a, b) in enumerate(sym):
            A[a, c] += v[b]
            if a != b:
                A[b, c] += v[a]
        A[:, 6:] = -R[k].T
        rows.append(A)
    x = np.linalg.svd(np.concatenate(rows))[2][-1]
    J = np.zeros((3, 3))
    for c, (a, b) in enumerate(sym):
        J[a, b] = J[b, a] = x[c]
    L = x[6:]
    if np.trace(J) < 0:
        J, L = -J, -L
    return J, L


# Runge-Kutta substeps a frame: at most this many radians of turn per substep (RK4's error per substep then
# stays near 1e-7 rad, far below any attitude error that matters).
_RK4_STEP_RAD = 0.1


def _integrate(params: np.ndarray, num_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bodies with ``params`` (M,8) = (rotvec of the attitude B(0) (3), body rates at frame 0 (3), log I1/I3,
    log I2/I3) integrated over the frames together by fixed-step RK4 on Euler's equations
    (:func:`coffee.data.motion.euler_rhs`): attitudes ``B(i) B(0)^T`` (M,N,3,3), ``B(i)`` (M,N,3,3), body
    rates (M,N,3)."""
    params = np.atleast_2d(params)
    B0 = Rotation.from_rotvec(params[:, :3])
    x, y, z, w = B0.as_quat().T
    inertia = _moments(params)
    state = np.concatenate([params[:, 3:6], np.stack([w, x, y, z], axis=1)], axis=1)
    substeps = max(1, int(np.ceil(np.abs(params[:, 3:6]).max() * np.sqrt(3) / _RK4_STEP_RAD)))
    h = 1.0 / substeps
    out = [state]
    for _ in range(num_frames - 1):
        for _ in range(substeps):
            k1 = euler_rhs(0.0, state, inertia)
            k2 = euler_rhs(0.0, state + 0.5 * h * k1, inertia)
            k3 = euler_rhs(0.0, state + 0.5 * h * k2, inertia)
            k4 = euler_rhs(0.0, state + h * k3, inertia)
            state = state + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            state[:, 3:] /= np.linalg.norm(state[:, 3:], axis=1, keepdims=True)
        out.append(state)
    states = np.stack(out, axis=1)  # (M,N,7)
    B = quat_to_matrix(states[..., 3:])
    return B @ np.swapaxes(B0.as_matrix(), -1, -2)[:, None], B, states[..., :3]


def _moments(params: np.ndarray) -> np.ndarray:
    """(...,3) principal moments (I1/I3, I2/I3, 1) of parameters (...,8)."""
    return np.concatenate([np.exp(params[..., 6:8]), np.ones_like(params[..., :1])], axis=-1)


def _momentum(params: np.ndarray) -> np.ndarray:
    L = Rotation.from_rotvec(params[:3]).as_matrix() @ (_moments(params) * params[3:6])
    return L / np.linalg.norm(L)


def fit_torque_free(
    rotations: np.ndarray, ok: np.ndarray | None = None, covariances: np.ndarray | None = None
) -> TumbleFit:
    """Euler's equations of a torque-free rigid body fitted to a sequence's attitudes. Beyond the paper.

    Start (linear): with ``omega_i`` the angular velocities (:func:`angular_velocities`) and ``J`` the inertia
    tensor in the body-fixed axes that coincide with the camera's at frame 0, the angular momentum ``L`` is
    constant in the camera frame, so ``J R_i^T omega_i = R_i^T L`` for every frame: a homogeneous linear
    system in ``J`` (6) and ``L`` (3) solved by its least singular vector. ``J``'s eigenvectors are the
    principal axes, its eigenvalues' ratios the moments'. Then (nonlinear): the principal axes at frame 0, the
    body rates and the two ratios refined by integrating Euler's equations (:func:`coffee.data.motion.
    euler_rhs`, one time unit a frame) against the attitudes, whitened by their covariances when given. The
    parameters' covariance is widened for correlated residuals as :func:`fit_spin`'s is.

    Args:
        rotations: (N,3,3) attitudes, ``R_0 = I``.
        ok: (N,) frames to use (default all).
        covariances: (N,3,3) each attitude's error covariance (rad^2), or None.

    Returns:
        A :class:`TumbleFit`.

    Raises:
        ValueError: bad shapes, fewer than 8 frames with an attitude, or a motion that does not determine
            the moments (the linear start's inertia tensor is not positive definite, as in a spin about one
            principal axis).
    """
    R, good = _check_rotations(rotations, ok, 8)
    N = len(R)
    omega = angular_velocities(R, good)
    J, L_lin = _linear_tumble(R, omega, good)
    moments, axes = np.linalg.eigh(J)
    if not moments[0] > 0:
        raise ValueError(f"the motion does not determine the moments (inertia tensor eigenvalues {moments})")
    if np.linalg.det(axes) < 0:
        axes[:, 2] = -axes[:, 2]
    omega_b = axes.T @ omega[np.flatnonzero(good)[0]]
    x0 = np.concatenate([Rotation.from_matrix(axes).as_rotvec(), omega_b, np.log(moments[:2] / moments[2])])
    idx = np.flatnonzero(good)
    W = _whiteners(None if covariances is None else np.asarray(covariances)[idx], len(idx))

    def whitened(params: np.ndarray) -> np.ndarray:  # (M,8) -> (M, 3 n) residuals
        params = np.atleast_2d(params)
        pred = _integrate(params, N)[0][:, idx]
        r = rotation_vector(pred @ np.swapaxes(R[idx], -1, -2))
        return np.einsum("nij,mnj->mni", W, r).reshape(len(params), -1)

    def jacobian(p: np.ndarray) -> np.ndarray:  # forward differences, all 8 in one integration
        steps = 1e-7 * np.maximum(1.0, np.abs(p))
        rows = whitened(np.vstack([p, p + np.diag(steps)]))
        return ((rows[1:] - rows[0]) / steps[:, None]).T

    sol = least_squares(lambda p: whitened(p)[0], x0, jac=jacobian, method="trf", x_scale="jac", max_nfev=50)
    p = sol.x
    pred, B, rates = (a[0] for a in _integrate(p, N))
    inertia = _moments(p)
    # The principal frame sorted by moment (a fit may swap them), right-handed.
    order = np.argsort(inertia)
    axes_fit = Rotation.from_rotvec(p[:3]).as_matrix()[:, order]
    if np.linalg.det(axes_fit) < 0:
        axes_fit[:, 2] = -axes_fit[:, 2]
    moments_fit = inertia[order]
    L = _momentum(p)
    cov = np.full((8, 8), np.inf)
    with contextlib.suppress(np.linalg.LinAlgError):
        cov = _residual_variance(sol.fun, idx, 8) * np.linalg.inv(sol.jac.T @ sol.jac)
    # First-order spread of L's direction through the parameters' covariance (central differences).
    G = np.zeros((3, 8))
    for c in range(8):
        d = np.zeros(8)
        d[c] = 1e-6
        G[:, c] = (_momentum(p + d) - _momentum(p - d)) / 2e-6
    L_cov = G @ cov @ G.T if np.isfinite(cov).all() else np.full((3, 3), np.inf)
    L_std = float(np.sqrt(max(np.linalg.eigvalsh(L_cov).max(), 0.0))) if np.isfinite(L_cov).all() else np.inf
    omega_body = axes_fit.T @ Rotation.from_rotvec(p[:3]).as_matrix() @ p[3:6]
    w_cam = np.einsum("nij,nj->ni", B, rates)
    err = np.linalg.norm(rotation_vector(pred[idx] @ np.swapaxes(R[idx], -1, -2)), axis=-1)
    return TumbleFit(
        inertia_ratios=moments_fit[:2] / moments_fit[2],
        principal_axes=axes_fit,
        omega_body=omega_body,
        momentum_direction=L,
        momentum_std_rad=L_std,
        angular_velocity=w_cam,
        residual_rms_deg=float(np.degrees(np.sqrt(np.mean(np.square(err))))),
        linear_momentum_direction=L_lin / np.linalg.norm(L_lin),
    )
