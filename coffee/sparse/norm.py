"""Normalisation over active sites only: batch norm (all sites of the batch) and instance norm (per image).

Inactive sites are not zeros to be averaged in: they do not exist, so the statistics run over the rows of
``feats``. A dense reference is the same formula over the masked pixels of ``x.dense()``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from coffee.sparse.tensor import SparseTensor

__all__ = ["SparseBatchNorm", "SparseInstanceNorm", "sparse_batch_norm", "sparse_instance_norm"]


def _check(x: SparseTensor, channels: int, name: str) -> None:
    if not isinstance(x, SparseTensor):
        raise TypeError(f"{name} expects a SparseTensor, got {type(x).__name__}")
    if x.num_channels != channels:
        raise ValueError(f"{name} expects {channels} channels, got feats of shape {tuple(x.feats.shape)}")


def sparse_batch_norm(
    x: SparseTensor,
    running_mean: torch.Tensor | None,
    running_var: torch.Tensor | None,
    weight: torch.Tensor | None = None,
    bias: torch.Tensor | None = None,
    training: bool = False,
    momentum: float = 0.1,
    eps: float = 1e-5,
) -> SparseTensor:
    """Batch norm of (N, C) feats over all active sites of the batch (``F.batch_norm`` semantics).

    With fewer than two sites in training, the batch statistics are used (the output is ``bias``) and the
    running statistics are left alone, where ``F.batch_norm`` would raise.
    """
    feats = x.feats
    if training and feats.shape[0] < 2:
        if feats.shape[0] == 0:
            return x
        out = (feats - feats.mean(0)) * torch.rsqrt(feats.new_full((feats.shape[1],), eps))
        if weight is not None:
            out = out * weight.to(out.dtype)
        if bias is not None:
            out = out + bias.to(out.dtype)
        return x.replace_feats(out)
    if feats.shape[0] == 0:
        return x
    out = F.batch_norm(feats, running_mean, running_var, weight, bias, training, momentum, eps)
    return x.replace_feats(out)


class SparseBatchNorm(nn.BatchNorm1d):
    """Module twin of :func:`sparse_batch_norm`; parameters and buffers as ``nn.BatchNorm1d(num_features)``.

    Shape:
        ``forward(x (N, C)) -> (N, C)`` over the same sites.
    """

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        _check(x, self.num_features, "SparseBatchNorm")
        if self.training and self.track_running_stats and x.num_sites >= 2:
            self.num_batches_tracked.add_(1)
        momentum = 0.0 if self.momentum is None else self.momentum
        if self.training and self.track_running_stats and self.momentum is None:
            momentum = 1.0 / float(self.num_batches_tracked)
        use_batch = self.training or not self.track_running_stats
        return sparse_batch_norm(
            x,
            self.running_mean if not self.training or self.track_running_stats else None,
            self.running_var if not self.training or self.track_running_stats else None,
            self.weight,
            self.bias,
            use_batch,
            momentum,
            self.eps,
        )


def sparse_instance_norm(
    x: SparseTensor, weight: torch.Tensor | None = None, bias: torch.Tensor | None = None, eps: float = 1e-5
) -> SparseTensor:
    """Instance norm: each image's channels normalised over that image's active sites (biased variance).

    Statistics are computed in float32 at least (then cast back), so that autocast's half types do not
    lose the mean.

    Args:
        x: (N, C) sparse input.
        weight: (C,) scale or None.
        bias: (C,) shift or None.
        eps: added to the variance.

    Returns:
        (N, C) over the same sites.
    """
    feats = x.feats
    if feats.shape[0] == 0:
        return x
    work = feats.float() if feats.dtype in (torch.float16, torch.bfloat16) else feats
    b = x.coords[:, 0]
    nb = max(x.batch_size, int(b.max()) + 1)
    count = torch.bincount(b, minlength=nb).clamp_(min=1).to(work.dtype)[:, None]
    mean = work.new_zeros(nb, work.shape[1]).index_add_(0, b, work) / count
    centred = work - mean.index_select(0, b)
    var = work.new_zeros(nb, work.shape[1]).index_add_(0, b, centred * centred) / count
    out = centred * torch.rsqrt(var + eps).index_select(0, b)
    if weight is not None:
        out = out * weight.to(out.dtype)
    if bias is not None:
        out = out + bias.to(out.dtype)
    return x.replace_feats(out.to(feats.dtype))


class SparseInstanceNorm(nn.Module):
    """Module twin of :func:`sparse_instance_norm`.

    Args:
        num_features: C.
        eps: added to the variance.
        affine: learn a (C,) scale and shift.

    Shape:
        ``forward(x (N, C)) -> (N, C)`` over the same sites.
    """

    def __init__(self, num_features: int, eps: float = 1e-5, affine: bool = True) -> None:
        super().__init__()
        self.num_features = int(num_features)
        self.eps = float(eps)
        self.weight = nn.Parameter(torch.ones(num_features)) if affine else None
        self.bias = nn.Parameter(torch.zeros(num_features)) if affine else None

    def forward(self, x: SparseTensor) -> SparseTensor:
        _check(x, self.num_features, "SparseInstanceNorm")
        return sparse_instance_norm(x, self.weight, self.bias, self.eps)

    def extra_repr(self) -> str:
        return f"{self.num_features}, eps={self.eps}, affine={self.weight is not None}"
