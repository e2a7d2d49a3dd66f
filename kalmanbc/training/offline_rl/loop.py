"""The offline RL training loop, shared by the learners, with a resumable run directory.

In the order it runs::

    for step s = start .. cfg.steps - 1:            # start: 0, or the checkpoint's step
        idx   = randint(n, (batch_size,)) from a generator seeded by (cfg.seed, s) alone
        stats = learner.update(batch(idx))          # the algorithm's own update (cql.py, iql.py)
        every eval_every steps and at the end:  learner.validate over the held-out transitions
                                                -> metrics.jsonl
        every checkpoint_every steps:           checkpoint.pt
    best.pt (the deployable policy, the last iterate), critic.pt, last.pt, result.json

The run directory has the layout of behavioural cloning's (:mod:`kalmanbc.training.rundir`), so
``kalmanbc evaluate``, ``shift`` and ``monitor`` read it unchanged. Exact resume: the batches
depend on (seed, step) only and the checkpoint restores every network, optimizer and the global
RNG states, so on CPU an interrupted run resumed from any checkpoint ends with the same weights,
tensor for tensor, as one that ran through.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
from torch import nn

from kalmanbc._io import atomic_write_json, directory_lock, seed_everything
from kalmanbc.core.progress import progress_bar
from kalmanbc.data.transitions import TransitionBatch, iter_batches
from kalmanbc.policies import Policy
from kalmanbc.training.offline_rl.config import OfflineRLConfig
from kalmanbc.training.rundir import (
    check_run_dir,
    check_same_config,
    check_state_fits,
    load_checkpoint,
    read_run_config,
    repair_policy_file,
    resolved_config,
    rng_state,
    save_checkpoint,
    set_rng_state,
    write_metrics,
)

__all__ = ["CHECKPOINT_FORMAT", "Learner", "OfflineResult", "fit_offline"]

CHECKPOINT_FORMAT = "kalmanbc.offline-rl-checkpoint"
CHECKPOINT_VERSION = 1


class Transitions(Protocol):
    n_transitions: int

    def __len__(self) -> int: ...
    def get_batch(self, indices: Any) -> TransitionBatch: ...


class Learner(Protocol):
    """What the loop needs of an algorithm (:class:`~.cql.CQL`, :class:`~.iql.IQL`)."""

    cfg: OfflineRLConfig

    def modules(self) -> dict[str, nn.Module]: ...
    def optimizers(self) -> dict[str, torch.optim.Optimizer]: ...
    def update(self, batch: TransitionBatch) -> dict[str, float]: ...
    def validate(self, batch: TransitionBatch) -> dict[str, float]: ...
    @property
    def policy(self) -> Policy: ...
    @property
    def critic(self) -> Policy: ...


@dataclass
class OfflineResult:
    """What :func:`fit_offline` returns; ``history`` has one record per validation."""

    run_dir: Path
    algo: str
    steps: int
    final: dict[str, Any]
    history: list[dict[str, Any]] = field(repr=False)
    wall_s: float
    updates_per_s: float
    updates_per_cpu_s: float = float("nan")

    def to_dict(self) -> dict[str, Any]:
        return {
            "run_dir": str(self.run_dir),
            "algo": self.algo,
            "steps": self.steps,
            "final": self.final,
            "wall_s": self.wall_s,
            "updates_per_s": self.updates_per_s,
            "updates_per_cpu_s": self.updates_per_cpu_s,
        }


def _batch_indices(seed: int, step: int, n: int, size: int) -> torch.Tensor:
    """The items of step ``step``: uniform with replacement, from (seed, step) alone."""
    g = torch.Generator().manual_seed(seed * 1_000_003 + step)
    return torch.randint(n, (size,), generator=g)


@torch.no_grad()
def _validate(learner: Learner, items: Transitions, cfg: OfflineRLConfig) -> dict[str, float]:
    """The learner's validation sums over every held-out item, divided by their count."""
    modules = learner.modules()
    modes = {k: m.training for k, m in modules.items()}
    for m in modules.values():
        m.eval()
    try:
        total: dict[str, float] = {}
        for batch in iter_batches(items, cfg.eval_batch_size):
            for k, v in learner.validate(batch).items():
                total[k] = total.get(k, 0.0) + float(v)
    finally:
        for k, m in modules.items():
            m.train(modes[k])
    count = total.pop("count")
    return {f"val_{k}": v / count for k, v in total.items()}


def fit_offline(
    learner: Learner,
    train_items: Transitions,
    val_items: Transitions,
    run_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    metadata: Mapping[str, Any] | None = None,
) -> OfflineResult:
    """Train ``learner`` on ``train_items``; write (and with ``resume`` continue) ``run_dir``.

    The run directory's rules are behavioural cloning's: a fresh run refuses a directory that
    holds a run or other files, the whole run holds its lock, and resuming checks that the
    configuration is the same. ``metadata`` is stored under ``data`` in ``config.json``; the
    policy files carry ``learner.policy.metadata``.
    """
    run_dir = check_run_dir(run_dir, resume)
    with directory_lock(run_dir, "kalmanbc train"):
        return _fit_locked(learner, train_items, val_items, run_dir, resume, progress, metadata)


