"""Windows of observations for sequence policies, offline (training) and online (deployment).

The padding rule lives in :func:`kalmanbc.core.windows.window_mask` (the window of length ``L``
ending at step ``t`` holds steps ``t - L + 1, ..., t``; steps before the episode's start are zeros
with mask False). :class:`WindowDataset` builds its masks with it, and so does deployment
(:class:`kalmanbc.policies.DeployedPolicy`), so training sees exactly what deployment sees.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset as TorchDataset

from kalmanbc.core.checks import check_positive_int
from kalmanbc.core.windows import window_mask
from kalmanbc.data.dataset import Dataset

__all__ = [
    "WindowDataset",
    "episode_ids",
    "split_episodes",
]


def split_episodes(
    ds: Dataset, val_fraction: float = 0.2, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Random split BY EPISODE: ``(train_episodes, val_episodes)``, disjoint sorted id arrays.

    ``round(val_fraction * E)`` episodes (at least 1, at most ``E - 1``) go to validation.
    """
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction!r}")
    n = ds.n_episodes
    if n < 2:
        raise ValueError(f"split_episodes needs at least 2 episodes, the dataset has {n}")
    n_val = int(min(max(round(val_fraction * n), 1), n - 1))
    perm = np.random.default_rng(seed).permutation(n)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def episode_ids(ds: Dataset, episodes: Sequence[int] | np.ndarray | None) -> np.ndarray:
    """The sorted unique episode ids ``episodes`` of ``ds`` (default: all), checked in range."""
    if episodes is None:
        return np.arange(ds.n_episodes)
    eps = np.unique(np.asarray(episodes, dtype=np.int64))
    if eps.size == 0 or eps.min() < 0 or eps.max() >= ds.n_episodes:
        raise ValueError(
            f"episodes must be a non-empty list of ids in [0, {ds.n_episodes}), got "
            f"{len(eps)} ids ranging {eps.min() if eps.size else None}.."
            f"{eps.max() if eps.size else None}"
        )
    return eps


class WindowDataset(TorchDataset):
    """Windows of length ``L`` ending at EVERY step of the chosen episodes.

    Item ``i``: ``(obs (L, d) float32, mask (L,) bool, action () int64)`` where ``action`` is
    the expert's action at the window's last step. :meth:`get_batch` returns the same stacked:
    ``obs (B, L, d)``, ``mask (B, L)``, ``action (B,)`` (the training contract).

    With ``prev_action=True`` (policies with a control input, e.g. the DKF) items gain a 4th
    entry ``prev_action (L,) int64``: at the position of step ``s`` the action taken at step
    ``s - 1``, and -1 where there is none (``s = 0``, the episode's first step, and padding).
    """

    def __init__(
        self,
        ds: Dataset,
        length: int,
        episodes: Sequence[int] | np.ndarray | None = None,
        prev_action: bool = False,
    ) -> None:
        self.length = check_positive_int("length", length)
        self.episodes = eps = episode_ids(ds, episodes)
        steps = np.flatnonzero(np.isin(ds.episode, eps))
        self._step = steps  # global index of each window's last step
        self._t = ds.step_in_episode()[steps]
        self._obs = torch.from_numpy(ds.obs)
        self._action = torch.from_numpy(ds.action)
        self.obs_dim = ds.obs_dim
        self.prev_action = bool(prev_action)

    def __len__(self) -> int:
        return int(self._step.size)

    def get_batch(
        self, indices: Sequence[int] | np.ndarray | torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        """``(obs (B, L, d) float32, mask (B, L) bool, action (B,) int64[, prev_action (B, L)
        int64])`` for window indices."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < -len(self) or idx.max() >= len(self)):
            raise IndexError(f"window index out of range [0, {len(self)})")
        step, t = self._step[idx], self._t[idx]
        mask = window_mask(t, self.length)
        # Global index of each position; padded ones point at the episode's first step and are
        # zeroed below, so no window reads across an episode boundary.
        pos = step[:, None] - (self.length - 1) + np.arange(self.length)[None, :]
        pos = np.where(mask, pos, (step - t)[:, None])
        mask_t = torch.from_numpy(mask)
        obs = self._obs[torch.from_numpy(pos)] * mask_t.unsqueeze(-1)
        out: tuple[torch.Tensor, ...] = (obs, mask_t, self._action[torch.from_numpy(step)])
        if self.prev_action:
            # A position has a previous action iff it is past its episode's first step (padded
            # positions point at that first step); the action is then at pos - 1, same episode.
            has_prev = pos > (step - t)[:, None]
            prev = self._action[torch.from_numpy(np.maximum(pos - 1, 0))]
            out = (*out, torch.where(torch.from_numpy(has_prev), prev, -1))
        return out

    def __getitem__(self, i: int) -> tuple[torch.Tensor, ...]:
        return tuple(x[0] for x in self.get_batch([i]))

    def __getitems__(self, indices: list[int]) -> list[tuple[torch.Tensor, ...]]:
        # DataLoader's batched fetch: one vectorised gather instead of B calls.
        return list(zip(*self.get_batch(indices), strict=True))
