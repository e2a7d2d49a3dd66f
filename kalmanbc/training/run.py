"""From a dataset file to a trained policy: what ``kalmanbc train`` and each ``tune`` trial run.

:func:`train_bc` loads a dataset written by ``kalmanbc collect``, splits it BY EPISODE into
training and validation (:func:`kalmanbc.data.split_episodes`), builds the policy with
:func:`kalmanbc.policies.make_policy`, cuts windows of the policy's context length
(:class:`kalmanbc.data.WindowDataset`) and calls :func:`kalmanbc.training.fit`. Everything needed
to redo this is stored in the run's ``config.json`` (section ``data``), so :func:`resume_bc`
continues a run from its directory alone.

A continuous policy (a Box action space) is calibrated at the end of training, as evaluation
calibrates a discrete one: :func:`calibrate_continuous` fits the continuous calibrators
(``raw``, ``variance``, ``isotonic``) on the policy's validation decisions, chooses one by NLL
cross-validated over folds of whole validation episodes
(:func:`kalmanbc.calibration.continuous.select_continuous_calibrator`) and writes it beside the
policy as ``calibrator.json``, which deployment and ``kalmanbc evaluate`` apply.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from kalmanbc._io import file_sha256, reading, resolved
from kalmanbc.calibration.continuous import (
    ContinuousCalibratorSelection,
    save_continuous_calibrator,
    select_continuous_calibrator,
)
from kalmanbc.calibration.selection import CALIBRATOR_FILE
from kalmanbc.core.checks import check_choice, check_nonnegative_int, check_number

# The constructor argument behind the common names "hidden" (the thesis's hidden nodes) and
# "seq_len" (the window length L, the policy's context_length) for each policy.
from kalmanbc.core.registry import HIDDEN_ARG, POLICY_NAMES, SEQ_LEN_ARG
from kalmanbc.data import EpisodeDataset, WindowDataset, load_dataset, split_episodes
from kalmanbc.policies import make_policy
from kalmanbc.training.config import MAX_ABS_INPUT, FitResult, TrainConfig
from kalmanbc.training.fit import fit, predict
from kalmanbc.training.rundir import check_run_dir, read_run_config

__all__ = [
    "HIDDEN_ARG",
    "POLICY_NAMES",
    "SEQ_LEN_ARG",
    "build_policy",
    "calibrate_continuous",
    "file_sha256",
    "policy_kwargs",
    "resume_bc",
    "train_bc",
]


def policy_kwargs(
    policy: str,
    hidden: int | None = None,
    seq_len: int | None = None,
    policy_args: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Constructor arguments of ``policy`` from the common names and any extra ones.

    ``hidden`` and ``seq_len`` map to the policy's own names (:data:`HIDDEN_ARG`,
    :data:`SEQ_LEN_ARG`); giving both a common name and its own name is an error.
    """
    check_choice("policy", policy, POLICY_NAMES)
    kwargs = dict(policy_args or {})
    for common, value, own in (
        ("hidden", hidden, HIDDEN_ARG[policy]),
        ("seq_len", seq_len, SEQ_LEN_ARG[policy]),
    ):
        if value is None:
            continue
        if own in kwargs and kwargs[own] != value:
            raise ValueError(
                f"{common}={value} and policy argument {own}={kwargs[own]} disagree "
                f"({common} is {policy}'s {own})"
            )
        kwargs[own] = value
    return kwargs


