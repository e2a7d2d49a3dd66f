"""Transitions for temporal-difference learning: each decision with the history after it.

A TD learner needs, for every step t of an episode, the history h_t the policy acts from, the
action a_t, the reward r_{t+1}, whether the episode ended in a terminal state, and the history
h_{t+1} one step later (whose newest observation is ``next_obs[t]``: at an episode's last step
the true final observation). Two layouts, the same two units as behavioural cloning:

:class:`TransitionWindows` (``unit="window"``, the stored-window scheme)
    item t: the window of ``L + 1`` steps ending at t + 1, so that positions ``[:L]`` are the
    window of h_t and ``[1:]`` the window of h_{t+1}, both padded by
    :func:`kalmanbc.core.windows.window_mask` exactly as :class:`~kalmanbc.data.WindowDataset`
    pads a policy's training windows (``L`` is the policy's context length)::

        obs (B, L+1, d), mask (B, L+1), action (B,), reward (B,), terminated (B,)[, prev_action
        (B, L+1)]

:class:`EpisodeTransitions` (``unit="episode"``, whole episodes for policies deployed streaming)
    item e: the episode's observations followed by its final ``next_obs``, so that a recurrent
    pass over ``T_e + 1`` steps gives h_0 ... h_{T_e} at once; right-padded to the batch's longest
    episode, ``valid`` True at the ``T_e`` positions that have a transition::

        obs (B, T+1, d), mask (B, T+1), valid (B, T+1), action, reward, terminated (B, T+1)
        [, prev_action (B, T+1)]

A step that ends its episode by truncation (the time limit) is not terminal: its target
bootstraps from h_{t+1}, as every step's does except a terminal one.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from kalmanbc.data.dataset import Dataset
from kalmanbc.data.windows import WindowDataset, episode_ids

__all__ = ["EpisodeTransitions", "TransitionBatch", "TransitionWindows", "iter_batches"]

# An episode item holds a whole episode (up to a few hundred transitions): a batch of episodes
# holds about as many transitions as one of this many times as many windows.
_EPISODE_SHARE = 128


class TransitionBatch(NamedTuple):
    """A batch of transitions (see the module docstring for the two layouts).

    ``valid`` is None for windows (every item is one transition) and ``(B, T+1)`` bool for
    episodes. ``belief`` True: ``obs`` holds a fixed encoder's features ``(B, 2, D)`` at h_t and
    h_{t+1}, computed once (:class:`kalmanbc.training.offline_rl.belief.BeliefTransitions`).
    """

    obs: Tensor
    mask: Tensor
    action: Tensor
    reward: Tensor
    terminated: Tensor
    prev_action: Tensor | None
    valid: Tensor | None
    belief: bool = False


class TransitionWindows:
    """Windows of ``length + 1`` steps ending at the successor of every step of ``episodes``:
    the policy's training window of h_t (:class:`~kalmanbc.data.WindowDataset`, the one home of
    the padding and the previous actions) with the successor's observation appended."""

    def __init__(
        self,
        ds: Dataset,
        length: int,
        episodes: Sequence[int] | np.ndarray | None = None,
        prev_action: bool = False,
    ) -> None:
        self._windows = WindowDataset(ds, length, episodes, prev_action=prev_action)
        self.length = self._windows.length
        self.episodes = self._windows.episodes
        self._next_obs = torch.from_numpy(ds.next_obs)
        self._action = torch.from_numpy(ds.action)
        self._reward = torch.from_numpy(ds.reward)
        self._terminated = torch.from_numpy(ds.terminated)
        self.obs_dim = ds.obs_dim
        self.prev_action = bool(prev_action)

    def __len__(self) -> int:
        return len(self._windows)

    @property
    def n_transitions(self) -> int:
        return len(self)

    def get_batch(self, indices: Sequence[int] | np.ndarray | Tensor) -> TransitionBatch:
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size == 0 or idx.min() < -len(self) or idx.max() >= len(self):
            raise IndexError(f"transition index out of range [0, {len(self)})")
        items = self._windows.get_batch(idx)
        step_t = torch.from_numpy(self._windows._step[idx])
        # Position L holds next_obs[t], always real; the action before it is a_t.
        obs = torch.cat([items[0], self._next_obs[step_t][:, None]], 1)
        mask = torch.cat([items[1], torch.ones(idx.size, 1, dtype=torch.bool)], 1)
        prev = None
        if self.prev_action:
            prev = torch.cat([items[3], self._action[step_t][:, None]], 1)
        return TransitionBatch(
            obs,
            mask,
            items[2],
            self._reward[step_t],
            self._terminated[step_t],
            prev,
            None,
        )


