"""Behavioural cloning by mini-batch Adam on the cross-entropy, with a resumable run directory.

The loop, in the order it runs (CleanRL style: :func:`_fit_locked` reads top to bottom, one epoch
in :func:`_train_epoch`, its validation in :func:`_end_epoch`)::

    for epoch e:
        order = permutation of the training windows drawn from seed (cfg.seed, e)
        for batch b in order:                    # skipped up to the saved position on resume
            loss = CE(policy(obs, mask), action) = -(1/B) Σ_i log softmax(z_i)_{a_i}
                   (continuous actions: the squashed Gaussian's NLL -(1/B) Σ_i log p(a_i))
            g = ∇loss, clipped to ‖g‖₂ ≤ grad_clip;  Adam step
            with cfg.ema = d:  θ̄ ← d_t θ̄ + (1 - d_t) θ,  d_t = min(d, (1 + t) / (10 + t))
            every checkpoint_every batches: checkpoint.pt   (mid-epoch position)
        validation metrics (accuracy, NLL, ECE, Brier, AUROC: evaluation.metrics.offline_report)
                                                 # of the averaged weights θ̄ when cfg.ema is set
        better by cfg.select ?  ->  best.pt
        metrics.jsonl, checkpoint.pt (start of epoch e + 1)
        no improvement for cfg.patience epochs ?  ->  stop
    last.pt, result.json; the policy is left holding the best weights

The run directory (every file written atomically through :mod:`kalmanbc._io`):

===================  ========================================================================
``config.json``      the resolved configuration: ``train`` (:class:`TrainConfig`), ``policy``
                     (class and ``policy.config``), ``data`` (what the caller passes as metadata)
``metrics.jsonl``    one JSON object per finished epoch
``checkpoint.pt``    everything needed to continue: the position (epoch, batch), model and
                     optimizer state, the torch / numpy / Python RNG states, the running sums of
                     the epoch, the best model so far, the history
``best.pt``          the policy (``policy.save``) at the best validation epoch
``last.pt``          the policy at the end of training (the averaged weights with ``ema``)
``result.json``      summary: best epoch and its metrics, epochs run, early stop, wall time
===================  ========================================================================

Exact resume. The order of the windows in epoch e is ``randperm(n)`` from a torch generator
seeded with ``cfg.seed`` and e alone, so the sampler's state *is* (epoch, batch): a checkpoint
stores that position and nothing else is needed to rebuild the order. Everything else random
(dropout, sampling inside a policy) draws from the global generators, whose states the checkpoint
restores. So on CPU a run interrupted at any moment and resumed ends with the same weights,
tensor for tensor, as an uninterrupted one (``tests/test_training.py`` proves it).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import Dataset

from kalmanbc._io import atomic_write_json, directory_lock, seed_everything
from kalmanbc.calibration.metrics import offline_report
from kalmanbc.core.progress import progress_bar
from kalmanbc.training.averaging import WeightAverage, clone_state
from kalmanbc.training.batches import (
    check_windows,
    fetch_batch,
    is_episodes,
    policy_outputs,
    predict,
)
from kalmanbc.training.config import MAX_ABS_INPUT, FitResult, TrainConfig, resolve_batch_size
from kalmanbc.training.losses import (
    VAL_KEYS,
    bc_loss,
    continuous_report,
    resolve_nll_beta,
    score,
)
from kalmanbc.training.rundir import (
    TrainState,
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

__all__ = [
    "FitResult",
    "TrainConfig",
    "TrainState",
    "TrainingDiverged",
    "check_run_dir",
    "fit",
    "load_checkpoint",
    "predict",
    "read_run_config",
]


# --------------------------------------------------------------------------- helpers
def _check_policy(policy: Any) -> None:
    if not isinstance(policy, nn.Module):
        raise ValueError(f"policy must be a torch.nn.Module, got {type(policy).__name__}")
    missing = [a for a in ("save", "config") if not hasattr(policy, a)]
    if missing:
        raise ValueError(
            f"policy must follow the kalmanbc policy interface (save(path), config); "
            f"{type(policy).__name__} lacks {missing}"
        )
    if not any(p.requires_grad for p in policy.parameters()):
        raise ValueError(f"policy {type(policy).__name__} has no trainable parameters")


def _chunks(T: int, tbptt: int | None) -> list[slice]:
    """The truncated-backpropagation chunks of T steps (one chunk when ``tbptt`` is None)."""
    K = T if tbptt is None else tbptt
    return [slice(s, min(s + K, T)) for s in range(0, T, K)]


def _epoch_order(seed: int, epoch: int, n: int) -> torch.Tensor:
    """The epoch's window order: a permutation of ``n`` that depends on (seed, epoch) only."""
    g = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    return torch.randperm(n, generator=g)


