"""Vectorised episodes in wrapped environments: :func:`run_episodes` and :func:`evaluate_policy`.

:func:`run_episodes` builds the vector environment of a gymnasium id and wrappers and runs the
one rollout loop of kalmanbc, :func:`kalmanbc.core.rollout.rollout_loop`, in it (the protocol,
the per-episode seeds and the statistics are there too): collection records its transitions; the
evaluation of experts and of learned policies only sums rewards. Episode ``k`` of a run with seed
``S`` resets with ``episode_seeds(S, n)[k]`` whatever slot runs it, so the result is the same for
any ``n_envs``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from kalmanbc.core.checks import check_choice, check_positive_int
from kalmanbc.core.rollout import (
    ONLINE_SEED,
    VecPolicy,
    episode_seeds,
    episode_statistics,
    rollout_loop,
)
from kalmanbc.data.dataset import Dataset
from kalmanbc.data.envs import validate_wrappers
from kalmanbc.data.vector_envs import VECTOR_ENVS, make_rollout_env

__all__ = ["Rollout", "VecPolicy", "episode_seeds", "evaluate_policy", "run_episodes"]


@dataclass
class Rollout:
    """Per-step arrays (episode-major, time order within an episode) and per-episode summaries.

    ``obs, next_obs (N, d)`` float32 as observed; ``state, next_state (N, d)`` float32 true
    states (only with ``record_state``); ``action (N,)`` int64; ``reward (N,)`` float32;
    ``terminated, truncated (N,)`` bool; ``episode (N,)`` int64 in ``0..E-1``.
    ``returns, lengths, seeds (E,)``. Step arrays are ``None`` when not recorded.
    """

    returns: np.ndarray
    lengths: np.ndarray
    seeds: np.ndarray
    seconds: float
    obs: np.ndarray | None = None
    action: np.ndarray | None = None
    reward: np.ndarray | None = None
    next_obs: np.ndarray | None = None
    terminated: np.ndarray | None = None
    truncated: np.ndarray | None = None
    episode: np.ndarray | None = None
    state: np.ndarray | None = None
    next_state: np.ndarray | None = None

    def to_dataset(self, metadata: dict[str, Any]) -> Dataset:
        """The recorded steps as a :class:`Dataset` (needs ``run_episodes(record=True)``)."""
        steps = (self.obs, self.action, self.reward, self.next_obs, self.terminated,
                 self.truncated, self.episode)  # fmt: skip
        if any(a is None for a in steps):
            raise ValueError("rollout: expected recorded steps (run_episodes(record=True))")
        return Dataset(
            obs=self.obs,
            action=self.action,
            reward=self.reward,
            next_obs=self.next_obs,
            terminated=self.terminated,
            truncated=self.truncated,
            episode=self.episode,
            metadata=metadata,
            episode_seed=self.seeds,
            state=self.state,
            next_state=self.next_state,
        )


def run_episodes(
    env_id: str,
    policy: VecPolicy,
    n_episodes: int,
    seed: int,
    wrappers: Sequence[dict[str, Any]] | None = None,
    n_envs: int = 16,
    record: bool = True,
    record_state: bool = False,
    progress: bool = False,
    vector_env: str = "auto",
) -> Rollout:
    """Roll ``policy`` out for ``n_episodes`` episodes in ``n_envs`` wrapped environments.

    Builds the vector environment (:func:`kalmanbc.data.vector_envs.make_rollout_env`: numpy
    arrays for CartPole and Acrobot with ``vector_env="auto"``, gymnasium's ``SyncVectorEnv``
    otherwise or with ``"gymnasium"``; the same episodes either way) and runs
    :func:`kalmanbc.core.rollout.rollout_loop` in it.
    """
    n_episodes = check_positive_int("n_episodes", n_episodes)
    n_envs = check_positive_int("n_envs", n_envs)
    check_choice("vector_env", vector_env, VECTOR_ENVS)
    spec = validate_wrappers(wrappers)
    seeds = episode_seeds(seed, n_episodes)
    n_envs = min(n_envs, n_episodes)
    t0 = time.perf_counter()
    vec = make_rollout_env(env_id, spec, n_envs=n_envs, vector_env=vector_env)
    try:
        arrays = rollout_loop(
            vec,
            policy,
            seeds,
            record=record,
            record_state=record_state,
            progress=progress,
            desc=env_id,
        )
    finally:
        vec.close()
    return Rollout(seeds=seeds, seconds=time.perf_counter() - t0, **arrays)


def evaluate_policy(
    policy: VecPolicy,
    env_id: str,
    n_episodes: int = 100,
    seed: int = ONLINE_SEED,
    wrappers: Sequence[dict[str, Any]] | None = None,
    n_envs: int = 16,
    progress: bool = False,
    vector_env: str = "auto",
) -> dict[str, float]:
    """Mean, std, min, max return (and mean length) of ``policy`` over ``n_episodes``
    (``vector_env`` as in :func:`run_episodes`)."""
    r = run_episodes(
        env_id,
        policy,
        n_episodes,
        seed,
        wrappers=wrappers,
        n_envs=n_envs,
        record=False,
        progress=progress,
        vector_env=vector_env,
    )
    return {
        **episode_statistics(r.returns, r.lengths),
        "episodes": n_episodes,
        "seconds": round(r.seconds, 2),
    }
