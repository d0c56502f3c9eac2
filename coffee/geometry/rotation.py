"""Rotations and rigid transforms: the angle of a rotation, the geodesic error, the log map, ``T_0to1``.

The one home of each formula in coffee. numpy in, numpy out (float64); :func:`rotation_angle` and
:func:`rotation_error` also take tensors and stay differentiable. Importing this module does not import
torch (a tensor can only exist once torch is imported), so that the data engine's planner and its render
workers, which use these on numpy, stay as light as they were.
"""

from __future__ import annotations

import sys

import numpy as np

__all__ = ["pose_matrix", "rotation_angle", "rotation_error", "rotation_vector"]


def _is_tensor(x) -> bool:
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def _safe_norm(x):
    """``|x|`` over the last dim of a tensor with a zero (not NaN) gradient at 0."""
    import torch

    sq = (x * x).sum(-1)
    ok = sq > 0
    return torch.where(ok, torch.sqrt(torch.where(ok, sq, torch.ones_like(sq))), torch.zeros_like(sq))


def _vee_skew(R):
    """The 3 entries of ``vee(R - R^T)`` (twice ``sin(angle) * axis``), numpy or torch."""
    return [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]]


def rotation_angle(R):
    """The angle of a rotation matrix, in radians, in [0, pi].

    Computed as ``atan2(|vee(R - R^T)| / 2, (tr(R) - 1) / 2)``: accurate near 0 and pi (where ``arccos`` of
    a clamped cosine loses precision and has an infinite derivative) and with a finite gradient everywhere
    in torch.

    Args:
        R: (...,3,3) rotation, numpy array (or anything ``np.asarray`` takes) or tensor.

    Returns:
        (...) angles: numpy float64 for numpy inputs, a tensor (differentiable) for torch inputs.
    """
    if _is_tensor(R):
        import torch

        cos = 0.5 * (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0)
        return torch.atan2(0.5 * _safe_norm(torch.stack(_vee_skew(R), -1)), cos)
    R = np.asarray(R, np.float64)
    cos = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(0.5 * np.linalg.norm(np.stack(_vee_skew(R), -1), axis=-1), cos)


def rotation_error(R_est, R_gt):
    """Geodesic angle between rotations, in radians, in [0, pi]: :func:`rotation_angle` of ``R_est R_gt^T``.

    Args:
        R_est: (...,3,3) numpy array or tensor.
        R_gt: (...,3,3), broadcastable with ``R_est``.

    Returns:
        (...) angles: numpy float64 for numpy inputs, a tensor (differentiable) for torch inputs (either
        argument a tensor: the other is converted to its dtype and device).
    """
    if _is_tensor(R_est) or _is_tensor(R_gt):
        import torch

        ref = R_est if _is_tensor(R_est) else R_gt
        R_est = torch.as_tensor(R_est, dtype=ref.dtype, device=ref.device)
        R_gt = torch.as_tensor(R_gt, dtype=ref.dtype, device=ref.device)
        return rotation_angle(R_est @ R_gt.transpose(-1, -2))
    R_est, R_gt = np.asarray(R_est, np.float64), np.asarray(R_gt, np.float64)
    return rotation_angle(R_est @ np.swapaxes(R_gt, -1, -2))


def rotation_vector(R) -> np.ndarray:
    """The log map: (...,3,3) rotations to (...,3) rotation vectors ``angle * axis`` (radians, <= pi).

    ``Rot(v / |v|, |v|)`` gives ``R`` back; accurate near the identity (via scipy's quaternions).
    """
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(*R.shape[:-2], 3)


def pose_matrix(R, t) -> np.ndarray:
    """The (4,4) float64 homogeneous form ``[[R, t], [0, 1]]`` of a (3,3) rotation and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.reshape(t, 3)
    return T
