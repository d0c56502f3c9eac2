"""``ResumableDataLoader``: a resumed epoch hands out exactly the batches an uninterrupted one would have,
without reading the skipped ones, alone and under Lightning."""

from __future__ import annotations

import pytest
import torch
from torch.utils.data import Dataset, DistributedSampler, RandomSampler

from coffee.data.loader import ResumableDataLoader
from coffee.data.sampler import FrameSizeBatchSampler


class _Items(Dataset):
    """Item i is i; every read is recorded."""

    def __init__(self, n: int):
        self.n, self.reads = n, []

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> torch.Tensor:
        self.reads.append(int(i))
        return torch.tensor([float(i)])


def _loader(data: _Items, seed: int, groups: list[int] | None = None, **kw) -> ResumableDataLoader:
    order = RandomSampler(data, generator=torch.Generator().manual_seed(seed))
    if groups is not None:
        return ResumableDataLoader(data, batch_sampler=FrameSizeBatchSampler(order, 3, False, groups), **kw)
    return ResumableDataLoader(data, sampler=order, batch_size=3, **kw)


def _epoch(loader, stop: int | None = None) -> list[list[int]]:
    out = []
    for batch in loader:
        out.append([int(v) for v in batch.flatten()])
        if stop is not None and len(out) == stop:
            break
    return out


@pytest.mark.parametrize("groups", [None, [0, 1] * 8])
@pytest.mark.parametrize("workers", [0, 1])
def test_resume_within_an_epoch_hands_out_the_rest_unread(groups, workers):
    plain = _loader(_Items(16), seed=0, groups=groups, num_workers=workers)
    uninterrupted = [_epoch(plain) for _ in range(3)]
    assert uninterrupted[1] != uninterrupted[0]  # the order changes between epochs

    first = _loader(_Items(16), seed=0, groups=groups, num_workers=workers)
    assert _epoch(first) == uninterrupted[0]
    assert _epoch(first, stop=2) == uninterrupted[1][:2]  # interrupted after two batches
    state = first.state_dict()
    assert state["batches"] == 2  # counted as handed out, not as the worker fetched ahead

    data = _Items(16)
    resumed = _loader(data, seed=123, groups=groups, num_workers=workers)  # its own seed: the state decides
    resumed.load_state_dict(state)
    assert _epoch(resumed) == uninterrupted[1][2:]
    if workers == 0:  # (a worker process records into its own copy of the dataset)
        assert sorted(data.reads) == sorted(i for b in uninterrupted[1][2:] for i in b)  # the rest only
    assert _epoch(resumed) == uninterrupted[2]  # and the epoch after goes on as before


def test_resume_at_an_epoch_end_starts_the_next_epoch():
    plain = _loader(_Items(10), seed=0)
    uninterrupted = [_epoch(plain) for _ in range(2)]
    first = _loader(_Items(10), seed=0)
    _epoch(first)
    state = first.state_dict()
    assert state["batches"] == 0
    resumed = _loader(_Items(10), seed=5)
    resumed.load_state_dict(state)
    assert _epoch(resumed) == uninterrupted[1]


def test_resume_with_a_distributed_sampler():
    """DDP's sampler: the order comes from its seed and the epoch; only the count is restored."""
    data = _Items(12)

    def loader() -> ResumableDataLoader:
        sampler = DistributedSampler(data, num_replicas=2, rank=1, shuffle=True, seed=3)
        sampler.set_epoch(4)
        return ResumableDataLoader(data, sampler=sampler, batch_size=2)

    full = _epoch(loader())
    first = loader()
    _epoch(first, stop=1)
    resumed = loader()
    resumed.load_state_dict(first.state_dict())
    assert _epoch(resumed) == full[1:]
    assert len(resumed) == len(full) == 3  # Lightning counts the epoch by len: unchanged


def test_bad_state_raises():
    loader = _loader(_Items(4), seed=0)
    for bad in (None, {}, {"batches": -1}, {"batches": "2"}):
        with pytest.raises(ValueError, match="not a ResumableDataLoader state"):
            loader.load_state_dict(bad)
    loader.load_state_dict({"batches": 7, "order": None})  # more than the epoch holds: a fresh epoch
    assert len(_epoch(loader)) == len(loader) == 2


def test_lightning_resumes_mid_epoch_on_the_batches_it_had_not_trained(tmp_path):
    """A real Trainer stopped at step 7 of 4-batch epochs and resumed to step 12 trains on the batches
    steps 8-12 of an uninterrupted run trained on (Lightning's own loader would repeat epoch 1's first)."""
    import lightning as L
    from lightning.pytorch.callbacks import ModelCheckpoint

    class Recorder(L.LightningModule):
        def __init__(self):
            super().__init__()
            self.layer = torch.nn.Linear(1, 1)
            self.seen: list[list[int]] = []

        def training_step(self, batch, batch_idx):
            self.seen.append([int(v) for v in batch.flatten()])
            return self.layer(batch).pow(2).mean()

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.01)

        def train_dataloader(self):
            return _loader(_Items(12), seed=0)

    def trainer(steps: int, root, callbacks=()) -> L.Trainer:
        return L.Trainer(
            max_steps=steps, accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
            enable_model_summary=False, default_root_dir=root, callbacks=list(callbacks),
            enable_checkpointing=bool(callbacks),
        )  # fmt: skip

    whole = Recorder()
    trainer(12, tmp_path / "whole").fit(whole)
    assert len(whole.seen) == 12

    first = Recorder()
    saver = ModelCheckpoint(dirpath=tmp_path / "ck", every_n_train_steps=7, save_top_k=-1)
    trainer(7, tmp_path / "first", [saver]).fit(first)
    assert first.seen == whole.seen[:7]
    (ckpt,) = (tmp_path / "ck").glob("*.ckpt")
    resumed = Recorder()
    trainer(12, tmp_path / "resumed", [ModelCheckpoint(dirpath=tmp_path / "ck2")]).fit(
        resumed, ckpt_path=str(ckpt)
    )
    assert resumed.seen == whole.seen[7:]
