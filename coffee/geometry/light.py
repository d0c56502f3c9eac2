"""Where sunlight travels in the image: the sun's vanishing point and the per-pixel light direction.

Light travels along ``D = -sun`` (``sun`` points from the scene towards the sun, camera frame). The images
of the parallel rays ``P + lambda * D`` meet at the homogeneous vanishing point ``v_h = K @ D``. Moving a
point a little along ``D`` moves its image ``p`` along

    d(p) ∝ v_h[:2] - v_h[2] * p

(the derivative of the projection, up to the positive factor ``1 / z``). This form needs no division by
``D_z``: it points towards the vanishing point when ``D_z > 0`` (sun behind the camera), away from it when
``D_z < 0`` and is the constant ``(K @ D)[:2]`` when ``D_z = 0`` (90 degrees phase, vanishing point at
infinity).
"""

from __future__ import annotations

import torch
from torch import nn

from coffee.checks import check_finite, check_same_batch, check_shape
from coffee.geometry.camera import check_intrinsics, pixel_grid

__all__ = [
    "LightDirection",
    "check_sun",
    "light_direction",
    "light_direction_at",
    "light_frame",
    "vanishing_point",
]


def check_sun(sun: torch.Tensor, name: str = "sun") -> torch.Tensor:
    """Check a (B,3) sun vector and return it normalised to unit length.

    Raises:
        ValueError: wrong shape, NaN/inf, or a (near) zero vector.
    """
    check_shape(sun, ["B", "3"], name)
    check_finite(sun, name)
    norm = torch.linalg.vector_norm(sun, dim=-1, keepdim=True)
    if bool((norm <= 1e-12).any()):
        raise ValueError(f"{name} must be non-zero (got norms {norm.squeeze(-1).tolist()})")
    return sun / norm


def vanishing_point(K: torch.Tensor, sun: torch.Tensor) -> torch.Tensor:
    """Homogeneous vanishing point of the sun's rays, ``v_h = K @ D`` with ``D = -sun / |sun|``.

    Args:
        K: (B,3,3) intrinsics.
        sun: (B,3) vector from the scene towards the sun in camera coordinates (any non-zero length).

    Returns:
        (B,3) homogeneous pixel coordinates; the third entry is ``D_z`` for a standard ``K`` and is zero
        when the vanishing point is at infinity.
    """
    check_intrinsics(K)
    sun = check_sun(sun)
    check_same_batch(("K", K), ("sun", sun))
    D = -sun.to(K.dtype)
    return (K @ D.unsqueeze(-1)).squeeze(-1)


