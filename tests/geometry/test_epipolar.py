"""Epipolar errors against kornia's and against hand-made geometry; gradients finite and correct."""

from __future__ import annotations

import pytest
import torch
from kornia.geometry.epipolar import sampson_epipolar_distance, symmetrical_epipolar_distance

from coffee.geometry.epipolar import (
    SampsonError,
    cross_product_matrix,
    essential_from_pose,
    fundamental_from_essential,
    sampson_error,
    symmetric_epipolar_error,
)


def _scene(dtype, device, n=20):
    g = torch.Generator().manual_seed(0)
    X0 = torch.cat(
        [torch.rand(1, n, 2, generator=g) - 0.5, 3 + torch.rand(1, n, 1, generator=g)], -1
    ).double()
    c, s = torch.cos(torch.tensor(0.2)).item(), torch.sin(torch.tensor(0.2)).item()
    R = torch.tensor([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)[None]
    T[0, :3, :3] = R
    T[0, :3, 3] = torch.tensor([0.5, -0.1, 0.2])
    X1 = X0 @ R.T + T[0, :3, 3]
    K = torch.tensor([[[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]], dtype=torch.float64)
    p0 = (X0 @ K[0].T)[..., :2] / X0[..., 2:]
    p1 = (X1 @ K[0].T)[..., :2] / X1[..., 2:]
    return [x.to(device, dtype) for x in (p0, p1, K, T)]


def test_true_geometry_has_zero_error(device, dtype) -> None:
    p0, p1, K, T = _scene(dtype, device)
    F = fundamental_from_essential(essential_from_pose(T), K, K)
    tol = 1e-6 if dtype == torch.float64 else 1e-2
    assert sampson_error(p0, p1, F, squared=False).max() < tol
    assert symmetric_epipolar_error(p0, p1, F, squared=False).max() < tol


def test_matches_kornia(device, dtype) -> None:
    p0, p1, K, T = _scene(dtype, device)
    F = fundamental_from_essential(essential_from_pose(T), K, K)
    p1 = p1 + torch.randn_like(p1)  # off the epipolar lines
    torch.testing.assert_close(
        sampson_error(p0, p1, F), sampson_epipolar_distance(p0, p1, F), rtol=1e-4, atol=1e-4
    )
    torch.testing.assert_close(
        symmetric_epipolar_error(p0, p1, F), symmetrical_epipolar_distance(p0, p1, F), rtol=1e-4, atol=1e-4
    )
    torch.testing.assert_close(SampsonError()(p0, p1, F), sampson_error(p0, p1, F))


def test_hand_case_point_to_line() -> None:
    # E = [t]_x with t = x-axis (pure sideways translation, R = I): epipolar lines are image rows, so the
    # Sampson error of a vertical offset d is d^2 / 2 (split between both images), the symmetric one 2 d^2.
    E = cross_product_matrix(torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64))
    p0 = torch.tensor([[[0.1, 0.2]]], dtype=torch.float64)
    p1 = torch.tensor([[[0.5, 0.2 + 0.01]]], dtype=torch.float64)
    assert sampson_error(p0, p1, E).item() == pytest.approx(0.01**2 / 2)
    assert symmetric_epipolar_error(p0, p1, E).item() == pytest.approx(2 * 0.01**2)


def test_gradcheck_and_degenerate_gradients() -> None:
    p0, p1, K, T = _scene(torch.float64, "cpu", n=5)
    # normalised coordinates and E: entries of order 1, so finite differences are meaningful
    Ki = torch.linalg.inv(K)
    p0 = p0 @ Ki[0, :2, :2].T + Ki[0, :2, 2]
    p1 = p1 @ Ki[0, :2, :2].T + Ki[0, :2, 2]
    F = essential_from_pose(T)
    p1 = (p1 + 0.01).requires_grad_(True)
    F = F.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, f: sampson_error(p0, a, f, squared=False), (p1, F))
    assert torch.autograd.gradcheck(lambda a, f: symmetric_epipolar_error(p0, a, f), (p1, F))
    # a zero matrix: no epipolar lines at all; the error is 0 and the gradient finite
    Z = torch.zeros(1, 3, 3, dtype=torch.float64, requires_grad=True)
    e = sampson_error(p0, p1, Z, squared=False).sum() + symmetric_epipolar_error(p0, p1, Z).sum()
    e.backward()
    assert torch.isfinite(Z.grad).all() and torch.isfinite(p1.grad).all()


def test_bad_shapes_raise() -> None:
    with pytest.raises(ValueError, match="points0"):
        sampson_error(torch.zeros(1, 5, 3), torch.zeros(1, 5, 2), torch.zeros(1, 3, 3))
    with pytest.raises(ValueError, match="same shape"):
        sampson_error(torch.zeros(1, 5, 2), torch.zeros(1, 4, 2), torch.zeros(1, 3, 3))
    with pytest.raises(ValueError, match="batch"):
        sampson_error(torch.zeros(2, 5, 2), torch.zeros(2, 5, 2), torch.zeros(1, 3, 3))
