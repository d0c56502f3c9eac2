"""Ground truth against a hand-built scene: a plane at known depth seen from two known poses."""

from __future__ import annotations

import math

import pytest
import torch

from coffee.geometry.camera import pixel_grid, project, transform_points, unproject
from coffee.matching import GroundTruthMatcher, ground_truth_matches, sample_depth

H = W = 64
Z0 = 10.0


def _K(dtype) -> torch.Tensor:
    return torch.tensor([[60.0, 0.0, 31.5], [0.0, 60.0, 31.5], [0.0, 0.0, 1.0]], dtype=dtype)[None]


def _pose(dtype, angle_deg: float = 5.0, t=(0.5, -0.2, 0.3)) -> torch.Tensor:
    a = math.radians(angle_deg)
    R = torch.tensor([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])
    T = torch.eye(4)
    T[:3, :3] = R
    T[:3, 3] = torch.tensor(t)
    return T.to(dtype)[None]


def _plane_depth(K1: torch.Tensor, T: torch.Tensor, dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth of the plane z0 = Z0 (camera-0 frame) in both views, analytically."""
    depth0 = torch.full((1, 1, H, W), Z0, dtype=dtype)
    R, t = T[0, :3, :3], T[0, :3, 3]
    n1 = R @ torch.tensor([0.0, 0.0, 1.0], dtype=dtype)  # plane normal in camera 1
    c1 = Z0 + n1 @ t  # n1 . X1 = c1
    grid = pixel_grid(H, W, dtype=dtype).reshape(1, -1, 2)
    rays = unproject(grid, torch.ones(grid.shape[:2], dtype=dtype), K1)
    depth1 = (c1 / (rays @ n1)).reshape(1, 1, H, W)
    return depth0, depth1


def _reproject(kpts0, K0, K1, T, dtype):
    X1 = transform_points(T, unproject(kpts0, torch.full(kpts0.shape[:2], Z0, dtype=dtype), K0))
    return project(X1, K1)[0]


def _scene(dtype, K1=None):
    K, T = _K(dtype), _pose(dtype)
    K1 = K if K1 is None else K1
    depth0, depth1 = _plane_depth(K1, T, dtype)
    kpts0 = torch.tensor(
        [[10.3, 12.7], [20.0, 20.0], [33.2, 18.9], [45.5, 40.1], [25.0, 50.0], [40.0, 28.0], [62.0, 30.0]],
        dtype=dtype,
    )[None]
    kpts1_exact = _reproject(kpts0, K, K1, T, dtype)
    return K, T, depth0, depth1, kpts0, kpts1_exact


def test_plane_exact_matches(dtype) -> None:
    K, T, depth0, depth1, kpts0, exact = _scene(dtype)
    # Keep the six in-view points, shuffled, plus one keypoint far from any reprojection.
    assert exact[0, 6, 0] > W - 0.5  # the last keypoint leaves view 1
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    kpts1 = torch.cat([exact[:, perm], torch.tensor([[[60.0, 3.0]]], dtype=dtype)], 1)
    gt = ground_truth_matches(kpts0, kpts1, depth0, depth1, K, K, T)
    inv = torch.argsort(perm)
    expected0 = torch.cat([inv, torch.tensor([-1])])  # point 6 is out of view: unmatched
    assert gt.matches0[0].tolist() == expected0.tolist()
    assert gt.matches1[0].tolist() == [*perm.tolist(), -1]  # the extra keypoint has no counterpart
    assert gt.assignment.shape == (1, 7, 7)
    assert int(gt.assignment.sum()) == 6
    assert bool(gt.assignment[0, perm, torch.arange(6)].all())
    tol = 1e-3 if dtype == torch.float32 else 1e-9
    assert float(gt.reproj_error0[0, :6].max()) < tol
    # Bilinear depth is not exact on a tilted plane (depth is not linear in pixels): 1e-6 px here.
    assert float(gt.reproj_error1[0, :6].max()) < 1e-4


def test_occluded_missing_depth_and_duplicates() -> None:
    dtype = torch.float64
    K, T, depth0, depth1, kpts0, exact = _scene(dtype)
    # Point 1: an occluder in front of the plane in view 1 only; a keypoint of view 1 sits on the occluder
    # where point 1 reprojects (and lifted with the occluder's depth it lands in front of plane 0).
    u, v = exact[0, 1].round().long().tolist()
    depth1 = depth1.clone()
    depth1[..., v - 3 : v + 4, u - 3 : u + 4] = 5.0
    # Point 2: no depth in view 0 around it.
    depth0 = depth0.clone()
    x, y = kpts0[0, 2].floor().long().tolist()
    depth0[..., y - 1 : y + 3, x - 1 : x + 3] = 0.0
    # Point 3: two keypoints in view 1 within the threshold of its reprojection, 0.4 px apart: ambiguous
    # with a margin over 0.4 px.
    dup = exact[:, 3:4] + torch.tensor([0.4, 0.0], dtype=dtype)
    kpts1 = torch.cat([exact[:, :6], dup], 1)
    gt = ground_truth_matches(kpts0, kpts1, depth0, depth1, K, K, T, ambiguity_margin=0.5)
    assert gt.matches0[0].tolist() == [0, -1, -2, -2, 4, 5, -1]
    # View 1: 1 is inconsistent (in front of view 0's surface), 2 reprojects onto the hole of depth 0
    # (unknown), 3 and its duplicate are ambiguous.
    assert gt.matches1[0].tolist() == [0, -2, -2, -2, 4, 5, -2]
    assert not bool(gt.visible0[0, 1])  # occluded


def test_clear_nearest_neighbour_on_a_curve_is_kept() -> None:
    """Keypoints along a shadow outline sit about a pixel apart: the clearly nearest one is the match."""
    dtype = torch.float64
    K, T, depth0, depth1, kpts0, exact = _scene(dtype)
    # Beside each exact reprojection, a neighbour 0.9 px away (0.9 px farther than the nearest).
    kpts1 = torch.cat([exact[:, :6], exact[:, :6] + torch.tensor([0.9, 0.0], dtype=dtype)], 1)
    gt = ground_truth_matches(kpts0, kpts1, depth0, depth1, K, K, T)
    assert gt.matches0[0, :6].tolist() == [0, 1, 2, 3, 4, 5]
    # The strict rule (any second keypoint within the threshold) gives up on all of them.
    strict = ground_truth_matches(kpts0, kpts1, depth0, depth1, K, K, T, ambiguity_margin=1.0)
    assert strict.matches0[0, :6].tolist() == [-2] * 6
    # A near tie (the neighbour 0.1 px farther) stays ambiguous under the default margin.
    tie = torch.cat([exact[:, :6] + torch.tensor([0.45, 0.0], dtype=dtype),
                     exact[:, :6] - torch.tensor([0.5, 0.0], dtype=dtype)], 1)  # fmt: skip
    gt = ground_truth_matches(kpts0, tie, depth0, depth1, K, K, T)
    assert gt.matches0[0, :6].tolist() == [-2] * 6
    with pytest.raises(ValueError, match="ambiguity_margin"):
        ground_truth_matches(kpts0, kpts1, depth0, depth1, K, K, T, ambiguity_margin=-1.0)


def test_symmetry_swapping_views() -> None:
    dtype = torch.float64
    K1 = _K(dtype)
    K1[0, 0, 0] = 65.0  # different intrinsics, so that the roles of the views really differ
    K, T, depth0, depth1, kpts0, exact = _scene(dtype, K1)
    g = torch.Generator().manual_seed(1)
    kpts1 = torch.cat([exact[:, :5] + 0.3 * torch.rand(1, 5, 2, generator=g, dtype=dtype),
                       torch.rand(1, 4, 2, generator=g, dtype=dtype) * 63], 1)  # fmt: skip
    kpts1 = torch.cat([kpts1, kpts1[:, 2:3] + 0.5], 1)  # an ambiguous pair too
    a = ground_truth_matches(kpts0, kpts1, depth0, depth1, K, K1, T, threshold=1.0, ambiguity_margin=1.0)
    b = ground_truth_matches(
        kpts1, kpts0, depth1, depth0, K1, K, torch.linalg.inv(T), threshold=1.0, ambiguity_margin=1.0
    )
    assert torch.equal(a.assignment, b.assignment.transpose(1, 2))
    assert torch.equal(a.matches0, b.matches1)
    assert torch.equal(a.matches1, b.matches0)
    assert int(a.assignment.sum()) >= 3
    assert (a.matches0 == -2).any()


def test_batch_padding_and_threshold() -> None:
    dtype = torch.float32
    K, T, depth0, depth1, kpts0, exact = _scene(dtype)
    shifted = exact[:, :6] + torch.tensor([0.7, 0.0])
    kpts0_b = torch.cat([kpts0, kpts0]).clone()
    kpts1_b = torch.cat([shifted, shifted]).clone()
    mask0 = torch.ones(2, 7, dtype=torch.bool)
    mask0[1, 4:] = False
    kpts0_b[1, 4:] = 1e6  # padding junk must not matter
    gt = GroundTruthMatcher(threshold=1.0)(
        kpts0_b, kpts1_b, depth0.repeat(2, 1, 1, 1), depth1.repeat(2, 1, 1, 1), K.repeat(2, 1, 1),
        K.repeat(2, 1, 1), T.repeat(2, 1, 1), mask0=mask0,
    )  # fmt: skip
    assert gt.matches0[0].tolist() == [0, 1, 2, 3, 4, 5, -1]
    assert gt.matches0[1].tolist() == [0, 1, 2, 3, -2, -2, -2]
    assert gt.matches1[1].tolist() == [0, 1, 2, 3, -1, -1]  # their counterparts are padding: none
    strict = ground_truth_matches(kpts0, shifted, depth0, depth1, K, K, T, threshold=0.5)
    assert (strict.matches0 == -1).all()
    band = ground_truth_matches(kpts0, shifted, depth0, depth1, K, K, T, threshold=0.5, ignore_threshold=1.0)
    assert band.matches0[0].tolist() == [-2] * 6 + [-1]


def test_empty_sets() -> None:
    K, T, depth0, depth1, kpts0, _ = _scene(torch.float32)
    gt = ground_truth_matches(kpts0, torch.zeros(1, 0, 2), depth0, depth1, K, K, T)
    assert gt.matches0[0].tolist() == [-1] * 6 + [-1]
    assert gt.matches1.shape == (1, 0) and gt.assignment.shape == (1, 7, 0)
    gt = ground_truth_matches(torch.zeros(1, 0, 2), kpts0, depth0, depth1, K, K, T)
    assert gt.matches0.shape == (1, 0) and gt.matches1.shape == (1, 7)


def test_sample_depth_edges() -> None:
    depth = torch.zeros(1, 1, 8, 8)
    depth[..., :, :4] = 2.0
    depth[..., :, 4:] = 2.01
    pts = torch.tensor([[[1.5, 1.5], [3.5, 2.0], [7.0, 7.0], [7.4, 0.0], [8.0, 1.0], [-0.6, 1.0]]])
    z, ok = sample_depth(depth, pts, tolerance=0.02)
    assert ok[0].tolist() == [True, True, True, True, False, False]
    assert torch.allclose(z[0, :4], torch.tensor([2.0, 2.005, 2.01, 2.01]))
    z, ok = sample_depth(depth, pts[:, 1:2], tolerance=0.001)  # a step larger than the tolerance
    assert not bool(ok.any())
    depth[..., 0, 0] = 0.0
    z, ok = sample_depth(depth, torch.tensor([[[0.2, 0.2], [0.0, 2.0]]]), mode="nearest")
    assert ok[0].tolist() == [False, True] and float(z[0, 1]) == 2.0


def test_bad_inputs() -> None:
    K, T, depth0, depth1, kpts0, exact = _scene(torch.float32)
    with pytest.raises(ValueError, match="depth0"):
        ground_truth_matches(kpts0, exact, depth0[0], depth1, K, K, T)
    with pytest.raises(ValueError, match="K1"):
        ground_truth_matches(kpts0, exact, depth0, depth1, K, torch.zeros(1, 3, 3), T)
    with pytest.raises(ValueError, match="batch"):
        ground_truth_matches(kpts0, exact.repeat(2, 1, 1), depth0, depth1, K, K, T)
    with pytest.raises(ValueError, match="threshold"):
        ground_truth_matches(kpts0, exact, depth0, depth1, K, K, T, threshold=0.0)
