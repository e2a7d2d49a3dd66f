"""The run directory: its checks, its configuration file, checkpoints and the RNG states in them.

Every training loop of the library (behavioural cloning in :mod:`~kalmanbc.training.fit`, the
offline RL learners in :mod:`~kalmanbc.training.offline_rl`) writes the same layout:
``config.json`` (the resolved configuration: sections ``train``, ``policy``, ``data``),
``metrics.jsonl`` (one record per evaluation), ``checkpoint.pt`` (everything needed to continue,
the torch / numpy / Python RNG states included), the policy files and ``result.json``. Every file is
written atomically through :mod:`kalmanbc._io`. :class:`TrainState` is the behavioural-cloning
loop's state, the contents of its ``checkpoint.pt``.
"""

from __future__ import annotations

import dataclasses
import json
import random
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from kalmanbc import __version__
from kalmanbc._io import (
    LOCK_NAME,
    atomic_write_text,
    check_writable,
    json_default,
    load_torch,
    read_json,
    save_torch,
)

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "TrainState",
    "check_run_dir",
    "check_same_config",
    "check_state_fits",
    "load_checkpoint",
    "read_run_config",
    "repair_policy_file",
    "resolved_config",
    "rng_state",
    "save_checkpoint",
    "set_rng_state",
    "write_metrics",
]

CHECKPOINT_FORMAT = "kalmanbc.train-checkpoint"
CHECKPOINT_VERSION = 1
# The keys of a checkpoint after format and version, in the order the loop has always written
# them: those of every state, then the saved states, each once it exists.
_ALWAYS = ("epoch", "batch", "running", "history", "best", "since_best", "finished")
_ALWAYS += ("stopped_early", "wall_s")
_ONCE_SAVED = ("model", "optimizer", "rng", "ema")


@dataclasses.dataclass
class TrainState:
    """The state of :func:`kalmanbc.training.fit`'s loop: what ``checkpoint.pt`` holds.

    The position is (``epoch``, ``batch``): the next batch to train, ``running`` the epoch's sums
    so far (loss, correct, count, gradient norms, updates; None at the start of an epoch).
    ``history`` holds one record per finished epoch, ``best`` the best one so far
    (``{"epoch", "metrics", "model"}``, None before the first), ``since_best`` the epochs since
    it; ``finished`` and ``stopped_early`` say whether and how the run ended; ``wall_s`` is the
    training time of every session so far. ``model``, ``optimizer`` and ``rng`` (the state dicts
    and :func:`rng_state`) and ``ema`` (the weight average's state, with ``TrainConfig.ema``) are
    None until the first checkpoint. The file is the plain dictionary of :meth:`to_dict`, the
    format of version 1; :meth:`from_dict` reads it back (keys it does not know kept in
    ``extra``, written back as they were).
    """

    epoch: int = 0
    batch: int = 0
    running: dict[str, float] | None = None
    history: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    best: dict[str, Any] | None = None
    since_best: int = 0
    finished: bool = False
    stopped_early: bool = False
    wall_s: float = 0.0
    model: dict[str, torch.Tensor] | None = None
    optimizer: dict[str, Any] | None = None
    rng: dict[str, Any] | None = None
    ema: dict[str, Any] | None = None
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The checkpoint's dictionary: ``format``, ``version``, the fields, then the saved
        states that exist (the tensors themselves, not copies)."""
        out: dict[str, Any] = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION}
        out.update((k, getattr(self, k)) for k in _ALWAYS)
        out.update((k, getattr(self, k)) for k in _ONCE_SAVED if getattr(self, k) is not None)
        out.update(self.extra)
        return out

    @classmethod
    def from_dict(cls, state: Mapping[str, Any]) -> TrainState:
        """The state of a checkpoint's dictionary (:func:`load_checkpoint` checks its format
        and version); a key missing is ``ValueError`` naming it."""
        missing = [k for k in _ALWAYS if k not in state]
        if missing:
            raise ValueError(f"training checkpoint lacks {missing}: not a whole checkpoint")
        known = {*_ALWAYS, *_ONCE_SAVED, "format", "version"}
        return cls(
            **{k: state[k] for k in (*_ALWAYS, *_ONCE_SAVED) if k in state},
            extra={k: v for k, v in state.items() if k not in known},
        )


def rng_state() -> dict[str, Any]:
    """The torch, numpy and Python global RNG states, as torch-saveable values."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {
            "kind": kind,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": random.getstate(),
    }


def set_rng_state(s: Mapping[str, Any]) -> None:
    """Restore the states :func:`rng_state` captured."""
    torch.set_rng_state(s["torch"])
    n = s["numpy"]
    np.random.set_state(
        (
            n["kind"],
            n["keys"].numpy().astype(np.uint32),
            n["pos"],
            n["has_gauss"],
            n["cached_gaussian"],
        )
    )
    version, internal, gauss = s["python"]
    random.setstate((version, tuple(internal), gauss))


def resolved_config(
    train: Mapping[str, Any], policy: nn.Module, metadata: Mapping[str, Any] | None
) -> dict[str, Any]:
    """The contents of ``config.json``: the loop's settings (``train``), the policy's class and
    constructor arguments, what the caller passes as ``data``, and the library's version."""
    return {
        "train": dict(train),
        "policy": {"class": type(policy).__name__, "config": dict(policy.config)},
        "data": dict(metadata or {}),
        "kalmanbc_version": __version__,
    }


