"""Epipolar geometry in torch: essential/fundamental matrices from poses and differentiable point errors.

Conventions (docs/concepts.md): a relative pose maps camera-0 coordinates into camera-1 coordinates,
``X1 = R @ X0 + t``, so corresponding homogeneous points satisfy ``x1^T E x0 = 0`` with ``E = [t]_x R`` in
normalised coordinates and ``p1^T F p0 = 0`` with ``F = K1^-T E K0^-1`` in pixels.

Every error here is safe to differentiate: denominators are kept away from zero with ``torch.where`` (not an
``eps`` added everywhere, which would bias small errors), so a point on the epipole or a zero matrix gives a
finite value and a finite gradient.
"""

from __future__ import annotations

import torch
from torch import nn

from coffee.checks import check_shape

__all__ = [
    "SampsonError",
    "cross_product_matrix",
    "essential_from_pose",
    "fundamental_from_essential",
    "sampson_error",
    "symmetric_epipolar_error",
]


def cross_product_matrix(v: torch.Tensor) -> torch.Tensor:
    """The skew-symmetric ``[v]_x`` of (...,3) vectors, so that ``[v]_x @ w = v x w``; returns (...,3,3)."""
    zero = torch.zeros_like(v[..., 0])
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    rows = [
        torch.stack([zero, -z, y], dim=-1),
        torch.stack([z, zero, -x], dim=-1),
        torch.stack([-y, x, zero], dim=-1),
    ]
    return torch.stack(rows, dim=-2)


def essential_from_pose(T_0to1: torch.Tensor) -> torch.Tensor:
    """Essential matrix ``[t]_x R`` of (B,4,4) relative poses; returns (B,3,3), ``x1^T E x0 = 0``."""
    check_shape(T_0to1, ["B", "4", "4"], "T_0to1")
    return cross_product_matrix(T_0to1[:, :3, 3]) @ T_0to1[:, :3, :3]


def fundamental_from_essential(E: torch.Tensor, K0: torch.Tensor, K1: torch.Tensor) -> torch.Tensor:
    """Pixel fundamental matrix ``K1^-T E K0^-1`` of (B,3,3) ``E``, ``K0``, ``K1``; returns (B,3,3)."""
    check_shape(E, ["B", "3", "3"], "E")
    return torch.linalg.inv(K1).transpose(-1, -2) @ E @ torch.linalg.inv(K0)


def _homogeneous(points: torch.Tensor) -> torch.Tensor:
    return torch.cat([points, torch.ones_like(points[..., :1])], dim=-1)


def _safe_divide(num: torch.Tensor, den: torch.Tensor, tiny: float) -> torch.Tensor:
    # Double-where: the unused branch still gets a finite denominator, so its gradient is 0 and not NaN.
    ok = den > tiny
    return torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), torch.zeros_like(num))


def _check_points_and_matrix(points0: torch.Tensor, points1: torch.Tensor, F: torch.Tensor) -> None:
    check_shape(points0, ["B", "N", "2"], "points0")
    check_shape(points1, ["B", "N", "2"], "points1")
    check_shape(F, ["B", "3", "3"], "F")
    if points0.shape != points1.shape:
        raise ValueError(
            f"points0 and points1 must have the same shape, got {points0.shape} and {points1.shape}"
        )
    if F.shape[0] != points0.shape[0]:
        raise ValueError(f"F has batch {F.shape[0]} but the points have batch {points0.shape[0]}")


def sampson_error(
    points0: torch.Tensor, points1: torch.Tensor, F: torch.Tensor, squared: bool = True
) -> torch.Tensor:
    """First-order geometric (Sampson) error of correspondences under ``p1^T F p0 = 0``.

    The units are those of the points: pixels with a fundamental matrix, normalised coordinates with an
    essential one. The error is invariant to the scale of ``F``.

    Args:
        points0: (B,N,2) points in image 0.
        points1: (B,N,2) points in image 1.
        F: (B,3,3) fundamental (or essential) matrix with ``p1^T F p0 = 0``.
        squared: return the squared distance (the usual Sampson form) or its square root.

    Returns:
        (B,N) errors; 0 where the point pair sits on both epipoles (the error is undefined there).
    """
    _check_points_and_matrix(points0, points1, F)
    x0, x1 = _homogeneous(points0), _homogeneous(points1)
    Fx0 = x0 @ F.transpose(-1, -2)  # (B,N,3) epipolar lines in image 1
    Ftx1 = x1 @ F  # (B,N,3) epipolar lines in image 0
    num = (x1 * Fx0).sum(-1) ** 2
    den = Fx0[..., 0] ** 2 + Fx0[..., 1] ** 2 + Ftx1[..., 0] ** 2 + Ftx1[..., 1] ** 2
    tiny = torch.finfo(den.dtype).tiny ** 0.5
    err2 = _safe_divide(num, den, tiny)
    if squared:
        return err2
    return _safe_sqrt(err2)


def symmetric_epipolar_error(
    points0: torch.Tensor, points1: torch.Tensor, F: torch.Tensor, squared: bool = True
) -> torch.Tensor:
    """Squared distances of each point to the other's epipolar line, ``d(p1, F p0)^2 + d(p0, F^T p1)^2``.

    Args:
        points0: (B,N,2) points in image 0.
        points1: (B,N,2) points in image 1.
        F: (B,3,3) fundamental (or essential) matrix with ``p1^T F p0 = 0``.
        squared: return the sum of squared distances or its square root.

    Returns:
        (B,N) errors in the units of the points.
    """
    _check_points_and_matrix(points0, points1, F)
    x0, x1 = _homogeneous(points0), _homogeneous(points1)
    Fx0 = x0 @ F.transpose(-1, -2)
    Ftx1 = x1 @ F
    num = (x1 * Fx0).sum(-1) ** 2
    tiny = torch.finfo(num.dtype).tiny ** 0.5
    d1 = _safe_divide(num, Fx0[..., 0] ** 2 + Fx0[..., 1] ** 2, tiny)
    d0 = _safe_divide(num, Ftx1[..., 0] ** 2 + Ftx1[..., 1] ** 2, tiny)
    err2 = d0 + d1
    return err2 if squared else _safe_sqrt(err2)


def _safe_sqrt(x: torch.Tensor) -> torch.Tensor:
    ok = x > 0
    return torch.where(ok, torch.sqrt(torch.where(ok, x, torch.ones_like(x))), torch.zeros_like(x))


class SampsonError(nn.Module):
    """Module twin of :func:`sampson_error`."""

    def __init__(self, squared: bool = True) -> None:
        super().__init__()
        self.squared = squared

    def forward(self, points0: torch.Tensor, points1: torch.Tensor, F: torch.Tensor) -> torch.Tensor:
        return sampson_error(points0, points1, F, squared=self.squared)