class TrainingDiverged(ValueError):
    """The loss became NaN or infinite: a fault of the inputs' scale or the learning rate."""


def _divergence_message(
    loss: torch.Tensor,
    obs: torch.Tensor,
    epoch: int,
    batch: int,
    cfg: TrainConfig,
    ckpt_path: Path,
    state: TrainState,
) -> str:
    big = float(obs.abs().max()) if obs.numel() else 0.0
    if big > MAX_ABS_INPUT:
        cause = (
            f"the inputs are extreme (|obs| up to {big:.3g} in this batch): standardise the "
            "observations"
        )
    else:
        cause = f"the learning rate {cfg.lr:g} is likely too high for this data: try a lower one"
    if ckpt_path.is_file() and state.model is not None:
        where = (
            f"the last checkpoint, {ckpt_path} (epoch {state.epoch}, batch {state.batch}), "
            "holds the weights before the divergence"
        )
    else:
        where = "no checkpoint was written before it"
    return (
        f"training diverged: loss {loss.item()} at epoch {epoch}, batch {batch}; {cause}; {where}"
    )


# --------------------------------------------------------------------------- fit
def fit(
    policy: nn.Module,
    train_windows: Dataset,
    val_windows: Dataset,
    config: TrainConfig | Mapping[str, Any],
    run_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    metadata: Mapping[str, Any] | None = None,
) -> FitResult:
    """Train ``policy`` by behavioural cloning; write and (with ``resume``) continue ``run_dir``.

    ``train_windows`` / ``val_windows``: torch Datasets of ``(obs (L, d) float32, mask (L,) bool,
    action int64)`` (for example :class:`kalmanbc.data.WindowDataset`). ``metadata`` (JSON-able:
    dataset path, split...) is stored in ``config.json`` under ``data`` and must match on resume.

    A fresh run refuses a directory that already holds a checkpoint, or that holds other files
    and no run (:func:`check_run_dir`); ``resume=True`` continues from it (or starts fresh if the
    run died before its first checkpoint) after checking that the configuration is the same. The
    whole run holds the lock of ``run_dir`` (:func:`kalmanbc._io.directory_lock`): a second
    process training into it gets a ``ValueError`` naming the first. On return the policy holds
    the best validation weights.
    """
    run_dir = check_run_dir(run_dir, resume)
    with directory_lock(run_dir, "kalmanbc train"):
        return _fit_locked(
            policy, train_windows, val_windows, config, run_dir, resume, progress, metadata
        )


