"""Environments and wrappers: masking, seeded noise, physics changes, the true state in info."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from kalmanbc.data.envs import (
    env_info,
    make_env,
    make_vec_env,
    parse_wrapper_args,
    validate_wrappers,
)


def _rollout(env: gym.Env, seed: int, actions: list[int]) -> tuple[np.ndarray, np.ndarray]:
    obs, info = env.reset(seed=seed)
    observed, states = [obs], [info["state"]]
    for a in actions:
        obs, _, term, trunc, info = env.step(a)
        observed.append(obs)
        states.append(info["state"])
        if term or trunc:
            break
    return np.array(observed), np.array(states)


def test_env_info_thresholds_and_dt() -> None:
    cp0, cp1, ac = env_info("CartPole-v0"), env_info("CartPole-v1"), env_info("Acrobot-v1")
    assert (cp0["max_episode_steps"], cp0["reward_threshold"]) == (200, 195.0)
    assert (cp1["max_episode_steps"], cp1["reward_threshold"]) == (500, 475.0)
    assert (ac["max_episode_steps"], ac["reward_threshold"]) == (500, -100.0)
    assert cp1["dt"] == pytest.approx(0.02) and ac["dt"] == pytest.approx(0.2)
    assert (cp1["obs_dim"], cp1["n_actions"], ac["obs_dim"], ac["n_actions"]) == (4, 2, 6, 3)


class _FixedRateWorld(gym.Env):
    """An environment that, like gymnasium's Box2D ones, keeps its step as a module's FPS."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,))
    action_space = gym.spaces.Discrete(2)


FPS = 25


def test_dt_falls_back_to_the_modules_fps_and_else_is_none() -> None:
    from kalmanbc.data.envs import env_dt

    assert env_dt(_FixedRateWorld()) == pytest.approx(1 / 25)
    stepless = type("Stepless", (gym.Env,), {"__module__": "builtins"})
    assert env_dt(stepless()) is None


def test_masked_lunarlander_hides_its_velocities() -> None:
    pytest.importorskip("Box2D")
    from kalmanbc.evaluation.reproduce import load_setting

    cfg = load_setting("lunarlander-v3-masked")
    info = env_info(cfg["env_id"], cfg["wrappers"])
    assert (info["obs_dim"], info["n_actions"], info["max_episode_steps"]) == (8, 4, 1000)
    assert info["dt"] == pytest.approx(0.02)  # the world advances 1/50 s a step
    obs, states = _rollout(make_env(cfg["env_id"], cfg["wrappers"]), 3, [2, 1, 3, 0] * 10)
    np.testing.assert_array_equal(obs[:, [2, 3, 5]], 0.0)
    np.testing.assert_array_equal(obs[:, [0, 1, 4, 6, 7]], states[:, [0, 1, 4, 6, 7]])
    assert np.abs(states[:, [2, 3, 5]]).max() > 0.01


def test_mask_zeroes_entries_and_keeps_true_state() -> None:
    plain = make_env("CartPole-v1")
    masked = make_env("CartPole-v1", [{"kind": "mask", "indices": [3, 1]}])
    acts = [0, 1, 1, 0, 1] * 4
    obs_p, st_p = _rollout(plain, 7, acts)
    obs_m, st_m = _rollout(masked, 7, acts)
    np.testing.assert_array_equal(st_p, st_m)  # same dynamics
    np.testing.assert_array_equal(obs_p, st_p)  # no wrapper: obs is the state
    np.testing.assert_array_equal(obs_m[:, [1, 3]], 0.0)
    np.testing.assert_array_equal(obs_m[:, [0, 2]], st_m[:, [0, 2]])
    assert np.abs(st_m[:, [1, 3]]).max() > 0.01  # the hidden velocities are really non-zero
    assert masked.observation_space.shape == (4,)


def test_noise_is_seeded_gaussian_and_mask_after_noise_stays_zero() -> None:
    spec = [{"kind": "noise", "std": 0.5}, {"kind": "mask", "indices": [1]}]
    acts = [0, 1] * 5
    a_obs, _ = _rollout(make_env("CartPole-v1", spec), 3, acts)
    b_obs, _ = _rollout(make_env("CartPole-v1", spec), 3, acts)
    c_obs, _ = _rollout(make_env("CartPole-v1", spec), 4, acts)
    np.testing.assert_array_equal(a_obs, b_obs)  # same seed, same noise
    assert not np.allclose(a_obs[:, 0], c_obs[:, 0])
    np.testing.assert_array_equal(a_obs[:, 1], 0.0)
    # Empirical std of o - s over many resets (the first observation of each episode).
    env = make_env("CartPole-v1", [{"kind": "noise", "std": [0.1, 0.2, 0.3, 0.4]}])
    diffs = []
    for s in range(400):
        obs, info = env.reset(seed=s)
        diffs.append(obs - info["state"])
    std = np.std(diffs, axis=0)
    np.testing.assert_allclose(std, [0.1, 0.2, 0.3, 0.4], rtol=0.15)
    np.testing.assert_allclose(np.mean(diffs, axis=0), 0.0, atol=0.05)


