"""Minari export and import (the optional 'minari' extra; part of the [test] extra)."""

from __future__ import annotations

from pathlib import Path

# minari[hdf5] is in the [test] extra: where it is missing these tests fail rather than skip.
import h5py  # noqa: F401
import minari
import numpy as np
import pytest

from kalmanbc.cli import main
from kalmanbc.data.collect import collect
from kalmanbc.data.dataset import load_dataset
from kalmanbc.data.minari_io import export_minari, import_minari


@pytest.fixture
def minari_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def test_export_then_import_gives_back_the_same_dataset(minari_root: Path) -> None:
    ds = collect(
        "CartPole-v1",
        3,
        seed=4,
        epsilon=0.3,
        n_envs=2,
        wrappers=[{"kind": "mask", "indices": [1, 3]}],
    )
    mds = export_minari(ds, "kalmanbc/cartpole-test-v0")
    assert mds.total_episodes == 3 and mds.total_steps == ds.n_transitions
    back = import_minari("kalmanbc/cartpole-test-v0")
    for name in (
        "obs",
        "action",
        "reward",
        "next_obs",
        "terminated",
        "truncated",
        "episode",
        "episode_seed",
        "state",
        "next_state",
    ):
        np.testing.assert_array_equal(getattr(back, name), getattr(ds, name), err_msg=name)
    assert back.metadata["wrappers"] == ds.metadata["wrappers"]
    assert back.metadata["imported_from_minari"] == "kalmanbc/cartpole-test-v0"
    assert (minari_root / "kalmanbc").is_dir()


def test_cli_export_and_import(minari_root: Path, tmp_path: Path) -> None:
    src, dst = tmp_path / "a.npz", tmp_path / "b.npz"
    assert (
        main(["collect", "--env", "CartPole-v0", "--episodes", "2", "--out", str(src), "--quiet"])
        == 0
    )
    assert main(["dataset", "export-minari", str(src), "--dataset-id", "kalmanbc/cp-v0"]) == 0
    assert main(["dataset", "import-minari", "kalmanbc/cp-v0", "--out", str(dst)]) == 0
    a, b = load_dataset(src), load_dataset(dst)
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.action, b.action)


def _buffer_dataset(dataset_id: str, actions: np.ndarray, action_space: object) -> None:
    """A Minari dataset of one 3-step episode written from a buffer (no infos, no env spec)."""
    import gymnasium as gym
    from minari.data_collector import EpisodeBuffer

    episode = EpisodeBuffer(
        observations=np.zeros((4, 2), np.float32),
        actions=actions,
        rewards=np.ones(3, np.float32),
        terminations=np.array([False, False, True]),
        truncations=np.zeros(3, bool),
    )
    with pytest.warns(UserWarning):  # Minari warns that no environment is given
        minari.create_dataset_from_buffers(
            dataset_id,
            [episode],
            observation_space=gym.spaces.Box(-1, 1, (2,)),
            action_space=action_space,
            algorithm_name="test",
        )


def test_import_of_a_foreign_dataset_without_infos(minari_root: Path) -> None:
    import gymnasium as gym

    _buffer_dataset("other/int-v0", np.array([0, 1, 0]), gym.spaces.Discrete(2))
    ds = import_minari("other/int-v0")
    np.testing.assert_array_equal(ds.action, [0, 1, 0])
    assert ds.n_episodes == 1 and ds.state is None and ds.metadata["env_id"] is None


def test_import_keeps_box_actions_as_floats_rather_than_cast_them(minari_root: Path) -> None:
    import gymnasium as gym

    actions = np.array([[0.5], [1.0], [0.0]], np.float32)
    _buffer_dataset("other/float-v0", actions, gym.spaces.Box(-1, 1, (1,)))
    ds = import_minari("other/float-v0")  # a continuous dataset (tests/test_continuous_minari)
    assert ds.continuous and ds.action.dtype == np.float32
    np.testing.assert_array_equal(ds.action, actions)
