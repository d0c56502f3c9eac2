"""Sparse 2-D convolutions in pure PyTorch: submanifold, strided (down-sampling) and transposed.

Each conv gathers input rows with ``index_select`` (whose backward is a fast ``index_add_``), does one
matmul per kernel offset and scatters with ``index_add_``. Under ``torch.autocast`` the matmuls run in the
autocast dtype and the output takes it, as ``F.conv2d`` would.

Dense equivalences (``dense`` = ``x.dense()``, ``p`` the padding, read at the output's active sites):

* ``submanifold_conv2d(x, w, b)`` == ``F.conv2d(dense, w, b, padding=k // 2)``.
* ``sparse_conv2d(x, w, b, stride=s, padding=p)`` == ``F.conv2d(F.pad(dense, (p, p + e, p, p + e)), w, b,
  stride=s)[..., :ceil(H / s), :ceil(W / s)]`` with ``e`` large enough for the padded input to cover the
  ``ceil(H / s)`` output rows (``e = 0`` when ``s`` divides ``H`` and ``k = s``). Output sites are the set of
  ``floor(site / s)`` of the active input sites, in sorted (batch, y, x) order.
* ``sparse_conv_transpose2d(x, target, w, b, stride=s, padding=p)`` ==
  ``F.conv_transpose2d(dense, w, b, stride=s)[..., p:p + H, p:p + W]`` read at ``target``'s sites (zero
  padded when the transposed output is shorter): exactly the adjoint of the strided conv from ``target``.
"""

from __future__ import annotations

import math

import torch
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

__all__ = [
    "SparseConv2d",
    "SparseConvTranspose2d",
    "SubmanifoldConv2d",
    "sparse_conv2d",
    "sparse_conv_transpose2d",
    "submanifold_conv2d",
]


def _check_input(x: SparseTensor, channels: int, name: str) -> None:
    if not isinstance(x, SparseTensor):
        raise TypeError(f"{name} expects a SparseTensor, got {type(x).__name__}")
    if x.num_channels != channels:
        raise ValueError(
            f"{name} expects {channels} input channels, got feats of shape {tuple(x.feats.shape)}"
        )


def _check_weight(weight: torch.Tensor, name: str) -> tuple[int, int]:
    if not isinstance(weight, torch.Tensor) or weight.dim() != 4:
        raise ValueError(f"{name}: weight must be a 4-D tensor (kernel dims last)")
    return int(weight.shape[2]), int(weight.shape[3])


def _apply_taps(
    feats: torch.Tensor,
    taps: torch.Tensor,
    src: torch.Tensor,
    dst: torch.Tensor,
    segments: tuple[tuple[int, int], ...],
    num_out: int,
    identity: int | None,
) -> torch.Tensor:
    """``out[dst] += feats[src] @ taps[k]`` per offset group; ``taps`` is (K, Cin, Cout)."""
    if identity is not None:
        out = feats @ taps[identity]  # the centre tap of a submanifold conv maps every row onto itself
    else:
        # The matmul on zero rows only fixes the output dtype (the autocast one, if any).
        out = (feats[:0] @ taps[0]).new_zeros(num_out, taps.shape[2])
    if segments:
        gathered = feats.index_select(0, src)
        parts, start = [], 0
        for k, count in segments:
            parts.append(gathered[start : start + count] @ taps[k])
            start += count
        out.index_add_(0, dst, torch.cat(parts) if len(parts) > 1 else parts[0])
    return out


