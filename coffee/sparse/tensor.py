"""A sparse 2-D feature map: integer sites (batch, y, x) with one feature row each.

The coordinates live in the tensor's own grid: after a stride-2 layer a site ``(b, y, x)`` of the input
becomes ``(b, y // 2, x // 2)`` and ``spatial_shape`` becomes ``ceil(H / 2), ceil(W / 2)`` (spconv's
convention), while ``stride`` records the cumulative stride relative to the original image.

Every coordinate set owns a small cache (sorted keys, kernel maps, its down-sampled sets). Tensors made
with :meth:`SparseTensor.replace_feats` share it, so a stack of layers over the same sites builds each kernel
map once.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch

__all__ = ["SparseTensor"]

_set_ids = itertools.count()


def _as_shape(spatial_shape: Sequence[int] | torch.Size) -> tuple[int, int]:
    shape = tuple(int(s) for s in spatial_shape)
    if len(shape) != 2 or min(shape) <= 0:
        raise ValueError(f"spatial_shape must be two positive ints (H, W), got {tuple(spatial_shape)}")
    return shape  # type: ignore[return-value]


class SparseTensor:
    """Sparse features on integer pixel sites of a batch of 2-D grids.

    Args:
        coords: (N,3) integer tensor of (batch, y, x) sites, unique, inside ``spatial_shape``.
        feats: (N,C) features, row ``i`` at site ``coords[i]``.
        spatial_shape: (H, W) of the grid the coordinates live in.
        stride: cumulative stride of this grid relative to the original image.
        batch_size: number of images; inferred as ``max(batch) + 1`` when None (0 for an empty set).
        check: validate dtype, shapes and ranges (one host sync). Uniqueness is checked lazily, when the
            first kernel map is built.

    Example:
        >>> coords = torch.tensor([[0, 1, 2], [0, 3, 3]])
        >>> x = SparseTensor(coords, torch.randn(2, 4), (5, 5))
        >>> x.dense().shape
        torch.Size([1, 4, 5, 5])
    """

    def __init__(
        self,
        coords: torch.Tensor,
        feats: torch.Tensor,
        spatial_shape: Sequence[int] | torch.Size,
        stride: int = 1,
        *,
        batch_size: int | None = None,
        check: bool = True,
        _cache: dict | None = None,
    ) -> None:
        if not isinstance(coords, torch.Tensor) or not isinstance(feats, torch.Tensor):
            raise TypeError("coords and feats must be torch.Tensor")
        if coords.dim() != 2 or coords.shape[1] != 3:
            raise ValueError(f"coords must have shape (N, 3) as (batch, y, x), got {tuple(coords.shape)}")
        if coords.dtype.is_floating_point or coords.dtype.is_complex or coords.dtype == torch.bool:
            raise TypeError(f"coords must be an integer tensor, got {coords.dtype}")
        if feats.dim() != 2 or feats.shape[0] != coords.shape[0]:
            raise ValueError(
                f"feats must have shape (N, C), N = {coords.shape[0]} as in coords, got {tuple(feats.shape)}"
            )
        if feats.device != coords.device:
            raise ValueError(f"coords on {coords.device} but feats on {feats.device}")
        if int(stride) < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        self.coords = coords.long()
        self.feats = feats
        self.spatial_shape = _as_shape(spatial_shape)
        self.stride = int(stride)
        n = coords.shape[0]
        if check and n > 0:
            lo = self.coords.min(0).values
            hi = self.coords.max(0).values
            lo_b, lo_y, lo_x, hi_b, hi_y, hi_x = torch.cat([lo, hi]).tolist()
            h, w = self.spatial_shape
            if min(lo_b, lo_y, lo_x) < 0 or hi_y >= h or hi_x >= w:
                raise ValueError(
                    f"coords out of range: batch >= 0, 0 <= y < {h}, 0 <= x < {w} required, got "
                    f"batch in [{lo_b}, {hi_b}], y in [{lo_y}, {hi_y}], x in [{lo_x}, {hi_x}]"
                )
            if batch_size is not None and hi_b >= batch_size:
                raise ValueError(f"coords hold batch index {hi_b} but batch_size is {batch_size}")
            inferred = hi_b + 1
        elif n > 0:
            inferred = int(self.coords[:, 0].max()) + 1
        else:
            inferred = 0
        self.batch_size = int(batch_size) if batch_size is not None else inferred
        self._cache = {"id": next(_set_ids)} if _cache is None else _cache

    # ------------------------------------------------------------------ basics
    @property
    def num_sites(self) -> int:
        """N, the number of active sites."""
        return int(self.coords.shape[0])

    @property
    def num_channels(self) -> int:
        """C, the feature width."""
        return int(self.feats.shape[1])

    @property
    def set_id(self) -> int:
        """An id shared by every tensor over this very coordinate set (same object, same row order)."""
        return int(self._cache["id"])

    def __len__(self) -> int:
        return self.num_sites

    def __repr__(self) -> str:
        return (
            f"SparseTensor(num_sites={self.num_sites}, channels={self.num_channels}, "
            f"spatial_shape={self.spatial_shape}, stride={self.stride}, batch_size={self.batch_size}, "
            f"dtype={self.feats.dtype}, device={self.feats.device})"
        )

    def replace_feats(self, feats: torch.Tensor) -> SparseTensor:
        """A tensor over the same sites (and the same kernel-map cache) with new (N, C') features."""
        if feats.dim() != 2 or feats.shape[0] != self.num_sites:
            raise ValueError(f"feats must have shape ({self.num_sites}, C), got {tuple(feats.shape)}")
        return SparseTensor(
            self.coords,
            feats,
            self.spatial_shape,
            self.stride,
            batch_size=self.batch_size,
            check=False,
            _cache=self._cache,
        )

    # ------------------------------------------------------------------ keys
    def keys(self) -> torch.Tensor:
        """(N,) int64 row-major keys ``(b * H + y) * W + x``, unique per site."""
        h, w = self.spatial_shape
        b, y, x = self.coords.unbind(1)
        return (b * h + y) * w + x

    def sorted_keys(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Cached ``(sorted keys, perm)`` with ``keys()[perm] == sorted``; raises on duplicate sites."""
        hit = self._cache.get("sorted")
        if hit is None:
            keys, perm = torch.sort(self.keys())
            if keys.numel() > 1 and bool((keys[1:] == keys[:-1]).any()):
                raise ValueError("coords hold duplicate sites: every (batch, y, x) must appear once")
            hit = (keys, perm)
            self._cache["sorted"] = hit
        return hit

    # ------------------------------------------------------------------ dense <-> sparse
    def dense(self, batch_size: int | None = None) -> torch.Tensor:
        """Scatter into a zero-filled (B, C, H, W) tensor (differentiable)."""
        bsz = self.batch_size if batch_size is None else int(batch_size)
        h, w = self.spatial_shape
        flat = self.feats.new_zeros(bsz * h * w, self.num_channels)
        flat = flat.index_copy(0, self.keys(), self.feats)
        return flat.view(bsz, h, w, self.num_channels).permute(0, 3, 1, 2).contiguous()

    @classmethod
    def from_dense(cls, x: torch.Tensor, mask: torch.Tensor | None = None) -> SparseTensor:
        """Active sites of a dense (B, C, H, W) tensor.

        Args:
            x: (B, C, H, W) features.
            mask: (B, H, W) bool of active sites; default: sites where any channel is non-zero.

        Returns:
            A SparseTensor with rows in row-major (batch, y, x) order.
        """
        if x.dim() != 4:
            raise ValueError(f"x must have shape (B, C, H, W), got {tuple(x.shape)}")
        if mask is None:
            mask = (x != 0).any(dim=1)
        if mask.shape != (x.shape[0], x.shape[2], x.shape[3]) or mask.dtype != torch.bool:
            raise ValueError(f"mask must be bool (B, H, W) = {(x.shape[0], *x.shape[2:])}, got {mask.shape}")
        coords = mask.nonzero()
        feats = x.permute(0, 2, 3, 1)[mask]
        return cls(coords, feats, x.shape[2:], batch_size=x.shape[0], check=False)
