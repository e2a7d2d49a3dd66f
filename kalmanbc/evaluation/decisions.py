"""Every decision of a policy on a dataset, with what calibration and probes need beside it.

:func:`policy_decisions` runs a policy over the chosen episodes of a dataset the way it is
deployed: ``"window"`` (the last L steps, padded at an episode's start, as in training on windows)
or ``"stream"`` (the recursive state carried from the episode's first step, as in training on
whole episodes). Both give one row per step, in dataset order (episode by episode, step by step):

==================  ==========  ==============================================================
``logits``          (N, A)      the policy's logits
``labels``          (N,)        the expert's action
``episode``         (N,)        episode id in the dataset
``t``               (N,)        step in the episode (0 at its first step)
``uncertainty``     {k: (N,)}   the DKF's ``"logdet_P"``, ``"trace_P"`` of the filtered
                                covariance P_k the head acts on (empty for other policies)
``latent``          (N, k)      the recurrent state the head reads: the DKF's filtered mean x_k,
                                the LSTM's hidden state h_k (None for the FF)
``state``           (N, s)      the true environment state, when the dataset stores it
==================  ==========  ==============================================================
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from kalmanbc.calibration.features import covariance_features
from kalmanbc.data import Dataset, EpisodeDataset, WindowDataset
from kalmanbc.policies import DKFPolicy, LSTMPolicy, Policy
from kalmanbc.policies.deployment import MODES, default_mode

__all__ = [
    "Decisions",
    "policy_decisions",
]


@dataclass
class Decisions:
    """One row per decision; see the module docstring."""

    logits: np.ndarray
    labels: np.ndarray
    episode: np.ndarray
    t: np.ndarray
    uncertainty: dict[str, np.ndarray] = field(default_factory=dict)
    latent: np.ndarray | None = None
    state: np.ndarray | None = None
    mode: str = "window"

    def __len__(self) -> int:
        return int(self.labels.shape[0])


@torch.no_grad()
def policy_decisions(
    policy: Policy,
    ds: Dataset,
    episodes: Sequence[int] | np.ndarray | None = None,
    mode: str | None = None,
    batch_size: int = 4096,
) -> Decisions:
    """The decisions of ``policy`` at every step of ``episodes`` (default all) of ``ds``.

    ``mode``: ``"window"`` or ``"stream"`` (default: as the policy was trained,
    :func:`kalmanbc.policies.deployment.default_mode`).
    """
    if not isinstance(policy, Policy):
        raise ValueError(f"policy: expected a kalmanbc Policy, got {type(policy).__name__}")
    mode = default_mode(policy) if mode is None else mode
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {MODES} or None (as trained), got {mode!r}")
    if ds.obs_dim != policy.obs_dim:
        raise ValueError(
            f"ds: the dataset has obs_dim {ds.obs_dim}, the policy expects {policy.obs_dim}"
        )
    if ds.continuous or policy.continuous:
        theirs = ds.action_space
        ours = policy.config.get("action_space") or {"kind": "discrete", "n": policy.n_actions}
        if theirs != ours:
            raise ValueError(f"ds: the dataset's action space is {theirs}, the policy's {ours}")
    elif ds.n_actions > policy.n_actions:
        raise ValueError(
            f"ds: the dataset has {ds.n_actions} actions, the policy {policy.n_actions}"
        )
    control = bool(policy.uses_prev_action)
    was_training = policy.training
    policy.eval()
    logits, labels, latent = [], [], []
    unc: dict[str, list[torch.Tensor]] = {}
    try:
        if mode == "window":
            items: WindowDataset | EpisodeDataset = WindowDataset(
                ds, int(policy.context_length), episodes=episodes, prev_action=control
            )
            step = batch_size
        else:
            items = EpisodeDataset(ds, episodes, prev_action=control)
            step = max(1, batch_size // 64)  # an episode holds up to hundreds of decisions
        for start in range(0, len(items), step):
            batch = items.get_batch(np.arange(start, min(start + step, len(items))))
            obs, mask, action = batch[:3]
            prev = batch[3] if control else None
            if mode == "window":
                z, h, P = _window_pass(policy, obs, mask, prev)
                real = torch.ones(len(action), dtype=torch.bool)  # one decision per window
            else:
                z, h, P = _stream_pass(policy, obs, prev)
                real = mask  # one decision per real step of an episode
            logits.append(z[real].float())
            labels.append(action[real])
            if h is not None:
                latent.append(h[real].float())
            if P is not None:
                floor = float(getattr(policy, "min_eigenvalue", 0.0))
                for k, v in covariance_features(P, floor).items():
                    unc.setdefault(k, []).append(v[real].double())
    finally:
        policy.train(was_training)
    eps = items.episodes
    rows = np.flatnonzero(np.isin(ds.episode, eps))
    return Decisions(
        logits=torch.cat(logits).numpy(),
        labels=torch.cat(labels).numpy(),
        episode=ds.episode[rows].copy(),
        t=ds.step_in_episode()[rows].copy(),
        uncertainty={k: torch.cat(v).numpy() for k, v in unc.items()},
        latent=torch.cat(latent).numpy() if latent else None,
        state=None if ds.state is None else ds.state[rows].copy(),
        mode=mode,
    )


def _window_pass(
    policy: Policy, obs: torch.Tensor, mask: torch.Tensor, prev: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """(logits (B, A), latent (B, k) | None, P (B, n, n) | None) of windows."""
    if isinstance(policy, DKFPolicy):
        w = policy.filter_window(obs, mask, prev)
        return policy(obs, mask, prev), w.x_last, w.P_last
    if isinstance(policy, LSTMPolicy):
        h = policy.encode(obs, mask)
        return policy.head(h), h, None
    return (policy(obs, mask) if prev is None else policy(obs, mask, prev)), None, None


def _stream_pass(
    policy: Policy, obs: torch.Tensor, prev: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """(logits (B, T, A), latent (B, T, k) | None, P (B, T, n, n) | None) of whole episodes."""
    z, _ = policy.forward_sequence(obs, prev)
    if isinstance(policy, DKFPolicy) and policy.ode_mode.shared_covariances:
        w = policy.filter_sequence(obs, prev)
        return z, w.x, w.P
    if isinstance(policy, LSTMPolicy):
        h, _ = policy.encode_sequence(obs, prev)
        return z, h, None
    return z, None, None
