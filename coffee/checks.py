"""Boundary checks and conversions shared by every layer: clear messages instead of a crash deep inside.

Kornia's ``KORNIA_CHECK_SHAPE`` idea: a layer states the shape it expects with letters for free dimensions
and numbers for fixed ones, and the check names the argument and what it got. :func:`as_numpy` and
:func:`as_tensor` are the one place where tensors, arrays and lists cross between numpy and torch, with
the same optional shape and finiteness checks.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

__all__ = ["as_numpy", "as_tensor", "check_finite", "check_same_batch", "check_shape"]


def _check_dims(got: tuple[int, ...], shape: Sequence[str], name: str) -> None:
    if len(got) != len(shape) or any(w.isdigit() and g != int(w) for g, w in zip(got, shape)):
        raise ValueError(f"{name} must have shape ({', '.join(shape)}), got {got}")


def check_shape(x: torch.Tensor, shape: Sequence[str], name: str = "input") -> None:
    """Raise ``ValueError`` unless ``x`` has ``len(shape)`` dims and every numeric entry matches.

    Args:
        x: the tensor to check.
        shape: e.g. ``["B", "1", "H", "W"]``; letters are free, digits are required sizes.
        name: the argument's name, used in the message.
    """
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    _check_dims(tuple(x.shape), shape, name)


def as_numpy(
    x: Any,
    dtype: np.dtype | type | None = None,
    *,
    shape: Sequence[str] | None = None,
    finite: bool = False,
    name: str = "input",
) -> np.ndarray:
    """A numpy array of a tensor (detached, copied to the CPU), an array, a list or a scalar.

    Args:
        x: the value; a tensor of a dtype numpy lacks (bfloat16) is widened to float32 first (exactly).
        dtype: the array's dtype; None keeps the input's.
        shape: optional spec as in :func:`check_shape` (e.g. ``["N", "2"]``).
        finite: raise on NaN or infinity.
        name: the argument's name, used in the messages.

    Returns:
        The array (no copy where ``np.asarray`` needs none).

    Raises:
        ValueError: a shape other than ``shape``, or a non-finite value with ``finite``.
    """
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu()
        x = (x.float() if x.dtype == torch.bfloat16 else x).numpy()
    a = np.asarray(x, dtype=dtype)
    if shape is not None:
        _check_dims(a.shape, shape, name)
    if finite and not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return a


def as_tensor(
    x: Any,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
    *,
    shape: Sequence[str] | None = None,
    finite: bool = False,
    name: str = "input",
) -> torch.Tensor:
    """A tensor of an array, a list, a scalar or a tensor, on ``device`` in ``dtype`` (no copy if it is).

    Args:
        x: the value (a list of arrays goes through one ``np.asarray``, not element by element).
        dtype, device: the tensor's; None keeps the input's (a new tensor: torch's default device).
        shape: optional spec as in :func:`check_shape` (e.g. ``["3", "3"]``).
        finite: raise on NaN or infinity.
        name: the argument's name, used in the messages.

    Raises:
        ValueError: a shape other than ``shape``, or a non-finite value with ``finite``.
    """
    if not isinstance(x, torch.Tensor):
        x = np.asarray(x)
        if any(step < 0 for step in x.strides):  # a flipped view (image[::-1]): torch refuses these
            x = x.copy()
    t = torch.as_tensor(x).to(device=device, dtype=dtype)
    if shape is not None:
        _check_dims(tuple(t.shape), shape, name)
    if finite:
        check_finite(t, name)
    return t


def check_finite(x: torch.Tensor, name: str = "input") -> None:
    """Raise ``ValueError`` if ``x`` holds NaN or infinity."""
    # A finite sum proves every entry finite (NaN and inf propagate) at a twentieth of the elementwise test's
    # cost on a large frame; only a sum that is not (an overflow, or a bad entry) needs the full test.
    if bool(torch.isfinite(x.detach().sum())):
        return
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or infinite values")


def check_same_batch(*named: tuple[str, torch.Tensor]) -> int:
    """Raise ``ValueError`` unless all tensors share their first dimension; return it."""
    sizes = {name: int(t.shape[0]) for name, t in named}
    if len(set(sizes.values())) > 1:
        raise ValueError(f"batch sizes differ: {sizes}")
    return next(iter(sizes.values()))


def check_count(value, name: str, least: int = 1) -> int:
    """``value`` as an int if it is a whole number of at least ``least``, else ``ValueError`` naming it."""
    try:
        whole = not isinstance(value, bool) and int(value) == value
    except (TypeError, ValueError, OverflowError):
        whole = False
    if not whole or value < least:
        raise ValueError(f"{name} must be a whole number of at least {least}, got {value!r}")
    return int(value)
