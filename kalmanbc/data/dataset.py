"""The offline dataset: per-step arrays plus metadata, stored as one ``.npz`` file.

File format (schema version :data:`SCHEMA_VERSION`), an uncompressed numpy ``.npz`` whose
members are plain arrays (it loads with ``allow_pickle=False``):

=================  ===========  =========  ===================================================
member             shape        dtype      meaning
=================  ===========  =========  ===================================================
``format``         ()           str        ``"kalmanbc.dataset"``
``schema_version`` ()           int64      :data:`SCHEMA_VERSION`
``metadata``       ()           str        JSON: env id, wrappers, dt, expert, seed, versions...
``obs``            (N, d)       float32    observation ``o_t`` as the agent sees it (wrapped)
``action``         (N,)         int64      ``a_t`` taken by the expert (from the TRUE state)
                   (N, k)       float32    ... for a Box action space (continuous actions)
``reward``         (N,)         float32    ``r_{t+1}``
``next_obs``       (N, d)       float32    ``o_{t+1}`` (the true final observation at the end)
``terminated``     (N,)         bool       the episode ended in a terminal state after ``a_t``
``truncated``      (N,)         bool       the episode hit the time limit after ``a_t``
``episode``        (N,)         int64      episode id ``0..E-1``, non-decreasing, contiguous
``episode_seed``   (E,)         int64      the reset seed of each episode
``state``          (N, d)       float32    optional: true state ``s_t`` (when obs is wrapped)
``next_state``     (N, d)       float32    optional: true state ``s_{t+1}``
=================  ===========  =========  ===================================================

Steps are stored episode-major, in time order within each episode.

Continuous actions. A dataset of a Box action space holds ``action (N, k)`` float32 and records
the space in its metadata, ``"action_space": {"kind": "box", "shape": [k], "low": [...],
"high": [...]}`` (:func:`kalmanbc.data.envs.action_space_info`); every action must be finite
and inside ``[low, high]``. A discrete dataset has no ``action_space`` entry (``n_actions``
says all of it) and is stored exactly as before. :meth:`Dataset.require_discrete` is the one
refusal of a continuous dataset by what works on discrete actions only.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kalmanbc._io import atomic_save, check_input_file, json_default, safe_load_error
from kalmanbc.core.checks import check_box_space, check_positive_int
from kalmanbc.core.rollout import OPTIONAL_STEP_FIELDS, STEP_DTYPES, episode_statistics

__all__ = [
    "FORMAT",
    "SCHEMA_VERSION",
    "Dataset",
    "load_dataset",
    "save_dataset",
    "synthetic_dataset",
]

FORMAT = "kalmanbc.dataset"
SCHEMA_VERSION = 1

# The step fields (kalmanbc.core.rollout: one list for rollouts, datasets and Minari).
_STEP_FIELDS = {k: v for k, v in STEP_DTYPES.items() if k not in OPTIONAL_STEP_FIELDS}
_OPTIONAL_FIELDS = {k: STEP_DTYPES[k] for k in OPTIONAL_STEP_FIELDS}


@dataclass
class Dataset:
    """Per-step arrays of ``N`` transitions in ``E`` episodes (see the module docstring)."""

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    episode: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)
    episode_seed: np.ndarray | None = None
    state: np.ndarray | None = None
    next_state: np.ndarray | None = None

    def __post_init__(self) -> None:
        action = np.asarray(self.action)
        box = _box_space(self.metadata)
        if box is None and action.size and not np.issubdtype(action.dtype, np.integer):
            # A cast would turn 0.5 into 0 and 1.5 into 1 without a word.
            raise ValueError(
                f"action: expected integer actions (int64), got dtype {action.dtype}; "
                "non-integer actions are not cast (continuous actions (N, k) need metadata "
                "'action_space': {'kind': 'box', 'shape': [k], 'low': [...], 'high': [...]})"
            )
        for name, dtype in {**_STEP_FIELDS, **_OPTIONAL_FIELDS}.items():
            value = getattr(self, name)
            if name == "action" and box is not None:
                dtype = np.float32
            if value is not None:
                setattr(self, name, np.ascontiguousarray(value, dtype=dtype))
        if self.episode_seed is not None:
            self.episode_seed = np.asarray(self.episode_seed, dtype=np.int64)
        self._validate()
        # Episode boundaries: episode e is steps starts[e] .. starts[e] + lengths[e] - 1.
        self._lengths = np.bincount(self.episode, minlength=self.n_episodes).astype(np.int64)
        self._starts = np.concatenate([[0], np.cumsum(self._lengths)[:-1]]).astype(np.int64)

    def _validate(self) -> None:
        n = self.obs.shape[0]
        if self.obs.ndim != 2 or n == 0:
            raise ValueError(f"obs must have shape (N, d) with N >= 1, got {self.obs.shape}")
        d = self.obs.shape[1]
        for name in ("next_obs", "state", "next_state"):
            value = getattr(self, name)
            if value is not None and value.shape != (n, d):
                raise ValueError(f"{name} must have shape ({n}, {d}), got {value.shape}")
        box = _box_space(self.metadata)
        for name in ("action", "reward", "terminated", "truncated", "episode"):
            value = getattr(self, name)
            want = (n, *box["shape"]) if name == "action" and box is not None else (n,)
            if value.shape != want:
                raise ValueError(f"{name} must have shape {want}, got {value.shape}")
        ep = self.episode
        if ep[0] != 0 or np.any(np.diff(ep) < 0) or np.any(np.diff(ep) > 1):
            raise ValueError(
                "episode ids must start at 0, be non-decreasing and contiguous (0, 0, 1, 1, 2...)"
            )
        n_ep = int(ep[-1]) + 1
        if self.episode_seed is not None and self.episode_seed.shape != (n_ep,):
            raise ValueError(
                f"episode_seed must have shape ({n_ep},), got {self.episode_seed.shape}"
            )
        last = np.ones(n, dtype=bool)
        last[:-1] = ep[1:] != ep[:-1]
        done = self.terminated | self.truncated
        if np.any(done & ~last):
            raise ValueError("terminated/truncated is set on a step that is not its episode's last")
        if not isinstance(self.metadata, dict):
            raise ValueError(
                f"metadata: expected a JSON object (env id, wrappers...), got "
                f"{type(self.metadata).__name__}"
            )
        if box is not None:
            self._validate_box_actions(box)
        else:
            self._validate_discrete_actions()
        for name in ("obs", "next_obs", "reward", "state", "next_state"):
            value = getattr(self, name)
            if value is None:
                continue
            finite = np.isfinite(value)
            bad = ~finite if value.ndim == 1 else ~finite.all(axis=1)
            if np.any(bad):
                i = int(np.argmax(bad))
                raise ValueError(
                    f"{name}: expected finite values, got {value[i].tolist()} at "
                    f"{self._where(i)} ({int(bad.sum())} bad step(s) in all)"
                )

    def _validate_box_actions(self, box: dict[str, Any]) -> None:
        """Finite actions inside ``[low, high]`` (compared in float32, the actions' dtype)."""
        a = self.action
        low = np.asarray(box["low"], dtype=np.float32)
        high = np.asarray(box["high"], dtype=np.float32)
        finite = np.isfinite(a).all(axis=1)
        if not finite.all():
            i = int(np.argmax(~finite))
            raise ValueError(
                f"action: expected finite values, got {a[i].tolist()} at {self._where(i)} "
                f"({int((~finite).sum())} bad step(s) in all)"
            )
        bad = ((a < low) | (a > high)).any(axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(
                f"action: expected values in the action space's bounds [{low.tolist()}, "
                f"{high.tolist()}], got {a[i].tolist()} at {self._where(i)} "
                f"({int(bad.sum())} bad step(s) in all)"
            )

    def _validate_discrete_actions(self) -> None:
        n_actions = self.metadata.get("n_actions")
        if n_actions is not None:
            check_positive_int("metadata n_actions", n_actions)
        bad = self.action < 0
        if n_actions is not None:
            bad |= self.action >= n_actions
        if np.any(bad):
            i = int(np.argmax(bad))
            expected = f"[0, {n_actions})" if n_actions is not None else ">= 0"
            raise ValueError(
                f"action: expected integers in {expected}, got {int(self.action[i])} at "
                f"{self._where(i)} ({int(bad.sum())} bad step(s) in all)"
            )

    def _where(self, i: int) -> str:
        """``step i (episode e, step t of it)`` for error messages (before the boundaries)."""
        ep = self.episode
        e = int(ep[i])
        t = i - int(np.searchsorted(ep, e, side="left"))
        return f"step {i} (episode {e}, step {t} of that episode)"

    # ----------------------------------------------------------------------- shape and summary
    @property
    def n_transitions(self) -> int:
        return int(self.obs.shape[0])

    @property
    def n_episodes(self) -> int:
        return int(self.episode[-1]) + 1

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def continuous(self) -> bool:
        """Whether the actions are continuous (a Box action space, ``action (N, k)``)."""
        return _box_space(self.metadata) is not None

    @property
    def action_space(self) -> dict[str, Any]:
        """``{"kind": "box", "shape", "low", "high"}`` or ``{"kind": "discrete", "n"}``."""
        box = _box_space(self.metadata)
        return dict(box) if box is not None else {"kind": "discrete", "n": self.n_actions}

    @property
    def action_dim(self) -> int:
        """``k`` of continuous actions ``(N, k)``; 1 for discrete ones (one index a step)."""
        return int(self.action.shape[1]) if self.action.ndim == 2 else 1

    @property
    def n_actions(self) -> int:
        if self.continuous:
            raise ValueError(
                "dataset: n_actions is undefined for continuous actions "
                f"(Box {self.action_space['shape']}); this needs a discrete-action dataset"
            )
        return int(self.metadata.get("n_actions", int(self.action.max()) + 1))

    def require_discrete(self, what: str, needs: str) -> None:
        """The one-line refusal of a continuous dataset: ``what`` (the argument or file) and
        ``needs`` (the command or method that works on discrete actions only)."""
        if self.continuous:
            box = self.action_space
            raise ValueError(
                f"{what}: {needs} needs discrete actions, got a continuous dataset (Box action "
                f"space of shape {box['shape']}, bounds [{box['low']}, {box['high']}])"
            )

    @property
    def episode_starts(self) -> np.ndarray:
        """Index of each episode's first step, ``(E,)``."""
        return self._starts.copy()

    @property
    def episode_lengths(self) -> np.ndarray:
        return self._lengths.copy()

    def step_in_episode(self) -> np.ndarray:
        """``t`` of every step within its episode, ``(N,)`` (0 at each episode's start)."""
        return np.arange(self.n_transitions, dtype=np.int64) - self._starts[self.episode]

    def episode_returns(self) -> np.ndarray:
        """Undiscounted return ``sum_t r_t`` of each episode, ``(E,)`` float64."""
        return np.bincount(
            self.episode, weights=self.reward.astype(np.float64), minlength=self.n_episodes
        )

    def summary(self) -> dict[str, Any]:
        """Episodes, transitions, returns (mean, std, min, max), lengths and the metadata."""
        returns = self.episode_returns()
        return {
            "episodes": self.n_episodes,
            "transitions": self.n_transitions,
            "obs_dim": self.obs_dim,
            "returns": episode_statistics(returns),
            "length": {
                "mean": float(self._lengths.mean()),
                "min": int(self._lengths.min()),
                "max": int(self._lengths.max()),
            },
            "terminated_episodes": int(self.terminated.sum()),
            "truncated_episodes": int(self.truncated.sum()),
            **self._action_summary(),
            "has_state": self.state is not None,
            "metadata": self.metadata,
        }

    def _action_summary(self) -> dict[str, Any]:
        """Discrete: ``action_counts``; continuous: per dimension mean, std, min and max."""
        if not self.continuous:
            return {"action_counts": np.bincount(self.action, minlength=self.n_actions).tolist()}
        a = self.action.astype(np.float64)
        return {
            "action_space": self.action_space,
            "action_stats": {
                "mean": a.mean(axis=0).tolist(),
                "std": a.std(axis=0).tolist(),
                "min": a.min(axis=0).tolist(),
                "max": a.max(axis=0).tolist(),
            },
        }

    def subset(self, episodes: np.ndarray | list[int]) -> Dataset:
        """A new dataset of the given episodes (in the given order, renumbered ``0..k-1``)."""
        eps = np.asarray(episodes, dtype=np.int64)
        if eps.ndim != 1 or eps.size == 0 or eps.min() < 0 or eps.max() >= self.n_episodes:
            raise ValueError(
                f"episodes must be a non-empty 1-d list of ids in [0, {self.n_episodes}), "
                f"got {eps if eps.size < 10 else eps.shape}"
            )
        idx = np.concatenate(
            [np.arange(self._starts[e], self._starts[e] + self._lengths[e]) for e in eps]
        )
        new_ep = np.repeat(np.arange(eps.size), self._lengths[eps])
        meta = {**self.metadata, "subset_of_episodes": int(self.n_episodes)}
        return Dataset(
            obs=self.obs[idx],
            action=self.action[idx],
            reward=self.reward[idx],
            next_obs=self.next_obs[idx],
            terminated=self.terminated[idx],
            truncated=self.truncated[idx],
            episode=new_ep,
            metadata=meta,
            episode_seed=None if self.episode_seed is None else self.episode_seed[eps],
            state=None if self.state is None else self.state[idx],
            next_state=None if self.next_state is None else self.next_state[idx],
        )

    # ----------------------------------------------------------------------- file
    def save(self, path: str | Path) -> None:
        save_dataset(self, path)


def _box_space(metadata: Any) -> dict[str, Any] | None:
    """The metadata's Box action space, checked, or None for a discrete dataset."""
    if not isinstance(metadata, dict) or metadata.get("action_space") is None:
        return None
    return check_box_space("metadata action_space", metadata["action_space"])


def save_dataset(ds: Dataset, path: str | Path) -> None:
    """Write ``ds`` to ``path`` (``.npz``) atomically, in schema :data:`SCHEMA_VERSION`."""
    arrays: dict[str, np.ndarray] = {
        "format": np.array(FORMAT),
        "schema_version": np.array(SCHEMA_VERSION, dtype=np.int64),
        "metadata": np.array(json.dumps(ds.metadata, sort_keys=True, default=json_default)),
    }
    for name in (*_STEP_FIELDS, *_OPTIONAL_FIELDS, "episode_seed"):
        value = getattr(ds, name)
        if value is not None:
            arrays[name] = value
    atomic_save(path, lambda f: np.savez(f, **arrays))


def load_dataset(path: str | Path) -> Dataset:
    """Read a dataset written by :func:`save_dataset`.

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` for a file of another
    format or schema version, or one that is truncated or corrupt.
    """
    path = check_input_file(path, "dataset")
    try:
        with np.load(path, allow_pickle=False) as z:
            members = set(z.files)
            if "format" not in members or str(z["format"]) != FORMAT:
                raise ValueError(f"{path} is not a kalmanbc dataset (no format {FORMAT!r})")
            version = int(z["schema_version"])
            if version != SCHEMA_VERSION:
                raise ValueError(
                    f"{path} has dataset schema version {version}; this kalmanbc reads version "
                    f"{SCHEMA_VERSION}"
                )
            missing = [k for k in (*_STEP_FIELDS, "metadata") if k not in members]
            if missing:
                raise ValueError(f"{path} lacks dataset member(s) {missing}")
            fields = {
                k: z[k] for k in (*_STEP_FIELDS, *_OPTIONAL_FIELDS, "episode_seed") if k in members
            }
            metadata = json.loads(str(z["metadata"]))
    except ValueError as exc:
        if str(path) in str(exc):
            raise
        # numpy's own words would advise allow_pickle=True, which runs what the file holds.
        raise ValueError(
            f"{path} is not a readable kalmanbc dataset: {safe_load_error(exc)}"
        ) from None
    except (zipfile.BadZipFile, EOFError, KeyError, json.JSONDecodeError) as exc:
        raise ValueError(
            f"{path} is not a readable kalmanbc dataset (truncated or corrupt?): {exc}"
        ) from None
    except OSError as exc:
        if isinstance(exc, PermissionError):
            raise
        raise ValueError(
            f"{path} is not a readable kalmanbc dataset (truncated or corrupt?): {exc}"
        ) from None
    try:
        return Dataset(metadata=metadata, **fields)
    except ValueError as exc:
        raise ValueError(f"{path}: inconsistent dataset: {exc}") from exc


def synthetic_dataset(
    lengths: list[int],
    obs_dim: int = 3,
    n_actions: int = 2,
    seed: int = 0,
    done: str = "terminated",
    action_dim: int | None = None,
) -> Dataset:
    """A small dataset with episodes of the given ``lengths``, for tests and examples.

    Every step says where it is: ``obs[:, 0] = 1000 e + t + 1`` (episode ``e``, step ``t``), the
    other entries are standard normal; actions are uniform; rewards 1; the last step of each
    episode is flagged ``done`` (``"terminated"`` or ``"truncated"``). With ``action_dim`` k the
    actions are continuous, ``(N, k)`` uniform in the Box ``[-2, 2]^k`` (``n_actions`` unused).
    """
    if not lengths or min(lengths) < 1 or obs_dim < 1 or done not in ("terminated", "truncated"):
        raise ValueError(
            f"need lengths >= 1, obs_dim >= 1 and done in (terminated, truncated), got "
            f"lengths={lengths}, obs_dim={obs_dim}, done={done!r}"
        )
    rng = np.random.default_rng(seed)
    ep = np.repeat(np.arange(len(lengths)), lengths)
    t = np.concatenate([np.arange(n) for n in lengths])
    obs = np.zeros((ep.size, obs_dim), dtype=np.float32)
    obs[:, 0] = 1000 * ep + t + 1
    obs[:, 1:] = rng.normal(size=(ep.size, obs_dim - 1))
    next_obs = np.roll(obs, -1, axis=0)
    last = np.r_[ep[1:] != ep[:-1], True]
    flags = {"terminated": np.zeros(ep.size, bool), "truncated": np.zeros(ep.size, bool)}
    flags[done][last] = True
    meta: dict[str, Any] = {"env_id": "Synthetic", "n_actions": n_actions, "wrappers": []}
    if action_dim is None:
        action = rng.integers(0, n_actions, ep.size)
    else:
        k = check_positive_int("action_dim", action_dim)
        action = rng.uniform(-2.0, 2.0, (ep.size, k))
        meta["n_actions"] = None
        meta["action_space"] = {"kind": "box", "shape": [k], "low": [-2.0] * k, "high": [2.0] * k}
    return Dataset(
        obs=obs,
        action=action,
        reward=np.ones(ep.size),
        next_obs=next_obs,
        episode=ep,
        metadata=meta,
        episode_seed=np.arange(len(lengths)) + 100,
        **flags,
    )
