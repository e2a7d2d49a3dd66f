"""The dataset file: round trip, schema version, truncated/corrupt files, validation, summary."""

from __future__ import annotations

import io
import re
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
    with pytest.raises(ValueError, match=rf"^{re.escape(str(foreign))} is not a kalmanbc dataset "
                       r"\(no format 'kalmanbc\.dataset'\)$"):  # fmt: skip
        load_dataset(foreign)  # the file's own refusal, as it is: it names the file already
    path = tmp_path / "d.npz"
    save_dataset(synthetic_dataset([2, 2]), path)
    path.write_bytes(path.read_bytes()[:-40])  # the zip's directory cut short
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))} is not a readable kalmanbc "
                       r"dataset \(truncated or corrupt\?\): "):  # fmt: skip
        load_dataset(path)
    save_dataset(synthetic_dataset([2, 2]), path)
    buf = io.BytesIO()
    with zipfile.ZipFile(path) as zin, zipfile.ZipFile(buf, "w") as zout:
        for item in zin.infolist():
            if item.filename != "action.npy":
                zout.writestr(item, zin.read(item.filename))
    path.write_bytes(buf.getvalue())
    with pytest.raises(ValueError, match="action"):
        load_dataset(path)
    with pytest.raises(FileNotFoundError, match=r"absent\.npz: no such dataset file$"):
        load_dataset(tmp_path / "absent.npz")
    with pytest.raises(ValueError, match=r": expected a dataset file, it is a directory$"):
        load_dataset(tmp_path)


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


def test_the_schema_at_its_edges() -> None:
    """The schema's checks one by one, each with its message, and what it must accept: one
    transition, an episode of one step last, every field cast to its dtype."""
    ds = synthetic_dataset([3, 1])
    with pytest.raises(ValueError, match=r"^obs must have shape \(N, d\) with N >= 1, got \(4,\)$"):
        _with(ds, obs=ds.obs[:, 0])
    with pytest.raises(ValueError, match=r"got \(0, 3\)$"):
        _with(ds, **{k: getattr(ds, k)[:0] for k in ("obs", "action", "reward", "next_obs",
              "terminated", "truncated", "episode")})  # fmt: skip
    with pytest.raises(ValueError, match=r"^reward must have shape \(4,\), got \(3,\)$"):
        _with(ds, reward=ds.reward[:3])
    for episode in ([1, 1, 1, 2], [0, 1, 0, 1], [0, 0, 2, 2]):  # not from 0, decreasing, a gap
        with pytest.raises(ValueError, match=r"^episode ids must start at 0, be non-decreasing"):
            _with(ds, episode=np.array(episode), terminated=np.zeros(4, bool))
    with pytest.raises(ValueError, match=r"^episode_seed must have shape \(2,\), got \(1,\)$"):
        _with(ds, episode_seed=[7])
    assert _with(ds, episode_seed=[7, 8]).episode_seed.tolist() == [
        7,
        8,
    ]  # the last episode: 1 step
    done = np.array([False, False, True, True])  # each episode's last step
    assert _with(ds, terminated=done, truncated=np.zeros(4, bool)).n_episodes == 2
    with pytest.raises(ValueError, match=r"^terminated/truncated is set on a step that is not"):
        _with(ds, terminated=np.array([False, True, False, True]))
    with pytest.raises(ValueError, match=r"^metadata n_actions: expected a positive int"):
        _with(ds, metadata={"n_actions": 0})
    with pytest.raises(ValueError, match=r"^action: expected integers in >= 0, got -1 at step 0"):
        _with(ds, action=np.array([-1, 0, 0, 0]), metadata={})
    bad = ds.obs + 0.5
    bad[2, 1] = np.nan  # next_state checked where state is absent too
    with pytest.raises(ValueError, match=r"^next_state: expected finite values"):
        _with(ds, state=None, next_state=bad)
    one = synthetic_dataset([1])
    assert one.n_transitions == 1 and one.step_in_episode().tolist() == [0]
    assert ds.step_in_episode().tolist() == [0, 1, 2, 0]
    assert ds.step_in_episode().dtype == np.int64
    # Lists and other dtypes are cast to the schema's, contiguous.
    cast = _with(ds, obs=ds.obs.astype(np.float64).tolist(), action=ds.action.astype(np.int32),
                 reward=ds.reward.astype(np.float64), terminated=ds.terminated.astype(int),
                 state=np.asfortranarray(ds.obs.astype(np.float64)),
                 episode_seed=np.array([5, 6], dtype=np.int32))  # fmt: skip
    for name, dtype in (("obs", np.float32), ("action", np.int64), ("reward", np.float32),
                        ("terminated", np.bool_), ("state", np.float32),
                        ("episode_seed", np.int64)):  # fmt: skip
        value = getattr(cast, name)
        assert value.dtype == dtype and value.flags.c_contiguous, name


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
    ds = _with(ds, state=ds.obs + 0.5, next_state=ds.next_obs + 0.5, episode_seed=ds.episode_seed)
    sub = ds.subset([2, 0])
    assert sub.episode_lengths.tolist() == [2, 3]
    rows = [8, 9, 0, 1, 2]  # episode 2's steps, then episode 0's
    for name in ("obs", "action", "reward", "next_obs", "terminated", "truncated", "state",
                 "next_state"):  # fmt: skip
        np.testing.assert_array_equal(getattr(sub, name), getattr(ds, name)[rows], err_msg=name)
    assert sub.episode.tolist() == [0, 0, 1, 1, 1]
    assert sub.episode_seed.tolist() == [102, 100]
    assert sub.metadata == {**ds.metadata, "subset_of_episodes": 3}
    one = ds.subset([1])  # a single episode
    assert one.n_episodes == 1 and one.obs[:, 0].tolist() == [1001, 1002, 1003, 1004, 1005]
    for bad in ([3], [-1], [], [[0, 1]]):
        with pytest.raises(ValueError, match=r"episodes must be a non-empty 1-d list of ids in "
                           r"\[0, 3\), got"):  # fmt: skip
            ds.subset(bad)
    with pytest.raises(ValueError, match=r"got \[-1  0\]$"):  # the ids, or their shape if many
        ds.subset([-1, 0])
    with pytest.raises(ValueError, match=r"got \(12,\)$"):
        ds.subset([0] * 11 + [3])


