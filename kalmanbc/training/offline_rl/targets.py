"""The temporal-difference targets and losses of the offline RL learners, as pure functions.

Every function takes flat tensors over N transitions; the learners (:mod:`.cql`, :mod:`.iql`,
:mod:`.fqe`) call them on whatever their encoders produce. Each one is tested against a hand
computation on a three-state chain (``tests/test_offline_rl.py``).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["awr_weights", "cql_penalty", "expectile_loss", "td_target", "value_bounds"]


def value_bounds(reward: Tensor, gamma: float) -> tuple[float, float]:
    """The range every discounted return lies in, ``[min(0, r_min), max(0, r_max)] / (1 − γ)``,
    from the data's rewards ``(N,)``. The learners clip their TD targets to it: a bootstrap
    from an over-valued successor cannot then run away (the deadly triad: off-policy data,
    bootstrapping, a function approximator; on CartPole's mixed data an unclipped CQL's values
    grew past 900 where no return exceeds 100)."""
    return (
        min(0.0, float(reward.min())) / (1.0 - gamma),
        max(0.0, float(reward.max())) / (1.0 - gamma),
    )


def td_target(
    reward: Tensor,
    terminated: Tensor,
    next_value: Tensor,
    gamma: float,
    bounds: tuple[float, float] | None = None,
) -> Tensor:
    """``y = r + γ (1 − d) v'`` ``(N,)``: ``d`` the terminal flag (a terminal step does not
    bootstrap; a step truncated by the time limit does, since its successor still has a value),
    ``v'`` the successor's value, clipped to ``bounds`` (:func:`value_bounds`) when given.
    ``next_value`` is detached: a target is a constant."""
    not_done = (~terminated.bool()).to(next_value.dtype)
    y = reward.to(next_value.dtype) + gamma * not_done * next_value.detach()
    return y if bounds is None else y.clamp(*bounds)


def expectile_loss(diff: Tensor, expectile: float) -> Tensor:
    """IQL's asymmetric square ``mean(|τ − 1[u < 0]| u²)`` of ``u = Q − V`` ``(N,)``: for
    ``τ > 0.5`` it weighs the transitions where Q is above V more, so V tends to an upper
    expectile of Q over the data's actions (τ = 0.5 is the mean, τ → 1 the maximum)."""
    weight = torch.where(diff < 0, 1.0 - expectile, expectile)
    return (weight * diff.square()).mean()


def cql_penalty(q: Tensor, action: Tensor) -> Tensor:
    """CQL's conservative term for discrete actions, ``mean(logsumexp_a Q(h, a) − Q(h, a_data))``
    over ``q (N, A)``: it pushes down every action's value in proportion to its softmax weight
    and pushes up the data's, so actions the data never took are not over-valued. Its gradient
    in ``Q(h, ·)`` is ``(softmax(Q) − onehot(a_data)) / N``."""
    return (torch.logsumexp(q, dim=-1) - q.gather(-1, action[:, None]).squeeze(-1)).mean()


def awr_weights(advantage: Tensor, beta: float, max_weight: float) -> Tensor:
    """Advantage-weighted regression's weights ``min(exp(β A), w_max)`` (detached): the policy
    is the behaviour policy reweighted by ``exp(β A)``, clipped for stability as in IQL."""
    return torch.exp(beta * advantage.detach()).clamp(max=max_weight)
