"""Whole episodes as training items, for policies deployed as recursive filters.

A window dataset (:class:`kalmanbc.data.WindowDataset`) asks a policy to act from the last L steps,
filtered from the prior at every step. A streamed policy (the DKF's natural deployment: one
predict/update per environment step, for the whole episode) sees the whole history instead. To
train it on what it will see, :class:`EpisodeDataset` yields whole episodes, each starting at the
episode's first step, with the expert's action at EVERY step as the label::

    item e:  obs (T_e, d), mask (T_e,) all True, action (T_e,)[, prev_action (T_e,)]

:meth:`EpisodeDataset.get_batch` stacks a batch RIGHT-padded to its longest episode: ``mask`` is
True at real steps and False after an episode's end. A recursive policy runs over the padding
(the padding never influences a real step, which all come before it) and the loss ignores it.
So every row of a batch is at the same in-episode step at every position, which keeps a filter's
covariance recursion shared by the batch.

The decisions are the same set as the window dataset's over the same episodes, in the same order
(episode by episode, step by step): flattening ``logits[mask]`` of :meth:`get_batch` over all
items gives one row per step, aligned with ``WindowDataset(ds, L, episodes).get_batch``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset as TorchDataset

from kalmanbc.data.dataset import Dataset
from kalmanbc.data.windows import episode_ids

__all__ = [
    "EpisodeDataset",
]


class EpisodeDataset(TorchDataset):
    """Whole episodes of ``ds`` (default all, else the sorted unique ``episodes``).

    With ``prev_action=True`` items gain ``prev_action (T,) int64``: the action taken at the
    previous step, -1 at the episode's first step (the DKF's control input u_k).
    """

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
        self._action = torch.from_numpy(ds.action)
        self.obs_dim = ds.obs_dim
        self.prev_action = bool(prev_action)

    def __len__(self) -> int:
        return int(self.episodes.size)

    @property
    def n_steps(self) -> int:
        """The number of decisions (steps) over all items."""
        return int(self._lengths.sum())

    @property
    def lengths(self) -> np.ndarray:
        """Episode lengths ``(E,)`` in item order."""
        return self._lengths.copy()

    def get_batch(
        self, indices: Sequence[int] | np.ndarray | torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        """``(obs (B, T, d) float32, mask (B, T) bool, action (B, T) int64[, prev_action (B, T)
        int64])``, right-padded to the longest episode T of the batch (zeros, action 0)."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size == 0 or idx.min() < -len(self) or idx.max() >= len(self):
            raise IndexError(f"episode item index out of range [0, {len(self)})")
        starts, lengths = self._starts[idx], self._lengths[idx]
        T = int(lengths.max())
        j = np.arange(T)[None, :]
        mask = j < lengths[:, None]
        pos = torch.from_numpy(np.where(mask, starts[:, None] + j, starts[:, None]))
        mask_t = torch.from_numpy(mask)
        obs = self._obs[pos] * mask_t.unsqueeze(-1)
        # Continuous actions (B, T, k) are padded with zeros per entry too.
        real = mask_t if self._action.dim() == 1 else mask_t[..., None]
        action = torch.where(real, self._action[pos], 0)
        out: tuple[torch.Tensor, ...] = (obs, mask_t, action)
        if self.prev_action:
            prev = self._action[(pos - 1).clamp(min=0)]
            has_prev = torch.from_numpy(mask & (j > 0))
            out = (*out, torch.where(has_prev, prev, -1))
        return out

    def __getitem__(self, i: int) -> tuple[torch.Tensor, ...]:
        # One episode, unpadded.
        batch = self.get_batch([i])
        T = int(self._lengths[i])
        return tuple(x[0, :T] for x in batch)
