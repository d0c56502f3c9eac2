"""light_direction / vanishing_point: unit, finite, and equal to the projected motion of a 3-D ray."""

from __future__ import annotations

import math

import pytest
import torch

from coffee.geometry import LightDirection, light_direction, light_direction_at, vanishing_point


def _random_K(B: int, dtype: torch.dtype) -> torch.Tensor:
    K = torch.zeros(B, 3, 3, dtype=dtype)
    K[:, 0, 0] = 80 + 100 * torch.rand(B, dtype=dtype)
    K[:, 1, 1] = K[:, 0, 0] * (0.9 + 0.2 * torch.rand(B, dtype=dtype))
    K[:, 0, 1] = 0.5 * torch.randn(B, dtype=dtype)  # a little skew, to catch transposed-K bugs
    K[:, 0, 2] = 20 + 30 * torch.rand(B, dtype=dtype)
    K[:, 1, 2] = 15 + 30 * torch.rand(B, dtype=dtype)
    K[:, 2, 2] = 1
    return K


def _suns(dtype: torch.dtype) -> torch.Tensor:
    """Random suns plus the special cases: D_z = 0, D_z < 0, D_z > 0, along the axis."""
    rnd = torch.randn(6, 3, dtype=dtype)
    special = torch.tensor(
        [[0.6, -0.8, 0.0], [0.0, 1.0, 0.0], [0.3, 0.2, 0.9], [-0.2, 0.4, -0.8], [0, 0, -1.0], [0, 0, 1.0]],
        dtype=dtype,
    )
    return torch.cat([rnd, special]) * 2.5  # not unit on purpose: must be normalised


def test_vanishing_point_is_K_times_D(dtype: torch.dtype, device: torch.device) -> None:
    sun = _suns(dtype).to(device)
    K = _random_K(sun.shape[0], dtype).to(device)
    v = vanishing_point(K, sun)
    D = -sun / sun.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(v, (K @ D.unsqueeze(-1)).squeeze(-1))
    assert v.shape == (sun.shape[0], 3) and v.dtype == dtype


def test_light_direction_unit_finite_and_matches_projected_ray(
    dtype: torch.dtype, device: torch.device
) -> None:
    H, W = 24, 32
    sun = _suns(torch.float64)
    B = sun.shape[0]
    K = _random_K(B, torch.float64)
    d = light_direction(K.to(device, dtype), sun.to(device, dtype), H, W)
    assert d.shape == (B, 2, H, W) and d.dtype == dtype and d.device.type == device.type
    assert bool(torch.isfinite(d).all())
    torch.testing.assert_close(d.norm(dim=1), torch.ones(B, H, W, dtype=dtype, device=device))

    # Reference: back-project each pixel to a 3-D point at some depth, move it by eps along D, project.
    ys, xs = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    pix = torch.stack([xs, ys, torch.ones_like(xs)], -1).reshape(-1, 3)
    D = -sun / sun.norm(dim=-1, keepdim=True)
    for b in range(B):
        depth = 3.0 + 4.0 * torch.rand(pix.shape[0], 1, dtype=torch.float64)
        P = (torch.linalg.inv(K[b]) @ pix.T).T * depth
        eps = 1e-6
        Q = P + eps * D[b]
        p0 = (K[b] @ P.T).T
        p1 = (K[b] @ Q.T).T
        ref = p1[:, :2] / p1[:, 2:] - p0[:, :2] / p0[:, 2:]
        ref = ref / ref.norm(dim=-1, keepdim=True)
        got = d[b].reshape(2, -1).T.double().cpu()
        ok = ref.norm(dim=-1) > 0  # the reference is undefined only exactly at the vanishing point
        cos = (ref[ok] * got[ok]).sum(-1)
        assert float(cos.min()) > 1 - 1e-4, f"sun {sun[b].tolist()}: direction disagrees with projected ray"


def test_dz_zero_is_constant_and_dz_sign_flips(dtype: torch.dtype) -> None:
    K = torch.tensor([[[100.0, 0, 16], [0, 100.0, 12], [0, 0, 1]]], dtype=dtype)
    side = light_direction(K, torch.tensor([[-1.0, 0.0, 0.0]], dtype=dtype), 24, 32)  # light travels +x
    torch.testing.assert_close(side[0, 0], torch.ones(24, 32, dtype=dtype))
    torch.testing.assert_close(side[0, 1], torch.zeros(24, 32, dtype=dtype))
    # Sun behind the camera (D_z > 0): light runs towards the principal point's vanishing point.
    behind = light_direction(K, torch.tensor([[0.0, 0.0, -1.0]], dtype=dtype), 24, 32)
    assert float(behind[0, 0, 12, 0]) > 0.99  # left of centre: travels right, towards (16, 12)
    # Sun in front (D_z < 0): light runs away from it.
    front = light_direction(K, torch.tensor([[0.0, 0.0, 1.0]], dtype=dtype), 24, 32)
    torch.testing.assert_close(front[0, :, :12, :], -behind[0, :, :12, :])


def test_vanishing_point_pixel_gets_finite_fallback() -> None:
    K = torch.tensor([[[100.0, 0, 16], [0, 100.0, 12], [0, 0, 1]]])
    d = light_direction(K, torch.tensor([[0.0, 0.0, -1.0]]), 24, 32)  # vanishing point at pixel (16, 12)
    assert bool(torch.isfinite(d).all())
    torch.testing.assert_close(d[0, :, 12, 16], torch.tensor([1.0, 0.0]))
    pts = torch.tensor([[[16.0, 12.0], [17.0, 12.0]]])
    at = light_direction_at(vanishing_point(K, torch.tensor([[0.0, 0.0, -1.0]])), pts)
    torch.testing.assert_close(at, torch.tensor([[[1.0, 0.0], [-1.0, 0.0]]]))


def test_module_twin_matches_function() -> None:
    K = _random_K(2, torch.float32)
    sun = torch.randn(2, 3)
    torch.testing.assert_close(LightDirection(8, 9)(K, sun), light_direction(K, sun, 8, 9))


@pytest.mark.parametrize(
    ("K", "sun", "match"),
    [
        (torch.eye(3)[None], torch.zeros(1, 3), "non-zero"),
        (torch.eye(3)[None], torch.tensor([[math.nan, 0, 1]]), "NaN"),
        (torch.eye(3)[None], torch.ones(1, 2), "shape"),
        (torch.eye(3), torch.ones(1, 3), "shape"),
        (torch.zeros(1, 3, 3), torch.ones(1, 3), "singular"),
        (torch.eye(3).repeat(2, 1, 1), torch.ones(3, 3), "batch"),
    ],
)
def test_bad_inputs_raise(K: torch.Tensor, sun: torch.Tensor, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        light_direction(K, sun, 8, 8)


def test_bad_size_raises() -> None:
    with pytest.raises(ValueError, match="positive"):
        light_direction(torch.eye(3)[None], torch.ones(1, 3), 0, 8)
