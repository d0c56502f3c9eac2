"""Check a pair's ground truth: depth 0 lifted, moved by T_0to1 and projected must agree with depth 1.

For every pixel of view 0 with a surface, the 3-D point ``z0 K0^-1 p`` is moved into camera 1 and
projected. Where it lands inside view 1 on surface pixels, the depths of the 2x2 pixels around it bracket
what view 1 sees there. The point is

- consistent if its depth lies within those depths (widened by ``rel_tol``),
- occluded if it is behind them (something nearer hides it in view 1: legitimate),
- in front of them otherwise, which a correct ground truth never produces (nothing can be seen in front
  of the visible surface).

``agreement = consistent / (consistent + in_front)`` is the fraction of points visible in both views whose
depths agree; ``agreement_all = consistent / landed`` also counts occluded points as failures (a strict
lower bound, since real self-occlusion is small for 5-30 degree rotations). A wrong pose or a wrong depth
convention puts points in front as often as behind and drives both down.
"""

from __future__ import annotations

import numpy as np

__all__ = ["reprojection_agreement"]


def reprojection_agreement(
    depth0: np.ndarray,
    depth1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    T_0to1: np.ndarray,
    rel_tol: float = 0.01,
) -> dict[str, float]:
    """Ground-truth consistency of one pair (numpy, (H,W) depths with 0 = no surface).

    Args:
        depth0, depth1: (H,W) camera-z depth maps.
        K0, K1: (3,3) intrinsics.
        T_0to1: (4,4) camera-0 to camera-1 transform.
        rel_tol: relative depth tolerance.

    Returns:
        dict with ``agreement`` (consistent / visible in both), ``agreement_all`` (consistent / landed),
        ``occluded_fraction`` (of points landing
        on view-1 surface), and the counts ``consistent``, ``in_front``, ``occluded``, ``landed``.
    """
    depth0 = np.asarray(depth0, dtype=np.float64)
    depth1 = np.asarray(depth1, dtype=np.float64)
    H, W = depth0.shape
    ys, xs = np.nonzero(depth0 > 0)
    z = depth0[ys, xs]
    pix = np.stack([xs, ys, np.ones_like(xs)], axis=0).astype(np.float64)
    X0 = (np.linalg.inv(K0) @ pix) * z
    X1 = T_0to1[:3, :3] @ X0 + T_0to1[:3, 3:4]
    uvw = K1 @ X1
    front_of_cam = uvw[2] > 1e-9
    u = uvw[0] / np.where(front_of_cam, uvw[2], 1.0)
    v = uvw[1] / np.where(front_of_cam, uvw[2], 1.0)
    x0, y0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    inside = front_of_cam & (x0 >= 0) & (y0 >= 0) & (x0 + 1 < W) & (y0 + 1 < H)
    x0, y0, zp = x0[inside], y0[inside], X1[2, inside]
    nb = np.stack([depth1[y0, x0], depth1[y0, x0 + 1], depth1[y0 + 1, x0], depth1[y0 + 1, x0 + 1]])
    on_surface = (nb > 0).all(axis=0)  # skip silhouettes, where the 2x2 bracket is undefined
    nb, zp = nb[:, on_surface], zp[on_surface]
    lo, hi = nb.min(axis=0) * (1 - rel_tol), nb.max(axis=0) * (1 + rel_tol)
    consistent = int(((zp >= lo) & (zp <= hi)).sum())
    in_front = int((zp < lo).sum())
    occluded = int((zp > hi).sum())
    landed = consistent + in_front + occluded
    return {
        "agreement": consistent / max(consistent + in_front, 1),
        "agreement_all": consistent / max(landed, 1),
        "occluded_fraction": occluded / max(landed, 1),
        "consistent": consistent,
        "in_front": in_front,
        "occluded": occluded,
        "landed": landed,
    }
