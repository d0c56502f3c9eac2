"""``AsteroidPairs``: a torch Dataset over a generated split; ``ConcatPairs``: several read as one; and a
tiny split made on the fly."""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from coffee.data.io import MANIFEST, DatasetError, read_json, read_sample

__all__ = ["AsteroidPairs", "ConcatPairs", "DatasetError", "make_tiny_split", "parse_split"]


def _image(a: np.ndarray, path: Path, key: str) -> torch.Tensor:
    """(1,H,W) float32 in [0,1]: sensor integers (uint8, uint16) over their type's maximum, floats clipped."""
    if a.dtype in (np.uint8, np.uint16):
        return torch.from_numpy(a.astype(np.float32) / float(np.iinfo(a.dtype).max))[None]
    if a.dtype.kind != "f":
        raise DatasetError(f"{path}: {key} has dtype {a.dtype}; expected uint8, uint16 or float")
    return torch.from_numpy(np.clip(a.astype(np.float32), 0.0, 1.0))[None]


class AsteroidPairs(Dataset):
    """Pairs of a generated split (``root/split/manifest.json`` and its ``pair_XXXXXX.npz`` files).

    Args:
        root: dataset root given to ``generate_split``.
        split: ``train``, ``val``, ``test`` or ``benchmark``.
        in_memory: keep every pair once read (decoded, checked) in memory, so that later epochs skip the
            file reads: about 4 float32 planes a pair (1 MB at 256 px, 16 MB at 1024 px). Each DataLoader
            worker and DDP process holds its own copy of what it has read.

    Each item is a dict of float32 tensors, the pair sample: ``image0, image1`` (1,H,W) in [0,1] (8- and
    16-bit frames divided by 255 and 65535);
    ``depth0, depth1`` (1,H,W) camera z, 0.0 where there is no surface; ``K0, K1`` (3,3); ``T_0to1`` (4,4)
    with ``X1 = R @ X0 + t``; ``sun0, sun1`` (3,) unit vectors towards the sun in each camera frame. Also
    ``index`` (int) and ``shape`` (int, the shape's index in the split; -1 where the manifest has none).

    Raises:
        DatasetError: naming the file, if the manifest or a pair file is missing or corrupt.
    """

    def __init__(self, root: str | Path, split: str = "train", in_memory: bool = False):
        self.root = Path(root)
        self.in_memory = bool(in_memory)
        self._memory: dict[int, dict[str, torch.Tensor]] = {}
        self.split = split
        self.dir = self.root / split
        self.manifest = read_json(self.dir / MANIFEST)
        if self.manifest.get("split") not in (None, split):
            raise DatasetError(
                f"{self.dir / MANIFEST} describes split {self.manifest.get('split')!r}, not {split!r}"
            )
        try:
            self.pairs = self.manifest["pairs"]
            self.image_size = tuple(self.manifest["image_size"])
        except (KeyError, TypeError) as e:
            raise DatasetError(f"malformed manifest {self.dir / MANIFEST}: lacks {e}") from e

    def __len__(self) -> int:
        return len(self.pairs)

    def path(self, index: int) -> Path:
        """The file of pair ``index``."""
        return self.dir / self.pairs[index]["file"]

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"pair {index} out of range for {len(self)} pairs in {self.dir}")
        index = index % len(self)
        if index in self._memory:
            return dict(self._memory[index])  # a shallow copy: the caller may add or drop keys
        path = self.path(index)
        a = read_sample(path)
        H, W = self.image_size
        for key in ("image0", "image1", "depth0", "depth1"):
            if a[key].shape != (H, W):
                raise DatasetError(f"{path}: {key} has shape {a[key].shape}, expected {(H, W)}")
        for key, shape in (
            ("K0", (3, 3)),
            ("K1", (3, 3)),
            ("T_0to1", (4, 4)),
            ("sun0", (3,)),
            ("sun1", (3,)),
        ):
            if a[key].shape != shape:
                raise DatasetError(f"{path}: {key} has shape {a[key].shape}, expected {shape}")
        out = {
            "image0": _image(a["image0"], path, "image0"),
            "image1": _image(a["image1"], path, "image1"),
            "depth0": torch.from_numpy(a["depth0"].astype(np.float32))[None],
            "depth1": torch.from_numpy(a["depth1"].astype(np.float32))[None],
        }
        for key in ("K0", "K1", "T_0to1", "sun0", "sun1"):
            out[key] = torch.from_numpy(a[key].astype(np.float32))
        for key, value in out.items():
            if not bool(torch.isfinite(value).all()):
                raise DatasetError(f"{path}: {key} holds NaN or infinite values")
        out["index"] = index
        # The body's index in the manifest's shapes; -1 where the manifest does not say (renders from
        # elsewhere, whose manifest need only name the files).
        out["shape"] = int(self.pairs[index].get("shape", -1))
        if self.in_memory:
            self._memory[index] = dict(out)
        return out

    @property
    def frame_size(self) -> tuple[int, int]:
        """(H, W) of every frame of the split."""
        return (int(self.image_size[0]), int(self.image_size[1]))


