"""Offline RL on a trained policy's belief: start every network from its weights, and optionally
keep its encoder fixed so that only the heads learn, on features computed once.

A policy is an encoder (everything below its head: the DKF's filter, the LSTM, the FF's hidden
layers) and a head (:meth:`kalmanbc.policies.Policy.head_module`). With ``init`` a run of
behavioural cloning, say, every network of a learner starts from that policy's encoder, with a
new head (values are not logits)::

    kalmanbc train bc-dkf/ ...                                   # the belief, by cloning
    kalmanbc train DATA --algo cql --init bc-dkf --freeze-encoder   # values on that belief

Why: learning a recurrent belief and values on it at once, from rewards alone, is slow and
unstable (a DKF's step costs about ten FF steps, and its TD targets move with its filter). A
belief fitted first, by cloning (or by the filter's own likelihood), is the POMDP's sufficient
statistic the values need; the velocities a mask hides are read from the BC-DKF's filtered
state by a linear probe with R² above 0.99 on masked CartPole. With ``freeze_encoder`` the
features of h_t and h_{t+1} are computed once (:class:`BeliefTransitions`, one pass over the
data in the deployment's own layout), so each update costs an FF head's, and the deployed
policy is the encoder with the learned head: it runs (streaming or windowed) as the initial
policy did.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from kalmanbc.data.transitions import TransitionBatch, iter_batches
from kalmanbc.policies import Policy
from kalmanbc.training.offline_rl import _passes

__all__ = ["BeliefTransitions", "check_init", "init_file", "init_network"]


def init_file(path: str | os.PathLike[str]) -> Path:
    """The policy file of ``path``: a run directory's ``best.pt``, or a policy file itself."""
    p = Path(path)
    if p.is_dir():
        p = p / "best.pt"
    if not p.is_file():
        raise ValueError(
            f"init: expected a run directory with best.pt or a policy file, got {path} "
            "(no such file)"
        )
    return p


def check_init(policy: Policy, path: str | os.PathLike[str], obs_dim: int, n_actions: int) -> None:
    """Refuse an initial policy (read from ``path``) of other sizes than the dataset's."""
    if policy.obs_dim != obs_dim or policy.n_actions != n_actions:
        raise ValueError(
            f"init: {path} is a policy for {policy.obs_dim} observations and {policy.n_actions} "
            f"actions; the dataset has {obs_dim} and {n_actions}"
        )


def _head_names(net: Policy) -> set[str]:
    ids = {id(p) for p in net.head_module().parameters()}
    return {n for n, p in net.named_parameters() if id(p) in ids}


def init_network(net: Policy, source: Policy, freeze: bool) -> Policy:
    """``net`` with ``source``'s encoder weights (its own head kept, freshly initialised) and,
    with ``freeze``, every encoder parameter fixed. ``net`` must be ``source``'s architecture
    up to the head's width (``kalmanbc.training.run.build_policy`` with ``source.config``)."""
    head = _head_names(net)
    own = net.state_dict()
    state = {}
    for k, v in source.state_dict().items():
        if k in head:
            continue
        if k in own and v.dim() == 2 and own[k].shape == (v.shape[0], v.shape[1] + 1):
            # A control matrix sized by the outputs (the DKF's B, one one-hot column per
            # action) in a network with one output more (IQL's V): the source's columns, and
            # the spare one, for an action that never occurs, as initialised.
            v = torch.cat([v, own[k][:, v.shape[1] :]], 1)
        state[k] = v
    try:
        result = net.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # a shape that differs: an argument changed the encoder
        first = str(exc).strip().splitlines()[-1].strip()
        raise ValueError(
            f"init: the {source.kind} policy's encoder does not fit the learner's network "
            f"(only the head's arguments may differ): {first}"
        ) from None
    if result.unexpected_keys or set(result.missing_keys) != head:
        raise ValueError(
            f"init: the {source.kind} policy's weights do not fit the learner's network "
            f"(missing {sorted(set(result.missing_keys) - head)}, unexpected "
            f"{sorted(result.unexpected_keys)})"
        )
    if freeze:
        for name, p in net.named_parameters():
            p.requires_grad_(name in head)
    return net


class BeliefTransitions:
    """The transitions of ``items`` (:class:`~kalmanbc.data.transitions.TransitionWindows` or
    :class:`~kalmanbc.data.transitions.EpisodeTransitions`) with a fixed encoder's features at
    h_t and h_{t+1}, computed once, in ``encoder``'s dtype::

        obs (N, 2, D) [features of h_t, of h_{t+1}], mask (N, 2), action, reward, terminated (N,)

    (``belief=True``; the learners apply their networks' heads to ``obs``). The features are
    the head's input: :func:`_passes.outputs` of the encoder with its head replaced by the
    identity, so they are what the deployed policy's head sees, in either layout."""

    def __init__(self, encoder: Policy, items: Any, chunk: int = 2048) -> None:
        enc = copy.deepcopy(encoder)
        enc.replace_head(nn.Identity())
        enc.eval()
        parts: list[tuple[Tensor, ...]] = []
        with torch.no_grad():
            for batch in iter_batches(items, chunk):
                now, after, _ = _passes.outputs(enc, batch)
                assert now is not None and after is not None
                parts.append((torch.stack([now, after], 1), *_passes.flat(batch)))
        self.features, self.action, self.reward, self.terminated = (
            torch.cat([p[i] for p in parts]) for i in range(4)
        )

    def __len__(self) -> int:
        return int(self.action.shape[0])

    @property
    def n_transitions(self) -> int:
        return len(self)

    def get_batch(self, indices: Any) -> TransitionBatch:
        idx = torch.as_tensor(np.asarray(indices, dtype=np.int64).reshape(-1))
        if idx.numel() == 0 or int(idx.min()) < -len(self) or int(idx.max()) >= len(self):
            raise IndexError(f"transition index out of range [0, {len(self)})")
        return TransitionBatch(
            self.features[idx],
            torch.ones(idx.numel(), 2, dtype=torch.bool),
            self.action[idx],
            self.reward[idx],
            self.terminated[idx],
            None,
            None,
            belief=True,
        )
