"""coffee.checks: the shape checks and the one numpy <-> torch coercion (as_numpy / as_tensor)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from coffee.checks import as_numpy, as_tensor, check_finite, check_shape


def test_as_numpy_of_tensors_arrays_and_lists():
    t = torch.arange(6.0, requires_grad=True).reshape(2, 3)
    a = as_numpy(t)  # detached, no error about grad
    assert isinstance(a, np.ndarray) and a.dtype == np.float32 and a.shape == (2, 3)
    assert as_numpy(t, np.float64).dtype == np.float64
    bf16 = as_numpy(torch.tensor([1.5, -2.0], dtype=torch.bfloat16), np.float64)  # numpy has no bfloat16
    assert bf16.tolist() == [1.5, -2.0]
    assert as_numpy([[1, 0], [0, 1]], bool).dtype == bool
    x = np.zeros((4, 2))
    assert as_numpy(x) is x  # no copy where none is needed


def test_as_numpy_checks_shape_and_finiteness_with_the_argument_name():
    with pytest.raises(ValueError, match=r"kpts0 must have shape \(N, 2\), got \(5, 3\)"):
        as_numpy(np.zeros((5, 3)), shape=["N", "2"], name="kpts0")
    with pytest.raises(ValueError, match=r"K must have shape \(3, 3\), got \(3,\)"):
        as_numpy(torch.zeros(3), shape=["3", "3"], name="K")
    with pytest.raises(ValueError, match="sun contains NaN or infinite values"):
        as_numpy([0.0, np.nan, 1.0], finite=True, name="sun")
    with pytest.raises(ValueError, match="infinite"):
        as_numpy(torch.tensor([np.inf]), finite=True)
    as_numpy([np.nan])  # without finite=True NaN passes: pose estimation reports it as data


def test_as_tensor_dtype_device_shape_and_finiteness():
    t = as_tensor(np.eye(3), torch.float32, "cpu", shape=["3", "3"], name="K")
    assert t.dtype == torch.float32 and t.device.type == "cpu" and torch.equal(t, torch.eye(3))
    same = torch.ones(2, dtype=torch.float64)
    assert as_tensor(same) is same  # no copy when dtype and device already fit
    assert as_tensor([np.zeros(2), np.ones(2)]).shape == (2, 2)  # a list of arrays, in one go
    with pytest.raises(ValueError, match=r"sun must have shape \(3\), got \(4,\)"):
        as_tensor(np.zeros(4), shape=["3"], name="sun")
    with pytest.raises(ValueError, match="image contains NaN"):
        as_tensor(np.array([[np.nan]]), finite=True, name="image")
    flipped = np.arange(12.0).reshape(3, 4)[::-1, ::-2]  # negative strides, which torch refuses
    assert torch.equal(as_tensor(flipped), torch.from_numpy(flipped.copy()))


def test_check_shape_message_and_type():
    with pytest.raises(ValueError, match=r"image must have shape \(B, 1, H, W\), got \(2, 3, 8, 8\)"):
        check_shape(torch.zeros(2, 3, 8, 8), ["B", "1", "H", "W"], "image")
    with pytest.raises(TypeError, match=r"must be a torch\.Tensor"):
        check_shape(np.zeros((1, 1, 8, 8)), ["B", "1", "H", "W"])


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_check_finite_finds_one_bad_entry_and_passes_sums_that_overflow(bad):
    big = torch.full((64, 64), 3e38)  # every entry finite, their sum not: must pass
    check_finite(big, "big")
    check_finite(torch.zeros(0), "empty")
    x = torch.rand(3, 50, 50, requires_grad=True)
    check_finite(x, "x")
    for t in (x.detach().clone(), big.clone()):
        t.view(-1)[137] = bad
        with pytest.raises(ValueError, match="frame contains NaN or infinite"):
            check_finite(t, "frame")


def test_check_count_takes_whole_numbers_of_at_least_its_floor():
    from coffee.checks import check_count

    assert check_count(3, "n") == 3 and check_count(5.0, "n", 5) == 5
    assert isinstance(check_count(np.int64(7), "n"), int)
    for bad in (0, -2, 2.5, math.nan, math.inf, True, "3", None):
        with pytest.raises(ValueError, match="n must be a whole number of at least 1"):
            check_count(bad, "n")
    with pytest.raises(ValueError, match="at least 5, got 4"):
        check_count(4, "n", 5)