def _fit_locked(
    policy: nn.Module,
    train_windows: Dataset,
    val_windows: Dataset,
    config: TrainConfig | Mapping[str, Any],
    run_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    metadata: Mapping[str, Any] | None = None,
) -> FitResult:
    """:func:`fit`'s work, with ``run_dir`` checked and locked: the epoch loop of the module
    docstring, one epoch's batches in :func:`_train_epoch`, its validation in :func:`_end_epoch`."""
    cfg = config if isinstance(config, TrainConfig) else TrainConfig.from_dict(config)
    # The size used is what config.json records, so a resume (which reads it) needs no rule.
    cfg = dataclasses.replace(
        cfg, batch_size=resolve_batch_size(cfg.batch_size, len(train_windows))
    )
    _check_policy(policy)
    resolve_nll_beta(policy, cfg.nll_beta)  # a discrete policy takes none: refuse before work
    obs_shape = check_windows(train_windows, "train_windows", policy)
    check_windows(val_windows, "val_windows", policy, obs_shape)
    run_dir = Path(run_dir)
    ckpt_path = run_dir / "checkpoint.pt"
    params = [p for p in policy.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=cfg.lr)
    state = _start_or_resume(policy, optimizer, cfg, run_dir, resume, metadata)
    episodes = is_episodes(train_windows)  # whole episodes (TBPTT chunks) or windows
    average = None if cfg.ema is None else WeightAverage(policy, cfg.ema, state.ema)

    t_session = time.perf_counter()
    wall_before = float(state.wall_s)

    def checkpoint(epoch: int, batch: int, running: dict[str, float] | None) -> None:
        state.epoch, state.batch, state.running = epoch, batch, running
        state.model, state.optimizer = policy.state_dict(), optimizer.state_dict()
        state.rng = rng_state()
        state.wall_s = wall_before + time.perf_counter() - t_session
        if average is not None:
            state.ema = average.state()
        save_checkpoint(ckpt_path, state.to_dict())

    loop = _Loop(
        policy, optimizer, params, train_windows, cfg, checkpoint, progress, ckpt_path, episodes,
        average,
    )  # fmt: skip

    # A bar on a terminal; elsewhere a plain line every so often (kalmanbc.core.progress).
    epochs_bar = progress_bar(
        cfg.epochs,
        f"train {run_dir.name}",
        unit="epoch",
        enabled=progress and not state.finished,
        initial=state.epoch,
    )
    policy.train()
    epoch = state.epoch
    while not state.finished and epoch < cfg.epochs:
        t_epoch = time.perf_counter()
        run = _train_epoch(loop, epoch, state)
        with average.swapped() if average is not None else contextlib.nullcontext():
            record = _end_epoch(policy, val_windows, cfg, epoch, run, state, run_dir)
        record["epoch_wall_s"] = time.perf_counter() - t_epoch
        write_metrics(run_dir, state.history)
        stop = cfg.patience is not None and state.since_best >= cfg.patience
        epoch += 1
        state.finished = stop or epoch >= cfg.epochs
        state.stopped_early = stop and epoch < cfg.epochs
        checkpoint(epoch, 0, None)
        epochs_bar.update(1)
        shown = ("val_acc", "val_accuracy") if "val_accuracy" in record else ("val_mse",) * 2
        epochs_bar.set_postfix(
            **{shown[0]: f"{record[shown[1]]:.4f}"},
            val_loss=f"{record['val_loss']:.4f}",
            refresh=False,
        )
    epochs_bar.close()
    return _finish(policy, state, run_dir)


def _start_or_resume(
    policy: nn.Module,
    optimizer: torch.optim.Optimizer,
    cfg: TrainConfig,
    run_dir: Path,
    resume: bool,
    metadata: Mapping[str, Any] | None,
) -> TrainState:
    """The training state: restored from ``run_dir/checkpoint.pt`` (the configuration checked to
    be the same, model, optimizer and RNGs restored), or fresh (``config.json`` written, the RNGs
    seeded from ``cfg.seed``)."""
    ckpt_path = run_dir / "checkpoint.pt"
    resolved = resolved_config(dataclasses.asdict(cfg), policy, metadata)
    if ckpt_path.exists() and not resume:
        raise ValueError(
            f"run_dir {run_dir} already holds a run (checkpoint.pt); pass "
            f"resume=True (kalmanbc train --resume) or choose a new directory"
        )
    if resume and (ckpt_path.exists() or ckpt_path.is_symlink()):  # a loop: say so
        stored = read_run_config(run_dir)
        check_same_config(stored, resolved, run_dir)
        state = TrainState.from_dict(load_checkpoint(run_dir))
        check_state_fits(policy, state.model, ckpt_path, stored)
        policy.load_state_dict(state.model)
        optimizer.load_state_dict(state.optimizer)
        set_rng_state(state.rng)
        return state
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(run_dir / "config.json", resolved)
    seed_everything(cfg.seed)
    return TrainState()


