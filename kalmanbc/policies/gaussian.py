"""The squashed-Gaussian action head of continuous-action policies (a Box action space).

A policy's last layer gives ``2k`` numbers per decision, ``out = [mu | s]``, read as a Gaussian
over the pre-squash action ``u ∈ R^k`` with a diagonal covariance::

    log σ = clamp(s, LOG_STD_MIN, LOG_STD_MAX),   u ~ N(mu, diag(σ²))
    a = c + h ⊙ tanh(u),   c = (high + low) / 2,   h = (high - low) / 2

so every action lies inside the bounds. Its density (change of variables, ``y = (a - c) / h``)::

    log p(a) = Σ_j [ log N(u_j; mu_j, σ_j²) - log h_j - log(1 - y_j²) ],   u = atanh(y)

Behavioural cloning minimises the mean of ``-log p(a)`` over the expert's actions
(:meth:`SquashedGaussian.nll`), or its β-weighted form (Seitzer et al. 2022, "On the pitfalls
of heteroscedastic uncertainty estimation with probabilistic neural networks")::

    L_β = -(1/B) Σ_i Σ_j sg(σ_ij^{2β}) log p_j(a_ij),   sg = stop-gradient,

β = 0 the NLL itself. With β = 0 the gradient on a mean is (mu - u) / σ², so decisions the head
finds hard (a large σ) barely move the mean: on Pendulum, where 3 of 4 expert actions are one
balancing torque, the NLL-trained mean never learns the swing-up. β = 1 gives each mean the
squared-error gradient; β = 0.5 is the paper's default. The map and its clip are those of
:mod:`kalmanbc.calibration.continuous` (one home: its ``BOUND_EPS``, re-exported here as
``EPS``), computed in the same form, so the head's NLL is ``gaussian_nll`` of the calibration
metrics: with ``v = (a - low) / (high - low) = (y + 1) / 2``,

    a = low + (high - low) expit(2u),   u = logit(v) / 2,
    log h + log(1 - y²) = log(2 (high - low)) + log v + log(1 - v),

and an action on a bound (a = high exactly, a clipped controller's: ``v = 1``, ``u = inf``) has
``v`` clipped to ``[EPS, 1 - EPS]`` first, so it counts as ``logit(1 - EPS) / 2`` (about 6.91)
with a finite density.

Deployment: the mean action ``c + h ⊙ tanh(mu)`` by default (the squashed mean, which is what
SAC's deterministic policy acts with), or a draw ``u = mu + σ ⊙ ε`` from a seeded generator.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from kalmanbc.calibration.continuous.distribution import BOUND_EPS
from kalmanbc.core.checks import check_box_space

__all__ = ["EPS", "LOG_STD_MAX", "LOG_STD_MIN", "SquashedGaussian", "check_box"]

#: the clamp of the log standard deviation (σ from 0.0067 to 7.4 in the pre-squash space)
LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0
#: ``v = (a - low) / (high - low)`` is clipped to ``[EPS, 1 - EPS]`` before the inverse map
#: (saturated actions): the calibration's constant, not a copy of it
EPS = BOUND_EPS


def check_box(action_space: Any) -> dict[str, Any]:
    """``action_space`` as ``{"kind": "box", "shape": [k], "low": [k], "high": [k]}``,
    checked (:func:`kalmanbc.core.checks.check_box_space`)."""
    return check_box_space("action_space", action_space)


class SquashedGaussian:
    """The head's distribution over a Box ``[low, high]`` of ``k`` dimensions (module
    docstring); ``out (..., 2k)`` is the policy's output."""

    def __init__(self, action_space: Mapping[str, Any]) -> None:
        box = check_box(action_space)
        self.k = box["shape"][0]
        self.low = torch.tensor(box["low"], dtype=torch.float64)
        self.high = torch.tensor(box["high"], dtype=torch.float64)

    @property
    def out_dim(self) -> int:
        """The number of outputs of the policy's last layer, ``2k``."""
        return 2 * self.k

    def _low_width(self, like: Tensor) -> tuple[Tensor, Tensor]:
        low = self.low.to(like.device, like.dtype)
        high = self.high.to(like.device, like.dtype)
        return low, high - low

    def _squash(self, u: Tensor) -> Tensor:
        """``a = low + (high - low) expit(2u) = c + h tanh(u)`` (the expit form of
        :func:`kalmanbc.calibration.continuous.squash`: no cancellation for u ≪ 0)."""
        low, width = self._low_width(u)
        return low + width * torch.sigmoid(2.0 * u)

    def split(self, out: Tensor) -> tuple[Tensor, Tensor]:
        """``(mu (..., k), log σ (..., k))`` of ``out (..., 2k)``, log σ clamped."""
        if out.shape[-1] != 2 * self.k:
            raise ValueError(
                f"out: expected a last dimension of {2 * self.k} (mean and log-std of "
                f"{self.k} action dimensions), got shape {tuple(out.shape)}"
            )
        mu, s = out[..., : self.k], out[..., self.k :]
        return mu, s.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def log_prob(self, out: Tensor, action: Tensor) -> Tensor:
        """``log p(a) (...,)`` of actions ``(..., k)`` inside the bounds (module docstring)."""
        return self._log_prob_dims(out, action).sum(-1)

    def _log_prob_dims(self, out: Tensor, action: Tensor) -> Tensor:
        """The per-dimension terms ``log p_j(a_j) (..., k)`` whose sum is :meth:`log_prob`."""
        mu, log_std = self.split(out)
        a = action.to(out.dtype)
        if a.shape != mu.shape:
            raise ValueError(f"action: expected shape {tuple(mu.shape)}, got {tuple(action.shape)}")
        low, width = self._low_width(out)
        v = ((a - low) / width).clamp(EPS, 1.0 - EPS)
        log_v, log_1mv = torch.log(v), torch.log1p(-v)
        u = 0.5 * (log_v - log_1mv)  # logit(v) / 2 = atanh(2v - 1)
        z = (u - mu) * torch.exp(-log_std)
        log_normal = -0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi)
        log_det = torch.log(2.0 * width) + log_v + log_1mv
        return log_normal - log_det

    def nll(self, out: Tensor, action: Tensor, beta: float = 0.0) -> Tensor:
        """The training loss, a scalar: the mean ``-log p(a)`` over the batch (``beta = 0``),
        or the β-NLL ``-(1/B) Σ_i Σ_j sg(σ_ij^{2β}) log p_j(a_ij)`` (module docstring), β in
        ``[0, 1]``: the same minimiser, a mean gradient ``(mu - u) / σ^{2 - 2β}``."""
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta: expected a number in [0, 1], got {beta!r}")
        terms = self._log_prob_dims(out, action)
        if beta == 0.0:
            return -terms.sum(-1).mean()
        _, log_std = self.split(out)
        weight = torch.exp(2.0 * beta * log_std.detach())  # sg(σ^{2β})
        return -(weight * terms).sum(-1).mean()

    def mean_action(self, out: Tensor) -> Tensor:
        """The squashed mean ``c + h ⊙ tanh(mu)`` ``(..., k)``."""
        mu, _ = self.split(out)
        return self._squash(mu)

    def sample(
        self, out: Tensor, generator: torch.Generator | None = None, eps: Tensor | None = None
    ) -> Tensor:
        """A draw ``c + h ⊙ tanh(mu + σ ⊙ ε)``, ``ε ~ N(0, I)`` from ``generator`` (or the
        standard normal draws ``eps (..., k)`` given)."""
        mu, log_std = self.split(out)
        if eps is None:
            eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        elif eps.shape != mu.shape:
            raise ValueError(f"eps: expected shape {tuple(mu.shape)}, got {tuple(eps.shape)}")
        eps = eps.to(mu.dtype)
        return self._squash(mu + torch.exp(log_std) * eps)
