"""Online evaluation: a learned policy rolled out in the environments its dataset came from.

The policy runs in ``n_envs`` vectorised gymnasium environments built with the SAME wrappers as
its training data (mask, noise, physics: read from the dataset's metadata), through
:func:`kalmanbc.data.run_episodes`, the library's one rollout loop. Inference is batched over
the environments by :class:`kalmanbc.policies.PolicyRunner`:

``window`` (default)
    the last L observations (L = the policy's training context) are fed to ``policy.forward``
    every step; the first L - 1 steps of an episode are left-padded with zeros and mask False,
    exactly as :class:`kalmanbc.data.WindowDataset` pads them in training;
``stream``
    ``policy.step`` carries the recurrent state (the filter's (x, P), the LSTM's (h, c)) since the
    episode began: O(1) per step, and equal to ``window`` for the first L steps.

Actions are greedy, ``a_t = argmax_a logits_t``. The previous action (the DKF's control input) is
-1 at an episode's first step, as in training.

Seeds. Episode ``k`` of a run with seed ``S`` is reset with ``episode_seeds(S, n)[k]`` whatever
slot runs it (the observation noise is re-seeded from it too), so the returns do not depend on
``n_envs``, a run with more episodes extends one with fewer, and the report's ``episode_seeds``
replay any episode. The report gives the cumulative reward ``Σ_k G_k`` over the N episodes, the
per-episode mean ``Ḡ = (1/N) Σ_k G_k`` and its standard error ``s / √N`` (``s`` the sample
standard deviation, ``ddof = 1``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from kalmanbc.data import env_info, run_episodes, validate_wrappers
from kalmanbc.policies import Policy, PolicyRunner

DEFAULT_EPISODES = 1000
DEFAULT_SEED = 20_000
MODES = ("window", "stream")


class RunnerPolicy:
    """A :class:`~kalmanbc.policies.PolicyRunner` behind the :class:`kalmanbc.data.VecPolicy`
    protocol of :func:`kalmanbc.data.run_episodes`.

    The runner keeps one window (or recurrent state) per slot of the vector environment, for all
    ``n_envs`` slots at once, so every step is ONE batched call ``(n_envs, L, d) -> (n_envs, A)``.
    ``reset_env(i, seed)`` marks slot ``i`` as starting an episode; the runner restarts the
    marked slots (``reset_where``) just before the next action. ``act(x (n, d), env_indices
    (n,))`` writes the active slots' observations, steps every slot and returns the active
    slots' greedy actions ``(n,) int64``; slots that have finished for good keep stepping on
    their last observation, and their actions are discarded by ``run_episodes``.
    """

    uses_state = False

    def __init__(
        self, policy: Policy, n_envs: int, mode: str = "window", window: int | None = None
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
        if not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
            raise ValueError(f"n_envs: expected an int >= 1, got {n_envs!r}")
        policy.eval()
        self.runner = PolicyRunner(policy, mode=mode, window=window)
        self.n_envs = int(n_envs)
        self.runner.reset(self.n_envs)
        dtype = next(policy.parameters()).dtype
        self._obs = torch.zeros(self.n_envs, policy.obs_dim, dtype=dtype)
        self._restart = np.zeros(self.n_envs, dtype=bool)

    def reset_env(self, env_index: int, episode_seed: int) -> None:
        self._restart[env_index] = True

    def act(self, x: np.ndarray, env_indices: Sequence[int]) -> np.ndarray:
        if self._restart.any():
            self.runner.reset_where(torch.from_numpy(self._restart.copy()))
            self._restart[:] = False
        idx = torch.as_tensor(np.asarray(env_indices, dtype=np.int64))
        self._obs[idx] = torch.as_tensor(np.asarray(x), dtype=self._obs.dtype)
        actions = self.runner.act(self._obs)
        return actions[idx].numpy()


def standard_error(values: Sequence[float] | np.ndarray) -> float:
    """``s / √n`` with the sample standard deviation ``s`` (ddof = 1); 0.0 for n = 1."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1 or v.size == 0:
        raise ValueError(f"values must be a non-empty 1-d sequence, got shape {v.shape}")
    if v.size == 1:
        return 0.0
    return float(v.std(ddof=1) / math.sqrt(v.size))


def environment_of(metadata: Mapping[str, Any]) -> tuple[str, list[dict[str, Any]]]:
    """``(env_id, wrappers)`` of a dataset's metadata (what online evaluation must rebuild)."""
    env_id = metadata.get("env_id")
    if not isinstance(env_id, str) or not env_id or env_id == "Synthetic":
        raise ValueError(
            f"metadata: expected the gymnasium env_id the data came from, got {env_id!r}"
        )
    return env_id, validate_wrappers(metadata.get("wrappers") or [])


def evaluate_online(
    policy: Policy,
    env_id: str,
    wrappers: Sequence[dict[str, Any]] | None = None,
    n_episodes: int = DEFAULT_EPISODES,
    seed: int = DEFAULT_SEED,
    mode: str = "window",
    n_envs: int = 100,
    window: int | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Roll ``policy`` out greedily for ``n_episodes`` episodes of ``env_id`` + ``wrappers``.

    Returns a JSON-ready dict: ``env_id, wrappers, runner`` (kind, mode, window), ``seed``,
    ``n_episodes``, ``cumulative_reward`` ``Σ_k G_k``, ``mean_return`` ``Ḡ``, ``stderr_return``
    ``s/√N``, ``std_return, min_return, max_return, mean_length``, ``seconds``, and per episode
    (``(N,)`` lists, in episode order) ``returns``, ``lengths`` and ``episode_seeds``.
    """
    if not isinstance(policy, Policy):
        raise ValueError(f"policy: expected a kalmanbc Policy, got {type(policy).__name__}")
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    if not isinstance(n_episodes, (int, np.integer)) or n_episodes < 1:
        raise ValueError(f"n_episodes: expected an int >= 1, got {n_episodes!r}")
    if not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
        raise ValueError(f"n_envs: expected an int >= 1, got {n_envs!r}")
    spec = validate_wrappers(wrappers)
    info = env_info(env_id, spec)
    if (info["obs_dim"], info["n_actions"]) != (policy.obs_dim, policy.n_actions):
        raise ValueError(
            f"policy maps obs_dim {policy.obs_dim} -> {policy.n_actions} actions, but {env_id} "
            f"has obs_dim {info['obs_dim']} and {info['n_actions']} actions"
        )
    n_envs = int(min(n_envs, n_episodes))  # run_episodes uses no more slots than episodes
    adapter = RunnerPolicy(policy, n_envs, mode=mode, window=window)
    rollout = run_episodes(
        env_id,
        adapter,
        int(n_episodes),
        seed,
        wrappers=spec,
        n_envs=n_envs,
        record=False,
        progress=progress,
    )
    returns = rollout.returns.astype(np.float64)
    return {
        "env_id": env_id,
        "wrappers": spec,
        "runner": adapter.runner.describe(),
        "seed": int(seed),
        "n_episodes": int(n_episodes),
        "n_envs": n_envs,
        "cumulative_reward": float(returns.sum()),
        "mean_return": float(returns.mean()),
        "stderr_return": standard_error(returns),
        "std_return": float(returns.std(ddof=1)) if returns.size > 1 else 0.0,
        "min_return": float(returns.min()),
        "max_return": float(returns.max()),
        "mean_length": float(rollout.lengths.mean()),
        "seconds": round(float(rollout.seconds), 3),
        "returns": returns.tolist(),
        "lengths": rollout.lengths.astype(int).tolist(),
        "episode_seeds": [int(s) for s in rollout.seeds],
    }