def _with(ds: Dataset, **changes: object) -> Dataset:
    fields = {
        k: getattr(ds, k)
        for k in ("obs", "action", "reward", "next_obs", "terminated", "truncated", "episode")
    }
    fields.update(metadata=dict(ds.metadata), state=ds.state, next_state=ds.next_state)
    fields.update(changes)
    return Dataset(**fields)


@pytest.mark.parametrize("with_n_actions", [True, False])
def test_negative_actions_are_refused_naming_the_episode_and_step(with_n_actions: bool) -> None:
    ds = synthetic_dataset([3, 4])
    meta = ds.metadata if with_n_actions else {"env_id": "Synthetic"}
    action = ds.action.copy()
    action[5] = -1  # episode 1, its step 2
    with pytest.raises(ValueError, match=r"got -1 at step 5 \(episode 1, step 2 of that episode\)"):
        _with(ds, action=action, metadata=meta)


def test_out_of_range_and_float_actions_are_refused(tmp_path: Path) -> None:
    ds = synthetic_dataset([3, 4], n_actions=2)
    action = ds.action.copy()
    action[[4, 6]] = 7
    with pytest.raises(
        ValueError, match=r"integers in \[0, 2\), got 7 at step 4 \(episode 1, step 1"
    ):
        _with(ds, action=action)
    # The boundary: n_actions itself is out of range, n_actions - 1 and 0 are in it.
    action = ds.action.copy()
    action[2] = 2
    with pytest.raises(ValueError, match=r"integers in \[0, 2\), got 2 at step 2 \(episode 0"):
        _with(ds, action=action)
    action[:] = 0
    action[2] = 1
    assert _with(ds, action=action).n_actions == 2
    action = ds.action.copy()
    action[[4, 6]] = 7
    # Without a stated n_actions any non-negative int is an action.
    assert _with(ds, action=action, metadata={}).n_actions == 8
    with pytest.raises(ValueError, match=r"^action: expected integer actions \(int64\), got dtype "
                       r"float64; non-integer actions are not cast \(continuous actions \(N, k\) "
                       r"need metadata 'action_space': \{'kind': 'box', 'shape': \[k\], "
                       r"'low': \[\.\.\.\], 'high': \[\.\.\.\]\}\)$"):  # fmt: skip
        _with(ds, action=ds.action + 0.5)
    # The same checks on a file: the error names it.
    path = tmp_path / "bad.npz"
    ds.save(path)
    _rewrite(path, action=np.where(np.arange(7) == 3, 7, ds.action))
    with pytest.raises(ValueError, match=r"bad\.npz: .*got 7 at step 3 \(episode 1, step 0"):
        load_dataset(path)
    _rewrite(path, action=ds.action.astype(np.float64) + 0.5)
    with pytest.raises(ValueError, match=r"bad\.npz: .*integer actions"):
        load_dataset(path)


