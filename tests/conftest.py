"""Shared test setup: one torch thread (the filters' per-step ops are tiny, and CI has 2 cores),
a non-interactive matplotlib backend."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import torch

torch.set_num_threads(1)
