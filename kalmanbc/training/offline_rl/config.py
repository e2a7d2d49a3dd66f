"""The offline RL learners' hyperparameters: one frozen dataclass per algorithm (d3rlpy's rule),
the loop's fields shared through :class:`OfflineRLConfig`.

The field metadata builds ``kalmanbc train --algo ...``'s options ("help", and "cli_none": the
number that stands for None on the command line), as :class:`kalmanbc.training.TrainConfig`'s do.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from kalmanbc.core.checks import (
    check_choice,
    check_nonnegative_int,
    check_number,
    check_positive_int,
)
from kalmanbc.training.config import UNITS

__all__ = ["ALGOS", "CQLConfig", "IQLConfig", "OfflineRLConfig", "config_class"]


@dataclass(frozen=True)
class OfflineRLConfig:
    """The training loop's settings, shared by every learner.

    ``steps`` gradient steps of ``batch_size`` items each (transitions with ``unit="window"``,
    whole episodes with ``unit="episode"``), drawn uniformly with replacement by a generator
    seeded from ``(seed, step)`` alone, so that a resumed run draws the same batches.
    ``gamma`` the discount, ``tau`` the Polyak rate of the target networks
    (``θ' ← (1 − τ) θ' + τ θ`` after every step), ``grad_clip`` the largest ℓ2 norm of each
    network's gradient. Validation every ``eval_every`` steps (and at the end); a checkpoint
    every ``checkpoint_every`` steps. The saved policy is the last iterate: the validation
    figures are logged, never used to pick a step (the data's actions are no target to select
    on when the point is to improve on them).
    """

    steps: int = field(default=20_000, metadata={"help": "gradient steps"})
    batch_size: int = field(default=256, metadata={"help": "transitions (or episodes) a step"})
    lr: float = field(default=3e-4, metadata={"help": "Adam learning rate of every network"})
    gamma: float = field(default=0.99, metadata={"help": "discount"})
    tau: float = field(default=0.005, metadata={"help": "Polyak rate of the target networks"})
    grad_clip: float | None = field(
        default=10.0, metadata={"help": "max gradient L2 norm, 0 = off", "cli_none": 0}
    )
    seed: int = field(default=0, metadata={"help": "seed of the weights, the batches, the split"})
    eval_every: int = field(default=2_000, metadata={"help": "validation every K steps"})
    checkpoint_every: int = field(default=2_000, metadata={"help": "checkpoint every K steps"})
    unit: str = field(
        default="window",
        metadata={
            "help": "training item: transitions as windows of the policy's context length, or "
            "whole episodes (the policy is then deployed streaming)",
            "choices": UNITS,
        },
    )
    eval_batch_size: int = field(default=2048, metadata={"help": "batch size of validation"})
    freeze_encoder: bool = field(
        default=False,
        metadata={
            "help": "with an initial policy (--init): keep its encoder fixed and train the "
            "heads only, on its features computed once"
        },
    )

    algo: str = dataclasses.field(default="", init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "eval_every", "checkpoint_every", "eval_batch_size"):
            check_positive_int(name, getattr(self, name))
        check_number("lr", self.lr)
        check_number("gamma", self.gamma, strict=False, below=1.0)
        if check_number("tau", self.tau) > 1.0:
            raise ValueError(f"tau: expected a number in (0, 1], got {self.tau!r}")
        if self.grad_clip is not None:
            check_number("grad_clip", self.grad_clip)
        check_nonnegative_int("seed", self.seed)
        check_choice("unit", self.unit, UNITS)
        if not isinstance(self.freeze_encoder, bool):
            raise ValueError(f"freeze_encoder: expected True or False, got {self.freeze_encoder!r}")

    def to_dict(self) -> dict[str, Any]:
        return {"algo": self.algo, **{f.name: getattr(self, f.name) for f in _fields(type(self))}}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> OfflineRLConfig:
        d = dict(d)
        algo = d.pop("algo", None)
        klass = cls if algo is None else config_class(algo)
        known = {f.name for f in _fields(klass)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown {klass.algo} options {unknown}; known: {sorted(known)}")
        return klass(**d)


def _fields(cls: type) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if f.init]


@dataclass(frozen=True)
class CQLConfig(OfflineRLConfig):
    """Conservative Q-learning for discrete actions (Kumar et al. 2020), on a double DQN.

    ``alpha`` weighs the conservative term ``logsumexp_a Q(h, a) − Q(h, a_data)`` against the
    Huber TD loss (d3rlpy's DiscreteCQL: 1.0).
    """

    alpha: float = field(default=1.0, metadata={"help": "weight of the conservative penalty"})
    algo: str = dataclasses.field(default="cql", init=False, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number("alpha", self.alpha, strict=False)


@dataclass(frozen=True)
class IQLConfig(OfflineRLConfig):
    """Implicit Q-learning (Kostrikov et al. 2021) for discrete actions.

    V is the ``expectile`` of Q over the data's actions; Q is fitted to ``r + γ V(h')``; the
    policy is extracted by advantage-weighted regression with temperature ``beta`` and weights
    clipped at ``max_weight`` (CORL's defaults: 0.7, 3.0, 100).
    """

    expectile: float = field(default=0.7, metadata={"help": "expectile of V (0.5..1)"})
    beta: float = field(default=3.0, metadata={"help": "inverse temperature of the AWR weights"})
    max_weight: float = field(default=100.0, metadata={"help": "clip of the AWR weights"})
    algo: str = dataclasses.field(default="iql", init=False, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number("expectile", self.expectile, minimum=0.5, strict=False, below=1.0)
        check_number("beta", self.beta, strict=False)
        check_number("max_weight", self.max_weight)


#: the offline RL algorithms and their configuration classes (``bc`` is kalmanbc.training.fit)
ALGOS: dict[str, type[OfflineRLConfig]] = {"cql": CQLConfig, "iql": IQLConfig}


def config_class(algo: str) -> type[OfflineRLConfig]:
    """The configuration class of ``algo`` ("cql", "iql")."""
    check_choice("algo", algo, tuple(ALGOS))
    return ALGOS[algo]