@pytest.mark.parametrize("name", ["obs", "next_obs", "reward", "state", "next_state"])
def test_non_finite_values_are_refused_naming_the_step(name: str) -> None:
    ds = synthetic_dataset([3, 4])
    ds = _with(ds, state=ds.obs.copy(), next_state=ds.next_obs.copy())
    value = getattr(ds, name).copy()
    value[6] = np.inf if name == "reward" else value[6]
    if name != "reward":
        value[6, 1] = np.nan
    with pytest.raises(ValueError, match=rf"{name}: expected finite values, got .* at step 6 "
                       r"\(episode 1, step 3 of that episode\)"):  # fmt: skip
        _with(ds, **{name: value})


def test_pickled_objects_in_a_dataset_file_are_refused_without_unsafe_advice(
    tmp_path: Path,
) -> None:
    path = tmp_path / "evil.npz"
    synthetic_dataset([3]).save(path)
    _rewrite(path, obs=np.array([print], dtype=object))
    with pytest.raises(ValueError, match=r"evil\.npz.*refused") as info:
        load_dataset(path)
    assert "allow_pickle" not in str(info.value)


def test_the_synthetic_dataset_is_what_its_docstring_says() -> None:
    """Its defaults, its metadata, ``next_obs`` the next step's ``obs`` within an episode, the
    other entries distinct normal draws, every action drawn, the same seed the same data."""
    ds = synthetic_dataset([60, 40])
    assert ds.metadata == {"env_id": "Synthetic", "n_actions": 2, "wrappers": []}
    assert ds.obs.shape == (100, 3) and ds.terminated.sum() == 2 and not ds.truncated.any()
    inner = np.flatnonzero(ds.episode[1:] == ds.episode[:-1])  # steps that are not an end
    np.testing.assert_array_equal(ds.next_obs[inner], ds.obs[inner + 1])
    assert np.unique(ds.obs[:, 1:]).size == ds.obs[:, 1:].size
    assert set(ds.action.tolist()) == {0, 1}
    assert set(synthetic_dataset([60], n_actions=3).action.tolist()) == {0, 1, 2}
    for name in ("obs", "action"):
        same, other = synthetic_dataset([60, 40], seed=0), synthetic_dataset([60, 40], seed=1)
        np.testing.assert_array_equal(getattr(same, name), getattr(ds, name))
        assert not np.array_equal(getattr(other, name), getattr(ds, name)), name
    one = synthetic_dataset([2], obs_dim=1, done="truncated")  # the smallest it accepts
    assert one.obs[:, 0].tolist() == [1, 2] and one.truncated.tolist() == [False, True]
    for kw in ({"lengths": []}, {"lengths": [2, 0]}, {"lengths": [2], "obs_dim": 0},
               {"lengths": [2], "done": "ended"}):  # fmt: skip
        with pytest.raises(ValueError, match=r"^need lengths >= 1, obs_dim >= 1 and done in "
                           r"\(terminated, truncated\), got lengths="):  # fmt: skip
            synthetic_dataset(**kw)


def test_the_synthetic_continuous_dataset_is_what_its_docstring_says() -> None:
    """With ``action_dim`` k: actions (N, k) uniform in [-2, 2]^k, that Box in the metadata and
    no ``n_actions``; the refusal of a discrete-only use names the Box word for word."""
    ds = synthetic_dataset([150, 50], action_dim=2)
    assert ds.metadata == {
        "env_id": "Synthetic",
        "n_actions": None,
        "wrappers": [],
        "action_space": {"kind": "box", "shape": [2], "low": [-2.0, -2.0], "high": [2.0, 2.0]},
    }
    assert ds.action.shape == (200, 2) and ds.action.dtype == np.float32
    assert (ds.action.min(axis=0) < -1.9).all() and (ds.action.max(axis=0) > 1.9).all()
    bad = {**ds.metadata, "action_space": {"kind": "box", "shape": [2], "low": [1.0, 1.0],
                                           "high": [0.0, 0.0]}}  # fmt: skip
    with pytest.raises(ValueError, match=r"^metadata action_space: "):
        _with(ds, metadata=bad)
    with pytest.raises(ValueError, match=r"^action_dim: expected a positive int, got 0$"):
        synthetic_dataset([2], action_dim=0)
    with pytest.raises(ValueError) as info:
        synthetic_dataset([2], action_dim=1).require_discrete("d.npz", "cql")
    assert str(info.value) == (
        "d.npz: cql needs discrete actions, got a continuous dataset (Box action space of shape "
        "[1], bounds [[-2.0], [2.0]])"
    )


