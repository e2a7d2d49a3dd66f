"""SAC experts for Box action spaces: the actor's mean action, its files (loaded with torch
only), training with stable-baselines3, and the shipped Pendulum-v1 expert."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from kalmanbc.data.experts import EXPERTS_DIR
from kalmanbc.data.experts.gaussian import (
    GaussianActor,
    GaussianExpert,
    gaussian_expert_paths,
    load_gaussian_expert,
    save_gaussian_actor,
    train_sac,
)
from kalmanbc.data.experts.resolve import resolve_expert
from kalmanbc.files import read_json


def test_the_mean_action_is_the_squashed_actor_mean(tmp_path: Path) -> None:
    torch.manual_seed(0)
    actor = GaussianActor(3, 2, [-2.0, 0.0], [2.0, 1.0], hidden=[8])
    s = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    with torch.no_grad():
        mu = actor.mu(actor.latent(torch.from_numpy(s))).double().numpy()
    want = np.array([-2.0, 0.0]) + 0.5 * (np.tanh(mu) + 1) * np.array([4.0, 1.0])
    np.testing.assert_allclose(actor.mean_action(s), want, rtol=1e-6, atol=1e-6)
    save_gaussian_actor(actor, tmp_path / "sac_X.pt")
    back = load_gaussian_expert("X", path=tmp_path / "sac_X.pt")
    np.testing.assert_array_equal(back.act(s), actor.mean_action(s))
    assert back.describe()["kind"] == "sac"
    with pytest.raises(ValueError, match="bounds must be finite with low < high"):
        GaussianActor(3, 1, [1.0], [1.0])


def test_sac_training_copies_the_deterministic_policy() -> None:
    pytest.importorskip("stable_baselines3")
    # train_sac compares the copy with SB3's predict(deterministic=True) itself (1e-4).
    actor, seconds = train_sac("Pendulum-v1", seed=0, total_timesteps=120)
    assert actor.config["obs_dim"] == 3 and actor.config["low"] == [-2.0] and seconds > 0
    with pytest.raises(ValueError, match="no rl-baselines3-zoo SAC hyperparameters"):
        train_sac("MountainCarContinuous-v0", seed=0)


def test_the_shipped_pendulum_expert_loads_without_stable_baselines3(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)  # any import of it fails
    weights, manifest_path = gaussian_expert_paths("Pendulum-v1")
    assert weights.parent == EXPERTS_DIR and weights.is_file()
    manifest = read_json(manifest_path, dict, "manifest")
    assert manifest["algorithm"] == "stable_baselines3.SAC" and manifest["eval"]["episodes"] == 100
    # The zoo's SAC reaches about -150 on Pendulum-v1; the shipped one is within reach of it.
    assert manifest["eval"]["mean_return"] > -200
    expert = resolve_expert(None, "Pendulum-v1", 3, None)
    assert isinstance(expert, GaussianExpert)
    a = expert.act(np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]], dtype=np.float32))
    assert a.shape == (2, 1) and np.all(np.abs(a) <= 2.0)
    with pytest.raises(ValueError, match="epsilon-greedy exploration needs discrete actions"):
        resolve_expert(None, "Pendulum-v1", 3, None, epsilon=0.1)
    with pytest.raises(ValueError, match="reads obs_dim 3"):
        resolve_expert(None, "Pendulum-v1", 4, None)
