"""The configuration and result types of behavioural cloning (:func:`kalmanbc.training.fit`).

:class:`TrainConfig` holds the loop's hyperparameters (the policy's own live in
``policy.config``); its field metadata builds ``kalmanbc train``'s options. :class:`FitResult` is
what a finished run returns and writes as ``result.json``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kalmanbc.core.checks import (
    check_choice,
    check_nonnegative_int,
    check_number,
    check_optional_positive_int,
    check_positive_int,
)

__all__ = [
    "DEFAULT_BATCH_SIZE",
    "DEFAULT_NLL_BETA",
    "MAX_ABS_INPUT",
    "MAX_BATCHES_PER_EPOCH",
    "MAX_DEFAULT_BATCH_SIZE",
    "SELECT_METRICS",
    "UNITS",
    "FitResult",
    "TrainConfig",
    "resolve_batch_size",
]

SELECT_METRICS = ("accuracy", "loss")
UNITS = ("window", "episode")
#: Observations larger than this in magnitude are refused before training (see
#: :func:`kalmanbc.training.run.check_training_inputs`): float32 training on them overflows
#: or learns nothing.
MAX_ABS_INPUT = 1e6
#: β of the β-NLL loss of continuous actions when ``TrainConfig.nll_beta`` is None.
DEFAULT_NLL_BETA = 0.5
#: ``TrainConfig.batch_size`` None: this many items, doubled while an epoch would take more than
#: MAX_BATCHES_PER_EPOCH batches, up to MAX_DEFAULT_BATCH_SIZE (see :func:`resolve_batch_size`)
DEFAULT_BATCH_SIZE, MAX_BATCHES_PER_EPOCH, MAX_DEFAULT_BATCH_SIZE = 32, 1000, 512


def resolve_batch_size(batch_size: int | None, n_items: int) -> int:
    """The mini-batch size of a run over ``n_items`` training items: ``batch_size`` if given;
    otherwise :data:`DEFAULT_BATCH_SIZE` (32), doubled while an epoch would take more than
    :data:`MAX_BATCHES_PER_EPOCH` (1,000) batches, at most :data:`MAX_DEFAULT_BATCH_SIZE` (512).

    Why: a step's cost grows far slower than its batch on small models (the DKF's filter is a
    sequential pass whatever the batch), so a fixed 32 makes an epoch of a large dataset take
    thousands of steps. Measured on 800 episodes of a 200-step point mass (160,000 windows), the
    DKF's defaults, one thread: an epoch took 80 s of CPU at 32 and 11 s at 256, and the
    20-epoch run at 256 (221 s of CPU) reached a validation accuracy of 0.929 (docs/training.md).
    Small datasets (up to 32,000 items) keep 32, so their runs are unchanged."""
    if batch_size is not None:
        return batch_size
    size = DEFAULT_BATCH_SIZE
    while size < MAX_DEFAULT_BATCH_SIZE and -(-n_items // size) > MAX_BATCHES_PER_EPOCH:
        size *= 2
    return size


# The validation figures logged each epoch (from offline_report's "raw" part).
_VAL_KEYS = ("accuracy", "nll", "ece", "brier", "auroc", "mean_confidence")


@dataclass(frozen=True)
class TrainConfig:
    """Hyperparameters of :func:`fit` (the policy's own live in ``policy.config``).

    ``patience``: stop after this many epochs without a better validation score (``None``: run
    all ``epochs``). ``select``: ``"accuracy"`` (higher is better, ties broken by lower loss, the
    thesis's rule) or ``"loss"`` (the validation NLL; ties broken by higher accuracy).
    ``grad_clip``: the largest ℓ2 norm of the whole gradient (``None``: no clipping).
    ``checkpoint_every``: also checkpoint after every this many batches (0: at epoch ends only).
    ``unit``: what a training item is: ``"window"`` (the last L steps before each decision,
    filtered from the prior: :class:`~kalmanbc.data.WindowDataset`) or ``"episode"`` (whole
    episodes from their first step, a loss at every step, for policies deployed as recursive
    filters: :class:`~kalmanbc.data.EpisodeDataset`); ``batch_size`` counts items (None: from
    the number of training items, :func:`resolve_batch_size`; the run's config.json records the
    size used).
    ``tbptt``: with episodes, the chunk length of truncated backpropagation through time (one
    optimizer step per chunk, the recurrent state carried, detached, into the next chunk);
    ``None``: one step per batch through whole episodes.
    ``ema``: the decay d of an exponential moving average of the weights (Polyak averaging),
    updated after every optimizer step with the usual warm-up d_t = min(d, (1 + t) / (10 + t));
    validation, the best checkpoint and ``last.pt`` then use the averaged weights, while Adam
    keeps stepping the raw ones. ``None``: off. Averaging removes most of the iterate noise of a
    high learning rate, which is what makes the online return differ between seeds of the same
    validation accuracy.
    ``nll_beta``: continuous actions only: β of the β-NLL training loss
    (:meth:`kalmanbc.policies.gaussian.SquashedGaussian.nll`), in ``[0, 1]``; 0 is the plain
    NLL; None (the default) is :data:`DEFAULT_NLL_BETA`, 0.5, because the plain NLL fits the
    frequent actions with a small σ and leaves the rare ones' means unfitted (on Pendulum it
    never clones the swing-up). Validation, early stopping and selection use the plain NLL.
    """

    # Field metadata: "help" is the command line's help text; "cli_none" the number that stands
    # for None on the command line (kalmanbc train/tune build their options from these fields).
    lr: float = field(default=1e-3, metadata={"help": "Adam learning rate"})
    batch_size: int | None = field(
        default=None,
        metadata={
            "help": "mini-batch size",
            "shown": "32, doubled while an epoch has over 1,000 batches, at most 512",
        },
    )
    epochs: int = field(default=20, metadata={"help": "epochs"})
    patience: int | None = field(
        default=5, metadata={"help": "early-stopping patience in epochs, 0 = off", "cli_none": 0}
    )
    select: str = field(
        default="accuracy",
        metadata={"help": "validation metric for the best checkpoint", "choices": SELECT_METRICS},
    )
    grad_clip: float | None = field(
        default=1.0, metadata={"help": "max gradient L2 norm, 0 = off", "cli_none": 0}
    )
    seed: int = field(
        default=0, metadata={"help": "seed of the weights, the batches and the split"}
    )
    checkpoint_every: int = field(
        default=200, metadata={"help": "also checkpoint every K batches, 0 = at epoch ends only"}
    )
    eval_batch_size: int = field(default=4096, metadata={"help": "batch size of evaluation"})
    unit: str = field(
        default="window",
        metadata={
            "help": "training item: windows of the policy's context length, or whole episodes "
            "(a loss at every step; the policy is then deployed streaming)",
            "choices": UNITS,
        },
    )
    tbptt: int | None = field(
        default=None, metadata={"help": "with --unit episode: backpropagation chunk in steps"}
    )
    ema: float | None = field(
        default=None,
        metadata={
            "help": "decay of a moving average of the weights, used for validation and the "
            "saved models, 0 = off",
            "cli_none": 0,
        },
    )

    nll_beta: float | None = field(
        default=None,
        metadata={
            "help": "continuous actions: beta of the beta-NLL loss, weighting each step by its "
            "detached sigma^(2 beta), in [0, 1]; 0 = the plain NLL",
            "shown": "0.5 for continuous actions",
        },
    )

    def __post_init__(self) -> None:
        check_number("lr", self.lr)
        for name in ("epochs", "eval_batch_size"):
            check_positive_int(name, getattr(self, name))
        check_optional_positive_int("batch_size", self.batch_size)
        check_optional_positive_int("patience", self.patience)
        check_choice("select", self.select, SELECT_METRICS)
        if self.grad_clip is not None:
            check_number("grad_clip", self.grad_clip)
        check_nonnegative_int("seed", self.seed)
        check_nonnegative_int("checkpoint_every", self.checkpoint_every)
        check_choice("unit", self.unit, UNITS)
        check_optional_positive_int("tbptt", self.tbptt)
        if self.tbptt is not None and self.unit != "episode":
            raise ValueError(
                f"tbptt={self.tbptt}: chunks whole episodes, so it needs unit='episode' (--unit "
                f"episode); with unit={self.unit!r} it would be ignored"
            )
        if self.ema is not None:
            check_number("ema", self.ema, below=1.0)
        beta = self.nll_beta
        if beta is not None and not (
            isinstance(beta, int | float) and not isinstance(beta, bool) and 0.0 <= beta <= 1.0
        ):
            raise ValueError(f"nll_beta: expected a number in [0, 1] or None, got {beta!r}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown training options {unknown}; known: {sorted(known)}")
        return cls(**dict(d))


@dataclass
class FitResult:
    """What :func:`fit` returns; ``history`` has one dict per finished epoch."""

    run_dir: Path
    best_epoch: int
    best: dict[str, Any]
    history: list[dict[str, Any]] = field(repr=False)
    epochs_run: int
    stopped_early: bool
    wall_s: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "run_dir": str(self.run_dir),
            "best_epoch": self.best_epoch,
            "best": self.best,
            "epochs_run": self.epochs_run,
            "stopped_early": self.stopped_early,
            "wall_s": self.wall_s,
        }