class ConcatPairs(Dataset):
    """Several splits read as one, e.g. the reference renders and renders through other cameras.

    Items are the parts' own, with ``index`` renumbered to the item's position in the concatenation, so
    that what is keyed by it (the training loop's detection cache) keeps one entry a pair, and ``source``
    the part it came from (``shape`` stays the part's own index). The parts may differ in frame size;
    such pairs cannot share a batch (torch's default collate stacks them), which
    :class:`~coffee.data.sampler.FrameSizeBatchSampler` sees to, by :attr:`frame_sizes`.

    Args:
        parts: the splits, in order.

    Raises:
        ValueError: if ``parts`` is empty.
    """

    def __init__(self, parts: Sequence[AsteroidPairs]):
        if not parts:
            raise ValueError("ConcatPairs needs at least one split")
        self.parts = list(parts)
        self.ends: list[int] = []
        for part in self.parts:
            self.ends.append((self.ends[-1] if self.ends else 0) + len(part))

    def __len__(self) -> int:
        return self.ends[-1]

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"pair {index} out of range for {len(self)} pairs in {len(self.parts)} splits")
        index = index % len(self)
        k = bisect.bisect_right(self.ends, index)
        item = self.parts[k][index - (self.ends[k - 1] if k else 0)]
        item["index"] = index
        item["source"] = k
        return item

    @property
    def frame_sizes(self) -> list[tuple[int, int]]:
        """(H, W) of each item, in order."""
        return [part.frame_size for part in self.parts for _ in range(len(part))]


def parse_split(spec: str | Path, default: str | None = None) -> tuple[Path, str]:
    """``"ROOT:SPLIT"`` -> (ROOT, SPLIT); ``"ROOT"`` -> (ROOT, ``default``). A colon followed by a path
    (``C:/data``) is part of the root.

    Raises:
        ValueError: on an empty root, or on a spec without a split when there is no ``default``.
    """
    text = str(spec)
    root, sep, split = text.rpartition(":")
    if not sep or not split or "/" in split or "\\" in split:
        root, split = text, default
    if not root or split is None:
        raise ValueError(f"a split is ROOT:SPLIT{'' if default is None else ' or ROOT'}, got {spec!r}")
    return Path(root), split


def make_tiny_split(
    root: str | Path,
    split: str = "train",
    num_pairs: int = 4,
    image_size: int = 128,
    seed: int = 0,
    **options,
) -> Path:
    """A split small enough to make in seconds on a CPU (tests, quickstart, notebooks).

    Coarse meshes (icosphere level 4: ~5k faces plus boulders; the benchmark model at ~16k faces), 2 spp,
    2 pairs per shape. Options override these defaults (see ``GenerateOptions``).
    """
    from coffee.data.generate import generate_split

    defaults = {
        "subdivisions": 4,
        "spp": 2,
        "pairs_per_shape": 2,
        "model_min_faces": 16_000,
        "progress": False,
    }
    defaults.update(options)
    return generate_split(root, split, num_pairs, image_size, seed=seed, workers=1, **defaults)
