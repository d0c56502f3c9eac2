"""Rotations and rigid transforms (coffee.geometry.rotation): analytic cases near 0 and pi, torch twins,
gradients, and an import that stays free of torch (the data engine's workers use it)."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from coffee.geometry import RelativePose, pose_matrix, rotation_angle, rotation_error, rotation_vector


def _rodrigues(axis, angle: float) -> np.ndarray:
    """Rot(axis, angle) written out by hand: an oracle apart from the code under test."""
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * K @ K


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-6, 0.3, 2.0, math.pi - 1e-6, math.pi])
def test_rotation_angle_against_analytic_rotations(angle: float) -> None:
    # Near 0 and pi is where arccos of the trace loses digits (1e-9 rad would come out as ~1e-8).
    R = _rodrigues([1.0, -2.0, 0.5], angle)
    assert rotation_angle(R) == pytest.approx(angle, abs=1e-12)
    t = rotation_angle(torch.from_numpy(R))
    assert t.dtype == torch.float64 and float(t) == pytest.approx(angle, abs=1e-12)
    assert rotation_error(R, np.eye(3)) == rotation_angle(R)  # the error is the angle of R_est R_gt^T


def test_rotation_angle_batched_and_differentiable() -> None:
    batch = np.stack([_rodrigues([0, 0, 1], 0.3), np.eye(3), _rodrigues([1, 1, 0], 3.0)])
    np.testing.assert_allclose(rotation_angle(batch), [0.3, 0.0, 3.0], atol=1e-12)
    R = torch.from_numpy(_rodrigues([0.2, 1.0, -0.4], 0.7)).requires_grad_()
    assert torch.autograd.gradcheck(rotation_angle, (R,))


def test_rotation_vector_is_the_log_map():
    v = np.array([0.3, -1.2, 0.5])
    np.testing.assert_allclose(rotation_vector(_rodrigues(v, np.linalg.norm(v))), v, atol=1e-12)
    assert rotation_vector(np.stack([np.eye(3)] * 2)).shape == (2, 3)


def test_pose_matrix_and_relative_pose_use_it():
    R, t = _rodrigues([0, 1, 0], 0.4), np.array([1.0, -2.0, 3.0])
    T = pose_matrix(R, t)
    assert T.dtype == np.float64 and np.array_equal(T[:3, :3], R) and np.array_equal(T[:3, 3], t)
    assert np.array_equal(T[3], [0, 0, 0, 1])
    X0 = np.array([0.5, 0.1, 4.0])
    np.testing.assert_allclose((T @ np.r_[X0, 1.0])[:3], R @ X0 + t)  # X1 = R X0 + t
    assert np.array_equal(pose_matrix(R, t[:, None]), T)  # a (3,1) column is a (3,) translation
    failed = RelativePose.failure("no parallax", num_matches=7, method="magsac")
    assert not failed.ok and failed.reason == "no parallax" and failed.inliers.shape == (7,)
    assert not failed.inliers.any() and np.array_equal(failed.T_0to1, np.eye(4))


def test_rotation_module_does_not_import_torch():
    code = "import sys, coffee.geometry.rotation, coffee.data.generate; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False", "the data engine would import torch in every render worker"
