"""Environments, wrappers, experts, collection and datasets.

A layer above :mod:`kalmanbc.core`, beside :mod:`kalmanbc.policies` (neither imports the other).


* :mod:`~kalmanbc.data.envs`: ``make_env`` / ``make_vec_env`` by gymnasium id with a
  serialisable wrapper spec (mask, noise, physics); the true state rides in ``info["state"]``.
* :mod:`~kalmanbc.data.experts`: DQN experts (the zoo's hyperparameters, the Q-network, torch-only
  loading, any policy as the expert, SB3 training, sub-optimal checkpoints), epsilon-greedy.
* :mod:`~kalmanbc.data.rollout`: ``run_episodes`` (the rollout loop of
  :mod:`kalmanbc.core.rollout` in environments built from an id and wrappers); ``evaluate_policy``.
* :mod:`~kalmanbc.data.collect`: ``collect`` an expert's dataset.
* :mod:`~kalmanbc.data.dataset`: the ``.npz`` format, ``load_dataset`` / ``save_dataset``.
* :mod:`~kalmanbc.data.sequences`: ``EpisodeDataset``, whole episodes for recursive policies.
* :mod:`~kalmanbc.data.windows`: ``WindowDataset`` (its padding rule is
  :func:`kalmanbc.core.windows.window_mask`) and ``split_episodes``.
"""

from kalmanbc.data.collect import CARTPOLE_VELOCITIES, collect
from kalmanbc.data.dataset import (
    SCHEMA_VERSION,
    Dataset,
    load_dataset,
    save_dataset,
    synthetic_dataset,
)
from kalmanbc.data.envs import (
    env_dt,
    env_info,
    make_env,
    make_vec_env,
    parse_wrapper_args,
    validate_wrappers,
)
from kalmanbc.data.experts import Expert, QNetwork, load_expert, train_until_solved
from kalmanbc.data.rollout import VecPolicy, episode_seeds, evaluate_policy, run_episodes
from kalmanbc.data.sequences import EpisodeDataset
from kalmanbc.data.windows import WindowDataset, split_episodes

__all__ = [
    "CARTPOLE_VELOCITIES",
    "SCHEMA_VERSION",
    "Dataset",
    "EpisodeDataset",
    "Expert",
    "QNetwork",
    "VecPolicy",
    "WindowDataset",
    "collect",
    "env_dt",
    "env_info",
    "episode_seeds",
    "evaluate_policy",
    "load_dataset",
    "load_expert",
    "make_env",
    "make_vec_env",
    "parse_wrapper_args",
    "run_episodes",
    "save_dataset",
    "split_episodes",
    "synthetic_dataset",
    "train_until_solved",
    "validate_wrappers",
]
