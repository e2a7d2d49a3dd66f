"""The DKF policy on a CUDA device gives the CPU's logits, and a file saved from the device loads
on the CPU (runs wherever a device exists; see the ``cuda`` fixture in conftest.py)."""

from __future__ import annotations

import torch

from kalmanbc.files import load_torch, save_torch
from kalmanbc.policies import make_policy


def test_dkf_window_on_cuda_matches_cpu(cuda: torch.device) -> None:
    policy = make_policy("dkf", 3, 2, dt=0.02, latent_dim=2, window=6, zero_init=False, seed=1)
    policy = policy.double()
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(5, 6, 3, generator=gen, dtype=torch.float64)
    mask = torch.ones(5, 6, dtype=torch.bool)
    mask[:2, :3] = False  # left padding, as at an episode's start
    with torch.no_grad():
        cpu = policy(obs, mask)
        gpu = policy.to(cuda)(obs.to(cuda), mask.to(cuda))
    assert gpu.device.type == cuda.type
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-9, atol=1e-9)


def test_a_file_saved_from_the_device_loads_on_the_cpu(cuda: torch.device, tmp_path) -> None:
    """Checkpoints are read onto the CPU whatever device wrote them (a run trained on a GPU
    resumes or evaluates on a machine without one)."""
    path = tmp_path / "w.pt"
    save_torch(path, {"w": torch.arange(3.0, device=cuda)})
    w = load_torch(path, "checkpoint")["w"]
    assert w.device.type == "cpu" and torch.equal(w, torch.arange(3.0))
