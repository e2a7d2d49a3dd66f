"""The rollout protocol, the one rollout loop, per-episode seeds and episode statistics.

A batched policy (an expert, or a learned policy behind
:class:`kalmanbc.policies.VecDeployedPolicy`) implements :class:`VecPolicy`; :func:`rollout_loop`
steps it through a gymnasium vector environment; :func:`kalmanbc.data.run_episodes` builds that
environment from an id and wrappers and calls it. Episode ``k`` of a run with seed ``S`` resets
with :func:`episode_seeds` ``(S, n)[k]`` whatever slot of the vector environment runs it, so the
result is the same for any number of environments.

The vector environment runs with autoreset DISABLED: a finished slot is reset here, with the next
episode's seed, so the reset step is never mistaken for a transition and ``next_obs`` of a final
step is the true final observation.

Statistics (:func:`episode_statistics`): over the N episodes' returns ``G_k``, the mean
``Ḡ = (1/N) Σ_k G_k``, the sample standard deviation ``s`` (ddof = 1) and the standard error
``s / √N``, everywhere in kalmanbc.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from kalmanbc.core.checks import check_nonnegative_int, check_positive_int
from kalmanbc.core.progress import progress_bar

__all__ = [
    "ONLINE_SEED",
    "OPTIONAL_STEP_FIELDS",
    "STEP_DTYPES",
    "STEP_FIELDS",
    "VecPolicy",
    "episode_seeds",
    "episode_statistics",
    "mean_se",
    "rollout_loop",
    "standard_error",
]

#: the per-step arrays a recorded rollout (and a dataset) holds, in this order, with their dtypes;
#: ``state`` / ``next_state`` only where the environment exposes its true state
STEP_DTYPES: dict[str, type] = {
    "obs": np.float32,
    "action": np.int64,
    "reward": np.float32,
    "next_obs": np.float32,
    "terminated": np.bool_,
    "truncated": np.bool_,
    "episode": np.int64,
    "state": np.float32,
    "next_state": np.float32,
}
STEP_FIELDS = tuple(STEP_DTYPES)
#: the step fields a dataset may lack
OPTIONAL_STEP_FIELDS = ("state", "next_state")


class VecPolicy(Protocol):
    """A policy for several environments at once.

    ``uses_state``: True if :meth:`act` gets the true states (experts), False if it gets the
    wrapped observations (learned policies). ``reset_env(i, seed)`` is called when a new episode
    starts in slot ``i``; ``act(x (n, d), env_indices (n,)) -> actions (n,)`` for the active slots.
    """

    uses_state: bool

    def reset_env(self, env_index: int, episode_seed: int) -> None: ...

    def act(self, x: np.ndarray, env_indices: Sequence[int]) -> np.ndarray: ...


#: The default seed of online episodes, the one seed of ``kalmanbc evaluate``, ``shift`` and
#: ``expert eval`` (and of :func:`kalmanbc.data.evaluate_policy` and
#: :func:`kalmanbc.evaluation.evaluate_online`): by default an expert and the policies cloned
#: from it play the same episodes (:func:`episode_seeds` of it), so their returns compare on
#: common random numbers. It is apart from the data's seeds (``collect`` 0 and 1) and from the
#: episodes ``expert train`` chooses its checkpoint on (10000), so neither training nor model
#: selection has seen them. 20000 was ``evaluate``'s default before there was one convention,
#: so every recorded ``evaluate`` command keeps its meaning.
ONLINE_SEED = 20_000


def episode_seeds(seed: int, n_episodes: int) -> np.ndarray:
    """Reset seeds ``(n_episodes,) int64`` of a run: episode ``k`` gets a 63-bit hash of
    ``(seed, k)``, so runs with different seeds share no episode and a longer run extends a
    shorter one."""
    seed = check_nonnegative_int("seed", seed)
    n_episodes = check_nonnegative_int("n_episodes", n_episodes)
    return np.array(
        [
            np.random.SeedSequence([seed, k]).generate_state(1, np.uint64)[0] >> np.uint64(1)
            for k in range(n_episodes)
        ],
        dtype=np.int64,
    )


def standard_error(values: Sequence[float] | np.ndarray) -> float:
    """``s / √n`` with the sample standard deviation ``s`` (ddof = 1); 0.0 for n = 1."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1 or v.size == 0:
        raise ValueError(f"values: expected a non-empty 1-d sequence, got shape {v.shape}")
    if v.size == 1:
        return 0.0
    return float(v.std(ddof=1) / math.sqrt(v.size))


def mean_se(values: Sequence[float | None]) -> dict[str, Any]:
    """``{"mean", "se", "n", "values"}`` over trials: the mean and :func:`standard_error` of the
    finite values (``None`` and non-finite values are left out; all ``None`` when none is left)."""
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    if not v:
        return {"mean": None, "se": None, "n": 0, "values": []}
    return {"mean": float(np.mean(v)), "se": standard_error(v), "n": len(v), "values": v}


def episode_statistics(
    returns: Sequence[float] | np.ndarray, lengths: Sequence[int] | np.ndarray | None = None
) -> dict[str, float]:
    """``{mean_return, std_return, stderr_return, min_return, max_return[, mean_length]}`` of
    ``returns (E,)``; ``std_return`` is the sample standard deviation (ddof = 1; 0.0 for E = 1)."""
    r = np.asarray(returns, dtype=np.float64)
    if r.ndim != 1 or r.size == 0:
        raise ValueError(f"returns: expected a non-empty 1-d sequence, got shape {r.shape}")
    out = {
        "mean_return": float(r.mean()),
        "std_return": float(r.std(ddof=1)) if r.size > 1 else 0.0,
        "stderr_return": standard_error(r),
        "min_return": float(r.min()),
        "max_return": float(r.max()),
    }
    if lengths is not None:
        out["mean_length"] = float(np.mean(lengths))
    return out