@dataclasses.dataclass
class _Loop:
    """What every epoch of one :func:`fit` call trains with: the policy, its optimizer over
    ``params``, the training windows (whole ``episodes`` or windows), the configuration, the
    ``checkpoint(epoch, batch, running)`` callback and its file, whether to show progress, and
    the weight average (``cfg.ema``) or None."""

    policy: nn.Module
    optimizer: torch.optim.Optimizer
    params: list[nn.Parameter]
    train_windows: Dataset
    cfg: TrainConfig
    checkpoint: Callable[[int, int, dict[str, float] | None], None]
    progress: bool
    ckpt_path: Path
    episodes: bool
    average: WeightAverage | None = None


def _train_epoch(loop: _Loop, epoch: int, state: TrainState) -> dict[str, float]:
    """One epoch's batches from the saved position ``state.batch``; the running sums of the
    epoch (loss, correct, count, gradient norms, updates). ``loop.checkpoint(epoch, batch,
    running)`` is called every ``cfg.checkpoint_every`` batches; a non-finite loss raises
    :class:`TrainingDiverged` naming ``loop.ckpt_path``. ``loop.average`` (``cfg.ema``) is
    updated after every optimizer step."""
    policy, optimizer, cfg, average = loop.policy, loop.optimizer, loop.cfg, loop.average
    train_windows = loop.train_windows
    n = len(train_windows)
    n_batches = math.ceil(n / cfg.batch_size)
    order = _epoch_order(cfg.seed, epoch, n)
    run = state.running or {"loss_sum": 0.0, "correct": 0, "count": 0, "grad_norm_sum": 0.0}
    batches_bar = progress_bar(
        n_batches,
        f"epoch {epoch}",
        unit="batch",
        enabled=loop.progress,
        initial=state.batch,
        leave=False,
    )
    for b in range(state.batch, n_batches):
        idx = order[b * cfg.batch_size : (b + 1) * cfg.batch_size]
        obs, mask, action, prev_action = fetch_batch(train_windows, idx)
        # A window batch is one optimizer step; an episode batch one per TBPTT chunk, the
        # recurrent state carried (detached) from chunk to chunk.
        seq_state = None
        for piece in _chunks(obs.shape[1], cfg.tbptt) if loop.episodes else [None]:
            aux = None
            if piece is None:
                logits, labels = policy_outputs(policy, obs, mask, prev_action), action
            else:
                real = mask[:, piece]
                if not bool(real.any()):
                    break  # every episode of the batch has ended
                pa = None if prev_action is None else prev_action[:, piece]
                z, seq_state, aux = policy.forward_sequence_aux(obs[:, piece], pa, seq_state)
                seq_state = {k: v.detach() for k, v in seq_state.items()}
                logits, labels = z[real], action[:, piece][real]
            ce, hits = bc_loss(policy, logits, labels, resolve_nll_beta(policy, cfg.nll_beta))
            # The policy's own per-step term (the DKF's observation likelihood) and its own
            # regulariser (the DKF's window memory); the logged train_loss stays the
            # cross-entropy (the NLL for continuous actions).
            loss = ce if aux is None else ce + aux[real].mean()
            penalty = policy.training_penalty() if hasattr(policy, "training_penalty") else None
            if penalty is not None:
                loss = loss + penalty
            if not torch.isfinite(loss):
                raise TrainingDiverged(
                    _divergence_message(loss, obs, epoch, b, cfg, loop.ckpt_path, state)
                )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            max_norm = cfg.grad_clip if cfg.grad_clip is not None else math.inf
            grad_norm = nn.utils.clip_grad_norm_(loop.params, max_norm)
            optimizer.step()
            if average is not None:
                average.update()
            bsz = len(labels)
            run["loss_sum"] += ce.item() * bsz
            run["correct"] += hits
            run["count"] += bsz
            run["grad_norm_sum"] += float(grad_norm)
            run["updates"] = run.get("updates", 0) + 1
        batches_bar.update(1)
        batches_bar.set_postfix(loss=f"{run['loss_sum'] / run['count']:.4f}", refresh=False)
        if cfg.checkpoint_every and (b + 1) % cfg.checkpoint_every == 0 and b + 1 < n_batches:
            loop.checkpoint(epoch, b + 1, run)
    batches_bar.close()
    run.setdefault("updates", n_batches)
    return run


