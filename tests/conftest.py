"""Shared fixtures: devices and dtypes to parametrise over, seeded randomness, small threads for CI."""

from __future__ import annotations

import os

import pytest
import torch

# Two cores: keep torch from oversubscribing them while mitsuba or OpenCV run beside it.
torch.set_num_threads(int(os.environ.get("COFFEE_TEST_THREADS", "2")))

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