def test_physics_change_alters_dynamics() -> None:
    acts = [1] * 10
    _, st0 = _rollout(make_env("CartPole-v1"), 0, acts)
    env = make_env("CartPole-v1", [{"kind": "physics", "params": {"length": 1.0, "masspole": 0.3}}])
    base = env.unwrapped
    assert base.polemass_length == pytest.approx(0.3) and base.total_mass == pytest.approx(1.3)
    _, st1 = _rollout(env, 0, acts)
    np.testing.assert_array_equal(st0[0], st1[0])  # same start
    assert np.abs(st0[-1] - st1[-1]).max() > 1e-3  # different trajectory
    ac = make_env("Acrobot-v1", [{"kind": "physics", "params": {"LINK_MASS_1": 2.0}}])
    assert ac.unwrapped.LINK_MASS_1 == 2.0
    assert gym.make("Acrobot-v1").unwrapped.LINK_MASS_1 == 1.0  # class constant untouched
    with pytest.raises(ValueError, match="not_a_constant"):
        make_env("CartPole-v1", [{"kind": "physics", "params": {"not_a_constant": 1.0}}])


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ([{"kind": "blur"}], "kind"),
        ([{"kind": "mask", "indices": []}], "indices"),
        ([{"kind": "mask", "indices": [4]}], r"\[0, 4\)"),
        ([{"kind": "noise", "std": -1.0}], "std"),
        ([{"kind": "noise", "std": [0.1, 0.2]}], r"shape \(4,\)"),
        ([{"kind": "physics", "params": {}}], "params"),
        ("mask", "list of dicts"),
    ],
)
def test_bad_wrapper_specs_raise(spec: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_env("CartPole-v1", spec)  # type: ignore[arg-type]


def test_wrapper_spec_normalises_and_parses_cli_strings() -> None:
    spec = parse_wrapper_args(mask="3,1", noise="0.005", physics=["length=1.0"])
    assert spec == [
        {"kind": "physics", "params": {"length": 1.0}},
        {"kind": "noise", "std": 0.005},
        {"kind": "mask", "indices": [1, 3]},
    ]
    assert validate_wrappers(spec) == spec
    with pytest.raises(ValueError, match="NAME=VALUE"):
        parse_wrapper_args(physics=["length"])


def test_unsupported_spaces_and_ids_raise() -> None:
    from kalmanbc.data.envs import _check_spaces

    env = make_env("Pendulum-v1")  # a bounded 1-d Box of actions is accepted
    env.action_space = gym.spaces.MultiDiscrete([2, 3])
    with pytest.raises(ValueError, match="Discrete or a 1-d Box action space"):
        _check_spaces("Pendulum-v1", env)
    env.action_space = gym.spaces.Box(-np.inf, np.inf, (2,))
    with pytest.raises(ValueError, match="finite bounds"):
        _check_spaces("Pendulum-v1", env)
    with pytest.raises(ValueError, match="env_id"):
        make_env("NoSuchEnv-v9")


def test_vec_env_resets_with_explicit_seeds_and_observes_through_wrappers() -> None:
    spec = [{"kind": "mask", "indices": [1, 3]}]
    vec = make_vec_env("CartPole-v1", spec, n_envs=3)
    obs, info = vec.reset(seed=[11, 12, 13])
    assert obs.shape == (3, 4) and info["state"].shape == (3, 4)
    np.testing.assert_array_equal(obs[:, [1, 3]], 0.0)
    single, single_info = make_env("CartPole-v1", spec).reset(seed=12)
    np.testing.assert_array_equal(obs[1], single)
    np.testing.assert_array_equal(info["state"][1], single_info["state"])
    vec.close()


def test_freeze_holds_an_entry_at_its_reset_value():
    from kalmanbc.data import make_env, validate_wrappers

    env = make_env("CartPole-v1", [{"kind": "freeze", "indices": [2]}])
    obs, info = env.reset(seed=3)
    held = obs[2]
    for _ in range(10):
        obs, *_, info = env.step(1)
        assert obs[2] == held and obs[0] == info["state"][0]
    assert info["state"][2] != held  # the true pole angle moved
    env.close()
    with pytest.raises(ValueError, match="freeze"):
        validate_wrappers([{"kind": "freeze", "indices": [7]}], obs_dim=4)
