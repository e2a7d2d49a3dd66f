"""Collection of offline datasets: an expert rolled out in wrapped, vectorised environments.

The expert picks ``a_t = argmax_a Q(s_t, a)`` (or epsilon-greedy) from the TRUE state ``s_t``;
the dataset stores the observation ``o_t`` that the wrappers (mask, noise) produce, so a policy
cloned from it must infer what the wrappers hide. Any policy can be the expert instead of a
Q-network: a function ``f(s (n, d)) -> actions (n,)``, an object with the
:class:`~kalmanbc.data.rollout.VecPolicy` protocol, or ``"module:attr"`` naming one
(:func:`kalmanbc.data.experts.resolve_expert`); the metadata's ``expert`` records which. Default
sizes follow the thesis: 800 training and 400 test episodes, collected with different seeds
(which share no episode).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from kalmanbc.data.dataset import SCHEMA_VERSION, Dataset
from kalmanbc.data.envs import env_info, validate_wrappers
from kalmanbc.data.experts import Expert, library_versions, resolve_expert
from kalmanbc.data.rollout import run_episodes

__all__ = [
    "CARTPOLE_VELOCITIES",
    "DEFAULT_TEST_EPISODES",
    "DEFAULT_TRAIN_EPISODES",
    "collect",
    "hides_state",
    "rollout_dataset",
]

DEFAULT_TRAIN_EPISODES = 800
DEFAULT_TEST_EPISODES = 400

#: The standard partially observed CartPole: cart velocity and pole angular velocity hidden.
CARTPOLE_VELOCITIES = [1, 3]


def collect(
    env_id: str,
    n_episodes: int = DEFAULT_TRAIN_EPISODES,
    seed: int = 0,
    wrappers: Sequence[dict[str, Any]] | None = None,
    epsilon: float = 0.0,
    expert: Expert | str | Path | Any | None = None,
    n_envs: int = 16,
    record_state: bool | None = None,
    command: str | None = None,
    progress: bool = False,
) -> Dataset:
    """Roll out the expert for ``n_episodes`` episodes and return the :class:`Dataset`.

    ``expert``: an :class:`Expert`, a path to a Q-network ``.pt`` or folder, ``None`` for the
    shipped expert of ``env_id``, or any policy: a callable ``obs (n, d) -> actions (n,)``, an
    object with the ``VecPolicy`` protocol, or ``"module:attr"`` naming one
    (:func:`~kalmanbc.data.experts.resolve_expert`). ``record_state`` (default: whenever a mask
    or noise wrapper changes the observation) also stores the true states ``state, next_state``.
    """
    spec = validate_wrappers(wrappers)
    info = env_info(env_id, spec)  # also checks the env id and the wrappers against obs_dim
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon!r}")
    policy = resolve_expert(expert, env_id, info["obs_dim"], info["n_actions"], epsilon=epsilon)
    if record_state is None:
        record_state = hides_state(spec)
    r = run_episodes(
        env_id,
        policy,
        n_episodes,
        seed,
        wrappers=spec,
        n_envs=n_envs,
        record=True,
        record_state=record_state,
        progress=progress,
    )
    return rollout_dataset(r, info, spec, policy.describe(), seed, n_episodes, n_envs, command)


def hides_state(wrappers: Sequence[dict[str, Any]]) -> bool:
    """Whether ``wrappers`` (validated) change what is observed (a mask or noise), so that a
    recorded dataset should also store the true states."""
    return any(w["kind"] in ("mask", "noise") for w in wrappers)


def rollout_dataset(
    rollout: Any,
    info: dict[str, Any],
    wrappers: list[dict[str, Any]],
    expert: dict[str, Any],
    seed: int,
    n_episodes: int,
    n_envs: int,
    command: str | None,
) -> Dataset:
    """The :class:`Dataset` of a recorded rollout (``run_episodes(record=True)``), with the
    metadata every collected file carries: the environment (``info``), ``wrappers``, what acted
    (``expert``), the seed and sizes, the command, the library versions, and the behaviour
    policy's mean return on these episodes (what an offline learner must beat)."""
    metadata = {
        **info,
        "wrappers": wrappers,
        "expert": expert,
        "seed": int(seed),
        "n_episodes": int(n_episodes),
        "n_envs": int(n_envs),
        "schema_version": SCHEMA_VERSION,
        "command": command,
        "versions": library_versions(),
    }
    ds = rollout.to_dataset(metadata)
    ds.metadata["behaviour_return"] = float(ds.episode_returns().mean())
    return ds
