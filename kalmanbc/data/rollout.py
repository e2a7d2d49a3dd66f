"""Vectorised episodes: any batched policy rolled out in wrapped environments with explicit seeds.

:func:`run_episodes` is the one rollout loop of kalmanbc: collection records its transitions;
the evaluation of experts (and of learned policies, by the layer above) only sums rewards.
Episode ``k`` of a run with seed ``S`` resets with :func:`episode_seeds` ``(S, n)[k]`` whatever
slot of the vector environment runs it, so the result is the same for any ``n_envs``.

The vector environment runs with autoreset DISABLED: a finished slot is reset here, with the
next episode's seed, so the reset step is never mistaken for a transition and ``next_obs`` of a
final step is the true final observation.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from kalmanbc.data.dataset import Dataset
from kalmanbc.data.envs import make_vec_env, validate_wrappers


class VecPolicy(Protocol):
    """A policy for several environments at once.

    ``uses_state``: True if :meth:`act` gets the true states (experts), False if it gets the
    wrapped observations (learned policies). ``reset_env(i, seed)`` is called when a new episode
    starts in slot ``i``; ``act(x (n, d), env_indices (n,)) -> actions (n,)`` for the active slots.
    """

    uses_state: bool

    def reset_env(self, env_index: int, episode_seed: int) -> None: ...

    def act(self, x: np.ndarray, env_indices: Sequence[int]) -> np.ndarray: ...


def episode_seeds(seed: int, n_episodes: int) -> np.ndarray:
    """Reset seeds ``(n_episodes,) int64`` of a run: episode ``k`` gets a 63-bit hash of
    ``(seed, k)``, so runs with different seeds share no episode and a longer run extends a
    shorter one."""
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    if n_episodes < 0:
        raise ValueError(f"n_episodes must be >= 0, got {n_episodes}")
    return np.array(
        [
            np.random.SeedSequence([int(seed), k]).generate_state(1, np.uint64)[0] >> np.uint64(1)
            for k in range(n_episodes)
        ],
        dtype=np.int64,
    )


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
) -> Rollout:
    """Roll ``policy`` out for ``n_episodes`` episodes in ``n_envs`` wrapped environments."""
    if not isinstance(n_episodes, (int, np.integer)) or n_episodes < 1:
        raise ValueError(f"n_episodes must be an int >= 1, got {n_episodes!r}")
    if not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
        raise ValueError(f"n_envs must be an int >= 1, got {n_envs!r}")
    spec = validate_wrappers(wrappers)
    seeds = episode_seeds(seed, n_episodes)
    n_envs = int(min(n_envs, n_episodes))
    t0 = time.perf_counter()
    vec = make_vec_env(env_id, spec, n_envs=n_envs)
    returns = np.zeros(n_episodes, dtype=np.float64)
    lengths = np.zeros(n_episodes, dtype=np.int64)
    cols: dict[str, list[np.ndarray]] = {
        k: []
        for k in (
            "obs",
            "action",
            "reward",
            "next_obs",
            "terminated",
            "truncated",
            "episode",
            "state",
            "next_state",
        )
    }

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_episodes, unit="ep", desc=f"{env_id}", leave=False)
    try:
        obs, info = vec.reset(seed=[int(s) for s in seeds[:n_envs]])
        state = info["state"]
        slot_episode = np.arange(n_envs, dtype=np.int64)
        active = np.ones(n_envs, dtype=bool)
        for i in range(n_envs):
            policy.reset_env(i, int(seeds[i]))
        next_episode = n_envs
        actions = np.zeros(n_envs, dtype=np.int64)
        while active.any():
            idx = np.flatnonzero(active)
            x = state if policy.uses_state else obs
            actions[:] = 0  # idle slots take action 0; their steps are discarded
            actions[idx] = np.asarray(policy.act(x[idx], idx), dtype=np.int64)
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
                        if bar is not None:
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
        vec.close()
        if bar is not None:
            bar.close()
    seconds = time.perf_counter() - t0
    out = Rollout(returns=returns, lengths=lengths, seeds=seeds, seconds=seconds)
    if record:
        episode = np.concatenate(cols["episode"])
        # Stable sort: episode-major, and time order within each episode is kept.
        order = np.argsort(episode, kind="stable")
        out.episode = episode[order]
        out.obs = np.concatenate(cols["obs"]).astype(np.float32)[order]
        out.action = np.concatenate(cols["action"])[order]
        out.reward = np.concatenate(cols["reward"])[order]
        out.next_obs = np.concatenate(cols["next_obs"]).astype(np.float32)[order]
        out.terminated = np.concatenate(cols["terminated"]).astype(bool)[order]
        out.truncated = np.concatenate(cols["truncated"]).astype(bool)[order]
        if record_state:
            out.state = np.concatenate(cols["state"]).astype(np.float32)[order]
            out.next_state = np.concatenate(cols["next_state"]).astype(np.float32)[order]
    return out


def summarize_returns(returns: np.ndarray, lengths: np.ndarray | None = None) -> dict[str, float]:
    """``{mean_return, std_return, min_return, max_return[, mean_length]}`` of ``returns (E,)``."""
    r = np.asarray(returns, dtype=np.float64)
    out = {
        "mean_return": float(r.mean()),
        "std_return": float(r.std()),
        "min_return": float(r.min()),
        "max_return": float(r.max()),
    }
    if lengths is not None:
        out["mean_length"] = float(np.mean(lengths))
    return out


def evaluate_policy(
    policy: VecPolicy,
    env_id: str,
    n_episodes: int = 100,
    seed: int = 10_000,
    wrappers: Sequence[dict[str, Any]] | None = None,
    n_envs: int = 16,
    progress: bool = False,
) -> dict[str, float]:
    """Mean, std, min, max return (and mean length) of ``policy`` over ``n_episodes``."""
    r = run_episodes(
        env_id,
        policy,
        n_episodes,
        seed,
        wrappers=wrappers,
        n_envs=n_envs,
        record=False,
        progress=progress,
    )
    return {
        **summarize_returns(r.returns, r.lengths),
        "episodes": n_episodes,
        "seconds": round(r.seconds, 2),
    }
