"""Averages of a module's weights: the exponential moving average of the iterates (``ema``) and
the Polyak-averaged target networks of the offline RL learners, one operation (a lerp) for both.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

__all__ = ["Swap", "WeightAverage", "clone_state", "polyak_update"]


def clone_state(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


class WeightAverage:
    """The exponential moving average θ̄ of a module's state (``TrainConfig.ema``).

    Floating-point entries are averaged, ``θ̄ ← d_t θ̄ + (1 - d_t) θ`` with the warm-up
    ``d_t = min(d, (1 + t) / (10 + t))`` after the t-th update; the others (counters) copied.
    ``swapped()`` puts θ̄ into the module for validation and saving and the raw weights back after.
    """

    def __init__(self, module: nn.Module, decay: float, state: Mapping[str, Any] | None) -> None:
        self.module, self.decay = module, float(decay)
        live = module.state_dict()
        self.avg = clone_state(module) if state is None else dict(state["avg"])
        self.updates = 0 if state is None else int(state["updates"])
        if set(self.avg) != set(live):
            raise ValueError("the checkpoint's weight average does not match the policy's state")
        floats = {k for k, v in live.items() if v.is_floating_point()}
        self._avg_f = [self.avg[k] for k in live if k in floats]
        self._live_f = [live[k] for k in live if k in floats]
        self._other = [(self.avg[k], live[k]) for k in live if k not in floats]

    @torch.no_grad()
    def update(self) -> None:
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        torch._foreach_lerp_(self._avg_f, self._live_f, 1.0 - d)
        for a, v in self._other:
            a.copy_(v)

    def state(self) -> dict[str, Any]:
        return {"avg": self.avg, "updates": self.updates}

    def swapped(self) -> Swap:
        return Swap(self.module, self.avg)


class Swap:
    """Context: ``module`` holds ``weights`` inside, its own state again after."""

    def __init__(self, module: nn.Module, weights: Mapping[str, torch.Tensor]) -> None:
        self.module, self.weights = module, weights

    def __enter__(self) -> None:
        self.raw = clone_state(self.module)
        self.module.load_state_dict(self.weights)

    def __exit__(self, *exc: object) -> None:
        self.module.load_state_dict(self.raw)


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """``θ' ← (1 - τ) θ' + τ θ`` for every floating-point entry of ``target``'s state (the
    others, counters and buffers of integer type, copied): the target network of a TD learner.
    ``tau = 1`` copies ``source``."""
    t_state, s_state = target.state_dict(), source.state_dict()
    if set(t_state) != set(s_state):
        raise ValueError("polyak_update: target and source have different state entries")
    floats = [k for k, v in t_state.items() if v.is_floating_point()]
    torch._foreach_lerp_([t_state[k] for k in floats], [s_state[k] for k in floats], float(tau))
    for k, v in t_state.items():
        if not v.is_floating_point():
            v.copy_(s_state[k])
