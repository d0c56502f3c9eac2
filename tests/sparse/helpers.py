"""Random sparse inputs and dense references for the sparse layer tests."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from coffee.sparse import SparseTensor


def random_sparse(
    batch: int,
    channels: int,
    height: int,
    width: int,
    density: float = 0.3,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
    shuffle: bool = True,
    requires_grad: bool = True,
) -> SparseTensor:
    """Random active sites (the four corners of every image always active), rows in random order."""
    mask = torch.rand(batch, height, width, device=device) < density
    mask[:, 0, 0] = mask[:, -1, -1] = mask[:, 0, -1] = mask[:, -1, 0] = True
    coords = mask.nonzero()
    if shuffle:
        coords = coords[torch.randperm(coords.shape[0], device=device)]
    feats = torch.randn(coords.shape[0], channels, dtype=dtype, device=device, requires_grad=requires_grad)
    return SparseTensor(coords, feats, (height, width), batch_size=batch)


def read_at(dense: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """(B,C,H,W) dense values at (N,3) sites -> (N,C)."""
    return dense[coords[:, 0], :, coords[:, 1], coords[:, 2]]


def dense_strided_conv(
    dense: torch.Tensor, weight, bias, stride: int, padding: tuple[int, int], dilation: int = 1
) -> torch.Tensor:
    """Strided conv on the ceil(H/s) x ceil(W/s) output grid: pad p in front, enough zeros behind."""
    h, w = dense.shape[-2:]
    hc, wc = -(-h // stride), -(-w // stride)
    ext_h = dilation * (weight.shape[2] - 1) + 1
    ext_w = dilation * (weight.shape[3] - 1) + 1
    back_h = max(0, (hc - 1) * stride + ext_h - h - padding[0])
    back_w = max(0, (wc - 1) * stride + ext_w - w - padding[1])
    padded = F.pad(dense, (padding[1], back_w, padding[0], back_h))
    return F.conv2d(padded, weight, bias, stride=stride, dilation=dilation)[..., :hc, :wc]


def dense_transposed_conv(
    dense: torch.Tensor, weight, bias, stride: int, padding: tuple[int, int], out_shape: tuple[int, int],
    dilation: int = 1,
) -> torch.Tensor:  # fmt: skip
    """Full transposed conv, cropped by the padding to ``out_shape`` (zero padded when shorter)."""
    full = F.conv_transpose2d(dense, weight, None, stride=stride, dilation=dilation)
    h, w = out_shape
    full = F.pad(
        full, (0, max(0, padding[1] + w - full.shape[-1]), 0, max(0, padding[0] + h - full.shape[-2]))
    )
    out = full[..., padding[0] : padding[0] + h, padding[1] : padding[1] + w]
    return out if bias is None else out + bias[None, :, None, None]


def grads(out: torch.Tensor, upstream: torch.Tensor, inputs: list[torch.Tensor]) -> list[torch.Tensor]:
    return list(torch.autograd.grad((out * upstream).sum(), inputs, allow_unused=True, retain_graph=True))