class EpisodeTransitions:
    """Whole episodes of ``episodes``, each followed by its final ``next_obs``."""

    def __init__(
        self,
        ds: Dataset,
        episodes: Sequence[int] | np.ndarray | None = None,
        prev_action: bool = False,
    ) -> None:
        self.episodes = eps = episode_ids(ds, episodes)
        self._starts = ds.episode_starts[eps]
        self._lengths = ds.episode_lengths[eps]
        self._obs = torch.from_numpy(ds.obs)
        self._next_obs = torch.from_numpy(ds.next_obs)
        self._action = torch.from_numpy(ds.action)
        self._reward = torch.from_numpy(ds.reward)
        self._terminated = torch.from_numpy(ds.terminated)
        self.obs_dim = ds.obs_dim
        self.prev_action = bool(prev_action)

    def __len__(self) -> int:
        return int(self.episodes.size)

    @property
    def n_transitions(self) -> int:
        return int(self._lengths.sum())

    def get_batch(self, indices: Sequence[int] | np.ndarray | Tensor) -> TransitionBatch:
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size == 0 or idx.min() < -len(self) or idx.max() >= len(self):
            raise IndexError(f"episode item index out of range [0, {len(self)})")
        starts, lengths = self._starts[idx], self._lengths[idx]
        T = int(lengths.max())
        j = np.arange(T + 1)[None, :]
        valid = j < lengths[:, None]  # a transition leaves position j
        mask = j <= lengths[:, None]  # position j holds an observation
        last = starts + lengths - 1
        pos = torch.from_numpy(np.where(valid, starts[:, None] + j, last[:, None]))
        valid_t, mask_t = torch.from_numpy(valid), torch.from_numpy(mask)
        final = torch.from_numpy(~valid & mask)  # the successor of the last step
        obs = torch.where(final.unsqueeze(-1), self._next_obs[pos], self._obs[pos])
        obs = obs * mask_t.unsqueeze(-1)
        action = torch.where(valid_t, self._action[pos], 0)
        reward = torch.where(valid_t, self._reward[pos], 0.0)
        terminated = valid_t & self._terminated[pos]
        prev = None
        if self.prev_action:
            before = self._action[(pos - 1).clamp(min=0)]
            has_prev = torch.from_numpy(valid & (j > 0))
            prev = torch.where(has_prev, before, -1)
            prev = torch.where(final, self._action[pos], prev)  # a_{T-1} before next_obs
        return TransitionBatch(obs, mask_t, action, reward, terminated, prev, valid_t)


def iter_batches(items: Any, size: int = 2048) -> Iterator[TransitionBatch]:
    """Every item of ``items`` once, in order, in batches of about ``size`` transitions.

    ``items`` is any layout with ``len``, ``n_transitions`` and ``get_batch``: a layout of one
    transition per item (windows) is cut into batches of ``size`` items, one of whole episodes
    into batches of ``max(1, size // 128)`` episodes, so that either batch fits in memory alike.
    """
    if size < 1:
        raise ValueError(f"size: expected a positive batch size, got {size}")
    step = size if items.n_transitions == len(items) else max(1, size // _EPISODE_SHARE)
    for start in range(0, len(items), step):
        yield items.get_batch(np.arange(start, min(start + step, len(items))))