def _normalise_direction(d: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Unit vectors along the last dim of ``d`` (…,2); where ``|d|`` vanishes, fall back to +x.

    ``d`` is exactly zero only at the pixel that *is* the vanishing point (``D_z != 0``): every direction
    through it is a light ray, so any finite choice is as right as another; we use (1, 0).
    ``scale`` (broadcastable to ``d[..., 0]``) sets what "vanishes" means relative to ``v_h``'s size.
    """
    norm = torch.linalg.vector_norm(d, dim=-1, keepdim=True)
    tiny = (torch.finfo(d.dtype).eps * 16) * scale.unsqueeze(-1)
    degenerate = norm <= tiny
    fallback = torch.zeros_like(d)
    fallback[..., 0] = 1.0
    safe = torch.where(degenerate, torch.ones_like(norm), norm)
    return torch.where(degenerate, fallback, d / safe)


def light_direction_at(v_h: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Unit image direction of travelling light at arbitrary pixels.

    Args:
        v_h: (B,3) homogeneous vanishing point (see :func:`vanishing_point`).
        points: (B,N,2) xy pixel coordinates.

    Returns:
        (B,N,2) unit directions (``(1, 0)`` at the vanishing point itself).
    """
    v = v_h.to(points.dtype)
    d = v[:, None, :2] - v[:, None, 2:] * points
    scale = v[:, None, :2].abs().sum(-1) + v[:, None, 2].abs() * (points.abs().sum(-1) + 1.0)
    return _normalise_direction(d, scale)


def light_direction(K: torch.Tensor, sun: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Unit image direction in which light travels, at every pixel.

    Args:
        K: (B,3,3) intrinsics (finite, invertible).
        sun: (B,3) vector towards the sun in camera coordinates; normalised here.
        height: image height H in pixels.
        width: image width W in pixels.

    Returns:
        (B,2,H,W) unit (dx, dy) per pixel; finite everywhere, (1, 0) at the pixel that is the vanishing
        point.

    Raises:
        ValueError: bad K (shape, NaN, singular), bad sun (shape, NaN, zero), or non-positive size.
    """
    if int(height) <= 0 or int(width) <= 0:
        raise ValueError(f"height and width must be positive, got {height}x{width}")
    v_h = vanishing_point(K, sun)
    grid = pixel_grid(int(height), int(width), device=K.device, dtype=K.dtype)  # (H,W,2)
    B = K.shape[0]
    d = light_direction_at(v_h, grid.reshape(1, -1, 2).expand(B, -1, -1))  # (B,HW,2)
    return d.transpose(1, 2).reshape(B, 2, int(height), int(width))


class LightDirection(nn.Module):
    """Module twin of :func:`light_direction` for a fixed image size ``(height, width)``."""

    def __init__(self, height: int, width: int) -> None:
        super().__init__()
        self.height = int(height)
        self.width = int(width)

    def forward(self, K: torch.Tensor, sun: torch.Tensor) -> torch.Tensor:
        """(B,3,3) K, (B,3) sun -> (B,2,H,W) unit directions."""
        return light_direction(K, sun, self.height, self.width)


def light_frame(
    points: torch.Tensor,
    directions: torch.Tensor,
    image_size: torch.Tensor,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Points turned about their frame's centre so that the light travels along +x.

    The turn is the angle of the mean light direction over a frame's valid points, one angle a frame: the
    positions keep their layout, only the camera's roll about its axis is taken out. Two frames of a body
    under one sun then agree on where the light comes from, whatever the roll between them (a matcher's
    positional encoding sees the same layout). A frame whose directions cancel (or that has no valid
    point) is left as it is.

    Args:
        points: (B,N,2) xy pixels.
        directions: (B,N,2) unit image directions of travelling light at the points
            (:func:`light_direction_at`, the detector's ``ShadowKeypoints.directions``).
        image_size: (B,2) or (2,) width, height: the turn is about ``image_size / 2``.
        mask: (B,N) bool, False on padding rows (not counted in the mean), or None.

    Returns:
        (B,N,2) turned xy pixels, padding rows turned alike.

    Raises:
        ValueError: mismatched shapes or a size that is not positive.
    """
    check_shape(points, ["B", "N", "2"], "points")
    check_shape(directions, [str(s) for s in points.shape], "directions")
    b = points.shape[0]
    size = torch.as_tensor(image_size, device=points.device, dtype=points.dtype)
    if size.dim() == 1:
        size = size[None].expand(b, -1)
    check_shape(size, [str(b), "2"], "image_size")
    if bool((size <= 0).any()):
        raise ValueError(f"image_size must be positive (width, height), got {size.tolist()}")
    d = directions.to(points.dtype)
    if mask is not None:
        check_shape(mask, [str(b), str(points.shape[1])], "mask")
        d = d * mask[..., None].to(d.dtype)
    mean = d.sum(1)
    norm = torch.linalg.vector_norm(mean, dim=-1, keepdim=True)
    identity = mean.new_tensor([1.0, 0.0]).expand_as(mean)
    u = torch.where(norm > 1e-9, mean / norm.clamp(min=1e-9), identity)
    c, s = u[:, 0], u[:, 1]
    # The rotation taking u to +x: its rows are u and u turned by +90 degrees.
    R = torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], -2)
    centre = size[:, None] / 2
    return (points - centre) @ R.transpose(-1, -2) + centre
