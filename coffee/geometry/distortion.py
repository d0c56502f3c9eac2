"""Lens distortion in OpenCV's model: radial ``k1, k2[, k3]`` and tangential ``p1, p2``.

A camera point ``X`` projects to the ideal normalised point ``x = (X/Z, Y/Z)``; the lens moves it to

    x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + [2 p1 x y + p2 (r^2 + 2 x^2),  p1 (r^2 + 2 y^2) + 2 p2 x y]

with ``r^2 = x^2 + y^2``, and the sensor records the pixel ``K @ (x_d, 1)``. The coefficients are
OpenCV's ``distCoeffs`` in its order ``(k1, k2, p1, p2[, k3])`` (``cv2.projectPoints``,
``cv2.undistortPoints``). "Ideal" pixels are those a pinhole camera with the same ``K`` would record.

COFFEE removes the distortion from the frames before the detector (:func:`undistort_image`): the resampled
frame is a pinhole frame, so the sun's vanishing point ``K @ D`` and every shadow direction of
``coffee.geometry.light`` hold in it exactly, and the keypoints found there are what the pose solver needs.
:func:`distort_points` takes them back to the caller's pixels.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from coffee.checks import check_finite, check_shape
from coffee.geometry.camera import check_intrinsics, pixel_grid

__all__ = [
    "Distortion",
    "check_distortion",
    "distort_normalized",
    "distort_points",
    "undistort_image",
    "undistort_normalized",
    "undistort_points",
]

# Newton steps of the inverse: from x_d as the start it converges quadratically; 20 reach float64's
# precision for |k| <= 1 over any field a real lens covers (checked against cv2.undistortPointsIter).
_NEWTON_STEPS = 20


def check_distortion(dist: torch.Tensor, name: str = "dist") -> torch.Tensor:
    """Check (B,4) or (B,5) OpenCV coefficients ``k1 k2 p1 p2 [k3]``; return them as (B,5) (``k3`` = 0).

    Raises:
        ValueError: wrong shape or NaN/inf.
    """
    if dist.dim() != 2 or dist.shape[-1] not in (4, 5):
        raise ValueError(
            f"{name} must be (B,4) or (B,5) coefficients k1 k2 p1 p2 [k3], got {tuple(dist.shape)}"
        )
    check_finite(dist, name)
    if dist.shape[-1] == 4:
        dist = torch.cat([dist, dist.new_zeros(dist.shape[0], 1)], -1)
    return dist


def _terms(x: torch.Tensor, dist: torch.Tensor) -> tuple[torch.Tensor, ...]:
    k1, k2, p1, p2, k3 = (dist[:, i, None] for i in range(5))
    u, v = x[..., 0], x[..., 1]
    r2 = u * u + v * v
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return u, v, r2, radial, k1, k2, p1, p2, k3


def distort_normalized(x: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
    """Ideal normalised points (B,N,2) -> distorted normalised points (B,N,2); ``dist`` (B,4|5)."""
    check_shape(x, ["B", "N", "2"], "x")
    dist = check_distortion(dist).to(x.dtype)
    u, v, r2, radial, _, _, p1, p2, _ = _terms(x, dist)
    xd = u * radial + 2 * p1 * u * v + p2 * (r2 + 2 * u * u)
    yd = v * radial + p1 * (r2 + 2 * v * v) + 2 * p2 * u * v
    return torch.stack([xd, yd], -1)


def undistort_normalized(xd: torch.Tensor, dist: torch.Tensor, steps: int = _NEWTON_STEPS) -> torch.Tensor:
    """Distorted normalised points (B,N,2) -> ideal ones (B,N,2): Newton's method on the forward model.

    Solved in float64 whatever the input's dtype (the result has the input's dtype).
    """
    check_shape(xd, ["B", "N", "2"], "xd")
    dist = check_distortion(dist).double()
    target = xd.double()
    x = target.clone()
    for _ in range(int(steps)):
        u, v, r2, radial, k1, k2, p1, p2, k3 = _terms(x, dist)
        g = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d(radial) / d(r^2)
        fx = u * radial + 2 * p1 * u * v + p2 * (r2 + 2 * u * u) - target[..., 0]
        fy = v * radial + p1 * (r2 + 2 * v * v) + 2 * p2 * u * v - target[..., 1]
        a = radial + 2 * g * u * u + 2 * p1 * v + 6 * p2 * u
        b = 2 * g * u * v + 2 * p1 * u + 2 * p2 * v  # both off-diagonal entries are equal
        d = radial + 2 * g * v * v + 6 * p1 * v + 2 * p2 * u
        det = a * d - b * b
        det = torch.where(det.abs() < 1e-12, torch.full_like(det, 1e-12), det)
        x = x - torch.stack([(d * fx - b * fy) / det, (a * fy - b * fx) / det], -1)
    return x.to(xd.dtype)


def _entries(K: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """fx, fy, cx, cy, skew of (B,3,3) K, each (B,1)."""
    return tuple(K[:, i, j, None] for i, j in ((0, 0), (1, 1), (0, 2), (1, 2), (0, 1)))


def _to_normalized(points: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    fx, fy, cx, cy, s = _entries(K)
    y = (points[..., 1] - cy) / fy
    return torch.stack([(points[..., 0] - cx - s * y) / fx, y], -1)


def _to_pixels(x: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    fx, fy, cx, cy, s = _entries(K)
    return torch.stack([fx * x[..., 0] + s * x[..., 1] + cx, fy * x[..., 1] + cy], -1)


def _check(points: torch.Tensor, K: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
    check_shape(points, ["B", "N", "2"], "points")
    check_intrinsics(K)
    dist = check_distortion(dist)
    if not (points.shape[0] == K.shape[0] == dist.shape[0]):
        raise ValueError(
            f"points, K and dist need one batch size, got {points.shape[0]}, {K.shape[0]}, {dist.shape[0]}"
        )
    return dist


def distort_points(points: torch.Tensor, K: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
    """Ideal pixels -> the pixels the distorted camera records (``cv2.projectPoints`` of their rays).

    Args:
        points: (B,N,2) xy pixels of the pinhole camera ``K``.
        K: (B,3,3) intrinsics.
        dist: (B,4) or (B,5) coefficients ``k1 k2 p1 p2 [k3]``.

    Returns:
        (B,N,2) distorted xy pixels.
    """
    dist = _check(points, K, dist)
    K = K.to(points.dtype)
    return _to_pixels(distort_normalized(_to_normalized(points, K), dist), K)


def undistort_points(points: torch.Tensor, K: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
    """Recorded (distorted) pixels -> ideal pixels of the pinhole camera ``K``
    (``cv2.undistortPoints(points, K, dist, P=K)``, iterated to convergence).

    Args:
        points: (B,N,2) xy pixels as recorded.
        K: (B,3,3) intrinsics.
        dist: (B,4) or (B,5) coefficients ``k1 k2 p1 p2 [k3]``.

    Returns:
        (B,N,2) ideal xy pixels.
    """
    dist = _check(points, K, dist)
    K = K.to(points.dtype)
    return _to_pixels(undistort_normalized(_to_normalized(points, K), dist), K)


def undistort_image(
    image: torch.Tensor, K: torch.Tensor, dist: torch.Tensor, mode: str = "bicubic"
) -> torch.Tensor:
    """Resample a recorded frame to the pinhole camera with the same ``K`` and size.

    Each output pixel takes the input at :func:`distort_points` of itself
    (``cv2.initUndistortRectifyMap(K, dist, None, K, ...)`` + ``cv2.remap``); pixels whose source falls
    outside the frame are 0 (space). Bicubic by default: bilinear interpolation blurs by up to half a pixel
    where the source falls between pixels, and the shadow edges the detector measures lose that much.

    Args:
        image: (B,C,H,W) float frame.
        K: (B,3,3) intrinsics.
        dist: (B,4) or (B,5) coefficients ``k1 k2 p1 p2 [k3]``.
        mode: ``"bicubic"`` or ``"bilinear"`` (``cv2.INTER_CUBIC`` / ``cv2.INTER_LINEAR``); bicubic can
            overshoot beyond the input's range at sharp edges.

    Returns:
        (B,C,H,W) the pinhole frame, ``image``'s dtype.
    """
    if mode not in ("bicubic", "bilinear"):
        raise ValueError(f"mode must be 'bicubic' or 'bilinear', got {mode!r}")
    check_shape(image, ["B", "C", "H", "W"], "image")
    if not image.is_floating_point():
        raise ValueError(f"image must be float, got {image.dtype}")
    B, _, H, W = image.shape
    grid = pixel_grid(H, W, device=image.device, dtype=torch.float64).reshape(1, -1, 2).expand(B, -1, -1)
    src = distort_points(grid, K.to(image.device, torch.float64), dist.to(image.device, torch.float64))
    # align_corners=True: -1 and +1 are the centres of the first and the last pixel, our pixel origin.
    scale = src.new_tensor([2.0 / max(W - 1, 1), 2.0 / max(H - 1, 1)])
    norm = (src * scale - 1).reshape(B, H, W, 2).to(image.dtype)
    return F.grid_sample(image, norm, mode=mode, padding_mode="zeros", align_corners=True)


class Distortion(nn.Module):
    """A camera's ``K`` and distortion coefficients, with the point and frame maps as methods.

    Args:
        K: (3,3) or (B,3,3) intrinsics.
        dist: (4,), (5,), (B,4) or (B,5) coefficients ``k1 k2 p1 p2 [k3]``.
    """

    def __init__(self, K: torch.Tensor, dist: torch.Tensor) -> None:
        super().__init__()
        K = torch.as_tensor(K, dtype=torch.float64)
        dist = torch.as_tensor(dist, dtype=torch.float64)
        self.register_buffer("K", K[None] if K.dim() == 2 else K)
        self.register_buffer("dist", check_distortion(dist[None] if dist.dim() == 1 else dist))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """(B,N,2) ideal pixels -> (B,N,2) recorded pixels (:func:`distort_points`)."""
        return distort_points(points, self.K.expand(len(points), -1, -1), self.dist.expand(len(points), -1))

    def undistort(self, points: torch.Tensor) -> torch.Tensor:
        """(B,N,2) recorded pixels -> (B,N,2) ideal pixels (:func:`undistort_points`)."""
        return undistort_points(points, self.K.expand(len(points), -1, -1), self.dist.expand(len(points), -1))

    def undistort_image(self, image: torch.Tensor) -> torch.Tensor:
        """(B,C,H,W) recorded frame -> (B,C,H,W) pinhole frame (:func:`undistort_image`)."""
        B = len(image)
        return undistort_image(image, self.K.expand(B, -1, -1), self.dist.expand(B, -1))
