"""Minari export and import (the optional 'minari' extra; part of the [test] extra)."""

from __future__ import annotations

from pathlib import Path

# minari[hdf5] is in the [test] extra: where it is missing these tests fail rather than skip.
import h5py  # noqa: F401
import minari  # noqa: F401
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
