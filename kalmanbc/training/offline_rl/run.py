"""From a dataset file to an offline RL run: what ``kalmanbc train --algo cql|iql`` runs.

:func:`train_offline` does what :func:`kalmanbc.training.train_bc` does (load, check, split BY
EPISODE, build the networks with the dataset's defaults, record the run's ``data`` section),
with transitions instead of labelled windows, and the learner's loop
(:func:`~kalmanbc.training.offline_rl.loop.fit_offline`) instead of the cross-entropy's.
:func:`resume_offline` continues a run from its directory alone.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kalmanbc._io import file_sha256, reading, resolved
from kalmanbc.data import load_dataset, split_episodes
from kalmanbc.data.transitions import EpisodeTransitions, TransitionWindows
from kalmanbc.policies import Policy, load_policy
from kalmanbc.training.offline_rl.belief import (
    BeliefTransitions,
    check_init,
    init_file,
    init_network,
)
from kalmanbc.training.offline_rl.config import OfflineRLConfig
from kalmanbc.training.offline_rl.cql import CQL
from kalmanbc.training.offline_rl.iql import IQL
from kalmanbc.training.offline_rl.loop import OfflineResult, fit_offline
from kalmanbc.training.offline_rl.targets import value_bounds
from kalmanbc.training.run import (
    build_policy,
    check_training_inputs,
    policy_kwargs,
    policy_provenance,
    run_metadata,
    stored_run,
)
from kalmanbc.training.rundir import check_run_dir

__all__ = ["check_rl_inputs", "make_learner", "resume_offline", "train_offline"]

LEARNERS = {"cql": CQL, "iql": IQL}


def check_rl_inputs(ds: Any, path: str | Path) -> None:
    """Refuse a dataset a TD learner cannot use, naming the file and the first bad step: a step
    flagged both terminated and truncated (its target would either bootstrap or not), and
    rewards that are all zero with no terminal step (nothing to learn a value from: a dataset
    written without rewards). Missing or non-finite rewards are refused when it is read. The
    learners' critics score discrete actions: a continuous dataset is refused."""
    ds.require_discrete(f"dataset {path}", "offline RL (cql, iql and their critics)")
    both = ds.terminated & ds.truncated
    if np.any(both):
        i = int(np.argmax(both))
        e, t = int(ds.episode[i]), int(ds.step_in_episode()[i])
        raise ValueError(
            f"{path}: step {i} (episode {e}, step {t} of that episode) is flagged both "
            f"terminated and truncated ({int(both.sum())} such step(s)); a TD target needs one: "
            "terminated if the episode reached a terminal state"
        )
    if not np.any(ds.reward) and not np.any(ds.terminated):
        raise ValueError(
            f"{path}: every reward is 0 and no episode terminates: the dataset carries no "
            "reward signal to learn values from (collected without rewards?)"
        )


def make_learner(
    algo: str,
    policy: str,
    ds: Any,
    kwargs: Mapping[str, Any],
    cfg: OfflineRLConfig,
    init: Policy | None = None,
) -> CQL | IQL:
    """The learner ``algo`` with its networks of kind ``policy`` built for ``ds``; with
    ``init``, each starts from that policy's encoder (a new head), fixed if
    ``cfg.freeze_encoder`` (:mod:`~kalmanbc.training.offline_rl.belief`)."""
    if algo not in LEARNERS or cfg.algo != algo:
        raise ValueError(f"algo: expected one of {tuple(LEARNERS)} with its config, got {algo!r}")

    def make_net(n_outputs: int, seed: int) -> Any:
        net = build_policy(policy, ds, {**kwargs, "seed": seed}, n_outputs=n_outputs)
        return net if init is None else init_network(net, init, cfg.freeze_encoder)

    bounds = value_bounds(torch.from_numpy(ds.reward), cfg.gamma)
    return LEARNERS[algo](make_net, ds.n_actions, cfg, bounds)


