"""Renders through a distorted lens: the depth is the ray-sphere intersection through each recorded pixel's
undistorted ray, and undistorting the frame gives the pinhole render back."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from coffee.data.options import GenerateOptions
from coffee.data.render import Renderer, RenderSettings, intrinsics
from coffee.geometry.distortion import undistort_image, undistort_points

DIST = (-0.2, 0.05, 0.002, -0.001)


@pytest.fixture(scope="module")
def ball():
    return trimesh.creation.icosphere(subdivisions=4, radius=0.3)


def _depth_error(depth: np.ndarray, pixels: np.ndarray, K: np.ndarray, t: np.ndarray) -> tuple[float, float]:
    """The share of the rays through ``pixels`` (N,2) that hit the ball (radius 0.3 at ``t``), and the median
    |depth - z| over them, ``depth`` (N,) the rendered depth of each."""
    rays = np.linalg.inv(K) @ np.c_[pixels, np.ones(len(pixels))].T  # z = 1
    b, a = rays.T @ t, (rays**2).sum(0)
    disc = b**2 - a * (t @ t - 0.3**2)
    hit = disc > 0
    z = (b[hit] - np.sqrt(disc[hit])) / a[hit]
    return float(hit.mean()), float(np.median(np.abs(depth[hit] - z)))


# Off the axis, where the lens moves the image of the ball by about 3 px at 160 px.
T_BALL = np.array([0.6, -0.5, 1.7])
SUN = np.array([0.6, -0.3, -0.74])


def test_depth_follows_the_distorted_rays(ball):
    K = intrinsics((160, 160), 60.0)
    r = Renderer(ball.vertices, ball.faces, RenderSettings(noise=False, spp=4, distortion=DIST))
    _, depth = r.render(np.eye(3), T_BALL, K, SUN, (160, 160))
    ys, xs = np.nonzero(depth > 0)
    pix = np.stack([xs, ys], -1).astype(np.float64)
    ideal = undistort_points(torch.from_numpy(pix)[None], torch.from_numpy(K)[None], torch.tensor([DIST]))[0]
    hit, err = _depth_error(depth[ys, xs], ideal.numpy(), K, T_BALL)
    assert hit > 0.99 and err < 2e-3
    _, err_pinhole = _depth_error(depth[ys, xs], pix, K, T_BALL)  # the same pixels taken as a pinhole's
    assert err_pinhole > 5 * err


def test_undistorted_render_is_the_pinhole_render(ball):
    K = intrinsics((120, 120), 60.0)
    pin = Renderer(ball.vertices, ball.faces, RenderSettings(noise=False, spp=8))
    dis = Renderer(ball.vertices, ball.faces, RenderSettings(noise=False, spp=8, distortion=DIST))
    a, _ = pin.render(np.eye(3), T_BALL, K, SUN, (120, 120))
    b, _ = dis.render(np.eye(3), T_BALL, K, SUN, (120, 120))
    u = undistort_image(
        torch.from_numpy(b.astype(np.float64))[None, None], torch.from_numpy(K)[None], torch.tensor([DIST])
    )[0, 0].numpy()
    assert np.abs(a - u)[4:-4, 4:-4].mean() < 0.15 * np.abs(a - b).mean()


def test_options_carry_the_distortion():
    o = GenerateOptions(distortion=list(DIST))
    assert o.render_settings().distortion == DIST and o.plan_dict()["distortion"] == list(DIST)
    assert "distortion" not in GenerateOptions().plan_dict()  # pinhole manifests as before the option
    with pytest.raises(ValueError, match="distortion"):
        RenderSettings(distortion=(0.1, 0.2))
