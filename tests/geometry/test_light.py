"""light_direction / vanishing_point: unit, finite, and equal to the projected motion of a 3-D ray."""

from __future__ import annotations

import math

import pytest
import torch

from coffee.geometry import LightDirection, light_direction, light_direction_at, light_frame, vanishing_point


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


def _roll(theta: float, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """(3,3) rotation of the camera frame about its optical axis."""
    c, s = math.cos(theta), math.sin(theta)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype)


@pytest.mark.parametrize("theta", [0.4, -2.0, math.pi])
def test_light_frame_takes_the_roll_out(theta: float) -> None:
    """A body seen by a camera and by it rolled about its axis: the same points in the light's frame."""
    g = torch.Generator().manual_seed(3)
    W, H = 96.0, 96.0
    K = torch.tensor([[90.0, 0, W / 2], [0, 90.0, H / 2], [0, 0, 1]], dtype=torch.float64)
    X = torch.randn(40, 3, generator=g, dtype=torch.float64) * 0.4 + torch.tensor(
        [0, 0, 3.0], dtype=torch.float64
    )
    sun = torch.tensor([0.5, -0.3, -0.8], dtype=torch.float64)
    frames = []
    for R in (torch.eye(3, dtype=torch.float64), _roll(theta)):
        x = (K @ (X @ R.T).T).T
        p = (x[:, :2] / x[:, 2:])[None]
        d = light_direction_at(vanishing_point(K[None], (R @ sun)[None]), p)
        frames.append(light_frame(p, d, torch.tensor([W, H], dtype=torch.float64)))
    torch.testing.assert_close(frames[1], frames[0])


def test_light_frame_turns_the_mean_light_direction_onto_x() -> None:
    """Light along +y: a point 10 px below the centre moves 10 px right of it; padding is not counted."""
    size = torch.tensor([[40.0, 20.0]])
    points = torch.tensor([[[20.0, 20.0], [25.0, 10.0], [0.0, 0.0]]])
    directions = torch.tensor([[[0.0, 1.0], [0.0, 1.0], [-1.0, 0.0]]])
    mask = torch.tensor([[True, True, False]])
    got = light_frame(points, directions, size, mask)
    torch.testing.assert_close(got[0, :2], torch.tensor([[30.0, 10.0], [20.0, 5.0]]))
    # The padding row is turned alike; its direction, counted, would have pulled the mean off +y.
    torch.testing.assert_close(got[0, 2], torch.tensor([10.0, 30.0]))
    assert not torch.allclose(light_frame(points, directions, size), got)
    # No valid point: the frame stays as it is.
    torch.testing.assert_close(light_frame(points, directions, size, torch.zeros_like(mask)), points)


def test_light_frame_bad_inputs_raise() -> None:
    p, d = torch.zeros(2, 5, 2), torch.ones(2, 5, 2)
    with pytest.raises(ValueError, match="directions"):
        light_frame(p, d[:, :4], torch.tensor([8.0, 8.0]))
    with pytest.raises(ValueError, match="image_size"):
        light_frame(p, d, torch.tensor([8.0, 0.0]))
    with pytest.raises(ValueError, match="mask"):
        light_frame(p, d, torch.tensor([8.0, 8.0]), torch.ones(2, 4, dtype=torch.bool))