def test_metadata_that_is_not_an_object_is_refused_by_its_type() -> None:
    with pytest.raises(ValueError) as info:
        _with(synthetic_dataset([2]), metadata=["env_id"])
    assert str(info.value) == "metadata: expected a JSON object (env id, wrappers...), got list"


def test_a_step_marked_done_is_checked_in_every_episode() -> None:
    ds = synthetic_dataset([2, 2, 2])
    early = ds.terminated.copy()
    early[2] = True  # the first step of episode 1
    with pytest.raises(ValueError, match=r"^terminated/truncated is set on a step that is not"):
        _with(ds, terminated=early)


def test_summary_names_every_figure() -> None:
    ds = synthetic_dataset([2, 3], n_actions=3)
    ds = _with(ds, action=np.array([0, 1, 1, 0, 0]), truncated=np.array([0, 0, 0, 0, 1], bool),
               terminated=np.array([0, 1, 0, 0, 0], bool))  # fmt: skip
    s = ds.summary()
    assert s.pop("returns")["mean_return"] == 2.5
    assert s == {
        "episodes": 2,
        "transitions": 5,
        "obs_dim": 3,
        "length": {"mean": 2.5, "min": 2, "max": 3},
        "terminated_episodes": 1,
        "truncated_episodes": 1,
        "action_counts": [3, 2, 0],  # an action never taken counts 0
        "has_state": False,
        "metadata": {"env_id": "Synthetic", "n_actions": 3, "wrappers": []},
    }
    assert _with(ds, state=ds.obs, next_state=ds.next_obs).summary()["has_state"] is True


def test_the_summary_of_continuous_actions_gives_each_dimensions_figures() -> None:
    """Per action dimension: mean, (population) std, min and max, beside the Box; no counts."""
    ds = synthetic_dataset([2, 1], action_dim=2)
    ds = _with(ds, action=np.array([[0.0, -1.0], [1.0, -1.0], [2.0, 2.0]], np.float32))
    s = ds.summary()
    assert "action_counts" not in s
    assert s["action_space"] == {"kind": "box", "shape": [2], "low": [-2.0] * 2, "high": [2.0] * 2}
    stats = s["action_stats"]
    assert list(stats) == ["mean", "std", "min", "max"]
    assert stats["mean"] == [1.0, 0.0]
    assert stats["std"] == pytest.approx([np.sqrt(2 / 3), np.sqrt(2)], rel=1e-15)
    assert (stats["min"], stats["max"]) == ([0.0, -1.0], [2.0, 2.0])
    assert all(type(v) is float for vs in stats.values() for v in vs)  # JSON numbers


def test_subset_of_a_dataset_without_seeds_and_its_message_at_ten_ids() -> None:
    ds = _with(synthetic_dataset([2, 3]), episode_seed=None)
    assert ds.subset([1]).episode_seed is None
    with pytest.raises(ValueError, match=r"got \[0 0 0 0 0 0 0 0 2\]$"):  # 9 ids: the ids
        ds.subset([0] * 8 + [2])
    with pytest.raises(ValueError, match=r"got \(10,\)$"):  # 10: their shape
        ds.subset([0] * 9 + [2])


def test_the_metadata_is_stored_sorted_as_json(tmp_path: Path) -> None:
    """Sorted keys: the same dataset gives the same file whatever order its metadata was built
    in; numpy values are stored as JSON numbers."""
    ds = synthetic_dataset([2])
    ds.metadata = {"seed": np.int64(3), "dt": np.float32(0.5), "env_id": "Synthetic"}
    path = tmp_path / "d.npz"
    ds.save(path)
    with np.load(path, allow_pickle=False) as z:
        assert str(z["metadata"]) == '{"dt": 0.5, "env_id": "Synthetic", "seed": 3}'


def test_a_read_error_of_the_dataset_is_named_and_a_denied_one_passes_up(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An input/output error while reading (a failing disk, a network file gone) is a one-line
    refusal naming the file; a permission error passes up as it is, to be reported as one."""
    path = tmp_path / "d.npz"
    save_dataset(synthetic_dataset([2, 2]), path)

    def failing(*args: object, **kwargs: object) -> None:
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(np, "load", failing)
    with pytest.raises(ValueError) as info:
        load_dataset(path)
    assert str(info.value) == (
        f"{path} is not a readable kalmanbc dataset (truncated or corrupt?): "
        "[Errno 5] Input/output error"
    )

    def denied(*args: object, **kwargs: object) -> None:
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(np, "load", denied)
    with pytest.raises(PermissionError):
        load_dataset(path)
