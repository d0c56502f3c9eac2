"""Renderer: OpenCV camera geometry (K, pose, principal point), camera-z depth, sun side, noise, variants."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from coffee.data.motion import random_rotation
from coffee.data.render import Renderer, RenderSettings, add_sensor_noise, intrinsics, select_variant


@pytest.fixture(scope="module")
def ball():
    return trimesh.creation.icosphere(subdivisions=4, radius=0.3)


def test_projection_follows_K_and_pose(ball):
    K = intrinsics((96, 128), 30.0)
    K[0, 2] += 7.3
    K[1, 2] -= 4.1  # off-centre principal point
    R = random_rotation(np.random.default_rng(0))
    t = np.array([0.4, -0.3, 6.0])
    r = Renderer(ball.vertices, ball.faces, RenderSettings(noise=False, spp=4))
    _, depth = r.render(R, t, K, np.array([0.0, 0.0, -1.0]), (96, 128))
    ys, xs = np.nonzero(depth > 0)
    c = K @ t
    # The sphere's image is an ellipse centred near the projected centre (perspective shifts it by
    # under a pixel at this size); its nearest point is at z = |t| - r along the ray through the centre.
    assert abs(xs.mean() - c[0] / c[2]) < 0.6 and abs(ys.mean() - c[1] / c[2]) < 0.6
    assert abs(depth[depth > 0].min() - (np.linalg.norm(t) - 0.3) * t[2] / np.linalg.norm(t)) < 5e-3
    # Depth is camera z of the surface through each pixel centre: check against ray-sphere intersection.
    rays = np.linalg.inv(K) @ np.stack([xs, ys, np.ones_like(xs)]).astype(float)
    b = rays.T @ t
    a = (rays**2).sum(0)
    disc = b**2 - a * (t @ t - 0.3**2)
    inside = disc > 0
    lam = (b[inside] - np.sqrt(disc[inside])) / a[inside]  # z of the nearer hit (rays have z = 1)
    err = np.abs(depth[ys[inside], xs[inside]] - lam)
    assert inside.mean() > 0.97 and np.median(err) < 2e-3  # a 5k-face sphere is 0.1 % flatter


def test_sun_lights_the_side_it_shines_on(ball):
    K = intrinsics(64, 30.0)
    r = Renderer(ball.vertices, ball.faces, RenderSettings(noise=False, spp=2))
    t = np.array([0.0, 0.0, 3.0])
    xs = np.arange(64)
    for sun, sign in (([1.0, 0.0, -0.2], 1), ([-1.0, 0.0, -0.2], -1)):  # from the right, from the left
        img, depth = r.render(np.eye(3), t, K, np.array(sun), (64, 64))
        centroid_lit = (img.sum(0) * xs).sum() / img.sum()
        centroid_body = ((depth > 0).sum(0) * xs).sum() / (depth > 0).sum()
        assert sign * (centroid_lit - centroid_body) > 2.0
    assert img.dtype == np.float32 and img.min() >= 0.0 and img.max() <= 1.0


def test_self_shadow_is_ray_traced():
    # A box with a pillar in front of it: with the sun grazing from the left, the pillar's shadow falls on
    # the box face to its right; a local shading model would leave it lit.
    box = trimesh.creation.box(extents=(2.0, 2.0, 0.2))
    pillar = trimesh.creation.box(extents=(0.2, 0.2, 1.0))
    pillar.apply_translation([-0.5, 0.0, -0.6])
    mesh = trimesh.util.concatenate([box, pillar])
    K = intrinsics(64, 40.0)
    r = Renderer(mesh.vertices, mesh.faces, RenderSettings(noise=False, spp=4))
    img, _ = r.render(np.eye(3), np.array([0.0, 0.0, 4.0]), K, np.array([-1.0, 0.0, -0.6]), (64, 64))
    row = img[32]
    lit_left = row[10:18].mean()
    shadow = row[36:44].mean()
    assert lit_left > 0.3 and shadow < 0.05 * lit_left


@pytest.mark.parametrize("bits", [8, 16])
def test_sensor_noise_is_quantised(bits):
    rng = np.random.default_rng(0)
    x = np.full((32, 32), 0.5, dtype=np.float32)
    y = add_sensor_noise(x, rng, 4000.0, 0.004, bit_depth=bits)
    levels = 2**bits - 1
    assert np.allclose(y * levels, np.round(y * levels), atol=1e-2)
    assert 0.004 < y.std() < 0.03 and abs(y.mean() - 0.5) < 0.01
    if bits == 16:  # finer than 8 bit: most values fall between the 8-bit levels
        assert np.mean(np.abs(y * 255.0 - np.round(y * 255.0)) > 1e-3) > 0.5
    with pytest.raises(ValueError, match="bit_depth"):
        RenderSettings(bit_depth=12)


def test_variant_override_and_bad_inputs(ball, monkeypatch):
    assert select_variant("scalar_rgb") == "scalar_rgb"
    with pytest.raises(ValueError, match="not available"):
        select_variant("no_such_variant")
    monkeypatch.setenv("COFFEE_MITSUBA_VARIANT", "no_such_variant2")
    with pytest.raises(ValueError, match="no_such_variant2"):
        select_variant()
    r = Renderer(ball.vertices, ball.faces, RenderSettings(noise=False, spp=1, variant="scalar_rgb"))
    K = intrinsics(32)
    K[0, 0] *= 1.1
    with pytest.raises(ValueError, match="square pixels"):
        r.render(np.eye(3), np.array([0, 0, 3.0]), K, np.array([0, 0, -1.0]), (32, 32))
    with pytest.raises(ValueError, match="rotation"):
        r.render(2 * np.eye(3), np.array([0, 0, 3.0]), intrinsics(32), np.array([0, 0, -1.0]), (32, 32))
    with pytest.raises(ValueError, match="faces"):
        Renderer(ball.vertices, ball.faces[:, :2])
