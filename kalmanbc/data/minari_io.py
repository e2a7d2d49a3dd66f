"""Export to and import from Minari, the gymnasium ecosystem's offline-RL dataset standard.

Optional: needs the ``minari`` extra (``pip install "kalmanbc[minari]"``, which brings minari
with its HDF5 backend). Minari stores per episode ``T + 1`` observations (``o_0 .. o_T``) and
``T`` actions, rewards and flags; our ``next_obs`` of an episode's last step is its ``o_T``.
The kalmanbc metadata travels as JSON in the Minari dataset's ``description`` (after the line
:data:`_META_TAG`), the true states (when stored) in each episode's ``infos["state"]`` and the
reset seed in the episode's ``seed``, so an import gives back the same arrays.

Both action kinds travel: discrete actions as Minari's ``(T,)`` integers, continuous ones (a Box
action space) as its ``(T, k)`` floats. A continuous dataset from elsewhere gets its
``action_space`` (shape and bounds) from the Minari dataset's own Box, so it trains as one
collected here.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from kalmanbc._io import check_distinct, check_writable, json_default, reading
from kalmanbc.core.rollout import STEP_FIELDS
from kalmanbc.data.dataset import Dataset
from kalmanbc.data.envs import action_space_info, make_env

__all__ = [
    "check_export_destination",
    "check_import_destination",
    "export_minari",
    "import_minari",
    "minari_dataset_dir",
    "require_minari",
]

_META_TAG = "kalmanbc-metadata:"


def require_minari() -> Any:
    """The ``minari`` module; ``ImportError`` naming the optional extra where it is missing."""
    try:
        import minari
    except ImportError as exc:  # the extra is optional
        raise ImportError(
            "Minari export/import needs the optional extra: pip install 'kalmanbc[minari]'"
        ) from exc
    return minari


def minari_dataset_dir(dataset_id: str) -> Path:
    """The folder of the local Minari dataset ``dataset_id`` (``MINARI_DATASETS_PATH``, default
    ``~/.minari/datasets``, then the id), where Minari writes and reads it; unlike Minari's own
    ``get_dataset_path`` it creates nothing, so a check can call it before any work."""
    return _datasets_root() / dataset_id


def _datasets_root() -> Path:
    return Path(os.environ.get("MINARI_DATASETS_PATH") or Path.home() / ".minari" / "datasets")


def check_export_destination(dataset_id: str, source: str | os.PathLike[str]) -> None:
    """Before any work: refuse an export whose destination folder exists (Minari never
    overwrites a dataset; it would refuse only after the episodes were converted), naming the
    source where that folder holds it, or is it (writing there would destroy what the export
    reads). Raises ``ValueError``."""
    dest = minari_dataset_dir(dataset_id)
    if not (dest.exists() or dest.is_symlink()):
        return
    src = Path(source)
    inside = Path(os.path.realpath(src)).is_relative_to(os.path.realpath(dest))
    if inside:
        raise ValueError(
            f"--dataset-id {dataset_id}: its folder {dest} holds the dataset file {src}: writing "
            "it would destroy what the command reads; choose another dataset id"
        )
    raise ValueError(
        f"--dataset-id {dataset_id}: a Minari dataset already exists at {dest} (Minari never "
        "overwrites one); choose another dataset id"
    )


def check_import_destination(dataset_id: str, out: str | os.PathLike[str]) -> None:
    """Before any work: refuse an ``--out`` that is one of the files of the Minari dataset read
    (its ``data/main_data.hdf5``, ``data/metadata.json``, ...; through links too,
    :func:`kalmanbc._io.check_distinct`). Raises ``ValueError``."""
    folder = minari_dataset_dir(dataset_id)
    files = sorted(p for p in folder.rglob("*") if p.is_file()) if folder.is_dir() else []
    check_distinct(
        {"--out": out},
        {f"the Minari dataset {dataset_id}'s {p.relative_to(folder)}": p for p in files},
    )


def export_minari(
    ds: Dataset, dataset_id: str, author: str | None = None, data_format: str = "hdf5"
) -> Any:
    """Write ``ds`` as the local Minari dataset ``dataset_id`` (under ``MINARI_DATASETS_PATH``,
    default ``~/.minari/datasets``); returns the ``MinariDataset``."""
    minari = require_minari()
    from minari.data_collector import EpisodeBuffer

    # Before any work: Minari writes under its datasets folder (and creates it).
    check_writable(
        _datasets_root(), "the Minari datasets folder (MINARI_DATASETS_PATH)", directory=True
    )
    env_id = ds.metadata.get("env_id")
    if not isinstance(env_id, str):
        raise ValueError("ds.metadata must name the 'env_id' the dataset was collected in")
    env = make_env(env_id, ds.metadata.get("wrappers"))
    starts, lengths = ds.episode_starts, ds.episode_lengths
    buffers = []
    for e in range(ds.n_episodes):
        sl = slice(int(starts[e]), int(starts[e] + lengths[e]))
        obs = np.concatenate([ds.obs[sl], ds.next_obs[sl][-1:]])
        infos: dict[str, Any] = {}
        if ds.state is not None and ds.next_state is not None:
            infos["state"] = np.concatenate([ds.state[sl], ds.next_state[sl][-1:]])
        buffers.append(
            EpisodeBuffer(
                id=e,
                seed=None if ds.episode_seed is None else int(ds.episode_seed[e]),
                observations=obs,
                actions=ds.action[sl],
                rewards=ds.reward[sl].astype(np.float64),
                terminations=ds.terminated[sl],
                truncations=ds.truncated[sl],
                infos=infos,
            )
        )
    expert = ds.metadata.get("expert", {})
    if ds.continuous and action_space_info(env.action_space) != ds.action_space:
        env.close()
        raise ValueError(
            f"ds: its action space {ds.action_space} is not {env_id}'s "
            f"{action_space_info(env.action_space) or env.action_space}"
        )
    # The continuous experts are SAC policies; the discrete ones DQN (as before).
    algorithm = "kalmanbc SAC expert" if ds.continuous else "kalmanbc DQN expert"
    description = (
        f"kalmanbc dataset of {env_id} with wrappers {ds.metadata.get('wrappers')}, expert "
        f"epsilon {expert.get('epsilon')}, seed {ds.metadata.get('seed')}.\n"
        f"{_META_TAG}{json.dumps(ds.metadata, sort_keys=True, default=json_default)}"
    )
    try:
        with warnings.catch_warnings():
            # Minari recommends author/e-mail/permalink fields; their absence is not an error here.
            warnings.filterwarnings("ignore", message=".*is set to None", category=UserWarning)
            return minari.create_dataset_from_buffers(
                dataset_id=dataset_id,
                buffer=buffers,
                env=env_id,
                algorithm_name=algorithm,
                author=author,
                observation_space=env.observation_space,
                action_space=env.action_space,
                description=description,
                data_format=data_format,
            )
    finally:
        env.close()


def import_minari(dataset_id: str) -> Dataset:
    """Read the local Minari dataset ``dataset_id`` (any Box-observation one, with Discrete or
    Box actions) as a :class:`Dataset`; kalmanbc metadata is restored when the dataset came from
    us, and a Box action space is recorded as the metadata's ``action_space`` otherwise."""
    minari = require_minari()
    from minari.storage import get_dataset_path

    # Minari reads DATASET/data/metadata.json; a damaged one would fail without naming it.
    meta_path = Path(get_dataset_path(dataset_id)) / "data" / "metadata.json"
    with reading(meta_path, f"Minari dataset metadata of {dataset_id!r}"):
        mds = minari.load_dataset(dataset_id)
        description = mds.storage.metadata.get("description") or ""
        box = action_space_info(mds.action_space)
    cols: dict[str, list[np.ndarray]] = {k: [] for k in STEP_FIELDS}
    seeds: list[int] = []
    for k, ep in enumerate(mds.iterate_episodes()):
        obs = np.asarray(ep.observations, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[0] != len(ep) + 1:
            raise ValueError(
                f"Minari dataset {dataset_id!r}: episode {ep.id} observations must have shape "
                f"(T + 1, d) = ({len(ep) + 1}, d), got {obs.shape}"
            )
        cols["obs"].append(obs[:-1])
        cols["next_obs"].append(obs[1:])
        if box is None:
            # the stored dtype is kept: Dataset refuses non-integer actions rather than cast them
            cols["action"].append(np.asarray(ep.actions).reshape(-1))
        else:  # (T, k) float32, the dataset's continuous actions (checked in the bounds there)
            cols["action"].append(np.asarray(ep.actions, dtype=np.float32).reshape(len(ep), -1))
        cols["reward"].append(np.asarray(ep.rewards, dtype=np.float32))
        cols["terminated"].append(np.asarray(ep.terminations, dtype=bool))
        cols["truncated"].append(np.asarray(ep.truncations, dtype=bool))
        cols["episode"].append(np.full(len(ep), k, dtype=np.int64))
        infos = ep.infos or {}  # None in datasets recorded without infos
        if "state" in infos:
            st = np.asarray(infos["state"], dtype=np.float32)
            cols["state"].append(st[:-1])
            cols["next_state"].append(st[1:])
        seeds.append(-1)
    # Seeds are per episode in Minari's storage metadata.
    for k, meta in enumerate(mds.storage.get_episode_metadata(range(mds.total_episodes))):
        if meta.get("seed") is not None:
            seeds[k] = int(meta["seed"])
    metadata: dict[str, Any] = {"imported_from_minari": dataset_id}
    if _META_TAG in description:
        with reading(meta_path, f"Minari dataset metadata of {dataset_id!r}"):
            stored = json.loads(description.split(_META_TAG, 1)[1])
            if not isinstance(stored, dict):
                raise ValueError(
                    f"the kalmanbc metadata in its description is a {type(stored).__name__}"
                )
        metadata = {**stored, **metadata}
    else:
        spec = mds.env_spec
        metadata["env_id"] = None if spec is None else spec.id
        if box is not None:
            metadata["action_space"] = box
    has_state = len(cols["state"]) == len(cols["obs"]) and cols["state"]
    return Dataset(
        obs=np.concatenate(cols["obs"]),
        action=np.concatenate(cols["action"]),
        reward=np.concatenate(cols["reward"]),
        next_obs=np.concatenate(cols["next_obs"]),
        terminated=np.concatenate(cols["terminated"]),
        truncated=np.concatenate(cols["truncated"]),
        episode=np.concatenate(cols["episode"]),
        metadata=metadata,
        episode_seed=np.asarray(seeds, dtype=np.int64) if all(s >= 0 for s in seeds) else None,
        state=np.concatenate(cols["state"]) if has_state else None,
        next_state=np.concatenate(cols["next_state"]) if has_state else None,
    )
