"""The dataset file: round trip, schema version, truncated/corrupt files, validation, summary."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pytest

from kalmanbc.data.dataset import (
    SCHEMA_VERSION,
    Dataset,
    load_dataset,
    save_dataset,
    synthetic_dataset,
)


def _rewrite(path: Path, **changes: np.ndarray) -> None:
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    np.savez(path, **arrays)


def test_round_trip_keeps_every_array_and_the_metadata(tmp_path: Path) -> None:
    ds = synthetic_dataset([3, 5, 2])
    ds.state = ds.obs + 1
    ds.next_state = ds.next_obs + 1
    path = tmp_path / "d.npz"
    save_dataset(ds, path)
    back = load_dataset(path)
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
        assert getattr(back, name).dtype == getattr(ds, name).dtype
    assert back.metadata == ds.metadata
    assert (back.obs.dtype, back.action.dtype, back.episode.dtype) == (
        np.float32,
        np.int64,
        np.int64,
    )
    with np.load(path, allow_pickle=False) as z:  # plain arrays only
        assert int(z["schema_version"]) == SCHEMA_VERSION


def test_another_schema_version_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "d.npz"
    save_dataset(synthetic_dataset([2, 2]), path)
    _rewrite(path, schema_version=np.array(SCHEMA_VERSION + 1))
    with pytest.raises(ValueError, match=f"schema version {SCHEMA_VERSION + 1}"):
        load_dataset(path)


@pytest.mark.parametrize("keep", [0.5, 0.95])
def test_truncated_file_gives_a_clear_error(tmp_path: Path, keep: float) -> None:
    path = tmp_path / "d.npz"
    save_dataset(synthetic_dataset([40, 30]), path)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(ValueError, match=r"d\.npz"):
        load_dataset(path)


def test_foreign_npz_and_missing_members_are_refused(tmp_path: Path) -> None:
    foreign = tmp_path / "f.npz"
    np.savez(foreign, x=np.zeros(3))
    with pytest.raises(ValueError, match="not a kalmanbc dataset"):
        load_dataset(foreign)
    path = tmp_path / "d.npz"
    save_dataset(synthetic_dataset([2, 2]), path)
    buf = io.BytesIO()
    with zipfile.ZipFile(path) as zin, zipfile.ZipFile(buf, "w") as zout:
        for item in zin.infolist():
            if item.filename != "action.npy":
                zout.writestr(item, zin.read(item.filename))
    path.write_bytes(buf.getvalue())
    with pytest.raises(ValueError, match="action"):
        load_dataset(path)
    with pytest.raises(FileNotFoundError):
        load_dataset(tmp_path / "absent.npz")


def test_inconsistent_arrays_are_refused() -> None:
    ds = synthetic_dataset([3, 3])
    with pytest.raises(ValueError, match="next_obs must have shape"):
        Dataset(
            obs=ds.obs,
            action=ds.action,
            reward=ds.reward,
            next_obs=ds.next_obs[:-1],
            terminated=ds.terminated,
            truncated=ds.truncated,
            episode=ds.episode,
        )
    with pytest.raises(ValueError, match="contiguous"):
        Dataset(
            obs=ds.obs,
            action=ds.action,
            reward=ds.reward,
            next_obs=ds.next_obs,
            terminated=ds.terminated,
            truncated=ds.truncated,
            episode=ds.episode * 2,
        )
    early = ds.terminated.copy()
    early[0] = True
    with pytest.raises(ValueError, match="not its episode's last"):
        Dataset(
            obs=ds.obs,
            action=ds.action,
            reward=ds.reward,
            next_obs=ds.next_obs,
            terminated=early,
            truncated=ds.truncated,
            episode=ds.episode,
        )
    bad_obs = ds.obs.copy()
    bad_obs[1, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        Dataset(
            obs=bad_obs,
            action=ds.action,
            reward=ds.reward,
            next_obs=ds.next_obs,
            terminated=ds.terminated,
            truncated=ds.truncated,
            episode=ds.episode,
        )


def test_summary_and_subset() -> None:
    ds = synthetic_dataset([3, 5, 2], done="truncated")
    ds.reward[:3] = 2.0
    s = ds.summary()
    assert (s["episodes"], s["transitions"]) == (3, 10)
    assert s["returns"] == {
        "mean_return": pytest.approx(13 / 3),
        "std_return": pytest.approx(np.std([6, 5, 2], ddof=1)),
        "stderr_return": pytest.approx(np.std([6, 5, 2], ddof=1) / np.sqrt(3)),
        "min_return": 2.0,
        "max_return": 6.0,
    }
    assert s["truncated_episodes"] == 3 and s["length"] == {"mean": 10 / 3, "min": 2, "max": 5}
    sub = ds.subset([2, 0])
    assert sub.episode_lengths.tolist() == [2, 3]
    np.testing.assert_array_equal(sub.obs[:2], ds.obs[8:10])
    assert sub.episode_seed.tolist() == [102, 100]
    with pytest.raises(ValueError, match="episodes"):
        ds.subset([3])
