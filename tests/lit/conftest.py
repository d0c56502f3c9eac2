"""Fixtures for the training tests: a few small generated pairs, made once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def tiny_pairs_root(tmp_path_factory) -> Path:
    """4 training and 2 validation pairs at 128 px, rendered by the data engine (seconds on 2 cores)."""
    from coffee.data import make_tiny_split

    root = tmp_path_factory.mktemp("pairs")
    make_tiny_split(root, "train", num_pairs=4, image_size=128, seed=0)
    make_tiny_split(root, "val", num_pairs=2, image_size=128, seed=1)
    return root
