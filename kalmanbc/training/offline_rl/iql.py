"""Discrete IQL: an expectile value, Q by a TD target on it, the policy by advantage-weighted
regression. No action outside the data is ever queried, which is what keeps it in-sample.

Networks (kalmanbc policies of one kind: FF, LSTM or DKF): the critic C, whose A + 1 outputs are
Q(h, ·) and V(h) on one shared encoder; C', its Polyak target; the actor π, a policy of A logits
with an encoder of its own (separate actor and critic encoders, as recurrent model-free RL does
best: Ni et al. 2022). One update, top to bottom, over N transitions::

    Q, V   = C(h_t)                                   with gradient
    Q'     = C'(h_t, a_t)                             no gradient
    V_next = V(h_{t+1})                               no gradient
    L_V    = mean |τ − 1[Q' − V < 0]| (Q' − V)²       (expectile regression)
    L_Q    = mean (Q(h_t, a_t) − y)²,  y = r + γ (1 − terminated) V_next  (clipped to the range
                                                                    of the discounted returns)
    w      = min(exp(β (Q' − V)), w_max)              no gradient
    L_π    = −mean w · log π(a_t | h_t)
    Adam steps on C (L_Q + L_V) and π (L_π), gradients clipped;  C' ← (1 − τ) C' + τ C

The deployed policy is π, greedy; its probabilities are a weighted behavioural clone's, so they
are calibrated as a clone's are.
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
from kalmanbc.training.offline_rl.config import IQLConfig
from kalmanbc.training.offline_rl.targets import awr_weights, expectile_loss, td_target

__all__ = ["IQL"]

_LOSSES = ("q_loss", "v_loss", "actor_loss")

#: the seed offset of the actor's weights from the critic's (so the two encoders differ)
_ACTOR_SEED = 1


class IQL:
    """The learner: ``make_net(n_outputs, seed)`` builds one encoder-and-head network."""

    def __init__(
        self,
        make_net: Callable[[int, int], Policy],
        n_actions: int,
        cfg: IQLConfig,
        bounds: tuple[float, float] | None = None,
    ):
        self.cfg = cfg
        self.bounds = bounds  # the TD targets' range (targets.value_bounds of the data)
        self.n_actions = n_actions
        self.critic_net = make_net(n_actions + 1, cfg.seed)
        self.critic_target = copy.deepcopy(self.critic_net).requires_grad_(False)
        self.actor = make_net(n_actions, cfg.seed + _ACTOR_SEED)
        self.critic_opt = torch.optim.Adam(self.critic_net.parameters(), lr=cfg.lr)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr)

    def modules(self) -> dict[str, nn.Module]:
        return {"critic": self.critic_net, "critic_target": self.critic_target, "actor": self.actor}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"critic": self.critic_opt, "actor": self.actor_opt}

    @property
    def policy(self) -> Policy:
        """The deployable policy: the actor."""
        return self.actor

    @property
    def critic(self) -> Policy:
        """The critic: outputs ``[Q(h, 0), ..., Q(h, A − 1), V(h)]``."""
        return self.critic_net

    def _losses(
        self, batch: TransitionBatch, grad: bool
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
        cfg, A = self.cfg, self.n_actions
        action, reward, terminated = _passes.flat(batch)
        episodes = batch.valid is not None
        with torch.set_grad_enabled(grad):
            out, out_next, aux = _passes.outputs(self.critic_net, batch, after=episodes)
        with torch.no_grad():
            if out_next is None:
                _, out_next, _ = _passes.outputs(self.critic_net, batch, now=False)
            q_target_all, _, _ = _passes.outputs(self.critic_target, batch, after=False)
            q_target = q_target_all[:, :A].gather(-1, action[:, None])[:, 0]
            y = td_target(reward, terminated, out_next.detach()[:, A], cfg.gamma, self.bounds)
        q = out[:, :A].gather(-1, action[:, None])[:, 0]
        v = out[:, A]
        advantage = q_target - v.detach()
        with torch.set_grad_enabled(grad):
            logits, _, actor_aux = _passes.outputs(self.actor, batch, after=False)
            logp = F.log_softmax(logits, -1).gather(-1, action[:, None])[:, 0]
        weights = awr_weights(advantage, cfg.beta, cfg.max_weight)
        losses = {
            "q_loss": F.mse_loss(q, y),
            "v_loss": expectile_loss(q_target - v, cfg.expectile),
            "actor_loss": -(weights * logp).mean(),
        }
        for name, term in (("critic_aux", aux), ("actor_aux", actor_aux)):
            if term is not None:
                losses[name] = term.mean()
        return losses, q, logits

    def update(self, batch: TransitionBatch) -> dict[str, float]:
        cfg = self.cfg
        losses, q, _ = self._losses(batch, grad=True)
        critic_loss = losses["q_loss"] + losses["v_loss"] + losses.get("critic_aux", 0.0)
        actor_loss = losses["actor_loss"] + losses.get("actor_aux", 0.0)
        for net in (self.critic_net, self.actor):
            extra = _passes.penalty(net)
            if extra is not None:
                if net is self.actor:
                    actor_loss = actor_loss + extra
                else:
                    critic_loss = critic_loss + extra
        if not (torch.isfinite(critic_loss) and torch.isfinite(actor_loss)):
            raise FloatingPointError(f"loss {critic_loss.item()} / {actor_loss.item()}")
        max_norm = cfg.grad_clip if cfg.grad_clip is not None else math.inf
        norms = {}
        for name, net, opt, loss in (
            ("critic", self.critic_net, self.critic_opt, critic_loss),
            ("actor", self.actor, self.actor_opt, actor_loss),
        ):
            opt.zero_grad(set_to_none=True)
            loss.backward()
            norms[name] = float(nn.utils.clip_grad_norm_(net.parameters(), max_norm))
            opt.step()
        polyak_update(self.critic_target, self.critic_net, cfg.tau)
        return {
            **{k: losses[k].item() for k in _LOSSES},
            "q_data": q.mean().item(),
            "grad_norm": norms["critic"],
            "actor_grad_norm": norms["actor"],
        }

    @torch.no_grad()
    def validate(self, batch: TransitionBatch) -> dict[str, float]:
        """The three losses, the data action's value and the actor's agreement with the data's
        actions on held-out transitions (sums, and their count)."""
        losses, q, logits = self._losses(batch, grad=False)
        action = _passes.flat(batch)[0]
        n = len(action)
        return {
            **{
                k: v.item() * n
                for k, v in losses.items()
                if k in ("q_loss", "v_loss", "actor_loss")
            },
            "q_data": q.sum().item(),
            "agreement": (logits.argmax(-1) == action).sum().item(),
            "count": n,
        }
