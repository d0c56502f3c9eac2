"""AsteroidDataModule: renders of two frame sizes read as one training set; a training loader that resumes."""

from __future__ import annotations

from pathlib import Path

import pytest

from coffee.data import ConcatPairs, DatasetError, make_tiny_split
from coffee.data.dataset import parse_split
from coffee.lit.datamodule import AsteroidDataModule


@pytest.fixture(scope="module")
def two_cameras(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("two_cameras")
    make_tiny_split(root / "ref", "train", num_pairs=4, image_size=32, seed=0)
    make_tiny_split(root / "ref", "val", num_pairs=2, image_size=32, seed=1)
    make_tiny_split(root / "wide", "train", num_pairs=3, image_size=48, seed=2, fov_deg=30.0, bit_depth=16)
    return root / "ref", root / "wide"


def test_extra_training_set_is_read_after_the_own_one(two_cameras):
    ref, wide = two_cameras
    dm = AsteroidDataModule(ref, image_size=32, batch_size=2, num_pairs={"train": 4, "val": 2},
                            generate_if_missing=False, extra_train=[str(wide)])  # fmt: skip
    dm.prepare_data()
    dm.setup("fit")
    train = dm.datasets["train"]
    assert isinstance(train, ConcatPairs) and len(train) == 7
    assert train.frame_sizes == [(32, 32)] * 4 + [(48, 48)] * 3
    item = train[5]
    assert item["index"] == 5 and item["source"] == 1 and item["image0"].shape == (1, 48, 48)
    assert train[-1]["index"] == 6
    with pytest.raises(IndexError):
        train[7]
    seen: list[int] = []
    for batch in dm.train_dataloader():
        assert batch["image0"].shape[-1] in (32, 48)  # a batch stacks one frame size
        assert {int(s) for s in batch["source"]} == ({0} if batch["image0"].shape[-1] == 32 else {1})
        seen += [int(i) for i in batch["index"]]
    assert set(seen) == set(range(7))
    assert len(dm.val_dataloader().dataset) == 2  # validation stays the own split


def test_missing_extra_set_names_the_command(two_cameras, tmp_path):
    ref, _ = two_cameras
    dm = AsteroidDataModule(ref, num_pairs={"train": 4, "val": 2}, generate_if_missing=False,
                            extra_train=[f"{tmp_path / 'none'}:train"])  # fmt: skip
    with pytest.raises(DatasetError, match=r"coffee\.data\.generate"):
        dm.prepare_data()


def test_own_renders_are_read_at_their_size_without_generating(two_cameras, tmp_path):
    """Without generation a listed split only has to exist intact: its size need not be num_pairs'."""
    ref, _ = two_cameras
    dm = AsteroidDataModule(ref, num_pairs={"train": 64, "val": 16}, generate_if_missing=False)
    dm.prepare_data()
    dm.setup("fit")
    assert (len(dm.datasets["train"]), len(dm.datasets["val"])) == (4, 2)
    missing = AsteroidDataModule(ref, num_pairs={"train": 4, "test": 2}, generate_if_missing=False)
    with pytest.raises(DatasetError, match=r"'test' is missing"):
        missing.prepare_data()


def test_split_spec():
    assert parse_split("data/cam512", default="train") == (Path("data/cam512"), "train")
    assert parse_split("data/cam512:val", default="train") == (Path("data/cam512"), "val")
    assert parse_split("C:/data/cam", default="train") == (Path("C:/data/cam"), "train")
    assert parse_split("C:/data/cam:test") == (Path("C:/data/cam"), "test")
    with pytest.raises(ValueError, match="ROOT"):
        parse_split(":train")
    with pytest.raises(ValueError, match="ROOT:SPLIT"):
        parse_split("data/cam512")  # no default: the split is required


@pytest.mark.parametrize("extra", [False, True])
def test_training_loader_resumes_within_an_epoch(two_cameras, extra):
    """The training loader is one Lightning resumes mid-epoch: a new data module of the same run (same
    seed) given the state after one batch hands out the epoch's other batches, as they came before."""
    import torch

    from coffee.data import ResumableDataLoader

    ref, wide = two_cameras

    def loader() -> ResumableDataLoader:
        torch.manual_seed(3)  # what seed_everything does at a run's start
        dm = AsteroidDataModule(ref, image_size=32, batch_size=2, num_pairs={"train": 4, "val": 2},
                                generate_if_missing=False,
                                extra_train=[str(wide)] if extra else [])  # fmt: skip
        dm.prepare_data()
        dm.setup("fit")
        return dm.train_dataloader()

    def indices(batches) -> list[list[int]]:
        return [batch["index"].tolist() for batch in batches]

    whole = loader()
    expected = [indices(whole), indices(whole)]  # two epochs, uninterrupted
    first = loader()
    assert isinstance(first, ResumableDataLoader)
    assert indices(first) == expected[0]
    head = indices([next(iter(first))])  # interrupted after the second epoch's first batch
    resumed = loader()
    resumed.load_state_dict(first.state_dict())
    assert head + indices(resumed) == expected[1]
