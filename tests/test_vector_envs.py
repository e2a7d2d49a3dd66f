"""Tests of kalmanbc.data.vector_envs: the numpy CartPole and Acrobot give the same episodes, bit
for bit, as gymnasium's per-environment SyncVectorEnv (observations, true states, actions,
rewards, terminations, returns, lengths), with every wrapper kind, for a fixed rule and for
learned policies; the automatic choice; bad input."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from kalmanbc.core.rollout import episode_seeds
from kalmanbc.data import run_episodes
from kalmanbc.data import vector_envs as ve
from kalmanbc.data.vector_envs import NumpyVectorEnv, make_rollout_env
from kalmanbc.evaluation.online import evaluate_online
from kalmanbc.policies import VecDeployedPolicy, make_policy

FIELDS = ("obs", "state", "action", "reward", "next_obs", "next_state", "terminated",
          "truncated", "episode", "returns", "lengths")  # fmt: skip
MASK_CARTPOLE = [{"kind": "mask", "indices": [1, 3]}]
MASK_ACROBOT = [{"kind": "mask", "indices": [4, 5]}]  # the angular velocities
CASES = [
    ("CartPole-v1", []),
    ("CartPole-v1", MASK_CARTPOLE),
    ("Acrobot-v1", []),
    ("Acrobot-v1", MASK_ACROBOT),
    # every kind at once, in an order where each one matters (the freeze holds a noisy value)
    ("CartPole-v1", [{"kind": "physics", "params": {"length": 1.0, "force_mag": 7.0}},
                     {"kind": "noise", "std": 0.01}, {"kind": "freeze", "indices": [2]},
                     {"kind": "mask", "indices": [1]}]),
    ("Acrobot-v1", [{"kind": "physics", "params": {"LINK_MASS_2": 1.5, "torque_noise_max": 0.2}},
                    {"kind": "noise", "std": [0.01, 0.0, 0.0, 0.02, 0.1, 0.1]}]),
    ("CartPole-v0", []),
]  # fmt: skip


class ObsRule:
    """A fixed policy whose action depends on every bit it sees: ``floor(1e4 Σ|o|) mod A``, so
    a rollout that drifts by one ulp soon takes another action."""

    uses_state = False

    def __init__(self, n_actions: int) -> None:
        self.n_actions = n_actions

    def reset_env(self, env_index: int, episode_seed: int) -> None:
        pass

    def act(self, x: np.ndarray, env_indices: Sequence[int]) -> np.ndarray:
        return np.floor(np.abs(x).sum(1) * 1e4).astype(np.int64) % self.n_actions


def _both(env_id: str, wrappers: list[dict[str, Any]], make_policy_: Any, **kw: Any) -> dict:
    out = {}
    for vector_env in ("gymnasium", "numpy"):
        r = run_episodes(
            env_id, make_policy_(), seed=3, wrappers=wrappers, record_state=True,
            vector_env=vector_env, **kw,
        )  # fmt: skip
        out[vector_env] = {f: getattr(r, f) for f in FIELDS}
    return out


def _assert_same(out: dict) -> None:
    for f in FIELDS:
        a, b = out["gymnasium"][f], out["numpy"][f]
        assert a.dtype == b.dtype and a.shape == b.shape, f
        np.testing.assert_array_equal(a, b, err_msg=f)


@pytest.mark.parametrize("env_id, wrappers", CASES)
def test_the_numpy_env_replays_gymnasiums_episodes_bit_for_bit(
    env_id: str, wrappers: list[dict[str, Any]]
) -> None:
    A = 3 if env_id.startswith("Acrobot") else 2
    n_episodes = 6 if env_id.startswith("Acrobot") else 12
    out = _both(env_id, wrappers, lambda: ObsRule(A), n_episodes=n_episodes, n_envs=4)
    _assert_same(out)
    r = out["numpy"]
    # the rule takes every action, and the episodes end (CartPole's fall, Acrobot's run out of
    # time): the comparison covers the ends and the resets after them
    assert set(r["action"].tolist()) == set(range(A))
    assert (r["terminated"] if env_id.startswith("CartPole") else r["truncated"]).any()


@pytest.mark.slow
@pytest.mark.parametrize(
    "env_id, wrappers, name, kwargs",
    [
        ("CartPole-v1", MASK_CARTPOLE, "ff", {"hidden": 16}),
        ("CartPole-v1", MASK_CARTPOLE, "dkf", {"dt": 0.02, "latent_dim": 4, "window": 3,
                                               "control": True}),
        ("Acrobot-v1", MASK_ACROBOT, "dkf", {"dt": 0.2, "latent_dim": 4, "window": 3}),
    ],
)  # fmt: skip
def test_learned_policies_see_the_same_episodes(
    env_id: str, wrappers: list[dict[str, Any]], name: str, kwargs: dict[str, Any]
) -> None:
    cartpole = env_id.startswith("CartPole")
    d, A, n = (4, 2, 5) if cartpole else (6, 3, 2)  # Acrobot's episodes are 500 steps long
    policy = make_policy(name, d, A, seed=1, **kwargs)
    out = _both(env_id, wrappers, lambda: VecDeployedPolicy(policy, 2), n_episodes=n, n_envs=2)
    _assert_same(out)
    if not cartpole:
        return
    reports = [
        evaluate_online(policy, env_id, wrappers, n_episodes=4, seed=5, n_envs=2, vector_env=v)
        for v in ("gymnasium", "numpy")
    ]
    assert reports[0]["returns"] == reports[1]["returns"]
    assert reports[0]["lengths"] == reports[1]["lengths"]


def _acrobot_state_mismatches(n_envs: int = 4, steps: int = 300) -> int:
    """Float64 states of gymnasium's Acrobot-v1 and the numpy one after each of ``steps``
    random actions from the same seeds: the number of entries that differ (the observations
    are float32 and hide the last bits)."""
    envs = [gym.make("Acrobot-v1") for _ in range(n_envs)]
    vec = NumpyVectorEnv("Acrobot-v1", None, n_envs=n_envs)
    vec.reset(seed=list(range(n_envs)))
    for i, e in enumerate(envs):
        e.reset(seed=i)
    actions = np.random.default_rng(0).integers(0, 3, size=(steps, n_envs))
    bad = 0
    for a in actions:
        vec.step(a)
        for i, e in enumerate(envs):
            e.step(int(a[i]))
            bad += int((np.asarray(e.unwrapped.state) != vec.physics.state[:, i]).sum())
    return bad


def test_acrobots_float64_state_is_gymnasiums_after_every_step(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    assert _acrobot_state_mismatches() == 0
    # One ulp breaks it: gymnasium squares numpy scalars with the C library's pow, which
    # differs from x * x in the last bit now and then.
    monkeypatch.setattr(ve, "_square", lambda x: x * x)
    assert _acrobot_state_mismatches() > 0


def test_auto_takes_the_numpy_env_only_where_it_applies() -> None:
    assert isinstance(make_rollout_env("CartPole-v1", MASK_CARTPOLE, 2), NumpyVectorEnv)
    assert isinstance(make_rollout_env("Acrobot-v1", None, 2), NumpyVectorEnv)
    sync = gym.vector.SyncVectorEnv
    assert isinstance(make_rollout_env("CartPole-v1", None, 2, vector_env="gymnasium"), sync)
    assert isinstance(make_rollout_env("MountainCar-v0", None, 2), sync)
    # a numeric attribute of gymnasium's CartPoleEnv that the array simulator does not have
    odd = [{"kind": "physics", "params": {"screen_width": 300}}]
    assert isinstance(make_rollout_env("CartPole-v1", odd, 2), sync)
    with pytest.raises(ValueError, match="vector_env: 'numpy' cannot run this"):
        make_rollout_env("MountainCar-v0", None, 2, vector_env="numpy")


def test_bad_input_is_one_line_naming_the_argument() -> None:
    with pytest.raises(ValueError, match="vector_env"):
        make_rollout_env("CartPole-v1", None, 2, vector_env="fast")
    with pytest.raises(ValueError, match="vector_env"):
        evaluate_online(make_policy("ff", 4, 2), "CartPole-v1", n_episodes=2, vector_env="np")
    env = NumpyVectorEnv("CartPole-v1", None, n_envs=2)
    with pytest.raises(ValueError, match="actions: slots \\[0, 1\\] finished"):
        env.step(np.zeros(2, dtype=np.int64))  # never reset
    with pytest.raises(ValueError, match="seed: expected 2 seeds"):
        env.reset(seed=[1, 2, 3])
    env.reset(seed=[1, 2])
    with pytest.raises(ValueError, match="actions: expected \\(2,\\) ints in \\[0, 2\\)"):
        env.step(np.array([0, 2]))
    with pytest.raises(ValueError, match="reset_mask"):
        env.reset(options={"reset_mask": np.zeros(2, dtype=bool)})
    with pytest.raises(ValueError, match="indices must lie in"):  # make_env's own check
        NumpyVectorEnv("CartPole-v1", [{"kind": "mask", "indices": [4]}], n_envs=2)


def test_the_episode_seeds_replay_whatever_the_slot() -> None:
    # Episode k is reset with episode_seeds(S, n)[k] in any slot: the numpy env's returns do
    # not depend on n_envs either.
    runs = [
        run_episodes("CartPole-v1", ObsRule(2), 7, seed=8, n_envs=n, record=False).returns
        for n in (1, 3)
    ]
    np.testing.assert_array_equal(runs[0], runs[1])
    assert len(episode_seeds(8, 7)) == len(runs[0])
