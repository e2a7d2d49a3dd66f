"""Vectorised rollouts and collection: per-episode seeds, no autoreset transitions, true state."""

from __future__ import annotations

import numpy as np
import pytest

from kalmanbc.data.collect import collect
from kalmanbc.data.envs import make_env
from kalmanbc.data.experts import load_expert
from kalmanbc.data.rollout import episode_seeds, evaluate_policy, run_episodes


class _Heuristic:
    """A deterministic CartPole controller on the true state that drops the pole in ~50 steps."""

    uses_state = True

    def reset_env(self, env_index: int, episode_seed: int) -> None:
        pass

    def act(self, x: np.ndarray, env_indices: object) -> np.ndarray:
        return (x[:, 2] > 0).astype(np.int64)


def test_episode_seeds_are_deterministic_distinct_and_prefix_stable() -> None:
    a = episode_seeds(0, 50)
    np.testing.assert_array_equal(a, episode_seeds(0, 50))
    np.testing.assert_array_equal(a[:20], episode_seeds(0, 20))
    assert len(set(a) | set(episode_seeds(1, 50))) == 100
    assert a.dtype == np.int64 and a.min() >= 0
    with pytest.raises(ValueError, match="seed"):
        episode_seeds(-1, 3)


def test_result_does_not_depend_on_the_number_of_envs() -> None:
    r1 = run_episodes("CartPole-v1", _Heuristic(), 7, seed=5, n_envs=1)
    r4 = run_episodes("CartPole-v1", _Heuristic(), 7, seed=5, n_envs=4)
    assert len(set(r1.lengths.tolist())) > 1  # episodes of different lengths
    for name in ("obs", "action", "reward", "next_obs", "terminated", "truncated", "episode"):
        np.testing.assert_array_equal(getattr(r1, name), getattr(r4, name), err_msg=name)
    np.testing.assert_array_equal(r1.returns, r4.returns)


def test_transitions_chain_within_episodes_and_start_at_the_seeded_reset() -> None:
    r = run_episodes("CartPole-v1", _Heuristic(), 6, seed=1, n_envs=4)
    ep = r.episode
    same = ep[1:] == ep[:-1]
    # Within an episode o_{t+1} (next_obs) is the next step's o_t: no autoreset step recorded.
    np.testing.assert_array_equal(r.next_obs[:-1][same], r.obs[1:][same])
    # Each episode starts where reset(seed=episode_seed) starts.
    starts = np.flatnonzero(np.r_[True, ~same])
    env = make_env("CartPole-v1")
    for e, i in enumerate(starts):
        np.testing.assert_array_equal(r.obs[i], env.reset(seed=int(r.seeds[e]))[0])
    # Done flags exactly on last steps; CartPole ends by terminating (the pole falls) here.
    last = np.r_[~same, True]
    np.testing.assert_array_equal(r.terminated | r.truncated, last)
    np.testing.assert_array_equal(np.bincount(ep), r.lengths)
    np.testing.assert_allclose(np.bincount(ep, weights=r.reward), r.returns)
    # The final next_obs is a terminal state: outside CartPole's angle or position limits.
    final = r.next_obs[last]
    assert np.all((np.abs(final[:, 2]) > 0.2095) | (np.abs(final[:, 0]) > 2.4))


def test_collect_stores_wrapped_obs_while_the_expert_acts_on_the_true_state() -> None:
    spec = [{"kind": "noise", "std": 0.05}, {"kind": "mask", "indices": [1, 3]}]
    ds = collect("CartPole-v0", 3, seed=2, wrappers=spec, n_envs=2)
    assert ds.state is not None and ds.next_state is not None
    np.testing.assert_array_equal(ds.obs[:, [1, 3]], 0.0)
    resid = ds.obs[:, [0, 2]] - ds.state[:, [0, 2]]
    assert 0.03 < resid.std() < 0.07  # the noise is there, of the given size
    expert = load_expert("CartPole-v0")
    np.testing.assert_array_equal(ds.action, expert.act(ds.state))
    assert ds.metadata["wrappers"] == spec and ds.metadata["dt"] == pytest.approx(0.02)
    assert ds.metadata["env_id"] == "CartPole-v0" and ds.metadata["seed"] == 2
    assert ds.episode_returns().tolist() == [200.0, 200.0, 200.0]
    assert ds.truncated.sum() == 3 and ds.terminated.sum() == 0


def test_epsilon_greedy_is_seeded_and_lowers_the_return() -> None:
    a = collect("CartPole-v1", 4, seed=0, epsilon=0.3, n_envs=2)
    b = collect("CartPole-v1", 4, seed=0, epsilon=0.3, n_envs=3)
    np.testing.assert_array_equal(a.action, b.action)  # per-episode exploration streams
    assert a.episode_returns().mean() < 475
    assert a.metadata["expert"]["epsilon"] == 0.3


def test_shipped_experts_meet_their_thresholds_on_a_few_episodes() -> None:
    cp = evaluate_policy(load_expert("CartPole-v1"), "CartPole-v1", n_episodes=8, seed=3)
    assert cp["mean_return"] >= 475
    ac = evaluate_policy(load_expert("Acrobot-v1"), "Acrobot-v1", n_episodes=8, seed=3)
    assert ac["mean_return"] >= -150  # few episodes: a looser bound than the -100 threshold


def test_bad_rollout_arguments_raise_before_work() -> None:
    with pytest.raises(ValueError, match="n_episodes"):
        run_episodes("CartPole-v1", _Heuristic(), 0, seed=0)
    with pytest.raises(ValueError, match="n_envs"):
        run_episodes("CartPole-v1", _Heuristic(), 2, seed=0, n_envs=0)
    with pytest.raises(ValueError, match="epsilon"):
        collect("CartPole-v1", 2, epsilon=1.5)
    with pytest.raises(ValueError, match="obs_dim"):
        collect("Acrobot-v1", 2, expert=load_expert("CartPole-v1"))
