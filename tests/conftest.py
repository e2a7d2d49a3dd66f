"""Shared test setup: one torch thread (the filters' per-step ops are tiny, and CI has 2 cores),
a non-interactive matplotlib backend, and the ``cuda`` fixture for the device tests."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import torch

torch.set_num_threads(1)


import pytest  # noqa: E402


@pytest.fixture
def cuda() -> torch.device:
    """The CUDA device: the device tests run wherever one exists. Without one they skip, unless
    KALMANBC_REQUIRE_CUDA=1 (set it on a GPU runner), where a missing device is a failure, so a
    broken CUDA install cannot pass as skipped."""
    if torch.cuda.is_available():
        return torch.device("cuda")
    if os.environ.get("KALMANBC_REQUIRE_CUDA") == "1":
        pytest.fail("KALMANBC_REQUIRE_CUDA=1 but torch sees no CUDA device")
    pytest.skip("no CUDA device (KALMANBC_REQUIRE_CUDA=1 makes this a failure)")
