"""Grid search over learning rate × hidden size × sequence length (the thesis's Algorithm 14).

Every configuration of the grid trains for a few epochs (:func:`kalmanbc.training.run.train_bc`,
same seed and same split for all) and is scored on the validation split; configurations are
ranked by validation accuracy, then by lowest validation loss (NLL), as the thesis selects
(Tables 4.2 and 4.3). Configurations run in parallel processes on one machine (each worker with
one torch thread), or as Ray tasks on a local or remote Ray cluster with ``backend="ray"`` (the
optional extra ``kalmanbc[ray]``; :mod:`kalmanbc.core.parallel`), with the same semantics.

The search directory ``out_dir`` holds ``tune.json`` (every configuration's score, the ranking
and the best, and ``failed``: key -> error of the configurations whose training raised; rewritten
atomically as each configuration ends) and ``trials/<key>/``, one training run directory per
configuration. A failed configuration does not stop the others; the search ends with one
``ValueError`` (one line: the first failed configuration and its cause, how many failed; every
error is kept in ``tune.json``'s ``failed``). Running the same search again skips the
configurations already scored, retries the failed ones and resumes the interrupted ones from
their checkpoints; a grid may be extended between runs.
"""

from __future__ import annotations

import functools
import inspect
import json
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from kalmanbc._io import (
    atomic_write_json,
    check_input_file,
    directory_lock,
    read_json,
    reading,
    resolved,
)
from kalmanbc.core.checks import check_choice
from kalmanbc.core.parallel import MissingExtraError, check_backend, run_tasks
from kalmanbc.core.progress import progress_bar
from kalmanbc.core.registry import POLICY_NAMES
from kalmanbc.data import load_dataset
from kalmanbc.training.fit import TrainConfig
from kalmanbc.training.run import (
    build_policy,
    file_sha256,
    policy_kwargs,
    train_bc,
)

GRID_KEYS = ("lr", "hidden", "seq_len")
#: a search trains a few epochs per configuration without early stopping, as in the thesis
TUNE_TRAIN_DEFAULTS: dict[str, Any] = {"epochs": 5, "patience": None}
# Values that appear in the thesis's Tables 4.2 and 4.3 (it does not list its whole grid).
DEFAULT_GRID: dict[str, list[Any]] = {
    "lr": [1e-3, 1e-2],
    "hidden": [16, 64, 256],
    "seq_len": [4, 16, 32],
}
RESULT_KEYS = (
    "key",
    "lr",
    "hidden",
    "seq_len",
    "val_accuracy",
    "val_loss",
    "val_ece",
    "best_epoch",
    "epochs_run",
    "wall_s",
    "run_dir",
)


__all__ = ["MissingExtraError", "tune"]  # MissingExtraError: the CLI catches it


# --------------------------------------------------------------------------- the grid
def parse_values(text: str, name: str) -> list[float] | list[int]:
    """``"1e-3,1e-2"`` -> ``[0.001, 0.01]`` (floats for ``lr``, ints otherwise)."""
    kind = float if name == "lr" else int
    try:
        values = [kind(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(
            f"--{name.replace('_', '-')}: expected comma-separated {kind.__name__}s, got {text!r}"
        ) from None
    if not values:
        raise ValueError(f"--{name.replace('_', '-')}: expected at least one value, got {text!r}")
    return values


def check_grid(grid: Mapping[str, Any]) -> dict[str, list[Any]]:
    """Validate ``{"lr": [...], "hidden": [...], "seq_len": [...]}``; return it as lists."""
    if not isinstance(grid, Mapping):
        raise ValueError(
            f"grid must be a mapping of {GRID_KEYS} to lists, got {type(grid).__name__}"
        )
    unknown = sorted(set(grid) - set(GRID_KEYS))
    missing = [k for k in GRID_KEYS if k not in grid]
    if unknown or missing:
        raise ValueError(
            f"grid must have exactly the keys {GRID_KEYS}; unknown {unknown}, missing {missing}"
        )
    out: dict[str, list[Any]] = {}
    for k in GRID_KEYS:
        values = grid[k]
        if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or not values:
            raise ValueError(f"grid[{k!r}] must be a non-empty list, got {values!r}")
        if k == "lr":
            ok = all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in values
            )
        else:
            ok = all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in values)
        if not ok:
            kind = "numbers > 0" if k == "lr" else "ints >= 1"
            raise ValueError(f"grid[{k!r}] must hold {kind}, got {list(values)!r}")
        if len(set(values)) != len(values):
            raise ValueError(f"grid[{k!r}] has repeated values: {list(values)!r}")
        out[k] = [float(v) for v in values] if k == "lr" else [int(v) for v in values]
    return out