def _box_shape(vec: Any) -> tuple[int, ...] | None:
    """The shape ``(k,)`` of one action when ``vec``'s action space is a Box, else None."""
    space = getattr(vec, "single_action_space", None)
    if space is None or type(space).__name__ != "Box":
        return None
    return tuple(int(n) for n in space.shape)


def _box_actions(raw: Any, shape: tuple[int, ...]) -> np.ndarray:
    """A policy's continuous actions as float32 of ``shape (n, k)``, refused when not so."""
    a = np.asarray(raw, dtype=np.float32)
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise ValueError(
            f"policy: expected finite continuous actions of shape {shape}, got shape {a.shape}"
            + ("" if a.shape != shape else " with non-finite entries")
        )
    return a


def rollout_loop(
    vec: Any,
    policy: VecPolicy,
    seeds: np.ndarray,
    record: bool = True,
    record_state: bool = False,
    progress: bool = False,
    desc: str = "",
) -> dict[str, np.ndarray]:
    """Run ``len(seeds)`` episodes of ``policy`` in the vector environment ``vec``.

    ``vec`` has ``num_envs`` slots, autoreset disabled, and puts the true state in
    ``info["state"]``. Returns ``returns (E,) float64``, ``lengths (E,) int64`` and, with
    ``record``, the per-step arrays of :data:`STEP_FIELDS` (``state``/``next_state`` only with
    ``record_state``), episode-major and in time order within an episode.
    """
    n_episodes = check_positive_int("n_episodes", len(seeds))
    n_envs = int(vec.num_envs)
    if n_envs > n_episodes:
        raise ValueError(f"vec: expected at most {n_episodes} environments, got {n_envs}")
    returns = np.zeros(n_episodes, dtype=np.float64)
    lengths = np.zeros(n_episodes, dtype=np.int64)
    cols: dict[str, list[np.ndarray]] = {k: [] for k in STEP_FIELDS}
    bar = progress_bar(
        n_episodes, desc or "episodes", unit="episode", enabled=progress, leave=False
    )
    try:
        obs, info = vec.reset(seed=[int(s) for s in seeds[:n_envs]])
        state = info["state"]
        slot_episode = np.arange(n_envs, dtype=np.int64)
        active = np.ones(n_envs, dtype=bool)
        for i in range(n_envs):
            policy.reset_env(i, int(seeds[i]))
        next_episode = n_envs
        box = _box_shape(vec)
        if box is None:
            actions = np.zeros(n_envs, dtype=np.int64)
        else:
            actions = np.zeros((n_envs, *box), dtype=np.float32)
        while active.any():
            idx = np.flatnonzero(active)
            x = state if policy.uses_state else obs
            actions[:] = 0  # idle slots take action 0; their steps are discarded
            if box is None:
                actions[idx] = np.asarray(policy.act(x[idx], idx), dtype=np.int64)
            else:
                actions[idx] = _box_actions(policy.act(x[idx], idx), (idx.size, *box))
            next_obs, reward, terminated, truncated, info = vec.step(actions)
            next_state = info["state"]
            ep = slot_episode[idx]
            np.add.at(returns, ep, reward[idx])
            lengths[ep] += 1
            if record:
                cols["obs"].append(obs[idx])
                cols["action"].append(actions[idx].copy())
                cols["reward"].append(reward[idx].astype(np.float32))
                cols["next_obs"].append(next_obs[idx])
                cols["terminated"].append(terminated[idx])
                cols["truncated"].append(truncated[idx])
                cols["episode"].append(ep)
                if record_state:
                    cols["state"].append(state[idx])
                    cols["next_state"].append(next_state[idx])
            done = terminated | truncated
            if done.any():
                # Idle slots are reset too: DISABLED autoreset refuses to step a finished env.
                reset_seeds: list[int | None] = [None] * n_envs
                for i in np.flatnonzero(done):
                    if active[i]:
                        bar.update(1)
                        if next_episode < n_episodes:
                            slot_episode[i] = next_episode
                            reset_seeds[i] = int(seeds[next_episode])
                            policy.reset_env(int(i), int(seeds[next_episode]))
                            next_episode += 1
                        else:
                            active[i] = False
                r_obs, r_info = vec.reset(seed=reset_seeds, options={"reset_mask": done.copy()})
                next_obs = next_obs.copy()
                next_state = next_state.copy()
                next_obs[done] = r_obs[done]
                next_state[done] = r_info["state"][done]
            obs, state = next_obs, next_state
    finally:
        bar.close()
    out: dict[str, np.ndarray] = {"returns": returns, "lengths": lengths}
    if record:
        episode = np.concatenate(cols["episode"])
        # Stable sort: episode-major, and time order within each episode is kept.
        order = np.argsort(episode, kind="stable")
        out["episode"] = episode[order]
        out["obs"] = np.concatenate(cols["obs"]).astype(np.float32)[order]
        out["action"] = np.concatenate(cols["action"])[order]
        out["reward"] = np.concatenate(cols["reward"])[order]
        out["next_obs"] = np.concatenate(cols["next_obs"]).astype(np.float32)[order]
        out["terminated"] = np.concatenate(cols["terminated"]).astype(bool)[order]
        out["truncated"] = np.concatenate(cols["truncated"]).astype(bool)[order]
        if record_state:
            out["state"] = np.concatenate(cols["state"]).astype(np.float32)[order]
            out["next_state"] = np.concatenate(cols["next_state"]).astype(np.float32)[order]
    return out
