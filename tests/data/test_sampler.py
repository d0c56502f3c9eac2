"""FrameSizeBatchSampler: one frame size a batch, every item served, and the same number of batches on
every DDP process whatever its shard's mix of sizes."""

from __future__ import annotations

import math
import random

import pytest
from torch.utils.data import DistributedSampler, RandomSampler, SequentialSampler

from coffee.data.sampler import FrameSizeBatchSampler


def _groups(n256: int, n512: int, seed: int = 0) -> list[tuple[int, int]]:
    sizes = [(256, 256)] * n256 + [(512, 512)] * n512
    random.Random(seed).shuffle(sizes)
    return sizes


class _Items:
    def __init__(self, n: int):
        self.n = n

    def __len__(self) -> int:
        return self.n


@pytest.mark.parametrize("drop_last", [False, True])
def test_batches_hold_one_frame_size_and_serve_every_item(drop_last):
    groups = _groups(23, 10)
    sampler = FrameSizeBatchSampler(RandomSampler(range(33)), 4, drop_last, groups)
    batches = list(sampler)
    assert len(batches) == len(sampler)
    assert all(len({groups[i] for i in b}) == 1 for b in batches)
    assert all(len(b) <= 4 for b in batches)
    served = [i for b in batches for i in b]
    if drop_last:
        assert all(len(b) == 4 for b in batches) and len(set(served)) == len(served)
        assert len(batches) == 33 // 4 - 2 + 1  # the bound any mix fills; here 5 + 2 full batches
    else:
        assert set(served) == set(range(33))
        # 23 -> 5 full + 3, 10 -> 2 full + 2: 9 batches, topped up to the bound ceil(33/4) + 1 = 10
        assert len(batches) == math.ceil(33 / 4) + 1 == 10


def test_one_size_is_plain_batching():
    batches = list(FrameSizeBatchSampler(SequentialSampler(range(10)), 4, False, [(64, 64)] * 10))
    assert batches == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9]]


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("drop_last", [False, True])
def test_every_ddp_process_yields_as_many_batches(seed, drop_last):
    """Each process of a DDP run gets its own DistributedSampler shard, mixed differently: the batch counts
    must still agree, or the process with more waits forever for the others' gradients."""
    groups = _groups(41, 19, seed)
    items = _Items(len(groups))
    counts, served = [], set()
    for rank in range(2):
        shard = DistributedSampler(items, num_replicas=2, rank=rank, shuffle=True, seed=seed)
        shard.set_epoch(3)
        batches = list(FrameSizeBatchSampler(shard, 3, drop_last, groups))
        assert all(len({groups[i] for i in b}) == 1 for b in batches)
        counts.append(len(batches))
        served |= {i for b in batches for i in b}
    assert counts[0] == counts[1] > 0
    if not drop_last:
        assert served == set(range(len(groups)))


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="batch_size"):
        FrameSizeBatchSampler(SequentialSampler(range(3)), 0, False, [1, 1, 1])
    with pytest.raises(ValueError, match="group key"):
        FrameSizeBatchSampler(SequentialSampler(range(3)), 2, False, [])
