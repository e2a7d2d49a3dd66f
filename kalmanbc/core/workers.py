"""Worker processes: parallelism comes from the processes, so each runs one torch thread."""

from __future__ import annotations

import torch

__all__ = [
    "init_worker",
]


def init_worker() -> None:
    """Initializer of every process pool in kalmanbc (search, reproduction).

    One intra-op thread per process keeps the processes from fighting over the cores.
    """
    torch.set_num_threads(1)
