"""Lens distortion against OpenCV: points both ways, the frame resampling, the module twin, bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from coffee.geometry.distortion import (
    Distortion,
    check_distortion,
    distort_points,
    undistort_image,
    undistort_points,
)

K = np.array([[443.4, 0.0, 255.5], [0.0, 441.0, 250.0], [0.0, 0.0, 1.0]])
DISTS = [
    [-0.2, 0.05, 0.002, -0.001],
    [0.2, -0.05, -0.002, 0.001, 0.01],
    [-0.1, 0.02, 0.001, 0.001],
]


def _rays(n: int = 200, half: float = 0.75) -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.c_[rng.uniform(-half, half, (n, 2)), np.ones(n)]


@pytest.mark.parametrize("dist", DISTS)
def test_distort_points_is_cv2_project_points(dist):
    X = _rays()
    expected = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, np.asarray(dist))[0][:, 0]
    ideal = torch.from_numpy((X @ K.T)[:, :2])[None]
    got = distort_points(ideal, torch.from_numpy(K)[None], torch.tensor(dist)[None])[0].numpy()
    np.testing.assert_allclose(got, expected, atol=1e-6)


@pytest.mark.parametrize("dist", DISTS)
def test_undistort_points_inverts_and_matches_cv2(dist):
    ideal = torch.from_numpy((_rays() @ K.T)[:, :2])[None]
    Kt, dt = torch.from_numpy(K)[None], torch.tensor(dist)[None]
    recorded = distort_points(ideal, Kt, dt)
    np.testing.assert_allclose(undistort_points(recorded, Kt, dt).numpy(), ideal.numpy(), atol=1e-8)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)  # iterated to convergence
    cv = cv2.undistortPoints(recorded[0].numpy()[:, None], K, np.asarray(dist), None, K, criteria=criteria)
    np.testing.assert_allclose(undistort_points(recorded, Kt, dt)[0].numpy(), cv[:, 0], atol=1e-5)


def test_undistort_image_is_cv2_remap():
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.random((64, 80)).astype(np.float32), (5, 5), 1.0)
    k = np.array([[60.0, 0.0, 40.0], [0.0, 60.0, 31.0], [0.0, 0.0, 1.0]])
    d = np.asarray(DISTS[0])
    mx, my = cv2.initUndistortRectifyMap(k, d, None, k, (80, 64), cv2.CV_32FC1)
    expected = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    args = (torch.from_numpy(img)[None, None], torch.from_numpy(k)[None], torch.from_numpy(d)[None])
    got = undistort_image(*args, mode="bilinear")
    assert got.shape == (1, 1, 64, 80) and got.dtype == torch.float32
    # OpenCV interpolates with 5-bit weights; inside the frame the two agree to those.
    np.testing.assert_allclose(got[0, 0].numpy()[2:-2, 2:-2], expected[2:-2, 2:-2], atol=2e-3)
    cubic = cv2.remap(img, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    got = undistort_image(*args)  # bicubic (torch's a = -0.75, OpenCV's too)
    np.testing.assert_allclose(got[0, 0].numpy()[3:-3, 3:-3], cubic[3:-3, 3:-3], atol=2e-3)
    with pytest.raises(ValueError, match="mode"):
        undistort_image(*args, mode="nearest")


def test_zero_distortion_is_the_identity(dtype):
    pts = torch.rand(2, 10, 2, dtype=dtype) * 500
    Ks = torch.from_numpy(K).to(dtype)[None].expand(2, -1, -1)
    zero = torch.zeros(2, 4, dtype=dtype)
    assert torch.allclose(distort_points(pts, Ks, zero), pts)
    assert torch.allclose(undistort_points(pts, Ks, zero), pts)
    assert undistort_points(pts, Ks, zero).dtype == dtype


def test_module_twin_and_batches():
    m = Distortion(torch.from_numpy(K), torch.tensor(DISTS[1]))
    pts = torch.rand(3, 7, 2, dtype=torch.float64) * 500
    back = m.undistort(m(pts))
    assert torch.allclose(back, pts, atol=1e-8)
    assert m.undistort_image(torch.rand(2, 1, 16, 16, dtype=torch.float64)).shape == (2, 1, 16, 16)


def test_gradcheck_distort_points():
    pts = (torch.rand(1, 5, 2, dtype=torch.float64) * 400).requires_grad_()
    d = torch.tensor([DISTS[0]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p, d: distort_points(p, torch.from_numpy(K)[None], d), (pts, d))


def test_bad_input_raises():
    with pytest.raises(ValueError, match="k1 k2 p1 p2"):
        check_distortion(torch.zeros(1, 3))
    with pytest.raises(ValueError, match="NaN"):
        check_distortion(torch.tensor([[float("nan"), 0.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="batch"):
        distort_points(torch.zeros(2, 3, 2), torch.eye(3)[None], torch.zeros(2, 4))
    with pytest.raises(ValueError, match="float"):
        undistort_image(torch.zeros(1, 1, 4, 4, dtype=torch.uint8), torch.eye(3)[None], torch.zeros(1, 4))
