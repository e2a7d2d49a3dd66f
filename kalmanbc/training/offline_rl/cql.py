"""Discrete CQL: a double DQN on the encoder's belief, with the conservative penalty.

One update, top to bottom (N transitions of a batch; Q the online network, Q' its Polyak target;
both are kalmanbc policies whose A outputs are read as action values)::

    q      = Q(h_t, ·)                                  (N, A), with gradient
    a*     = argmax_a Q(h_{t+1}, a)                     the online network picks (double DQN)
    y      = r + γ (1 − terminated) Q'(h_{t+1}, a*)     no gradient, clipped to the range of
                                                        the data's discounted returns
    loss   = Huber(q[a_t], y) + α · mean(logsumexp_a q − q[a_t])   (+ the encoder's own terms)
    Adam step on Q (gradient clipped);  Q' ← (1 − τ) Q' + τ Q

The deployed policy is Q itself, greedy: ``argmax_a Q(h, a)``; its action probabilities are
``softmax(Q)`` before calibration, which the evaluation's temperature calibrators rescale.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from kalmanbc.data.transitions import TransitionBatch
from kalmanbc.policies import Policy
from kalmanbc.training.averaging import polyak_update
from kalmanbc.training.offline_rl import _passes
from kalmanbc.training.offline_rl.config import CQLConfig
from kalmanbc.training.offline_rl.targets import cql_penalty, td_target

__all__ = ["CQL"]


class CQL:
    """The learner: ``make_net(n_outputs, seed)`` builds one encoder-and-head network."""

    def __init__(
        self,
        make_net: Callable[[int, int], Policy],
        n_actions: int,
        cfg: CQLConfig,
        bounds: tuple[float, float] | None = None,
    ):
        self.cfg = cfg
        self.bounds = bounds  # the TD targets' range (targets.value_bounds of the data)
        self.q = make_net(n_actions, cfg.seed)
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.q.parameters(), lr=cfg.lr)

    # the modules and optimizers a checkpoint holds
    def modules(self) -> dict[str, nn.Module]:
        return {"q": self.q, "q_target": self.q_target}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"q": self.optimizer}

    @property
    def policy(self) -> Policy:
        """The deployable policy: the Q-network (greedy on its outputs)."""
        return self.q

    @property
    def critic(self) -> Policy:
        return self.q

    def update(self, batch: TransitionBatch) -> dict[str, float]:
        cfg = self.cfg
        action, reward, terminated = _passes.flat(batch)
        # Episodes: one recurrent pass gives the successors' values too (used detached).
        q, q_next, aux = _passes.outputs(self.q, batch, after=batch.valid is not None)
        with torch.no_grad():
            if q_next is None:
                _, q_next, _ = _passes.outputs(self.q, batch, now=False)
            _, q_next_target, _ = _passes.outputs(self.q_target, batch, now=False)
            a_star = q_next.detach().argmax(-1, keepdim=True)
            v_next = q_next_target.gather(-1, a_star)[:, 0]
            y = td_target(reward, terminated, v_next, cfg.gamma, self.bounds)
        q_data = q.gather(-1, action[:, None]).squeeze(-1)
        td = F.smooth_l1_loss(q_data, y)
        conservative = cql_penalty(q, action)
        loss = td + cfg.alpha * conservative
        if aux is not None:
            loss = loss + aux.mean()
        extra = _passes.penalty(self.q)
        if extra is not None:
            loss = loss + extra
        if not torch.isfinite(loss):
            raise FloatingPointError(f"loss {loss.item()}")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        max_norm = cfg.grad_clip if cfg.grad_clip is not None else math.inf
        grad_norm = nn.utils.clip_grad_norm_(self.q.parameters(), max_norm)
        self.optimizer.step()
        polyak_update(self.q_target, self.q, cfg.tau)
        return {
            "td_loss": td.item(),
            "cql_penalty": conservative.item(),
            "q_data": q_data.mean().item(),
            "grad_norm": float(grad_norm),
        }

    @torch.no_grad()
    def validate(self, batch: TransitionBatch) -> dict[str, float]:
        """The TD loss, the penalty and the data action's value on held-out transitions, and how
        often the greedy action is the data's."""
        action, reward, terminated = _passes.flat(batch)
        q, q_next, _ = _passes.outputs(self.q, batch)
        _, q_next_target, _ = _passes.outputs(self.q_target, batch, now=False)
        a_star = q_next.argmax(-1, keepdim=True)
        v_next = q_next_target.gather(-1, a_star)[:, 0]
        y = td_target(reward, terminated, v_next, self.cfg.gamma, self.bounds)
        q_data = q.gather(-1, action[:, None]).squeeze(-1)
        return {
            "td_loss": F.smooth_l1_loss(q_data, y, reduction="sum").item(),
            "cql_penalty": cql_penalty(q, action).item() * len(action),
            "q_data": q_data.sum().item(),
            "q_max": q.max(-1).values.sum().item(),
            "agreement": (q.argmax(-1) == action).sum().item(),
            "count": len(action),
        }
