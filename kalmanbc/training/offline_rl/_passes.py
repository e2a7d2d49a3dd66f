"""One network's outputs at h_t and h_{t+1} for a batch of transitions, in either layout.

A network here is any kalmanbc policy (FF, LSTM, DKF): its K outputs are read as Q-values (and,
for IQL's critic, V in the last column) instead of logits. :func:`outputs` returns them flat over
the batch's N transitions, so the learners' losses never see the layout.
"""

from __future__ import annotations

import torch
from torch import Tensor

from kalmanbc.data.transitions import TransitionBatch
from kalmanbc.policies import Policy


def _window(net: Policy, batch: TransitionBatch, which: str) -> Tensor:
    part = slice(None, -1) if which == "now" else slice(1, None)
    pa = None if batch.prev_action is None else batch.prev_action[:, part]
    if pa is None:
        return net(batch.obs[:, part], batch.mask[:, part])
    return net(batch.obs[:, part], batch.mask[:, part], pa)


def outputs(
    net: Policy, batch: TransitionBatch, now: bool = True, after: bool = True
) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
    """``(out_t (N, K), out_{t+1} (N, K), aux (N,) | None)``: the network at every transition's
    history and at its successor's (None where not asked for), and the policy's own per-step
    training term (the DKF's observation likelihood) at h_t where it has one.

    Windows: one forward over the windows of h_t, one over those of h_{t+1}. Episodes: one
    recurrent pass over each episode and its final observation gives both (the successor's
    outputs are the same pass shifted by one step), so the two come from one graph. Features
    of a fixed encoder (``batch.belief``): the network's head alone, on them."""
    if batch.belief:
        head = net.head_module()
        return (
            head(batch.obs[:, 0]) if now else None,
            head(batch.obs[:, 1]) if after else None,
            None,
        )
    if batch.valid is None:
        return (
            _window(net, batch, "now") if now else None,
            _window(net, batch, "after") if after else None,
            None,
        )
    out, _, aux = net.forward_sequence_aux(batch.obs, batch.prev_action)
    valid = batch.valid
    # The successor of the valid position j is j + 1 (the final observation after the last).
    after_valid = torch.zeros_like(valid)
    after_valid[:, 1:] = valid[:, :-1]
    aux_t = None if aux is None else aux[valid]
    return (out[valid] if now else None, out[after_valid] if after else None, aux_t)


def flat(batch: TransitionBatch) -> tuple[Tensor, Tensor, Tensor]:
    """``(action (N,), reward (N,), terminated (N,))`` of the batch's transitions."""
    if batch.valid is None:
        return batch.action, batch.reward, batch.terminated
    v = batch.valid
    return batch.action[v], batch.reward[v], batch.terminated[v]


def penalty(net: Policy) -> Tensor | None:
    """The policy's own regulariser (the DKF's window memory), as behavioural cloning adds it."""
    fn = getattr(net, "training_penalty", None)
    return fn() if callable(fn) else None