def dataset_defaults(policy: str, ds: Any, dt: float | None = None) -> dict[str, Any]:
    """The DKF's hyperparameters derived from a dataset, for environments without a tuned
    configuration (every other policy: ``{}``). The rule, for observations of dimension d, the
    dataset's time step dt and median episode length T̃:

    * ``dt`` = ``metadata["dt"]`` (the ODE's physical time grid), unless ``dt`` is given;
    * ``latent_dim`` n = clip(4·d, 8, 32): room for positions, velocities and the features a
      linear model of a non-linear system needs (16 for CartPole, 24 for Acrobot);
    * ``window`` L = clip(T̃ // 4, 2, 16): the 16 steps of the tuned configurations, shorter
      only where episodes are short;
    * ``control=True``: the previous action enters the latent dynamics as B u_k (discrete
      actions; off for continuous ones);
    * a residual head on [x_L, F x_L, z_L] (the filtered state, its one-step prediction and
      the current observation): a linear feedback of the estimated state plus a hidden layer
      of 64 ReLU units whose output starts at zero (``head_hidden=64, head_residual=True``).
      On masked Acrobot it is level with the LSTM where the linear head is 13% behind; on
      masked CartPole the linear head is the more reliable (docs/dkf_study.md, which is why
      the shipped CartPole configurations keep it); calibration is left to the filter-based
      calibrators;
    * Euler steps for the Neural ODE (its field starts at zero; higher orders cost more and
      changed nothing measurable).
    """
    if policy != "dkf":
        return {}
    dt = ds.metadata.get("dt") if dt is None else dt
    if dt is None:
        raise ValueError(
            "the dataset's metadata has no time step dt, which the DKF needs; "
            "pass it as a policy argument (dt=...)"
        )
    median_length = int(np.median(ds.episode_lengths))
    return {
        "dt": float(dt),
        "latent_dim": int(np.clip(4 * ds.obs_dim, 8, 32)),
        "window": int(np.clip(median_length // 4, 2, 16)),
        # u_k = one-hot(a_{k-1}) is defined for discrete actions only.
        "control": not getattr(ds, "continuous", False),
        "head_inputs": ["mean", "prediction", "obs"],
        "head_hidden": 64,
        "head_residual": True,
        "method": "euler",
    }


def build_policy(policy: str, ds: Any, kwargs: dict[str, Any], n_outputs: int | None = None) -> Any:
    """``make_policy(policy, ds.obs_dim, n_outputs or ds.n_actions, **kwargs)``; the arguments
    not given are filled in ``kwargs`` from the dataset (:func:`dataset_defaults`: the DKF's
    ``dt``, latent size, window...). ``n_outputs`` builds a value network (the offline RL
    learners' Q and V heads) on the same encoder. Bad arguments raise ValueError."""
    if policy == "dkf" and "dt" not in kwargs and ds.metadata.get("dt") is None:
        raise ValueError(
            "the dataset's metadata has no time step dt, which the DKF needs; "
            "pass it as a policy argument (dt=...)"
        )
    dt = kwargs.get("dt")
    rule = dataset_defaults(policy, ds, dt if isinstance(dt, (int, float)) else None)
    if "head_hidden" in kwargs:
        # The user picked the head: the rule's residual flag belongs to its own hidden layer.
        rule.pop("head_residual", None)
    for key, value in rule.items():
        kwargs.setdefault(key, value)
    if getattr(ds, "continuous", False):
        if n_outputs is not None:
            ds.require_discrete("dataset", "a value network (the offline RL learners)")
        # The Gaussian head: n_actions is the number of action dimensions k.
        kwargs = {**kwargs, "action_space": ds.action_space}
        n_actions = ds.action_dim
    else:
        n_actions = n_outputs or ds.n_actions
    try:
        return make_policy(policy, ds.obs_dim, n_actions, **kwargs)
    except TypeError as exc:  # an unknown keyword: bad input, not a bug
        raise ValueError(
            f"policy arguments {sorted(kwargs)} do not fit {policy!r}: {exc}"
        ) from None


def train_bc(
    dataset: str | Path,
    policy: str,
    run_dir: str | Path,
    train: TrainConfig,
    hidden: int | None = None,
    seq_len: int | None = None,
    policy_args: Mapping[str, Any] | None = None,
    val_fraction: float = 0.2,
    split_seed: int | None = None,
    resume: bool = False,
    progress: bool = True,
) -> FitResult:
    """Train policy ``policy`` ("ff", "lstm", "dkf") on the dataset file ``dataset``.

    ``split_seed`` (default: ``train.seed``) draws the validation episodes; the policy's weights
    are initialised from ``train.seed`` unless ``policy_args`` sets ``seed``. The DKF's time step
    ``dt`` comes from the dataset's metadata unless ``policy_args`` sets it.
    """
    kwargs = policy_kwargs(policy, hidden, seq_len, policy_args)
    kwargs.setdefault("seed", train.seed)
    split_seed = train.seed if split_seed is None else split_seed
    check_run_dir(run_dir, resume)  # before the dataset is even read
    path = resolved(dataset, "dataset file")
    ds = load_dataset(path)
    check_training_inputs(ds, path)
    model = build_policy(policy, ds, kwargs)
    length = int(model.context_length)
    train_eps, val_eps = split_episodes(ds, val_fraction, split_seed)
    # Policies with a control input (the DKF with control=True) also see the previous actions.
    control = bool(getattr(model, "uses_prev_action", False))
    if train.unit == "episode":
        train_windows: Any = EpisodeDataset(ds, train_eps, prev_action=control)
        val_windows: Any = EpisodeDataset(ds, val_eps, prev_action=control)
    else:
        train_windows = WindowDataset(ds, length, episodes=train_eps, prev_action=control)
        val_windows = WindowDataset(ds, length, episodes=val_eps, prev_action=control)
    metadata = run_metadata(
        path, ds, run_dir, policy, kwargs, length, val_fraction, split_seed, train_eps, val_eps
    )
    metadata.update(train_windows=len(train_windows), val_windows=len(val_windows))
    model.metadata = policy_provenance(metadata, train.unit)
    result = fit(
        model,
        train_windows,
        val_windows,
        train,
        run_dir,
        resume=resume,
        progress=progress,
        metadata=metadata,
    )
    if getattr(ds, "continuous", False):
        # fit leaves the model holding the best weights, those of best.pt.
        calibrate_continuous(model, val_windows, ds, val_eps, Path(run_dir) / CALIBRATOR_FILE)
    return result


def calibrate_continuous(
    policy: Any, val_windows: Any, ds: Any, val_eps: np.ndarray, path: str | Path
) -> ContinuousCalibratorSelection:
    """Choose the continuous calibrator of a Gaussian-head ``policy`` on its validation
    decisions and write it to ``path`` (module docstring).

    The decisions are the policy's outputs on ``val_windows`` (windows or whole episodes, as
    trained), ``[mu | log σ]`` ``(N, 2k)`` with log σ clamped as in the head, and the expert's
    actions ``(N, k)`` inside the dataset's bounds; each decision's episode id makes the
    cross-validation's folds hold whole episodes (both kinds of items list the steps of the
    episodes ``val_eps`` in the dataset's order).
    """
    gaussian = policy.gaussian
    out, actions = predict(policy, val_windows)
    mu, log_std = gaussian.split(out.double())
    episodes = ds.episode[np.isin(ds.episode, val_eps)]
    if len(episodes) != len(actions):  # the contract above, checked: a silent mismatch is worse
        raise ValueError(
            f"val_windows: expected one decision per validation step ({len(episodes)}), got "
            f"{len(actions)}"
        )
    low, high = gaussian.low.numpy(), gaussian.high.numpy()
    selection = select_continuous_calibrator(
        mu.numpy(), log_std.exp().numpy(), actions.double().numpy(), low, high, episodes=episodes
    )
    save_continuous_calibrator(path, selection.calibrator, selection)
    return selection


def run_metadata(
    path: Path,
    ds: Any,
    run_dir: str | Path,
    policy: str,
    kwargs: Mapping[str, Any],
    length: int,
    val_fraction: float,
    split_seed: int,
    train_eps: np.ndarray,
    val_eps: np.ndarray,
) -> dict[str, Any]:
    """The ``data`` section of a run's ``config.json``: what redoes the run (dataset, its
    digest, policy and arguments, the split) and what evaluation reads (the validation
    episodes). The dataset's path is relative to the run directory (the run stays readable when
    the directory and its data move together, and no machine path is written)."""
    return {
        "dataset": os.path.relpath(path, Path(run_dir).resolve()),
        "dataset_sha256": file_sha256(path),
        "env_id": ds.metadata.get("env_id"),
        "policy": policy,
        "policy_args": dict(kwargs),
        "seq_len": length,
        "val_fraction": val_fraction,
        "split_seed": split_seed,
        "train_episodes": len(train_eps),
        "val_episode_ids": [int(e) for e in val_eps],
    }


def policy_provenance(metadata: Mapping[str, Any], unit: str) -> dict[str, Any]:
    """The provenance stored in a run's policy files (``best.pt``, ``last.pt``), and how to
    deploy them: as trained, a policy trained on whole episodes runs as a recursive filter."""
    return {
        "run_dir": ".",  # the policy files are written in the run directory
        "dataset": metadata["dataset"],
        "dataset_sha256": metadata["dataset_sha256"],
        "env_id": metadata["env_id"],
        "deployment": "stream" if unit == "episode" else "window",
    }


def stored_run(run_dir: str | Path) -> tuple[dict[str, Any], Path]:
    """``(config, dataset path)`` of the run in ``run_dir``, checked for a resume: the
    configuration written by ``kalmanbc train``, the dataset unchanged since (its sha256)."""
    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    config = read_run_config(run_dir)
    data = config["data"]
    needed = ("dataset", "dataset_sha256", "policy", "policy_args", "val_fraction", "split_seed")
    missing = [k for k in needed if k not in data]
    if missing:
        raise ValueError(
            f"{config_path} was not written by kalmanbc train (data lacks {', '.join(missing)})"
        )
    with reading(config_path, "run configuration"):  # its values, before any work
        for key, kind in (("policy_args", dict), ("dataset", str), ("dataset_sha256", str)):
            if not isinstance(data[key], kind):
                raise ValueError(f"data.{key}: expected a {kind.__name__}, got {data[key]!r}")
        policy_kwargs(data["policy"], policy_args=data["policy_args"])
        check_number("data.val_fraction", data["val_fraction"], below=1.0)
        if data["split_seed"] is not None:
            check_nonnegative_int("data.split_seed", data["split_seed"])
    dataset = run_dir / data["dataset"]  # relative to the run directory (absolute in old runs)
    if dataset.is_file() and file_sha256(dataset) != data["dataset_sha256"]:
        raise ValueError(
            f"cannot resume {run_dir}: {dataset} changed since the run began (its sha256 differs)"
        )
    return config, dataset


def check_training_inputs(ds: Any, path: str | Path) -> None:
    """Refuse observations too large to train on, naming the first such step.

    Non-finite values never reach here (the dataset refuses them); ``|obs| > MAX_ABS_INPUT``
    (``1e6``) would overflow float32 losses (±3e38 gives NaN at once) or train to a meaningless
    loss (all-1e30 observations train to a loss of about 1e29), so it is a ``ValueError`` before
    any work.
    """
    big = np.abs(ds.obs).max(axis=1) > MAX_ABS_INPUT
    if np.any(big):
        i = int(np.argmax(big))
        e, t = int(ds.episode[i]), int(ds.step_in_episode()[i])
        raise ValueError(
            f"{path}: observations too large to train on: |obs| = "
            f"{float(np.abs(ds.obs[i]).max()):.3g} at step {i} (episode {e}, step {t} of that "
            f"episode), above {MAX_ABS_INPUT:g}, in {int(big.sum())} step(s); standardise the "
            "observations first"
        )


def resume_bc(run_dir: str | Path, progress: bool = True) -> FitResult:
    """Continue (or, if it finished, just reload) the run in ``run_dir``."""
    config, dataset = stored_run(run_dir)
    data = config["data"]
    with reading(Path(run_dir) / "config.json", "run configuration"):
        train = TrainConfig.from_dict(config["train"])
    return train_bc(
        dataset,
        data["policy"],
        run_dir,
        train,
        policy_args=data["policy_args"],
        val_fraction=data["val_fraction"],
        split_seed=data["split_seed"],
        resume=True,
        progress=progress,
    )
