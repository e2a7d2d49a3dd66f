"""Online evaluation: a learned policy rolled out in the environments its dataset came from.

The policy runs in ``n_envs`` vectorised gymnasium environments built with the SAME wrappers as
its training data (mask, noise, physics: read from the dataset's metadata), through
:func:`kalmanbc.data.run_episodes`, the library's one rollout loop, with the policy behind
:class:`kalmanbc.policies.VecDeployedPolicy`. Inference is batched over the environments by
:class:`kalmanbc.policies.DeployedPolicy`:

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
standard deviation, ``ddof = 1``), from :func:`kalmanbc.core.rollout.episode_statistics`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from kalmanbc.calibration.continuous import ContinuousCalibrator
from kalmanbc.core.checks import check_choice, check_positive_int
from kalmanbc.core.rollout import ONLINE_SEED, episode_statistics
from kalmanbc.data import env_info, run_episodes, validate_wrappers
from kalmanbc.data.collect import hides_state, rollout_dataset
from kalmanbc.data.vector_envs import VECTOR_ENVS
from kalmanbc.policies import Policy, VecDeployedPolicy
from kalmanbc.policies.deployment import MODES

__all__ = [
    "DEFAULT_EPISODES",
    "environment_of",
    "evaluate_online",
]

DEFAULT_EPISODES = 1000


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
    seed: int = ONLINE_SEED,
    mode: str | None = None,
    n_envs: int = 100,
    window: int | None = None,
    progress: bool = False,
    discount: float | None = None,
    vector_env: str = "auto",
    record: str | Path | None = None,
    command: str | None = None,
    sample: bool = False,
    sample_seed: int = 0,
    calibrator: ContinuousCalibrator | None = None,
) -> dict[str, Any]:
    """Roll ``policy`` out greedily for ``n_episodes`` episodes of ``env_id`` + ``wrappers``.

    Returns a JSON-ready dict: ``env_id, wrappers, runner`` (kind, mode, window), ``seed``,
    ``n_episodes``, ``cumulative_reward`` ``Σ_k G_k``, ``mean_return`` ``Ḡ``, ``stderr_return``
    ``s/√N``, ``std_return, min_return, max_return, mean_length``, ``seconds``, and per episode
    (``(N,)`` lists, in episode order) ``returns``, ``lengths`` and ``episode_seeds``. With
    ``discount`` γ also ``discounted``: ``{gamma, mean, stderr, returns}`` of ``Σ_t γ^t r_t`` per
    episode (what fitted Q evaluation estimates). ``vector_env``: the environments as numpy
    arrays where they apply (``"auto"``: CartPole, Acrobot), or always gymnasium's per-environment
    ``SyncVectorEnv`` (``"gymnasium"``); the episodes are the same bit for bit
    (:mod:`kalmanbc.data.vector_envs`).

    ``record``: also write the episodes as a dataset file there (the format of
    ``kalmanbc collect``, with the true states where a mask or noise hides them, the policy as
    the ``expert`` of its metadata and ``command`` as its command), so that ``kalmanbc monitor``,
    ``dataset info`` or a learner can read what the policy did; ``out["recorded"]`` names it.

    A continuous policy (a Box action space) acts with its squashed mean action, or with
    ``sample`` with a draw from its Gaussian, seeded by each episode's seed and ``sample_seed``;
    with a continuous ``calibrator`` (the run's ``calibrator.json``) the draws and the median come
    from the calibrated distribution (:class:`kalmanbc.policies.DeployedPolicy`), and
    ``runner`` names it.
    """
    if not isinstance(policy, Policy):
        raise ValueError(f"policy: expected a kalmanbc Policy, got {type(policy).__name__}")
    if mode is not None:  # None: as the policy was trained
        check_choice("mode", mode, MODES)
    n_episodes = check_positive_int("n_episodes", n_episodes)
    n_envs = check_positive_int("n_envs", n_envs)
    check_choice("vector_env", vector_env, VECTOR_ENVS)
    spec = validate_wrappers(wrappers)
    info = env_info(env_id, spec)
    if policy.continuous or info["n_actions"] is None:
        box = info.get("action_space")
        mine = policy.config.get("action_space")
        if info["obs_dim"] != policy.obs_dim or box != mine:
            theirs = box if box is not None else f"{info['n_actions']} actions"
            ours = mine if mine is not None else f"{policy.n_actions} actions"
            raise ValueError(
                f"policy maps obs_dim {policy.obs_dim} -> {ours}, but {env_id} has obs_dim "
                f"{info['obs_dim']} and {theirs}"
            )
    elif (info["obs_dim"], info["n_actions"]) != (policy.obs_dim, policy.n_actions):
        raise ValueError(
            f"policy maps obs_dim {policy.obs_dim} -> {policy.n_actions} actions, but {env_id} "
            f"has obs_dim {info['obs_dim']} and {info['n_actions']} actions"
        )
    n_envs = min(n_envs, n_episodes)  # run_episodes uses no more slots than episodes
    adapter = VecDeployedPolicy(
        policy,
        n_envs,
        mode=mode,
        window=window,
        sample=sample,
        seed=sample_seed,
        calibrator=calibrator,
    )
    rollout = run_episodes(
        env_id,
        adapter,
        n_episodes,
        seed,
        wrappers=spec,
        n_envs=n_envs,
        record=discount is not None or record is not None,
        record_state=record is not None and hides_state(spec),
        progress=progress,
        vector_env=vector_env,
    )
    if record is not None:
        source = {"kind": "policy", "policy": policy.kind, **adapter.runner.describe()}
        ds = rollout_dataset(rollout, info, spec, source, seed, n_episodes, n_envs, command)
        ds.save(record)
    returns = rollout.returns.astype(np.float64)
    stats = episode_statistics(returns, rollout.lengths)
    extra: dict[str, Any] = {}
    if discount is not None:
        # Steps are episode-major in time order: t restarts at each episode's first step.
        ep = np.asarray(rollout.episode)
        starts = np.r_[0, np.flatnonzero(ep[1:] != ep[:-1]) + 1]
        t = np.arange(ep.size) - np.repeat(starts, np.diff(np.r_[starts, ep.size]))
        disc = np.bincount(ep, weights=rollout.reward * discount**t, minlength=n_episodes)
        d = episode_statistics(disc)
        extra["discounted"] = {
            "gamma": float(discount),
            "mean": d["mean_return"],
            "stderr": d["stderr_return"],
            "returns": disc.tolist(),
        }
    return {
        "env_id": env_id,
        "wrappers": spec,
        "runner": adapter.runner.describe(),
        "seed": int(seed),
        "n_episodes": int(n_episodes),
        "n_envs": n_envs,
        "cumulative_reward": float(returns.sum()),
        **stats,
        "seconds": round(float(rollout.seconds), 3),
        "returns": returns.tolist(),
        "lengths": rollout.lengths.astype(int).tolist(),
        "episode_seeds": [int(s) for s in rollout.seeds],
        **extra,
        **({} if record is None else {"recorded": str(record)}),
    }
