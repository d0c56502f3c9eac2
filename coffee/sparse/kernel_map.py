"""Kernel maps: which input site feeds which output site through which kernel offset.

A map is a list of (input row, output row) pairs grouped by kernel offset ``(ky, kx)`` in row-major order,
the same order as the last two dims of an ``nn.Conv2d`` weight. Neighbours are found by sorting int64
site keys once and ``searchsorted``-ing every shifted query (no hash table, no compiled extension).

The site rules, in the grid of each tensor (``p`` the padding, ``d`` the dilation, ``s`` the stride):

* submanifold: output sites = input sites; output ``o`` reads input ``o + (ky, kx) * d - p`` with
  ``p = d * (k // 2)``, exactly ``F.conv2d(dense, w, padding=p, dilation=d)`` read at the active sites.
* strided: output sites = the set of ``floor(site / s)`` over the active input sites (no new sites are
  generated around them); output ``o`` reads input ``o * s + (ky, kx) * d - p``.

Maps are cached per coordinate set under ``(kind, kernel size, stride, dilation, padding)`` and carry those
numbers plus the ids of the coordinate sets they were built on, so that a layer handed a shared map can
check that it fits instead of silently reading garbage (spconv's ``indice_key`` trap).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import torch

from coffee.sparse.tensor import SparseTensor

__all__ = ["KernelMap", "default_padding", "downsample", "strided_kernel_map", "submanifold_kernel_map"]


F = TypeVar("F", bound=Callable)


def _not_traced(fn: F) -> F:
    """``torch.compiler.disable(fn)``, made the first time ``torch.compile`` reaches ``fn``.

    Map building has data-dependent shapes, so compiled graphs must break around it. Disabling at import
    would import ``torch._dynamo`` (about 1.5 s) for every user, most of whom never compile.
    """
    disabled: list[Callable] = []

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if not torch.compiler.is_compiling():
            return fn(*args, **kwargs)
        if not disabled:
            disabled.append(torch.compiler.disable(fn))
        return disabled[0](*args, **kwargs)

    return wrapper  # type: ignore[return-value]


def _pair(v: int | tuple[int, int], name: str) -> tuple[int, int]:
    out = (int(v), int(v)) if isinstance(v, int) else tuple(int(a) for a in v)
    if len(out) != 2 or min(out) < 0:
        raise ValueError(f"{name} must be a non-negative int or a pair of them, got {v}")
    return out  # type: ignore[return-value]


def default_padding(kernel_size: tuple[int, int], stride: int, dilation: int = 1) -> tuple[int, int]:
    """Padding of a strided layer: centred as far as the window of output ``o`` still covers all of its
    children ``o * s ... o * s + s - 1`` (possible when ``d * (k - 1) + 1 >= s``).

    Gives 1 for k = 3, s = 2; 0 for k = s; 1 for k = 4, s = 2.
    """
    return tuple(max(0, min(dilation * (k - 1) // 2, dilation * (k - 1) - (stride - 1))) for k in kernel_size)


@dataclass(frozen=True, eq=False)
class KernelMap:
    """Gather/scatter pairs of one sparse convolution.

    Attributes:
        kind: ``"submanifold"`` or ``"strided"``.
        kernel_size: (kH, kW).
        stride: the stride (1 for submanifold).
        dilation: the dilation.
        padding: (pH, pW).
        in_set: ``set_id`` of the input coordinate set.
        out_set: ``set_id`` of the output coordinate set.
        num_in: number of input sites.
        num_out: number of output sites.
        in_idx: (M,) int64 input rows, grouped by kernel offset.
        out_idx: (M,) int64 output rows, same grouping.
        segments: ``(offset, count)`` per group in ``in_idx``: offset ``ky * kW + kx``.
        identity_offset: for submanifold maps, the offset whose pairs are ``(i, i)`` for every site; those
            pairs are left out of ``in_idx`` so a conv applies that tap as one plain matmul.
    """

    kind: str
    kernel_size: tuple[int, int]
    stride: int
    dilation: int
    padding: tuple[int, int]
    in_set: int
    out_set: int
    num_in: int
    num_out: int
    in_idx: torch.Tensor
    out_idx: torch.Tensor
    segments: tuple[tuple[int, int], ...]
    identity_offset: int | None

    @property
    def num_pairs(self) -> int:
        """All (input, output) pairs, identity pairs included."""
        return int(self.in_idx.numel()) + (self.num_out if self.identity_offset is not None else 0)

    def check(
        self,
        *,
        kind: str,
        kernel_size: tuple[int, int],
        stride: int,
        dilation: int,
        padding: tuple[int, int],
        in_set: int,
        out_set: int | None = None,
        layer: str = "layer",
    ) -> None:
        """Raise ``ValueError`` naming every field in which this map differs from what ``layer`` needs."""
        want = {
            "kind": kind,
            "kernel_size": tuple(kernel_size),
            "stride": int(stride),
            "dilation": int(dilation),
            "padding": tuple(padding),
        }
        got = {k: getattr(self, k) for k in want}
        bad = [f"{k}: map has {got[k]}, layer needs {want[k]}" for k in want if got[k] != want[k]]
        if self.in_set != in_set:
            bad.append("the map was built on another input coordinate set")
        if out_set is not None and self.out_set != out_set:
            bad.append("the map was built for another output coordinate set")
        if bad:
            raise ValueError(f"{layer} cannot use this kernel map: " + "; ".join(bad))


def _kernel_offsets(kernel_size: tuple[int, int], dilation: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """(K,) ky * d and kx * d for the K = kH * kW offsets in row-major order."""
    kh, kw = kernel_size
    ky = torch.arange(kh, device=device).repeat_interleave(kw) * dilation
    kx = torch.arange(kw, device=device).repeat(kh) * dilation
    return ky, kx


def _lookup(
    sorted_keys: torch.Tensor, query: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions of ``query`` keys in ``sorted_keys`` and whether they are there (and ``valid``)."""
    pos = torch.searchsorted(sorted_keys, query).clamp_(max=max(sorted_keys.numel() - 1, 0))
    return pos, valid & (sorted_keys[pos] == query)