def train_offline(
    dataset: str | Path,
    algo: str,
    policy: str | None,
    run_dir: str | Path,
    config: OfflineRLConfig,
    hidden: int | None = None,
    seq_len: int | None = None,
    policy_args: Mapping[str, Any] | None = None,
    val_fraction: float = 0.2,
    split_seed: int | None = None,
    resume: bool = False,
    progress: bool = True,
    init: str | Path | None = None,
) -> OfflineResult:
    """Train ``algo`` ("cql", "iql") with ``policy`` ("ff", "lstm", "dkf") encoders on the
    dataset file ``dataset``; the arguments are :func:`kalmanbc.training.train_bc`'s.

    ``init``: a trained run directory (its ``best.pt``) or policy file whose encoder every
    network starts from; the architecture is then that policy's (``policy`` may be None,
    ``hidden`` and ``seq_len`` are refused, and ``policy_args`` may change the head only:
    ``head_hidden``, ``head_inputs``). ``config.freeze_encoder`` keeps
    it fixed and trains the heads only, on its features computed once."""
    source: Policy | None = None
    init_path: Path | None = None
    if init is None:
        if config.freeze_encoder:
            raise ValueError("freeze_encoder: needs an initial policy to freeze (init=RUN)")
        if policy is None:
            raise ValueError("policy: expected 'ff', 'lstm' or 'dkf' (or an initial policy)")
        kwargs = policy_kwargs(policy, hidden, seq_len, policy_args)
    else:
        given = [n for n, v in (("hidden", hidden), ("seq_len", seq_len)) if v is not None]
        if given:
            raise ValueError(f"init: the architecture is the initial policy's; drop {given}")
        init_path = init_file(init)
        source = load_policy(init_path)
        if policy is not None and policy != source.kind:
            raise ValueError(f"policy: {init_path} is a {source.kind!r} policy, not {policy!r}")
        policy = source.kind
        kwargs = {}
    kwargs.setdefault("seed", config.seed)
    split_seed = config.seed if split_seed is None else split_seed
    check_run_dir(run_dir, resume)  # before the dataset is even read
    path = resolved(dataset, "dataset file")
    ds = load_dataset(path)
    check_training_inputs(ds, path)
    check_rl_inputs(ds, path)
    if source is not None:
        check_init(source, init_path, ds.obs_dim, ds.n_actions)
        kwargs = {k: v for k, v in source.config.items() if k not in ("obs_dim", "n_actions")}
        # Arguments that change the head only (head_hidden, head_inputs) apply; any that would
        # change the encoder's weights are refused by init_network, naming the file.
        kwargs.update(policy_args or {})
        kwargs["seed"] = config.seed
    learner = make_learner(algo, policy, ds, kwargs, config, init=source)
    # The stored arguments rebuild the deployable policy; the filled-in defaults are in them.
    kwargs = {k: v for k, v in learner.policy.config.items() if k not in ("obs_dim", "n_actions")}
    length = int(learner.policy.context_length)
    train_eps, val_eps = split_episodes(ds, val_fraction, split_seed)
    control = bool(getattr(learner.policy, "uses_prev_action", False))
    if config.unit == "episode":
        train_items: Any = EpisodeTransitions(ds, train_eps, prev_action=control)
        val_items: Any = EpisodeTransitions(ds, val_eps, prev_action=control)
    else:
        train_items = TransitionWindows(ds, length, train_eps, prev_action=control)
        val_items = TransitionWindows(ds, length, val_eps, prev_action=control)
    if source is not None and config.freeze_encoder:  # the features, once
        # The learner's own network reads the features: its head's inputs may differ
        # from the initial policy's; its encoder's weights are the initial policy's.
        train_items = BeliefTransitions(learner.policy, train_items)
        val_items = BeliefTransitions(learner.policy, val_items)
    metadata = run_metadata(
        path, ds, run_dir, policy, kwargs, length, val_fraction, split_seed, train_eps, val_eps
    )
    metadata.update(
        algo=algo,
        train_transitions=train_items.n_transitions,
        val_transitions=val_items.n_transitions,
        behaviour_return=float(ds.episode_returns().mean()),
    )
    if init_path is not None:  # relative to the run directory, as the dataset is
        metadata["init"] = {
            "policy": os.path.relpath(init_path, Path(run_dir).resolve()),
            "sha256": file_sha256(init_path),
        }
    learner.policy.metadata = {**policy_provenance(metadata, config.unit), "algo": algo}
    return fit_offline(
        learner,
        train_items,
        val_items,
        run_dir,
        resume=resume,
        progress=progress,
        metadata=metadata,
    )


def resume_offline(run_dir: str | Path, progress: bool = True) -> OfflineResult:
    """Continue (or, if it finished, just rewrite the files of) the offline RL run ``run_dir``."""
    config, dataset = stored_run(run_dir)
    data = config["data"]
    with reading(Path(run_dir) / "config.json", "run configuration"):
        cfg = OfflineRLConfig.from_dict(config["train"])
        init = None
        if data.get("init") is not None:
            init = Path(run_dir) / data["init"]["policy"]
            if init.is_file() and file_sha256(init) != data["init"]["sha256"]:
                raise ValueError(
                    f"cannot resume {run_dir}: its initial policy {init} changed since the run "
                    "began (its sha256 differs)"
                )
    return train_offline(
        dataset,
        cfg.algo,
        data["policy"],
        run_dir,
        cfg,
        policy_args=data["policy_args"],
        val_fraction=data["val_fraction"],
        split_seed=data["split_seed"],
        resume=True,
        progress=progress,
        init=init,
    )
