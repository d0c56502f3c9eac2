"""``FrameSizeBatchSampler``: batches of one frame size from a training set that mixes cameras."""

from __future__ import annotations

import math
from collections.abc import Hashable, Iterator, Sequence

from torch.utils.data import BatchSampler, Sampler

__all__ = ["FrameSizeBatchSampler"]


class FrameSizeBatchSampler(BatchSampler):
    """Batches whose pairs share a frame size, drawn in the order ``sampler`` gives.

    Torch's default collate stacks a batch, so frames of 256 and 512 px cannot share one. This walks
    ``sampler``'s indices with one bucket per group (``groups[i]``: item i's frame size) and yields a
    bucket whenever it holds ``batch_size`` indices; the partial buckets follow at the end (or are
    dropped with ``drop_last``).

    Under DDP, Lightning rebuilds this sampler around each process's ``DistributedSampler`` (the argument
    is named ``sampler`` for that). The processes' shards then mix the groups differently and would yield
    different numbers of batches, and DDP waits forever on the process that ran out; so every process
    yields exactly ``len(self)`` batches, a bound that holds for any mix: ``ceil(n / batch_size) + G - 1``
    (G groups), reached by repeating the epoch's first batches, or with ``drop_last`` ``n // batch_size -
    G + 1``, the surplus dropped.

    Args:
        sampler: the item order (``RandomSampler``, ``DistributedSampler``, ...).
        batch_size: items a batch.
        drop_last: drop the partial batches.
        groups: one hashable group key per item of the dataset (e.g. ``ConcatPairs.frame_sizes``).

    Raises:
        ValueError: on a non-positive ``batch_size`` or an empty ``groups``.
    """

    def __init__(self, sampler: Sampler[int], batch_size: int, drop_last: bool, groups: Sequence[Hashable]):
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be a positive integer, got {batch_size}")
        if len(groups) == 0:
            raise ValueError("FrameSizeBatchSampler needs one group key per item, got none")
        self.sampler = sampler
        self.batch_size = int(batch_size)
        self.drop_last = bool(drop_last)
        self.groups = list(groups)
        self.num_groups = len(set(self.groups))

    def __len__(self) -> int:
        n, b, g = len(self.sampler), self.batch_size, self.num_groups
        if self.drop_last:
            return max(0, n // b - g + 1)
        return 0 if n == 0 else math.ceil(n / b) + g - 1

    def __iter__(self) -> Iterator[list[int]]:
        buckets: dict[Hashable, list[int]] = {}
        batches: list[list[int]] = []
        for i in self.sampler:
            bucket = buckets.setdefault(self.groups[i], [])
            bucket.append(i)
            if len(bucket) == self.batch_size:
                batches.append(list(bucket))
                bucket.clear()
        if not self.drop_last:
            batches.extend(bucket for bucket in buckets.values() if bucket)
        want = len(self)
        batches = batches[:want]
        filled = list(batches)
        while batches and len(filled) < want:  # repeat from the start: every process yields `want`
            filled.extend(batches[: want - len(filled)])
        yield from filled
