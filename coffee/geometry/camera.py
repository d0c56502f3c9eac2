"""Pinhole camera helpers in OpenCV's frame (x right, y down, z forward).

Pixel coordinates are (x, y) with the origin at the centre of the top-left pixel. A relative pose maps
camera-0 coordinates into camera-1 coordinates, ``X1 = R @ X0 + t``; ``T_0to1`` is its 4x4 form.
"""

from __future__ import annotations

import torch

from coffee.checks import check_finite, check_shape

__all__ = ["check_intrinsics", "pixel_grid", "project", "transform_points", "unproject"]


def check_intrinsics(K: torch.Tensor, name: str = "K") -> None:
    """Raise ``ValueError`` unless ``K`` is (B,3,3), finite and invertible (non-zero focal lengths)."""
    check_shape(K, ["B", "3", "3"], name)
    check_finite(K, name)
    det = torch.linalg.det(K.double())
    if bool((det.abs() < 1e-12).any()):
        raise ValueError(f"{name} is singular (determinant {det.tolist()}): focal lengths must be non-zero")


def pixel_grid(height: int, width: int, device=None, dtype=None) -> torch.Tensor:
    """Pixel centres as (H,W,2) xy coordinates, origin at the top-left pixel centre."""
    ys, xs = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack([xs, ys], dim=-1)


def unproject(points: torch.Tensor, depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Lift pixels to 3-D camera points.

    Args:
        points: (B,N,2) xy pixels.
        depth: (B,N) z along the optical axis.
        K: (B,3,3) intrinsics.

    Returns:
        (B,N,3) points in the camera frame.
    """
    ones = torch.ones_like(points[..., :1])
    rays = torch.cat([points, ones], dim=-1) @ torch.linalg.inv(K).transpose(-1, -2)
    return rays * depth.unsqueeze(-1)


def project(X: torch.Tensor, K: torch.Tensor, eps: float = 1e-8) -> tuple[torch.Tensor, torch.Tensor]:
    """Project (B,N,3) camera points; return (B,N,2) xy pixels and (B,N) depth z."""
    z = X[..., 2]
    uvw = X @ K.transpose(-1, -2)
    safe = torch.where(z.abs() < eps, torch.full_like(z, eps), z)
    return uvw[..., :2] / safe.unsqueeze(-1), z


def transform_points(T: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """Apply (B,4,4) rigid transforms to (B,N,3) points."""
    return X @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]
