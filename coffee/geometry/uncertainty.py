"""How well a relative pose is determined by its inliers: first-order covariances of rotation and direction.

The pose ``(R, t)`` is perturbed as ``R(w) = expm([w]x) @ R`` and ``t(v) = (t + B v) / |t + B v|``
(``B`` (3,2) an orthonormal basis of the plane normal to ``t``). At the solution, the Gauss-Newton
approximation of the least-squares cost of the inliers' signed Sampson distances ``r(w, v)`` gives

    Cov([w; v]) = sigma^2 (J^T J)^-1,   J = d r / d [w; v],

with ``sigma^2 = sum r^2 / (n - 5)`` the noise level the residuals themselves show (five degrees of freedom:
three of rotation, two of direction). ``w`` is the rotation error vector of ``R_true = expm([w]x) @ R``, in
radians; the translation-direction covariance is ``B Cov(v) B^T`` (3,3), of rank two, in radians^2 of the
direction's angle. A set of inliers that pins the pose down poorly (few, bunched, on one edge) gives a large
covariance, and a near-singular ``J^T J`` an infinite one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PoseCovariance", "pose_covariance", "rotation_exp", "rotation_std_rad", "signed_sampson"]

# Central-difference step of the Jacobian, in radians: small against any pose error that matters, large
# against float64 rounding of the normalised residuals (~1e-16 relative).
_STEP = 1e-6
# J^T J with a reciprocal condition number under this is singular: the pose is not determined.
_RCOND = 1e-12


@dataclass
class PoseCovariance:
    """First-order uncertainty of a relative pose (:func:`pose_covariance`).

    Attributes:
        rotation: (3,3) covariance of the rotation error vector ``w`` (``R_true = expm([w]x) @ R``), rad^2.
        translation: (3,3) covariance of the unit translation direction (rank 2, normal to ``t``), rad^2.
        sigma: the residuals' noise level, in the units of the points given (normalised image coordinates:
            multiply by the focal length for pixels).
        num_inliers: the matches it rests on.
    """

    rotation: np.ndarray
    translation: np.ndarray
    sigma: float
    num_inliers: int

    @property
    def rotation_std_rad(self) -> float:
        """The rotation's 1-sigma error along its worst axis, in radians (inf when not determined)."""
        return rotation_std_rad(self.rotation)

    def inflated(self, scale: float, floor_rad: float, t: np.ndarray) -> PoseCovariance:
        """``scale^2 C + floor_rad^2 I``: the noise the residuals show, times ``scale``, and an error that
        does not average out over the inliers (a systematic one: a bias of the matches, the surface's
        own), ``floor_rad`` radians on every axis (of the direction: on the plane normal to ``t`` (3,))."""
        t = np.asarray(t, np.float64).reshape(3)
        tangent = np.eye(3) - np.outer(t, t) / max(float(t @ t), 1e-300)
        return PoseCovariance(
            rotation=scale**2 * self.rotation + floor_rad**2 * np.eye(3),
            translation=scale**2 * self.translation + floor_rad**2 * tangent,
            sigma=self.sigma,
            num_inliers=self.num_inliers,
        )

    @classmethod
    def undetermined(cls, num_inliers: int = 0) -> PoseCovariance:
        """An infinite covariance: too few inliers, or a degenerate set of them."""
        inf = np.full((3, 3), np.inf)
        return cls(rotation=inf, translation=inf.copy(), sigma=float("nan"), num_inliers=num_inliers)


def rotation_std_rad(covariance: np.ndarray) -> float:
    """The 1-sigma error along the worst axis of a (3,3) rotation covariance, in radians (inf when it is
    not finite)."""
    covariance = np.asarray(covariance, dtype=np.float64)
    if not np.isfinite(covariance).all():
        return float("inf")
    return float(np.sqrt(max(np.linalg.eigvalsh(covariance).max(), 0.0)))


def rotation_exp(w: np.ndarray) -> np.ndarray:
    """``expm([w]x)`` (3,3) of a rotation vector ``w`` (3,) in radians (Rodrigues' formula)."""
    w = np.asarray(w, dtype=np.float64).reshape(3)
    angle = float(np.linalg.norm(w))
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if angle < 1e-8:  # second order: exact to rounding at these angles
        return np.eye(3) + W + 0.5 * W @ W
    return np.eye(3) + np.sin(angle) / angle * W + (1.0 - np.cos(angle)) / angle**2 * W @ W


def signed_sampson(x0: np.ndarray, x1: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N,) signed Sampson distances of (N,2) normalised matches under ``E = [t]x R``: the first-order
    distance of each match to the epipolar constraint, signed so that it is differentiable at zero."""
    t = np.asarray(t, dtype=np.float64).reshape(3)
    E = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]]) @ R
    h0 = np.concatenate([x0, np.ones((len(x0), 1))], axis=1)
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], axis=1)
    Ex0, Etx1 = h0 @ E.T, h1 @ E
    num = np.einsum("ni,ni->n", h1, Ex0)
    den = np.sqrt(Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2)
    return num / np.maximum(den, 1e-300)


def _tangent_basis(t: np.ndarray) -> np.ndarray:
    """(3,2) orthonormal basis of the plane normal to the unit vector ``t``."""
    u, _, _ = np.linalg.svd(t.reshape(3, 1))
    return u[:, 1:]


def pose_covariance(x0: np.ndarray, x1: np.ndarray, R: np.ndarray, t: np.ndarray) -> PoseCovariance:
    """First-order covariance of a relative pose from its inliers (see the module docstring).

    Args:
        x0, x1: (N,2) normalised image coordinates (``K^-1 [u, v, 1]``) of the inlying matches.
        R: (3,3) rotation camera 0 -> camera 1 at the solution.
        t: (3,) translation at the solution (any length: only its direction is estimated).

    Returns:
        A :class:`PoseCovariance`; infinite when fewer than six inliers (no residual is left to estimate the
        noise from) or when the inliers do not determine the pose (a singular ``J^T J``).
    """
    x0, x1 = np.asarray(x0, np.float64).reshape(-1, 2), np.asarray(x1, np.float64).reshape(-1, 2)
    n = len(x0)
    if n != len(x1):
        raise ValueError(f"x0 and x1 must have the same length, got {n} and {len(x1)}")
    t = np.asarray(t, np.float64).reshape(3)
    norm = float(np.linalg.norm(t))
    if n <= 5 or not norm > 0 or not (np.isfinite(R).all() and np.isfinite(t).all()):
        return PoseCovariance.undetermined(n)
    t = t / norm
    B = _tangent_basis(t)

    def residuals(theta: np.ndarray) -> np.ndarray:
        tv = t + B @ theta[3:]
        return signed_sampson(x0, x1, rotation_exp(theta[:3]) @ R, tv / np.linalg.norm(tv))

    J = np.empty((n, 5))
    for k in range(5):
        step = np.zeros(5)
        step[k] = _STEP
        J[:, k] = (residuals(step) - residuals(-step)) / (2 * _STEP)
    r = residuals(np.zeros(5))
    sigma2 = float(r @ r) / (n - 5)
    JtJ = J.T @ J
    eig = np.linalg.eigvalsh(JtJ)
    if not np.isfinite(eig).all() or eig[0] <= _RCOND * max(eig[-1], 1e-300):
        return PoseCovariance.undetermined(n)
    cov = sigma2 * np.linalg.inv(JtJ)
    cov = 0.5 * (cov + cov.T)
    return PoseCovariance(
        rotation=cov[:3, :3], translation=B @ cov[3:, 3:] @ B.T, sigma=float(np.sqrt(sigma2)), num_inliers=n
    )