def check_same_config(stored: Mapping[str, Any], new: Mapping[str, Any], run_dir: Path) -> None:
    """Refuse to resume ``run_dir`` when its stored configuration differs from ``new``, naming
    every differing entry."""

    # Compare through JSON so that tuples/lists and numpy scalars compare as they were written.
    def norm(x: Any) -> Any:
        return json.loads(json.dumps(x, sort_keys=True, default=json_default))

    diffs = []
    for section in ("train", "policy", "data"):
        a, b = norm(stored.get(section, {})), norm(new.get(section, {}))
        diffs += [
            f"{section}.{k}: {a.get(k)!r} in the run, {b.get(k)!r} now"
            for k in sorted(set(a) | set(b))
            if a.get(k) != b.get(k)
        ]
    if diffs:
        raise ValueError(f"cannot resume {run_dir}: its configuration differs: " + "; ".join(diffs))


def write_metrics(run_dir: Path, history: list[dict[str, Any]]) -> None:
    """``run_dir/metrics.jsonl``: one JSON object per record of ``history``, atomically."""
    text = "".join(json.dumps(r, sort_keys=True, default=json_default) + "\n" for r in history)
    atomic_write_text(run_dir / "metrics.jsonl", text)


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Write a checkpoint atomically, with its payload digest (:func:`kalmanbc._io.save_torch`)."""
    save_torch(path, state)


def load_checkpoint(run_dir: str | Path, fmt: str = CHECKPOINT_FORMAT) -> dict[str, Any]:
    """The resume state of a run directory, checked to be a checkpoint of format ``fmt``."""
    path = Path(run_dir) / "checkpoint.pt"
    if not path.is_file() and not path.is_symlink():
        raise FileNotFoundError(f"{path} does not exist: no checkpoint to resume from")
    state = load_torch(path, "training checkpoint")
    if state.get("format") != fmt:
        raise ValueError(
            f"{path} is not a kalmanbc training checkpoint of this kind (expected format "
            f"{fmt!r}, got {state.get('format')!r})"
        )
    if state.get("version") != CHECKPOINT_VERSION:
        raise ValueError(
            f"{path} has checkpoint version {state.get('version')!r}, this kalmanbc "
            f"reads version {CHECKPOINT_VERSION}"
        )
    return state


def repair_policy_file(policy: nn.Module, path: Path) -> None:
    """Rewrite the policy file ``path`` from ``policy`` if it is missing or damaged."""
    from kalmanbc.policies.base import read_policy_file

    try:
        read_policy_file(path)
    except (ValueError, FileNotFoundError) as exc:
        print(f"kalmanbc: rewriting {path.name} from the checkpoint ({exc})", file=sys.stderr)
        policy.save(path)


def check_run_dir(run_dir: str | Path, resume: bool) -> Path:
    """Check, before any work, that a training run may write into ``run_dir``; return it.

    It must be writable (:func:`kalmanbc._io.check_writable`); for a fresh run it must not hold a
    checkpoint, and if it exists it must be empty or a run that died before its first checkpoint
    (a ``config.json``), never a folder of other files. Raises ``ValueError`` naming it.
    """
    run_dir = check_writable(run_dir, "run_dir", directory=True)
    if resume or not run_dir.is_dir():
        return run_dir
    if (run_dir / "checkpoint.pt").exists():
        raise ValueError(
            f"run_dir {run_dir} already holds a run (checkpoint.pt); pass "
            f"resume=True (kalmanbc train --resume) or choose a new directory"
        )
    others = sorted(
        p.name
        for p in run_dir.iterdir()
        if p.name != LOCK_NAME and not (p.name.startswith(".") and p.name.endswith(".tmp"))
    )
    if others and "config.json" not in others:
        shown = ", ".join(others[:5]) + (", ..." if len(others) > 5 else "")
        raise ValueError(
            f"run_dir {run_dir} is not empty and holds no kalmanbc run ({shown}); a run is "
            "not written beside other files: choose a new or an empty directory"
        )
    return run_dir


def read_run_config(run_dir: str | Path) -> dict[str, Any]:
    """``run_dir/config.json`` checked: a JSON object with the sections ``train``, ``policy`` and
    ``data``. Raises ``FileNotFoundError`` or ``ValueError`` naming the file and what is wrong."""
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: {run_dir} is not a training run")
    config = read_json(path, dict, "run configuration (a JSON object with train, policy, data)")
    missing = [k for k in ("train", "policy", "data") if not isinstance(config.get(k), dict)]
    if missing:
        raise ValueError(
            f"{path}: not a run configuration written by kalmanbc (no {', '.join(missing)} section)"
        )
    return config


def check_state_fits(
    policy: nn.Module, model: Any, ckpt_path: Path, config: Mapping[str, Any]
) -> None:
    """The checkpoint's weights are the configured policy's (the same names and shapes): a
    checkpoint.pt copied from a run of another policy is refused naming both files, before
    ``load_state_dict`` would fail with a page of missing and unexpected keys."""
    want = {k: tuple(v.shape) for k, v in policy.state_dict().items()}
    if not isinstance(model, Mapping) or not all(
        isinstance(v, torch.Tensor) for v in model.values()
    ):
        raise ValueError(f"{ckpt_path}: not a kalmanbc training checkpoint (no model weights)")
    got = {k: tuple(v.shape) for k, v in model.items()}
    if got == want:
        return
    missing, unexpected = sorted(set(want) - set(got)), sorted(set(got) - set(want))
    shapes = sorted(k for k in set(want) & set(got) if want[k] != got[k])
    what = "; ".join(
        f"{label} {', '.join(keys[:3])}{', ...' if len(keys) > 3 else ''}"
        for label, keys in (
            ("missing", missing),
            ("unexpected", unexpected),
            ("other shapes of", shapes),
        )
        if keys
    )
    cls = config.get("policy", {}).get("class", type(policy).__name__)
    raise ValueError(
        f"{ckpt_path}: holds the weights of another policy than the {cls} of "
        f"{ckpt_path.parent / 'config.json'} ({what}); was it copied from another run?"
    )
