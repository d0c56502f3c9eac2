"""An analytic pair: a textured height field seen by two cameras, ray-cast exactly (test helper).

The surface ``z = 2 + a sin(3x) cos(2y)`` (camera-0 frame) carries a texture defined on the surface, so both
images, both depth maps and the pose are exact, and the scene is not planar (the five-point solver has
parallax to work with).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from scipy.ndimage import map_coordinates

EXTENT = 1.6  # texture covers x, y in [-EXTENT, EXTENT] on the surface


def texture(size: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((size, size), np.float32)
    for sigma in (1.5, 3.0, 7.0):
        img += cv2.GaussianBlur(rng.random((size, size)).astype(np.float32), (0, 0), sigma) * sigma
    img -= img.min()
    return img / img.max()


def _height(x: np.ndarray, y: np.ndarray, amp: float) -> np.ndarray:
    return 2.0 + amp * np.sin(3 * x) * np.cos(2 * y)


def _render(K, R, t, size, tex, amp):
    """Image and camera-z depth of camera (R, t) (X_cam = R X_world + t; world = camera 0)."""
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float64)
    rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T  # camera frame, z = 1
    o = -R.T @ t
    d = rays @ R  # R^T r for each ray
    s = (2.0 - o[2]) / d[..., 2]
    for _ in range(30):  # fixed point on z(s) = h(x(s), y(s)); the surface is gentle so it converges
        p = o + s[..., None] * d
        s = (_height(p[..., 0], p[..., 1], amp) - o[2]) / d[..., 2]
    p = o + s[..., None] * d
    n = tex.shape[0]
    u = (p[..., 0] + EXTENT) / (2 * EXTENT) * (n - 1)
    v = (p[..., 1] + EXTENT) / (2 * EXTENT) * (n - 1)
    img = map_coordinates(tex, [v, u], order=1, mode="reflect").astype(np.float32)
    depth = s  # rays have z = 1 in the camera frame, so camera z = s
    return img, depth


def scene_pair(size: int = 160, seed: int = 0, rvec=(0.03, -0.08, 0.02), tvec=(0.2, -0.05, 0.05), amp=0.25):
    """A pair sample dict in the ``coffee.data.AsteroidPairs`` layout."""
    f = 1.2 * size
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1]])
    R = cv2.Rodrigues(np.asarray(rvec, np.float64))[0]
    t = np.asarray(tvec, np.float64)
    tex = texture(4 * size, seed)
    img0, depth0 = _render(K, np.eye(3), np.zeros(3), size, tex, amp)
    img1, depth1 = _render(K, R, t, size, tex, amp)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    as_t = lambda a: torch.as_tensor(np.asarray(a, np.float32))
    sun = as_t([0.0, -1.0, 0.0])
    return {
        "image0": as_t(img0)[None],
        "image1": as_t(img1)[None],
        "depth0": as_t(depth0)[None],
        "depth1": as_t(depth1)[None],
        "K0": as_t(K),
        "K1": as_t(K),
        "T_0to1": as_t(T),
        "sun0": sun,
        "sun1": sun,
    }
