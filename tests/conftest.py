"""Shared fixtures: devices and dtypes to parametrise over, seeded randomness, small threads for CI."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

# One thread by default: small test tensors run far slower with two threads contending for two cores
# (mitsuba and OpenCV run beside torch); COFFEE_TEST_THREADS overrides.
torch.set_num_threads(int(os.environ.get("COFFEE_TEST_THREADS", "1")))

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
DTYPES = [torch.float32, torch.float64]


@pytest.fixture(params=DEVICES)
def device(request) -> torch.device:
    return torch.device(request.param)


@pytest.fixture(params=DTYPES, ids=["float32", "float64"])
def dtype(request) -> torch.dtype:
    return request.param


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


@pytest.fixture(scope="session")
def tiny_pairs_root(tmp_path_factory) -> Path:
    """4 training and 2 validation pairs at 128 px, rendered by the data engine (seconds on 2 cores): the
    training tests' data, the smoke experiment's included."""
    from coffee.data import make_tiny_split

    root = tmp_path_factory.mktemp("pairs")
    make_tiny_split(root, "train", num_pairs=4, image_size=128, seed=0)
    make_tiny_split(root, "val", num_pairs=2, image_size=128, seed=1)
    return root


@pytest.fixture(scope="session")
def rendered_frames(tmp_path_factory) -> tuple:
    """One 256 px pair rendered by the data engine as ``relative_pose`` takes it: ``(image0, image1, K, sun0,
    sun1)`` numpy arrays (the whole-pipeline checks of the runtimes)."""
    from coffee.data import AsteroidPairs, make_tiny_split

    root = tmp_path_factory.mktemp("pair256")
    make_tiny_split(root, "val", num_pairs=1, image_size=256, seed=4)
    s = AsteroidPairs(root, "val")[0]
    return tuple(t.numpy() for t in (s["image0"][0], s["image1"][0], s["K0"], s["sun0"], s["sun1"]))


@pytest.fixture(scope="session")
def learned_packages() -> None:
    """Skip without the learned baselines' packages, except under CI (which installs them), where a skip
    would hide a missing step."""
    from coffee.matching import pretrained as P

    try:
        for name in P.WEIGHT_FILES:
            P.weight_file(name)
    except P.BaselineUnavailable:
        if os.environ.get("CI"):
            pytest.fail(f"CI must install the learned baselines: {P.INSTALL_COMMAND}")
        pytest.skip(f"learned baselines not installed ({P.INSTALL_COMMAND})")


@pytest.fixture(scope="session")
def quiet_trainer():
    """Factory of a silent CPU Lightning trainer for ``max_steps`` steps, no logger, no validation."""

    def make(max_steps: int):
        import lightning as L

        return L.Trainer(
            accelerator="cpu", max_steps=max_steps, logger=False, enable_checkpointing=False,
            enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0,
        )  # fmt: skip

    return make


@pytest.fixture(scope="session", autouse=True)
def onnx_cache(tmp_path_factory) -> Path:
    """One cache folder for the session (``COFFEE_CACHE``, subprocesses included): the shipped models'
    ONNX exports (``Coffee.from_pretrained``'s runtime "auto") are made once, and never in the user's home."""
    path = tmp_path_factory.mktemp("coffee-cache")
    os.environ["COFFEE_CACHE"] = str(path)
    return path
