"""Boundary checks shared by every layer: clear messages instead of a crash deep inside torch.

Kornia's ``KORNIA_CHECK_SHAPE`` idea: a layer states the shape it expects with letters for free dimensions
and numbers for fixed ones, and the check names the argument and what it got.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["check_finite", "check_same_batch", "check_shape"]


def check_shape(x: torch.Tensor, shape: Sequence[str], name: str = "input") -> None:
    """Raise ``ValueError`` unless ``x`` has ``len(shape)`` dims and every numeric entry matches.

    Args:
        x: the tensor to check.
        shape: e.g. ``["B", "1", "H", "W"]``; letters are free, digits are required sizes.
        name: the argument's name, used in the message.
    """
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() != len(shape):
        raise ValueError(f"{name} must have shape ({', '.join(shape)}), got {tuple(x.shape)}")
    for size, want in zip(x.shape, shape):
        if want.isdigit() and size != int(want):
            raise ValueError(f"{name} must have shape ({', '.join(shape)}), got {tuple(x.shape)}")


def check_finite(x: torch.Tensor, name: str = "input") -> None:
    """Raise ``ValueError`` if ``x`` holds NaN or infinity."""
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or infinite values")


def check_same_batch(*named: tuple[str, torch.Tensor]) -> int:
    """Raise ``ValueError`` unless all tensors share their first dimension; return it."""
    sizes = {name: int(t.shape[0]) for name, t in named}
    if len(set(sizes.values())) > 1:
        raise ValueError(f"batch sizes differ: {sizes}")
    return next(iter(sizes.values()))
