"""Shared fixtures: devices and dtypes to parametrise over, seeded randomness, small threads for CI."""

from __future__ import annotations

import os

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
