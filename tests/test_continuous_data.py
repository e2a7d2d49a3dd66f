"""Continuous actions in the data layer: the Box schema, its checks, the file round trip,
collection with a Box environment, and the one-line refusals of discrete-only commands."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kalmanbc.data.dataset import Dataset, load_dataset, synthetic_dataset
from kalmanbc.data.envs import env_info, make_env


def _box(ds: Dataset, **changes: object) -> Dataset:
    fields = {
        "obs": ds.obs,
        "action": ds.action,
        "reward": ds.reward,
        "next_obs": ds.next_obs,
        "terminated": ds.terminated,
        "truncated": ds.truncated,
        "episode": ds.episode,
        "metadata": ds.metadata,
    }
    fields.update(changes)
    return Dataset(**fields)  # type: ignore[arg-type]


def test_continuous_round_trip_keeps_float_actions_and_the_space(tmp_path: Path) -> None:
    ds = synthetic_dataset([3, 5], action_dim=2, seed=4)
    assert ds.continuous and ds.action.shape == (8, 2) and ds.action.dtype == np.float32
    assert ds.action_dim == 2
    path = tmp_path / "c.npz"
    ds.save(path)
    back = load_dataset(path)
    assert back.continuous
    np.testing.assert_array_equal(back.action, ds.action)
    assert back.action_space == {"kind": "box", "shape": [2], "low": [-2.0, -2.0],
                                 "high": [2.0, 2.0]}  # fmt: skip
    sub = back.subset([1])
    np.testing.assert_array_equal(sub.action, ds.action[3:])
    summary = back.summary()
    assert "action_counts" not in summary
    assert summary["action_stats"]["max"][0] <= 2.0


def test_discrete_datasets_are_unchanged() -> None:
    ds = synthetic_dataset([3, 5], seed=4)
    assert not ds.continuous and ds.action.dtype == np.int64 and ds.action.shape == (8,)
    assert "action_space" not in ds.metadata
    assert ds.action_space == {"kind": "discrete", "n": 2}
    # The discrete draws are the ones they always were (same seed, same actions).
    again = synthetic_dataset([3, 5], seed=4)
    np.testing.assert_array_equal(ds.action, again.action)
    assert ds.summary()["action_counts"] == np.bincount(ds.action, minlength=2).tolist()


@pytest.mark.parametrize(
    ("value", "words"),
    [(np.nan, "expected finite values"), (2.5, "inside|bounds"), (-np.inf, "finite")],
)
def test_a_bad_action_is_refused_naming_the_first_bad_step(value: float, words: str) -> None:
    ds = synthetic_dataset([3, 5], action_dim=2)
    action = ds.action.copy()
    action[4, 1] = value
    action[6, 0] = value
    with pytest.raises(ValueError, match=r"action: .*step 4 \(episode 1, step 1 of") as err:
        _box(ds, action=action)
    assert "2 bad step(s)" in str(err.value) and "\n" not in str(err.value)
    assert any(w in str(err.value) for w in words.split("|"))


def test_the_box_schema_is_checked() -> None:
    ds = synthetic_dataset([3, 5], action_dim=2)
    with pytest.raises(ValueError, match=r"action must have shape \(8, 2\), got \(8,\)"):
        _box(ds, action=ds.action[:, 0])
    bad_meta = {**ds.metadata, "action_space": {"kind": "box", "shape": [2], "low": [0, 0],
                                                "high": [0, 1]}}  # fmt: skip
    with pytest.raises(ValueError, match="metadata action_space: expected"):
        _box(ds, metadata=bad_meta)
    no_space = {k: v for k, v in ds.metadata.items() if k != "action_space"}
    with pytest.raises(ValueError, match=r"continuous actions .* need metadata 'action_space'"):
        _box(ds, metadata=no_space)
    with pytest.raises(ValueError, match="n_actions is undefined for continuous"):
        _ = ds.n_actions
    with pytest.raises(ValueError, match=r"^data.npz: cql needs discrete actions, got a contin"):
        ds.require_discrete("data.npz", "cql")


def test_box_environments_are_accepted_and_described() -> None:
    info = env_info("Pendulum-v1", [{"kind": "mask", "indices": [2]}])
    assert info["n_actions"] is None and info["dt"] == pytest.approx(0.05)
    assert info["action_space"] == {"kind": "box", "shape": [1], "low": [-2.0], "high": [2.0]}
    env = make_env("Pendulum-v1", [{"kind": "mask", "indices": [2]}])
    obs, info0 = env.reset(seed=3)
    assert obs[2] == 0.0 and info0["state"][2] != 0.0
    env.close()
    # A discrete environment's description keeps its old keys exactly.
    assert "action_space" not in env_info("CartPole-v1")


def test_collect_records_continuous_actions_and_the_true_state(tmp_path: Path) -> None:
    from kalmanbc.data.collect import collect

    def policy(s: np.ndarray) -> np.ndarray:  # a PD controller on the true angle
        return np.clip(-2.0 * s[:, 1:2] - 0.5 * s[:, 2:3], -2.0, 2.0)

    ds = collect("Pendulum-v1", n_episodes=2, seed=1, wrappers=[{"kind": "mask",
                 "indices": [2]}], expert=policy, n_envs=2)  # fmt: skip
    assert ds.continuous and ds.action.shape == (400, 1) and ds.state is not None
    np.testing.assert_allclose(ds.action, policy(ds.state), atol=1e-6)
    assert np.all(ds.obs[:, 2] == 0.0)
    ds.save(tmp_path / "p.npz")
    assert load_dataset(tmp_path / "p.npz").metadata["action_space"]["shape"] == [1]


def test_a_continuous_dataset_is_refused_by_discrete_only_learners(tmp_path: Path) -> None:
    from kalmanbc.training.offline_rl.run import check_rl_inputs
    from kalmanbc.training.sysid import dataset_sequences

    ds = synthetic_dataset([4, 4], action_dim=1)
    with pytest.raises(ValueError, match=r"^dataset d.npz: offline RL .* needs discrete"):
        check_rl_inputs(ds, "d.npz")
    with pytest.raises(ValueError, match="one-hot"):
        dataset_sequences(ds, None, True, None)
    zs, us, _ = dataset_sequences(ds, None, False, None)
    assert us is None and zs.shape[0] == 2


def test_continuous_datasets_merge_and_a_discrete_one_does_not_join_them() -> None:
    from kalmanbc.data.recipes import concatenate

    a, b = synthetic_dataset([3, 4], action_dim=1, seed=0), synthetic_dataset([2], action_dim=1)
    merged = concatenate([(a, "a"), (b, "b")])
    assert merged.continuous and merged.n_episodes == 3
    np.testing.assert_array_equal(merged.action, np.concatenate([a.action, b.action]))
    with pytest.raises(ValueError, match=r"^c: cannot merge datasets that differ in n_actions, ac"):
        concatenate([(a, "a"), (synthetic_dataset([2]), "c")])


def test_the_bounds_are_checked_on_both_sides_in_the_actions_float32() -> None:
    """An action below ``low`` is refused as one above ``high`` is; an action that is the float32
    rounding of a bound (float32(0.1) > 0.1 in float64) is inside it, as the environment that
    recorded it in float32 had it."""
    ds = synthetic_dataset([3, 5], action_dim=2)
    action = ds.action.copy()
    action[5, 0] = -2.5
    with pytest.raises(ValueError, match=r"action: expected values in the action space's bounds "
                       r"\[\[-2\.0, -2\.0\], \[2\.0, 2\.0\]\], got \[-2\.5, "):  # fmt: skip
        _box(ds, action=action)
    space = {"kind": "box", "shape": [2], "low": [-0.1, -0.1], "high": [0.1, 0.1]}
    edge = np.tile(np.float32([-0.1, 0.1]), (len(ds.action), 1))
    assert float(edge[0, 1]) > 0.1 and float(edge[0, 0]) < -0.1  # the float32 roundings
    ok = _box(ds, action=edge, metadata={**ds.metadata, "action_space": space})
    np.testing.assert_array_equal(ok.action, edge)