def _add_bias(out: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    return out if bias is None else out + bias.to(out.dtype)


def submanifold_conv2d(
    x: SparseTensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None = None,
    dilation: int = 1,
    kernel_map: KernelMap | None = None,
) -> SparseTensor:
    """Submanifold sparse conv (Graham et al. 2018): output sites = input sites, rows in input order.

    Args:
        x: (N, Cin) sparse input.
        weight: (Cout, Cin, kH, kW), ``nn.Conv2d``'s layout.
        bias: (Cout,) or None.
        dilation: spacing of the kernel taps.
        kernel_map: a shared map; checked against this conv (kind, kernel size, dilation, coordinate set).
            Default: the cached map of ``x``'s coordinate set.

    Returns:
        (N, Cout) SparseTensor over ``x``'s sites, equal to ``F.conv2d(x.dense(), weight, bias,
        padding=dilation * (k // 2), dilation=dilation)`` read there.
    """
    ks = _check_weight(weight, "submanifold_conv2d")
    _check_input(x, weight.shape[1], "submanifold_conv2d")
    pad = (dilation * (ks[0] // 2), dilation * (ks[1] // 2))
    if kernel_map is None:
        kernel_map = submanifold_kernel_map(x, ks, dilation)
    kernel_map.check(
        kind="submanifold", kernel_size=ks, stride=1, dilation=dilation, padding=pad, in_set=x.set_id,
        layer=f"submanifold_conv2d(kernel_size={ks}, dilation={dilation})",
    )  # fmt: skip
    taps = weight.permute(2, 3, 1, 0).reshape(ks[0] * ks[1], weight.shape[1], weight.shape[0])
    out = _apply_taps(
        x.feats, taps, kernel_map.in_idx, kernel_map.out_idx, kernel_map.segments, x.num_sites,
        kernel_map.identity_offset,
    )  # fmt: skip
    return x.replace_feats(_add_bias(out, bias))


def sparse_conv2d(
    x: SparseTensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None = None,
    stride: int = 2,
    padding: int | tuple[int, int] | None = None,
    dilation: int = 1,
    kernel_map: KernelMap | None = None,
) -> SparseTensor:
    """Strided sparse conv: output sites = ``{floor(site / stride)}`` of the active input sites.

    Args:
        x: (N, Cin) sparse input.
        weight: (Cout, Cin, kH, kW), ``nn.Conv2d``'s layout.
        bias: (Cout,) or None.
        stride: the down-sampling factor s.
        padding: p; default ``default_padding(k, s, d)``. Output ``o`` reads input ``o * s + k * d - p``.
        dilation: spacing of the kernel taps.
        kernel_map: a shared map; checked against this conv. Default: the cached one.

    Returns:
        (M, Cout) SparseTensor on the ``ceil(H / s), ceil(W / s)`` grid, rows in sorted (batch, y, x)
        order; see the module docstring for the dense equivalence.
    """
    ks = _check_weight(weight, "sparse_conv2d")
    _check_input(x, weight.shape[1], "sparse_conv2d")
    pad = _pair(padding, "padding") if padding is not None else default_padding(ks, stride, dilation)
    coarse = downsample(x, stride)
    if kernel_map is None:
        kernel_map, coarse = strided_kernel_map(x, ks, stride, pad, dilation)
    kernel_map.check(
        kind="strided", kernel_size=ks, stride=stride, dilation=dilation, padding=pad, in_set=x.set_id,
        out_set=coarse.set_id, layer=f"sparse_conv2d(kernel_size={ks}, stride={stride})",
    )  # fmt: skip
    taps = weight.permute(2, 3, 1, 0).reshape(ks[0] * ks[1], weight.shape[1], weight.shape[0])
    out = _apply_taps(
        x.feats, taps, kernel_map.in_idx, kernel_map.out_idx, kernel_map.segments, coarse.num_sites, None
    )
    return coarse.replace_feats(_add_bias(out, bias))


def sparse_conv_transpose2d(
    x: SparseTensor,
    target: SparseTensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None = None,
    stride: int = 2,
    padding: int | tuple[int, int] | None = None,
    dilation: int = 1,
    kernel_map: KernelMap | None = None,
) -> SparseTensor:
    """Transposed sparse conv that restores exactly the sites of ``target``.

    It is the adjoint of ``sparse_conv2d(target, ..., stride, padding)``: fine site ``j`` receives coarse
    site ``o`` through offset ``k`` iff ``j = o * s + k * d - p``. ``x`` is normally the output of a strided
    layer over ``target`` (the cached map is then shared); any set on the coarse grid works.

    Args:
        x: (M, Cin) coarse sparse input, on the ``ceil(H / s), ceil(W / s)`` grid of ``target``.
        target: the fine tensor whose sites (and row order) the output takes; its feats are not used.
        weight: (Cin, Cout, kH, kW), ``nn.ConvTranspose2d``'s layout.
        bias: (Cout,) or None.
        stride: the up-sampling factor s.
        padding: p; default ``default_padding(k, s, d)``.
        dilation: spacing of the kernel taps.
        kernel_map: a shared strided map from ``target`` to ``x``; checked.

    Returns:
        (N, Cout) SparseTensor over ``target``'s sites.
    """
    ks = _check_weight(weight, "sparse_conv_transpose2d")
    _check_input(x, weight.shape[0], "sparse_conv_transpose2d")
    if not isinstance(target, SparseTensor):
        raise TypeError(
            f"sparse_conv_transpose2d: target must be a SparseTensor, got {type(target).__name__}"
        )
    pad = _pair(padding, "padding") if padding is not None else default_padding(ks, stride, dilation)
    if kernel_map is None:
        kernel_map, _ = strided_kernel_map(target, ks, stride, pad, dilation, coarse=x)
    kernel_map.check(
        kind="strided", kernel_size=ks, stride=stride, dilation=dilation, padding=pad, in_set=target.set_id,
        out_set=x.set_id, layer=f"sparse_conv_transpose2d(kernel_size={ks}, stride={stride})",
    )  # fmt: skip
    taps = weight.permute(2, 3, 0, 1).reshape(ks[0] * ks[1], weight.shape[0], weight.shape[1])
    out = _apply_taps(
        x.feats, taps, kernel_map.out_idx, kernel_map.in_idx, kernel_map.segments, target.num_sites, None
    )
    return target.replace_feats(_add_bias(out, bias))


class _SparseConvBase(nn.Module):
    """Parameters and ``nn.Conv2d``'s initialisation, shared by the three convs."""

    def __init__(self, weight_shape: tuple[int, ...], out_channels: int, bias: bool) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(weight_shape))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        if self.bias is not None:
            fan_in, _ = nn.init._calculate_fan_in_and_fan_out(self.weight)
            bound = 1 / math.sqrt(fan_in) if fan_in > 0 else 0
            nn.init.uniform_(self.bias, -bound, bound)


class SubmanifoldConv2d(_SparseConvBase):
    """Module twin of :func:`submanifold_conv2d`.

    Args:
        in_channels: Cin.
        out_channels: Cout.
        kernel_size: k or (kH, kW).
        bias: learn a (Cout,) bias.
        dilation: spacing of the kernel taps.

    Shape:
        ``forward(x (N, Cin), kernel_map=None) -> (N, Cout)`` over the same sites, rows in x's order;
        ``.weight`` is (Cout, Cin, kH, kW) as in ``nn.Conv2d``.
    """

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int | tuple[int, int], bias: bool = True,
        dilation: int = 1,
    ) -> None:  # fmt: skip
        self.kernel_size = _pair(kernel_size, "kernel_size")
        self.dilation = int(dilation)
        super().__init__((out_channels, in_channels, *self.kernel_size), out_channels, bias)

    def forward(self, x: SparseTensor, kernel_map: KernelMap | None = None) -> SparseTensor:
        return submanifold_conv2d(x, self.weight, self.bias, self.dilation, kernel_map)

    def extra_repr(self) -> str:
        return (
            f"{self.weight.shape[1]}, {self.weight.shape[0]}, kernel_size={self.kernel_size}, "
            f"dilation={self.dilation}, bias={self.bias is not None}"
        )


class SparseConv2d(_SparseConvBase):
    """Module twin of :func:`sparse_conv2d` (strided, down-sampling).

    Args:
        in_channels: Cin.
        out_channels: Cout.
        kernel_size: k or (kH, kW).
        stride: the down-sampling factor.
        padding: default ``default_padding(k, s, d)``.
        dilation: spacing of the kernel taps.
        bias: learn a (Cout,) bias.

    Shape:
        ``forward(x (N, Cin), kernel_map=None) -> (M, Cout)`` on the coarse set ``{floor(site / s)}``.
    """

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int | tuple[int, int], stride: int = 2,
        padding: int | tuple[int, int] | None = None, dilation: int = 1, bias: bool = True,
    ) -> None:  # fmt: skip
        self.kernel_size = _pair(kernel_size, "kernel_size")
        self.stride = int(stride)
        self.dilation = int(dilation)
        self.padding = (
            _pair(padding, "padding") if padding is not None
            else default_padding(self.kernel_size, self.stride, self.dilation)
        )  # fmt: skip
        super().__init__((out_channels, in_channels, *self.kernel_size), out_channels, bias)

    def forward(self, x: SparseTensor, kernel_map: KernelMap | None = None) -> SparseTensor:
        return sparse_conv2d(x, self.weight, self.bias, self.stride, self.padding, self.dilation, kernel_map)

    def extra_repr(self) -> str:
        return (
            f"{self.weight.shape[1]}, {self.weight.shape[0]}, kernel_size={self.kernel_size}, "
            f"stride={self.stride}, padding={self.padding}, dilation={self.dilation}"
        )


