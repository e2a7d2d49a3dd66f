"""The batches of behavioural cloning: the window and episode contract, and the forward pass.

A training item is a window ``(obs (L, d) float32, mask (L,) bool, action, prev_action (L,)?)``
(``prev_action`` for policies with a control input) or a whole episode, with one label per step
(``action (T,)`` discrete, ``(T, k)`` continuous). :func:`check_windows` checks the contract on
the first item before any work, :func:`fetch_batch` gathers a batch, :func:`policy_outputs`
runs the policy on it, and :func:`predict` gives the outputs on every item (the validation pass
of :func:`kalmanbc.training.fit.fit`).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn
from torch.utils.data import Dataset, default_collate

__all__ = [
    "Batch",
    "check_windows",
    "episode_actions",
    "fetch_batch",
    "is_episodes",
    "policy_outputs",
    "predict",
]

Batch = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]


def fetch_batch(windows: Dataset, idx: torch.Tensor) -> Batch:
    """``(obs (B, L, d), mask (B, L), action (B,), prev_action (B, L) | None)`` at ``idx``.

    Windows are ``(obs, mask, action)`` or, for policies with a control input,
    ``(obs, mask, action, prev_action)``.
    """
    get_batch = getattr(windows, "get_batch", None)
    if callable(get_batch):  # WindowDataset: one vectorised gather
        items = get_batch(idx.numpy())
    else:
        items = default_collate([windows[int(i)] for i in idx])
    if len(items) not in (3, 4):
        raise ValueError(
            f"a window must be (obs, mask, action[, prev_action]), got {len(items)} entries"
        )
    return items[0], items[1], items[2], (items[3] if len(items) == 4 else None)


def policy_outputs(
    policy: nn.Module, obs: torch.Tensor, mask: torch.Tensor, prev_action: torch.Tensor | None
) -> torch.Tensor:
    # Only policies with a control input take prev_action (the policy interface).
    if prev_action is None:
        return policy(obs, mask)
    return policy(obs, mask, prev_action)


def check_windows(
    windows: Any, name: str, policy: nn.Module, obs_shape: tuple[int, ...] | None = None
) -> tuple[int, ...]:
    """Check the window contract on the first item; return its ``obs`` shape ``(L, d)``."""
    if not hasattr(windows, "__len__") or not hasattr(windows, "__getitem__"):
        raise ValueError(f"{name} must be a torch Dataset of windows, got {type(windows).__name__}")
    if len(windows) < 1:
        raise ValueError(f"{name} is empty")
    obs, mask, action, prev_action = fetch_batch(windows, torch.tensor([0]))
    if getattr(policy, "uses_prev_action", False) and prev_action is None:
        raise ValueError(
            f"{name}: the policy uses the previous action, so windows must be "
            f"(obs, mask, action, prev_action); they have no prev_action"
        )
    if obs.ndim != 3 or obs.dtype != torch.float32:
        raise ValueError(
            f"{name}: obs must be float32 of shape (L, d) per window, got "
            f"{tuple(obs.shape[1:])} {obs.dtype}"
        )
    if mask.shape != obs.shape[:2] or mask.dtype != torch.bool:
        raise ValueError(
            f"{name}: mask must be bool of shape {tuple(obs.shape[1:2])}, got "
            f"{tuple(mask.shape[1:])} {mask.dtype}"
        )
    gaussian = getattr(policy, "gaussian", None)
    if gaussian is not None:  # continuous actions: (k,) float32 per window, (T, k) per episode
        k = gaussian.k
        if tuple(action.shape[1:]) not in ((k,), (int(mask.shape[1]), k)) or (
            action.dtype != torch.float32
        ):
            raise ValueError(
                f"{name}: the policy's actions are continuous: action must be float32 of "
                f"shape ({k},) per window (or ({k},) per step of an episode), got "
                f"{tuple(action.shape[1:])} {action.dtype}"
            )
    elif action.shape not in ((1,), tuple(mask.shape)) or action.dtype != torch.int64:
        raise ValueError(
            f"{name}: action must be an int64 scalar per window (or one per step of an "
            f"episode), got {tuple(action.shape[1:])} {action.dtype}"
        )
    if episode_actions(action):  # whole episodes: lengths differ, only the feature size agrees
        return (-1, int(obs.shape[-1]))
    if obs_shape is not None and tuple(obs.shape[1:]) != obs_shape:
        raise ValueError(
            f"{name}: windows of shape {tuple(obs.shape[1:])} do not match the "
            f"training windows' {obs_shape}"
        )
    return tuple(obs.shape[1:])


@torch.no_grad()
def predict(
    policy: nn.Module, windows: Dataset, batch_size: int = 4096
) -> tuple[torch.Tensor, torch.Tensor]:
    """Logits ``(N, A)`` of ``policy`` on every window, in order, and the labels ``(N,)``.

    The policy is put in eval mode for the pass and returned to the mode it was in.
    """
    was_training = policy.training
    policy.eval()
    try:
        logits, labels = [], []
        episodes = is_episodes(windows)
        # An item of an episode dataset holds up to hundreds of decisions.
        step = max(1, batch_size // 64) if episodes else batch_size
        for start in range(0, len(windows), step):
            idx = torch.arange(start, min(start + step, len(windows)))
            obs, mask, action, prev_action = fetch_batch(windows, idx)
            if episodes:
                z, _ = policy.forward_sequence(obs, prev_action)
                logits.append(z[mask].float())
                labels.append(action[mask])
            else:
                logits.append(policy_outputs(policy, obs, mask, prev_action).float())
                labels.append(action)
    finally:
        policy.train(was_training)
    return torch.cat(logits), torch.cat(labels)


def is_episodes(items: Dataset) -> bool:
    """Whether ``items`` yields whole episodes (a label per step) rather than windows."""
    return episode_actions(fetch_batch(items, torch.tensor([0]))[2])


def episode_actions(action: torch.Tensor) -> bool:
    """Whether a batch of labels holds one per step: ``(B, T)`` discrete, ``(B, T, k)``
    continuous (a window's are ``(B,)`` and ``(B, k)``)."""
    return action.dim() == (3 if action.is_floating_point() else 2)