def load_grid(path: str | Path) -> dict[str, list[Any]]:
    """Read a grid from a JSON file ``{"lr": [...], "hidden": [...], "seq_len": [...]}``."""
    path = Path(path)
    grid = read_json(path, dict, "tune grid")
    with reading(path, "tune grid"):
        return check_grid(grid)


def read_tune_state(path: Path) -> dict[str, Any]:
    """An earlier run's ``tune.json``, checked: a JSON object whose ``trials`` map keys to scores
    (objects with :data:`RESULT_KEYS`) and whose ``failed`` map keys to errors. A damaged file is
    a ``ValueError`` naming it (remove it to start the search again)."""
    state = read_json(path, dict, "tune results file")
    what = "tune results file (remove it to start the search again)"
    with reading(path, what):
        trials, failed = state.get("trials") or {}, state.get("failed") or {}
        if not isinstance(trials, dict) or not isinstance(failed, dict):
            raise ValueError("trials and failed must be JSON objects")
        for key, t in trials.items():
            if not isinstance(t, dict) or any(k not in t for k in RESULT_KEYS):
                raise ValueError(f"trial {key!r} lacks its score ({', '.join(RESULT_KEYS)})")
    return state


def trial_key(lr: float, hidden: int, seq_len: int) -> str:
    """The thesis's notation "lr/hidden/seq_len" made a safe directory name."""
    return f"lr{lr:g}_h{hidden}_L{seq_len}"