class SparseConvTranspose2d(_SparseConvBase):
    """Module twin of :func:`sparse_conv_transpose2d`: up-samples back onto a given fine set.

    Args:
        in_channels: Cin.
        out_channels: Cout.
        kernel_size: k or (kH, kW).
        stride: the up-sampling factor.
        padding: default ``default_padding(k, s, d)``.
        dilation: spacing of the kernel taps.
        bias: learn a (Cout,) bias.

    Shape:
        ``forward(x (M, Cin), target (N, *), kernel_map=None) -> (N, Cout)`` over ``target``'s sites;
        ``.weight`` is (Cin, Cout, kH, kW) as in ``nn.ConvTranspose2d``.
    """

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int | tuple[int, int], stride: int = 2,
        padding: int | tuple[int, int] | None = None, dilation: int = 1, bias: bool = True,
    ) -> None:  # fmt: skip
        self.kernel_size = _pair(kernel_size, "kernel_size")
        self.stride = int(stride)
        self.dilation = int(dilation)
        self.padding = (
            _pair(padding, "padding") if padding is not None
            else default_padding(self.kernel_size, self.stride, self.dilation)
        )  # fmt: skip
        super().__init__((in_channels, out_channels, *self.kernel_size), out_channels, bias)

    def forward(
        self, x: SparseTensor, target: SparseTensor, kernel_map: KernelMap | None = None
    ) -> SparseTensor:
        return sparse_conv_transpose2d(
            x, target, self.weight, self.bias, self.stride, self.padding, self.dilation, kernel_map
        )

    def extra_repr(self) -> str:
        return (
            f"{self.weight.shape[0]}, {self.weight.shape[1]}, kernel_size={self.kernel_size}, "
            f"stride={self.stride}, padding={self.padding}, dilation={self.dilation}"
        )
