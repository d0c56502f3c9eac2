"""``AsteroidDataModule``: the synthetic asteroid pairs as a LightningDataModule.

Missing (or unfinished) splits are generated in ``prepare_data`` when ``generate_if_missing`` is set;
generation is resumable, so an interrupted preparation picks up where it stopped.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch.utils.data import DataLoader, RandomSampler, SequentialSampler

from coffee.data.dataset import AsteroidPairs, ConcatPairs, parse_split
from coffee.data.io import MANIFEST, DatasetError, check_sample_file, read_json
from coffee.data.loader import ResumableDataLoader
from coffee.data.sampler import FrameSizeBatchSampler

__all__ = ["AsteroidDataModule"]

DEFAULT_PAIRS = {"train": 64, "val": 16, "test": 16}


class AsteroidDataModule(L.LightningDataModule):
    """Train/val/test (and benchmark) loaders over ``coffee.data.AsteroidPairs``.

    Args:
        root: dataset root (``root/<split>/manifest.json``).
        image_size: square image side used when generating.
        batch_size: pairs per batch (fixed-size samples: torch's default collate stacks them).
        num_workers: DataLoader workers.
        num_pairs: pairs per split to generate, e.g. ``{"train": 64, "val": 16}``; splits missing from the
            mapping are not generated (``test`` and ``benchmark`` are loaded only if they exist or are
            listed). A split is read whole, whatever its size.
        generate_if_missing: generate splits that are missing, incomplete or of another size than
            ``num_pairs`` in ``prepare_data``; False: each listed split must exist, intact, at any size (your
            own renders).
        seed: generation seed.
        generate_workers: render processes used when generating.
        generate_options: extra ``GenerateOptions`` fields (e.g. ``{"subdivisions": 5, "spp": 4}``).
        pin_memory: DataLoader ``pin_memory``.
        in_memory: keep the training and validation pairs in memory once read (``AsteroidPairs``).
        extra_train: more training sets, each ``"ROOT"`` (its ``train`` split) or ``"ROOT:SPLIT"``, read
            after ``root``'s own as one (``ConcatPairs``), e.g. renders through other cameras made with
            ``python -m coffee.data.generate ... options.fov_deg=30 options.bit_depth=16``. They are never
            generated here (they have their own recipe). Pairs of different frame sizes go into different
            batches (``FrameSizeBatchSampler``).
    """

    def __init__(
        self,
        root: str | Path,
        image_size: int = 256,
        batch_size: int = 4,
        num_workers: int = 0,
        num_pairs: Mapping[str, int] | None = None,
        generate_if_missing: bool = True,
        seed: int = 0,
        generate_workers: int = 1,
        generate_options: Mapping[str, Any] | None = None,
        pin_memory: bool = False,
        in_memory: bool = False,
        extra_train: Sequence[str] = (),
    ):
        super().__init__()
        self.root = Path(root)
        self.image_size = int(image_size)
        self.batch_size = int(batch_size)
        self.num_workers = int(num_workers)
        self.num_pairs = dict(DEFAULT_PAIRS if num_pairs is None else num_pairs)
        self.generate_if_missing = bool(generate_if_missing)
        self.seed = int(seed)
        self.generate_workers = int(generate_workers)
        self.generate_options = dict(generate_options or {})
        self.pin_memory = bool(pin_memory)
        self.in_memory = bool(in_memory)
        if isinstance(extra_train, str):
            extra_train = [extra_train]
        self.extra_train = [parse_split(spec, default="train") for spec in extra_train]
        self.datasets: dict[str, AsteroidPairs | ConcatPairs] = {}

    def _complete(self, split: str, root: Path | None = None) -> bool:
        """Whether ``root/split`` (default: this root's) is complete; this root's splits also need the
        number of pairs ``num_pairs`` asks for."""
        own = root is None
        root = self.root if own else root
        manifest = root / split / MANIFEST
        if not manifest.is_file():
            return False
        m = read_json(manifest)
        if own and m.get("num_pairs") != self.num_pairs.get(split, m.get("num_pairs")):
            return False
        try:
            for p in m["pairs"]:
                check_sample_file(root / split / p["file"])
        except DatasetError:
            return False
        return True

    def prepare_data(self) -> None:
        """Generate every split listed in ``num_pairs`` that is missing or unfinished; check the extra
        training sets are complete."""
        for root, split in self.extra_train:
            if not self._complete(split, root):
                raise DatasetError(
                    f"extra training set {root}:{split} is missing or incomplete (no manifest, a pair "
                    f"file missing or corrupt): render it with `python -m coffee.data.generate "
                    f"root={root} split={split} ...` (it resumes where it stopped)"
                )
        for split, n in self.num_pairs.items():
            if self._complete(split):
                continue
            if not self.generate_if_missing:
                if self._complete(split, self.root):  # intact; its size is only a target of generation
                    continue
                raise DatasetError(
                    f"split {split!r} is missing or incomplete under {self.root}: generate it with "
                    f"`python -m coffee.data.generate root={self.root} split={split} num_pairs={n}` "
                    f"or set generate_if_missing=True"
                )
            from coffee.data.generate import generate_split

            generate_split(
                self.root,
                split,
                int(n),
                self.image_size,
                seed=self.seed,
                workers=self.generate_workers,
                **self.generate_options,
            )

    def setup(self, stage: str | None = None) -> None:
        wanted = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",), "predict": ("benchmark",)}
        for split in wanted.get(stage, ("train", "val", "test", "benchmark")):
            if split in self.datasets:
                continue
            if (self.root / split / MANIFEST).is_file() or split in self.num_pairs:
                memory = self.in_memory and split in ("train", "val")
                own = AsteroidPairs(self.root, split, in_memory=memory)
                if split == "train" and self.extra_train:
                    extra = [AsteroidPairs(r, s, in_memory=memory) for r, s in self.extra_train]
                    self.datasets[split] = ConcatPairs([own, *extra])
                else:
                    self.datasets[split] = own

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        if split not in self.datasets:
            self.setup(None)
        if split not in self.datasets:
            raise DatasetError(
                f"no {split!r} split under {self.root} (expected {self.root / split / MANIFEST})"
            )
        dataset = self.datasets[split]
        sizes = dataset.frame_sizes if isinstance(dataset, ConcatPairs) else []
        # Built here, in the hook, so that Lightning can rebuild them around a DistributedSampler. The
        # shuffle has its own generator (seeded by the run's seed) so that a run resumed within an epoch
        # skips exactly the batches it trained on (ResumableDataLoader).
        order = (
            RandomSampler(dataset, generator=torch.Generator().manual_seed(torch.initial_seed()))
            if shuffle
            else SequentialSampler(dataset)
        )
        common = {
            "num_workers": self.num_workers,
            "pin_memory": self.pin_memory,
            "persistent_workers": self.num_workers > 0,
        }
        loader = ResumableDataLoader if shuffle else DataLoader
        if len(set(sizes)) > 1:
            batches = FrameSizeBatchSampler(order, self.batch_size, drop_last=False, groups=sizes)
            return loader(dataset, batch_sampler=batches, **common)
        return loader(dataset, sampler=order, batch_size=self.batch_size, drop_last=False, **common)

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)

    def predict_dataloader(self) -> DataLoader:
        return self._loader("benchmark", shuffle=False)