def _group(found: torch.Tensor, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, tuple]:
    """Pairs from a (K, N) hit table: (row of N, position, segments by offset)."""
    k_idx, rows = found.nonzero(as_tuple=True)
    counts = torch.bincount(k_idx, minlength=found.shape[0]).tolist()
    segments = tuple((k, c) for k, c in enumerate(counts) if c > 0)
    return rows, pos[k_idx, rows], segments


@_not_traced
def submanifold_kernel_map(
    x: SparseTensor, kernel_size: int | tuple[int, int], dilation: int = 1
) -> KernelMap:
    """The (cached) map of a submanifold conv over ``x``'s sites: output sites = input sites.

    Args:
        x: the sparse tensor whose coordinate set is used.
        kernel_size: k or (kH, kW); even sizes are allowed (padding ``k // 2`` as in ``F.conv2d``).
        dilation: spacing of the kernel taps.

    Returns:
        A KernelMap with ``num_in == num_out == x.num_sites``.
    """
    ks = _pair(kernel_size, "kernel_size")
    if min(ks) < 1 or dilation < 1:
        raise ValueError(f"kernel_size and dilation must be >= 1, got {ks}, {dilation}")
    pad = (dilation * (ks[0] // 2), dilation * (ks[1] // 2))
    key = ("submanifold", ks, 1, int(dilation), pad)
    hit = x._cache.get(key)
    if hit is not None:
        return hit
    n = x.num_sites
    device = x.coords.device
    identity = (ks[0] // 2) * ks[1] + ks[1] // 2
    if n == 0:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        kmap = KernelMap(
            "submanifold", ks, 1, dilation, pad, x.set_id, x.set_id, 0, 0, empty, empty, (), identity
        )
    else:
        sorted_keys, perm = x.sorted_keys()
        h, w = x.spatial_shape
        ky, kx = _kernel_offsets(ks, dilation, device)
        b, y, xx = x.coords.unbind(1)
        qy = y[None] + (ky - pad[0])[:, None]  # (K, N)
        qx = xx[None] + (kx - pad[1])[:, None]
        # Bounds first: a shifted key would otherwise wrap into the next row or image.
        inside = (qy >= 0) & (qy < h) & (qx >= 0) & (qx < w)
        pos, found = _lookup(sorted_keys, (b[None] * h + qy) * w + qx, inside)
        found[identity] = False
        out_idx, pos_hit, segments = _group(found, pos)
        kmap = KernelMap(
            "submanifold",
            ks,
            1,
            dilation,
            pad,
            x.set_id,
            x.set_id,
            n,
            n,
            perm[pos_hit],
            out_idx,
            segments,
            identity,
        )
    x._cache[key] = kmap
    return kmap


@_not_traced
def downsample(x: SparseTensor, stride: int) -> SparseTensor:
    """The (cached) coarse coordinate set ``{floor(site / stride)}`` of ``x``, with zero-width feats.

    Rows come in sorted (batch, y, x) order, ``spatial_shape = ceil(H / stride), ceil(W / stride)`` and
    ``stride`` is multiplied. Every strided layer with this stride over ``x`` returns tensors over this one
    set, so the layers after it share its kernel maps.
    """
    stride = int(stride)
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    key = ("down", stride)
    hit = x._cache.get(key)
    if hit is not None:
        return hit
    h, w = x.spatial_shape
    hc, wc = -(-h // stride), -(-w // stride)
    b, y, xx = x.coords.unbind(1)
    coarse_keys = torch.unique((b * hc + torch.div(y, stride, rounding_mode="floor")) * wc + xx // stride)
    coords = torch.stack([coarse_keys // (hc * wc), (coarse_keys // wc) % hc, coarse_keys % wc], dim=1)
    out = SparseTensor(
        coords,
        x.feats.new_zeros(coords.shape[0], 0),
        (hc, wc),
        x.stride * stride,
        batch_size=x.batch_size,
        check=False,
    )
    # unique() returns sorted keys: seed the coarse set's own cache with them.
    out._cache["sorted"] = (coarse_keys, torch.arange(coarse_keys.numel(), device=coarse_keys.device))
    x._cache[key] = out
    return out


@_not_traced
def strided_kernel_map(
    x: SparseTensor,
    kernel_size: int | tuple[int, int],
    stride: int,
    padding: int | tuple[int, int] | None = None,
    dilation: int = 1,
    coarse: SparseTensor | None = None,
) -> tuple[KernelMap, SparseTensor]:
    """The map of a strided conv from ``x``'s sites to a coarse set, and that coarse set.

    Args:
        x: the fine tensor.
        kernel_size: k or (kH, kW).
        stride: the down-sampling factor s.
        padding: p; default :func:`default_padding` (1 for k = 3, s = 2; 0 for k = s), which makes every
            fine site reach its coarse site ``floor(site / s)`` whenever ``d * (k - 1) + 1 >= s``.
        dilation: spacing of the kernel taps.
        coarse: output coordinate set; default (and cached) ``downsample(x, stride)``. Any other set with
            the coarse grid's shape is accepted (the map is then built afresh, not cached).

    Returns:
        ``(map, coarse)`` where output row ``o`` of the map is row ``o`` of ``coarse``.
    """
    ks = _pair(kernel_size, "kernel_size")
    if min(ks) < 1 or dilation < 1 or stride < 1:
        raise ValueError(f"kernel_size, stride and dilation must be >= 1, got {ks}, {stride}, {dilation}")
    pad = _pair(padding, "padding") if padding is not None else default_padding(ks, stride, dilation)
    canonical = downsample(x, stride)
    if coarse is None or coarse.set_id == canonical.set_id:
        coarse, cacheable = canonical, True
    else:
        if coarse.spatial_shape != canonical.spatial_shape:
            raise ValueError(
                f"coarse set has spatial_shape {coarse.spatial_shape}, stride {stride} over "
                f"{x.spatial_shape} gives {canonical.spatial_shape}"
            )
        cacheable = False
    key = ("strided", ks, int(stride), int(dilation), pad)
    hit = x._cache.get(key) if cacheable else None
    if hit is not None:
        return hit, coarse
    device = x.coords.device
    if x.num_sites == 0 or coarse.num_sites == 0:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        kmap = KernelMap(
            "strided", ks, stride, dilation, pad, x.set_id, coarse.set_id, x.num_sites, coarse.num_sites,
            empty, empty, (), None,
        )  # fmt: skip
    else:
        sorted_keys, perm = coarse.sorted_keys()
        hc, wc = coarse.spatial_shape
        ky, kx = _kernel_offsets(ks, dilation, device)
        b, y, xx = x.coords.unbind(1)
        # Fine site j = o * s + k * d - p  <=>  o = (j + p - k * d) / s, when that is an integer in range.
        ny = y[None] + (pad[0] - ky)[:, None]  # (K, N)
        nx = xx[None] + (pad[1] - kx)[:, None]
        oy = torch.div(ny, stride, rounding_mode="floor")
        ox = torch.div(nx, stride, rounding_mode="floor")
        ok = (ny >= 0) & (nx >= 0) & (oy * stride == ny) & (ox * stride == nx) & (oy < hc) & (ox < wc)
        pos, found = _lookup(sorted_keys, (b[None] * hc + oy) * wc + ox, ok)
        in_idx, pos_hit, segments = _group(found, pos)
        kmap = KernelMap(
            "strided", ks, stride, dilation, pad, x.set_id, coarse.set_id, x.num_sites, coarse.num_sites,
            in_idx, perm[pos_hit], segments, None,
        )  # fmt: skip
    if cacheable:
        x._cache[key] = kmap
    return kmap, coarse
