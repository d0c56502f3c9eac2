"""Max pooling over active sites and the point-wise ReLU.

Max pooling takes the maximum over the active inputs under the window only (inactive sites are absent,
not zeros): with stride 1 it is submanifold (output sites = input sites), with stride s > 1 the output
sites are ``{floor(site / s)}`` as for :func:`coffee.sparse.sparse_conv2d`. Dense reference: set inactive
pixels to ``-inf``, ``F.max_pool2d`` (padding ``-inf`` to a ``ceil(H / s)`` output), read at the output sites.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from coffee.sparse.kernel_map import (
    KernelMap,
    _pair,
    default_padding,
    downsample,
    strided_kernel_map,
    submanifold_kernel_map,
)
from coffee.sparse.tensor import SparseTensor

__all__ = ["SparseMaxPool2d", "SparseReLU", "sparse_max_pool2d", "sparse_relu"]


def sparse_max_pool2d(
    x: SparseTensor,
    kernel_size: int | tuple[int, int],
    stride: int | None = None,
    padding: int | tuple[int, int] | None = None,
    dilation: int = 1,
    kernel_map: KernelMap | None = None,
) -> SparseTensor:
    """Max over the active sites under each window.

    Args:
        x: (N, C) sparse input.
        kernel_size: k or (kH, kW).
        stride: default ``kernel_size`` (first entry); 1 gives a submanifold pool.
        padding: for stride > 1, default ``default_padding(k, s, d)``; for stride 1 it is ``d * (k // 2)``.
        dilation: spacing of the window taps.
        kernel_map: a shared map; checked.

    Returns:
        (M, C) SparseTensor; M = N (same rows) for stride 1, else the coarse set in sorted order.
    """
    if not isinstance(x, SparseTensor):
        raise TypeError(f"sparse_max_pool2d expects a SparseTensor, got {type(x).__name__}")
    ks = _pair(kernel_size, "kernel_size")
    stride = ks[0] if stride is None else int(stride)
    name = f"sparse_max_pool2d(kernel_size={ks}, stride={stride})"
    if stride == 1:
        pad = (dilation * (ks[0] // 2), dilation * (ks[1] // 2))
        if padding is not None and _pair(padding, "padding") != pad:
            raise ValueError(f"{name}: a stride-1 (submanifold) pool uses padding {pad}, got {padding}")
        out_set = x
        if kernel_map is None:
            kernel_map = submanifold_kernel_map(x, ks, dilation)
        kind = "submanifold"
    else:
        pad = _pair(padding, "padding") if padding is not None else default_padding(ks, stride, dilation)
        out_set = downsample(x, stride)
        if kernel_map is None:
            kernel_map, out_set = strided_kernel_map(x, ks, stride, pad, dilation)
        kind = "strided"
    kernel_map.check(
        kind=kind, kernel_size=ks, stride=stride, dilation=dilation, padding=pad, in_set=x.set_id,
        out_set=out_set.set_id, layer=name,
    )  # fmt: skip
    src, dst = kernel_map.in_idx, kernel_map.out_idx
    if kernel_map.identity_offset is not None:
        rows = torch.arange(x.num_sites, device=src.device)
        src, dst = torch.cat([rows, src]), torch.cat([rows, dst])
    feats = x.feats
    index = dst[:, None].expand(-1, feats.shape[1])
    # Base zeros are not compared (include_self=False): a window with no active input would stay 0.
    out = feats.new_zeros(out_set.num_sites, feats.shape[1]).scatter_reduce(
        0, index, feats.index_select(0, src), "amax", include_self=False
    )
    return out_set.replace_feats(out)


class SparseMaxPool2d(nn.Module):
    """Module twin of :func:`sparse_max_pool2d`.

    Shape:
        ``forward(x (N, C), kernel_map=None) -> (M, C)``.
    """

    def __init__(
        self,
        kernel_size: int | tuple[int, int],
        stride: int | None = None,
        padding: int | tuple[int, int] | None = None,
        dilation: int = 1,
    ) -> None:
        super().__init__()
        self.kernel_size = _pair(kernel_size, "kernel_size")
        self.stride = self.kernel_size[0] if stride is None else int(stride)
        self.padding = padding
        self.dilation = int(dilation)

    def forward(self, x: SparseTensor, kernel_map: KernelMap | None = None) -> SparseTensor:
        return sparse_max_pool2d(x, self.kernel_size, self.stride, self.padding, self.dilation, kernel_map)

    def extra_repr(self) -> str:
        return f"kernel_size={self.kernel_size}, stride={self.stride}, padding={self.padding}"


def sparse_relu(x: SparseTensor) -> SparseTensor:
    """ReLU of the active sites' features (inactive sites stay absent)."""
    return x.replace_feats(F.relu(x.feats))


class SparseReLU(nn.Module):
    """Module twin of :func:`sparse_relu`. Shape: ``(N, C) -> (N, C)``."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        return sparse_relu(x)
