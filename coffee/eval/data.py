"""The evaluation's data: frames out of a pair sample, splits read (or generated) from disk.

A pair sample is the dict of ``coffee.data.AsteroidPairs``: ``image0, image1 (1,H,W)``, ``depth0, depth1``,
``K0, K1 (3,3)``, ``T_0to1 (4,4)``, ``sun0, sun1 (3,)``.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from coffee.checks import as_numpy
from coffee.data.dataset import AsteroidPairs
from coffee.data.generate import generate_split
from coffee.data.options import REFERENCE_DATA_OPTIONS

__all__ = ["Frames", "PairSubset", "as_image", "load_pairs", "open_split", "render_pairs", "sample_frames"]


def as_image(image) -> np.ndarray:
    """(H,W) float32 numpy from a numpy or torch image (H,W), (1,H,W) or (1,1,H,W) in [0, 1].

    Raises:
        ValueError: not one grey channel, or NaN / infinite values.
    """
    img = as_numpy(image, np.float32)
    while img.ndim > 2 and img.shape[0] == 1:
        img = img[0]
    if img.ndim != 2:
        raise ValueError(f"image must be (H,W) grayscale, got shape {np.shape(image)}")
    if not np.isfinite(img).all():
        raise ValueError("image contains NaN or infinite values")
    return img


class Frames(NamedTuple):
    """A pair sample in numpy: what a method and the pose solver read."""

    image0: np.ndarray  # (H,W) float32
    image1: np.ndarray  # (H,W) float32
    K0: np.ndarray  # (3,3) float64
    K1: np.ndarray  # (3,3) float64
    R: np.ndarray  # (3,3) float64, the true rotation from camera 0 to camera 1
    sun0: np.ndarray  # (3,) float64
    sun1: np.ndarray  # (3,) float64


def sample_frames(sample: Mapping[str, Any]) -> Frames:
    """The images, intrinsics, true rotation and sun vectors of a pair sample, in numpy."""
    return Frames(
        as_numpy(sample["image0"], np.float32).squeeze(),
        as_numpy(sample["image1"], np.float32).squeeze(),
        as_numpy(sample["K0"], np.float64),
        as_numpy(sample["K1"], np.float64),
        as_numpy(sample["T_0to1"], np.float64)[:3, :3],
        as_numpy(sample["sun0"], np.float64),
        as_numpy(sample["sun1"], np.float64),
    )


def load_pairs(root: str | Path, split: str, num_pairs: int | None = None) -> list[dict]:
    """The first ``num_pairs`` samples of a generated split (None: all of them)."""
    ds = AsteroidPairs(root, split)
    return [ds[i] for i in range(len(ds) if num_pairs is None else min(num_pairs, len(ds)))]


def open_split(
    root: str | Path, split: str, num_pairs: int, generate: Mapping[str, Any] | None = None
) -> AsteroidPairs:
    """A split on disk; a missing one is generated first when ``generate`` gives its recipe.

    Args:
        root: dataset root.
        split: split name.
        num_pairs: pairs to generate when it is missing.
        generate: ``image_size``, ``seed`` and optional ``options`` (``GenerateOptions`` fields); None: a
            missing split raises.

    Raises:
        FileNotFoundError: the split is missing and ``generate`` is None.
    """
    root = Path(root)
    if not (root / split / "manifest.json").is_file():
        if generate is None:
            raise FileNotFoundError(
                f"no split {split!r} under {root}: generate it (python -m coffee.data.generate root={root} "
                f"split={split} ...) or set data.generate_if_missing=true"
            )
        options = dict(generate.get("options") or {})
        generate_split(
            root, split, num_pairs, int(generate["image_size"]), seed=int(generate["seed"]), **options
        )
    return AsteroidPairs(root, split)


def render_pairs(data: str | Path | None, split: str, num_pairs: int, size: int, seed: int = 0) -> list[dict]:
    """Pairs from ``data/split`` (an existing generated split), or a split rendered now.

    Rendered frames follow the reference data's recipe (icosphere level 6, 4 spp), the surfaces the model
    was trained on: coarse meshes show so few shadows at 512 px that every method finds a few dozen
    keypoints, and the matcher's share of the time, which grows with them, shrinks.
    """
    if data is None:
        data = Path(tempfile.mkdtemp(prefix="coffee-bench-"))
        generate_split(data, split, num_pairs, size, seed=seed, progress=False, **REFERENCE_DATA_OPTIONS)
    return load_pairs(data, split, num_pairs)


class PairSubset:
    """The first ``n`` samples of a dataset (all for None), with a length for progress bars."""

    def __init__(self, data: Sequence[dict], n: int | None) -> None:
        self.data, self.n = data, len(data) if n is None else min(int(n), len(data))

    def __len__(self) -> int:
        return self.n

    def __iter__(self) -> Iterator[dict]:
        return (self.data[i] for i in range(self.n))
