"""Minari export and import of continuous datasets (a Box action space): a round trip of a small
synthetic dataset, and a foreign Box dataset read with its bounds."""

from __future__ import annotations

from pathlib import Path

import minari  # the [test] extra: where it is missing these tests fail rather than skip
import numpy as np
import pytest

from kalmanbc.data.dataset import Dataset, synthetic_dataset
from kalmanbc.data.minari_io import export_minari, import_minari

FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "truncated", "episode")


@pytest.fixture
def minari_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def _pendulum_like(seed: int) -> Dataset:
    """A synthetic Box dataset shaped as Pendulum-v1's (obs 3 in its bounds, one action in
    [-2, 2]), with saturated actions on the bounds."""
    ds = synthetic_dataset([7, 5, 9], obs_dim=3, action_dim=1, seed=seed)
    rng = np.random.default_rng(seed)
    for start, length in zip(ds.episode_starts, ds.episode_lengths, strict=True):
        # T + 1 observations per episode (Minari's form): next_obs[t] = obs[t + 1].
        theta = rng.uniform(-np.pi, np.pi, size=length + 1)
        o = np.stack([np.cos(theta), np.sin(theta), rng.uniform(-8, 8, size=length + 1)], 1)
        ds.obs[start : start + length] = o[:-1]
        ds.next_obs[start : start + length] = o[1:]
    ds.action[:2] = 2.0
    ds.action[2] = -2.0
    ds.metadata.update(env_id="Pendulum-v1", wrappers=[])
    return ds


def test_a_continuous_dataset_goes_to_minari_and_back(minari_root: Path) -> None:
    ds = _pendulum_like(0)
    assert ds.continuous and ds.action.shape == (21, 1)
    mds = export_minari(ds, "kalmanbc/pendulum-test-v0")
    assert mds.total_episodes == 3 and mds.total_steps == 21
    back = import_minari("kalmanbc/pendulum-test-v0")
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(back, name), getattr(ds, name), err_msg=name)
    assert back.action.dtype == np.float32 and back.continuous
    assert back.action_space == ds.action_space
    assert back.metadata["imported_from_minari"] == "kalmanbc/pendulum-test-v0"


def test_export_refuses_an_action_space_that_is_not_the_environments(minari_root: Path) -> None:
    ds = _pendulum_like(1)
    ds.metadata["action_space"] = {"kind": "box", "shape": [1], "low": [-1.0], "high": [3.0]}
    ds.action[:] = 0.5
    with pytest.raises(ValueError, match="is not Pendulum-v1's"):
        export_minari(ds, "kalmanbc/pendulum-bad-v0")
    assert not (minari_root / "kalmanbc" / "pendulum-bad-v0").exists()


def _foreign(dataset_id: str, actions: np.ndarray, low: float, high: float) -> None:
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
            action_space=gym.spaces.Box(low, high, (2,)),
            algorithm_name="test",
        )


def test_a_foreign_box_dataset_imports_with_its_bounds(minari_root: Path) -> None:
    actions = np.array([[0.5, -1.0], [1.0, 0.0], [0.0, 0.25]], np.float32)
    _foreign("other/box-v0", actions, -1.0, 1.0)
    ds = import_minari("other/box-v0")
    assert ds.continuous and ds.metadata["env_id"] is None
    np.testing.assert_array_equal(ds.action, actions)
    assert ds.action_space == {"kind": "box", "shape": [2], "low": [-1.0] * 2, "high": [1.0] * 2}
    # Actions outside the Box stored with them are refused, naming the step.
    _foreign("other/box-out-v0", actions * 3, -1.0, 1.0)
    with pytest.raises(ValueError, match="action"):
        import_minari("other/box-out-v0")
