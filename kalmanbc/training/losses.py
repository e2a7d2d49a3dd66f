"""The behavioural-cloning loss and the validation figures, for discrete and continuous actions.

Discrete actions: the cross-entropy and the greedy hits in training, the figures of
:func:`kalmanbc.calibration.metrics.offline_report` (:data:`VAL_KEYS`) in validation.
Continuous actions (a policy with a squashed-Gaussian head): its negative log-likelihood in
training, and NLL, MSE and MAE of its mean action in validation (:func:`continuous_report`).
:func:`score` orders two epochs' validation records for early stopping.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from kalmanbc.training.config import DEFAULT_NLL_BETA

__all__ = ["VAL_KEYS", "bc_loss", "continuous_report", "score"]

#: The validation figures logged each epoch (from offline_report's "raw" part).
VAL_KEYS = ("accuracy", "nll", "ece", "brier", "auroc", "mean_confidence")


def bc_loss(
    policy: nn.Module, out: torch.Tensor, labels: torch.Tensor, nll_beta: float = 0.0
) -> tuple[torch.Tensor, int]:
    """The behavioural-cloning loss of the policy's outputs on the expert's actions, and the
    number of greedy hits: the one place the action kind decides the loss.

    Discrete: the cross-entropy ``-(1/B) Σ_i log softmax(z_i)_{a_i}`` and the argmax hits.
    Continuous (a policy with a squashed-Gaussian head): its NLL ``-(1/B) Σ_i log p(a_i)``
    (:meth:`kalmanbc.policies.gaussian.SquashedGaussian.nll`), β-weighted with ``nll_beta``;
    no hits (0).
    """
    gaussian = getattr(policy, "gaussian", None)
    if gaussian is None:
        return F.cross_entropy(out, labels), int((out.argmax(1) == labels).sum())
    return gaussian.nll(out, labels, nll_beta), 0


def resolve_nll_beta(policy: nn.Module, nll_beta: float | None) -> float:
    """The β of ``policy``'s training loss: ``nll_beta``, or :data:`DEFAULT_NLL_BETA` for a
    continuous policy when it is None; a discrete policy takes none (ValueError)."""
    if getattr(policy, "gaussian", None) is None:
        if nll_beta not in (None, 0, 0.0):
            raise ValueError(
                f"nll_beta={nll_beta}: weights the NLL of continuous actions; this policy's "
                "actions are discrete (cross-entropy), so it takes no nll_beta"
            )
        return 0.0
    return DEFAULT_NLL_BETA if nll_beta is None else float(nll_beta)


def continuous_report(
    policy: nn.Module, out: torch.Tensor, labels: torch.Tensor
) -> dict[str, float]:
    """Validation figures of a continuous policy: ``nll`` (the training loss), and the mean
    squared and absolute error of its mean action ``mse``, ``mae`` (per action entry)."""
    gaussian = policy.gaussian  # type: ignore[union-attr]
    err = gaussian.mean_action(out.double()) - labels.double()
    return {
        "nll": float(gaussian.nll(out.double(), labels)),
        "mse": float((err**2).mean()),
        "mae": float(err.abs().mean()),
    }


def score(metrics: Mapping[str, Any], select: str) -> tuple[float, float]:
    """Larger is better: (accuracy, -loss) or (-loss, accuracy); for continuous actions (no
    accuracy) always (-loss, -mse), whatever ``select`` says."""
    if "val_accuracy" not in metrics:
        return (-float(metrics["val_loss"]), -float(metrics["val_mse"]))
    acc, loss = float(metrics["val_accuracy"]), float(metrics["val_loss"])
    return (acc, -loss) if select == "accuracy" else (-loss, acc)