def _fit_locked(
    learner: Learner,
    train_items: Transitions,
    val_items: Transitions,
    run_dir: Path,
    resume: bool,
    progress: bool,
    metadata: Mapping[str, Any] | None,
) -> OfflineResult:
    cfg = learner.cfg
    if len(train_items) < 1 or len(val_items) < 1:
        raise ValueError(
            f"expected training and validation transitions, got {len(train_items)} and "
            f"{len(val_items)} items"
        )
    ckpt_path = run_dir / "checkpoint.pt"
    resolved = resolved_config(cfg.to_dict(), learner.policy, metadata)
    modules, optimizers = learner.modules(), learner.optimizers()
    if resume and ckpt_path.exists():
        stored = read_run_config(run_dir)
        check_same_config(stored, resolved, run_dir)
        state = load_checkpoint(run_dir, CHECKPOINT_FORMAT)
        saved = state.get("modules") if isinstance(state.get("modules"), dict) else {}
        for k, m in modules.items():  # another run's checkpoint is named, not a traceback
            check_state_fits(m, saved.get(k), ckpt_path, stored)
        for k, m in modules.items():
            m.load_state_dict(saved[k])
        for k, o in optimizers.items():
            o.load_state_dict(state["optimizers"][k])
        set_rng_state(state["rng"])
    else:
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(run_dir / "config.json", resolved)
        seed_everything(cfg.seed)
        state = {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "step": 0,
            "history": [],
            "running": {},
            "wall_s": 0.0,
            "train_s": 0.0,
            "train_cpu_s": 0.0,
        }
    t_session = time.perf_counter()
    wall_before = float(state["wall_s"])

    def checkpoint(step: int) -> None:
        state.update(
            step=step,
            modules={k: m.state_dict() for k, m in modules.items()},
            optimizers={k: o.state_dict() for k, o in optimizers.items()},
            rng=rng_state(),
            wall_s=wall_before + time.perf_counter() - t_session,
        )
        save_checkpoint(ckpt_path, state)

    for m in modules.values():
        m.train()
    bar = progress_bar(
        cfg.steps,
        f"{cfg.algo} {run_dir.name}",
        unit="step",
        enabled=progress and state["step"] < cfg.steps,
        initial=state["step"],
    )
    n = len(train_items)
    running: dict[str, float] = dict(state["running"])
    for s in range(state["step"], cfg.steps):
        t0, c0 = time.perf_counter(), time.process_time()
        batch = train_items.get_batch(_batch_indices(cfg.seed, s, n, cfg.batch_size).numpy())
        try:
            stats = learner.update(batch)
        except FloatingPointError as exc:
            where = (
                f"the last checkpoint, {ckpt_path} (step {state['step']}), holds the weights "
                "before it"
                if ckpt_path.is_file()
                else "no checkpoint was written before it"
            )
            raise ValueError(
                f"training diverged at step {s}: {exc}; try a lower learning rate (--lr "
                f"{cfg.lr:g} now); {where}"
            ) from None
        state["train_s"] = float(state["train_s"]) + time.perf_counter() - t0
        # CPU time too: on a shared machine the wall clock measures the other processes.
        cpu = time.process_time() - c0
        state["train_cpu_s"] = float(state.get("train_cpu_s", 0.0)) + cpu
        for k, v in stats.items():
            running[k] = running.get(k, 0.0) + v
        running["updates"] = running.get("updates", 0.0) + 1
        done = s + 1
        if done % cfg.eval_every == 0 or done == cfg.steps:
            k = running.pop("updates")
            record = {"step": done, **{f"train_{n_}": v / k for n_, v in running.items()}}
            record.update(_validate(learner, val_items, cfg))
            state["history"].append(record)
            write_metrics(run_dir, state["history"])
            running = {}
            bar.set_postfix(
                **{k_: f"{v:.3g}" for k_, v in record.items() if k_.startswith("val_")},
                refresh=False,
            )
        state["running"] = running
        bar.update(1)
        if done % cfg.checkpoint_every == 0 or done == cfg.steps:
            checkpoint(done)
    bar.close()
    return _finish(learner, state, run_dir)


def _finish(learner: Learner, state: Mapping[str, Any], run_dir: Path) -> OfflineResult:
    """The policy files from the final weights (idempotent: a run killed here redoes it)."""
    cfg = learner.cfg
    policy = learner.policy
    policy.save(run_dir / "best.pt")
    policy.save(run_dir / "last.pt")
    repair_policy_file(policy, run_dir / "best.pt")
    critic = learner.critic
    critic.save(
        run_dir / "critic.pt",
        metadata={**policy.metadata, "role": "critic", "algo": cfg.algo},
    )
    write_metrics(run_dir, list(state["history"]))
    train_s, cpu_s = float(state["train_s"]), float(state.get("train_cpu_s", 0.0))
    result = OfflineResult(
        run_dir=run_dir,
        algo=cfg.algo,
        steps=cfg.steps,
        final=dict(state["history"][-1]) if state["history"] else {},
        history=list(state["history"]),
        wall_s=float(state["wall_s"]),
        updates_per_s=cfg.steps / train_s if train_s > 0 else float("nan"),
        updates_per_cpu_s=cfg.steps / cpu_s if cpu_s > 0 else float("nan"),
    )
    atomic_write_json(run_dir / "result.json", {**result.to_dict(), "run_dir": "."})
    return result