def rank(trials: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """Best first: highest validation accuracy, then lowest validation loss, then the key."""
    return sorted(trials, key=lambda t: (-t["val_accuracy"], t["val_loss"], t["key"]))


# --------------------------------------------------------------------------- one trial
def run_trial(spec: Mapping[str, Any]) -> dict[str, Any]:
    """Train one configuration (resuming its run directory if it was interrupted); its score.

    A module-level function of plain data, so that it pickles to worker processes and Ray.
    """
    train = TrainConfig.from_dict(spec["train"])
    result = train_bc(
        spec["dataset"],
        spec["policy"],
        spec["run_dir"],
        train,
        hidden=spec["hidden"],
        seq_len=spec["seq_len"],
        policy_args=spec["policy_args"],
        val_fraction=spec["val_fraction"],
        split_seed=spec["split_seed"],
        resume=True,
        progress=False,
    )
    return {
        "key": spec["key"],
        "lr": train.lr,
        "hidden": spec["hidden"],
        "seq_len": spec["seq_len"],
        "val_accuracy": result.best["val_accuracy"],
        "val_loss": result.best["val_loss"],
        "val_ece": result.best["val_ece"],
        "best_epoch": result.best_epoch,
        "epochs_run": result.epochs_run,
        "wall_s": result.wall_s,
        "run_dir": f"trials/{spec['key']}",  # relative to the search directory
    }


def _check_specs(dataset: Path, policy: str, specs: Sequence[Mapping[str, Any]]) -> None:
    """Build every configuration's policy once, so that bad input fails before any training."""
    if not specs:
        return
    ds = load_dataset(dataset)
    ds.require_discrete(f"dataset {dataset}", "tune (it ranks by validation accuracy)")
    for spec in specs:
        kwargs = policy_kwargs(policy, spec["hidden"], spec["seq_len"], spec["policy_args"])
        try:
            build_policy(policy, ds, kwargs)
        except ValueError as exc:
            raise ValueError(f"configuration {spec['key']}: {exc}") from None


# --------------------------------------------------------------------------- the search
def _locks_out_dir(fn: Callable[..., dict[str, Any]]) -> Callable[..., dict[str, Any]]:
    """Run ``fn`` holding the lock of its ``out_dir`` (:func:`kalmanbc._io.directory_lock`): two
    searches into one directory would each rewrite ``tune.json`` from what they alone know (the
    last writer wins, and a configuration the other finished is lost), so the second is
    refused, naming the first."""
    signature = inspect.signature(fn)

    @functools.wraps(fn)
    def locked(*args: Any, **kwargs: Any) -> dict[str, Any]:
        out_dir = signature.bind(*args, **kwargs).arguments["out_dir"]
        with directory_lock(resolved(out_dir, "tune directory"), "kalmanbc tune"):
            return fn(*args, **kwargs)

    return locked


@_locks_out_dir
def tune(
    dataset: str | Path,
    policy: str,
    out_dir: str | Path,
    grid: Mapping[str, Sequence[Any]] | None = None,
    train: TrainConfig | None = None,
    policy_args: Mapping[str, Any] | None = None,
    val_fraction: float = 0.2,
    split_seed: int | None = None,
    workers: int = 1,
    backend: str = "process",
    progress: bool = True,
    address: str | None = None,
) -> dict[str, Any]:
    """Score every configuration of ``grid`` (default :data:`DEFAULT_GRID`) for ``policy``.

    ``train`` holds the shared settings (epochs: a few, as in the thesis; its ``lr`` is replaced
    by the grid's). ``backend``, ``workers`` and ``address`` (a Ray cluster) as in
    :func:`kalmanbc.core.parallel.run_tasks`. Returns the content of ``out_dir/tune.json``:
    ``search`` (what defines the search), ``trials`` (key -> score), ``failed`` (key -> error),
    ``ranking`` (keys, best first) and ``best``.
    """
    check_choice("policy", policy, POLICY_NAMES)
    check_backend(backend, workers, address)  # a missing Ray fails here, before any work
    grid = check_grid(DEFAULT_GRID if grid is None else grid)
    train = TrainConfig(**TUNE_TRAIN_DEFAULTS) if train is None else train
    dataset = check_input_file(resolved(dataset, "dataset file"), "dataset")
    out_dir = resolved(out_dir, "tune directory")
    results_path = out_dir / "tune.json"
    search = {
        "dataset": os.path.relpath(dataset, out_dir),  # relative to the search directory
        "dataset_sha256": file_sha256(dataset),
        "policy": policy,
        "train": {k: v for k, v in asdict(train).items() if k != "lr"},
        "policy_args": dict(policy_args or {}),
        "val_fraction": val_fraction,
        "split_seed": train.seed if split_seed is None else split_seed,
    }
    state: dict[str, Any] = {"search": search, "grid": grid, "trials": {}, "failed": {}}
    if results_path.is_file() or results_path.is_symlink():  # a broken link is a fault too
        previous = read_tune_state(results_path)
        if json.loads(json.dumps(previous.get("search"))) != json.loads(json.dumps(search)):
            raise ValueError(
                f"{results_path} holds a different search (dataset, policy or "
                "settings differ); choose another --out directory"
            )
        state["trials"] = dict(previous.get("trials") or {})
        state["failed"] = dict(previous.get("failed") or {})  # retried below

    specs = []
    for lr in grid["lr"]:
        for hidden in grid["hidden"]:
            for seq_len in grid["seq_len"]:
                key = trial_key(lr, hidden, seq_len)
                if key in state["trials"]:
                    continue  # scored in an earlier run of this search
                specs.append(
                    {
                        "key": key,
                        "dataset": str(dataset),
                        "policy": policy,
                        "run_dir": str(out_dir / "trials" / key),
                        "hidden": hidden,
                        "seq_len": seq_len,
                        "train": asdict(replace(train, lr=lr)),
                        "policy_args": dict(policy_args or {}),
                        "val_fraction": val_fraction,
                        "split_seed": search["split_seed"],
                    }
                )

    def write() -> None:
        if state["trials"]:
            ranked = rank(list(state["trials"].values()))
            state["ranking"] = [t["key"] for t in ranked]
            state["best"] = ranked[0]
        atomic_write_json(results_path, state)

    _check_specs(dataset, policy, specs)
    failures: list[str] = []
    out_dir.mkdir(parents=True, exist_ok=True)
    bar = progress_bar(len(specs), f"tune {policy}", unit="config", enabled=progress)
    # Longest first: the sequence length and the hidden size drive a configuration's cost.
    order = sorted(specs, key=lambda s: -s["seq_len"] * s["hidden"])
    try:
        for spec, result, error in run_tasks(run_trial, order, workers, backend, address):
            key = spec["key"]
            if error is None:
                state["trials"][key] = {k: result[k] for k in RESULT_KEYS}
                state["failed"].pop(key, None)
            else:  # recorded at once; the other configurations go on
                message = f"{type(error).__name__}: {error}"
                state["failed"][key] = message
                failures.append(
                    f"configuration {key} (lr {spec['train']['lr']:g}, hidden {spec['hidden']}, "
                    f"seq_len {spec['seq_len']}) failed: " + " ".join(message.split())
                )
            write()
            bar.update(1)
    finally:
        bar.close()
    if failures:
        # One line, as every expected fault ends (exit 2, no traceback): the first failure with
        # its configuration and cause; the rest are in tune.json, whose path it names.
        more = f" (and {len(failures) - 1} more)" if len(failures) > 1 else ""
        raise ValueError(
            f"{failures[0]}{more}; {len(failures)} of {len(specs)} configurations failed, every "
            f"error and the others' scores are in {results_path}; run the search again to retry"
        )
    if not state["trials"]:
        raise ValueError("the grid is empty")
    if "ranking" not in state:  # everything was already scored: rewrite nothing, just rank
        ranked = rank(list(state["trials"].values()))
        state["ranking"], state["best"] = [t["key"] for t in ranked], ranked[0]
    return state