def _end_epoch(
    policy: nn.Module,
    val_windows: Dataset,
    cfg: TrainConfig,
    epoch: int,
    run: Mapping[str, float],
    state: TrainState,
    run_dir: Path,
) -> dict[str, Any]:
    """The epoch's record (training sums, validation metrics) appended to ``state.history``;
    the best model so far updated by ``cfg.select`` (``best.pt`` rewritten when it improves)."""
    val_logits, val_labels = predict(policy, val_windows, cfg.eval_batch_size)
    record: dict[str, Any] = {
        "epoch": epoch,
        "train_loss": run["loss_sum"] / run["count"],
        "train_accuracy": run["correct"] / run["count"],
        "grad_norm_mean": run["grad_norm_sum"] / max(1, run["updates"]),
    }
    if getattr(policy, "gaussian", None) is not None:  # no accuracy: the NLL, then the MSE
        cont = continuous_report(policy, val_logits, val_labels)
        del record["train_accuracy"]
        record.update(val_loss=cont["nll"], val_mse=cont["mse"], val_mae=cont["mae"])
    else:
        val = offline_report(val_logits, val_labels)["raw"]
        record.update(
            val_loss=val["nll"],
            val_accuracy=val["accuracy"],
            **{f"val_{k}": val[k] for k in VAL_KEYS if k not in ("accuracy", "nll")},
        )
    best = state.best
    improved = best is None or score(record, cfg.select) > score(best["metrics"], cfg.select)
    record["best"] = improved
    if improved:
        state.best = {"epoch": epoch, "metrics": record, "model": clone_state(policy)}
        state.since_best = 0
        policy.save(run_dir / "best.pt")
    else:
        state.since_best += 1
    state.history.append(record)
    return record


def _finish(policy: nn.Module, state: TrainState, run_dir: Path) -> FitResult:
    """``last.pt``, the best weights back into the policy, ``metrics.jsonl`` and ``best.pt``
    repaired from the checkpoint, ``result.json``; the :class:`FitResult`."""
    # Idempotent, so a run killed here and resumed just redoes it. With a weight average the
    # last model is the average (what validation saw), not the raw iterate.
    policy.load_state_dict(state.ema["avg"] if state.ema else state.model)
    policy.save(run_dir / "last.pt")
    policy.load_state_dict(state.best["model"])
    write_metrics(run_dir, state.history)
    repair_policy_file(policy, run_dir / "best.pt")
    result = FitResult(
        run_dir=run_dir,
        best_epoch=int(state.best["epoch"]),
        best=dict(state.best["metrics"]),
        history=list(state.history),
        epochs_run=len(state.history),
        stopped_early=bool(state.stopped_early),
        wall_s=float(state.wall_s),
    )
    # result.json sits in the run directory: it names it "." (no machine path in the file)
    atomic_write_json(run_dir / "result.json", {**result.to_dict(), "run_dir": "."})
    return result
