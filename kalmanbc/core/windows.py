"""The window rule, in ONE place, for training windows and deployment alike.

The window of length ``L`` ending at step ``t`` of an episode (``t = 0`` at its first step) holds
the steps ``t - L + 1, ..., t``; positions before the episode's start (step index < 0) are zeros
with mask False. So the first ``L - 1`` steps of every episode are left-padded, the last position
is always real, and a window never crosses an episode boundary.
:class:`kalmanbc.data.WindowDataset` (training) and :class:`kalmanbc.policies.DeployedPolicy`
(deployment) both build their masks with :func:`window_mask`, so training sees exactly what
deployment sees.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch
from torch import Tensor

from kalmanbc.core.checks import check_positive_int

__all__ = [
    "shift_real_steps_first",
    "window_mask",
]

ArrayT = TypeVar("ArrayT", np.ndarray, Tensor)


def window_mask(t: ArrayT, length: int) -> ArrayT:
    """Mask ``(n, L)`` of the windows ending at in-episode steps ``t (n,)``.

    Position ``j`` (0 = oldest) holds step ``t - (L - 1) + j``; it is real (True) iff that step
    index is ``>= 0``. The last position (``j = L - 1``) is real for every ``t >= 0``. ``t`` is a
    numpy array or a tensor; the mask comes back as the same kind (on ``t``'s device).
    """
    length = check_positive_int("length", length)
    if isinstance(t, Tensor):
        if t.dim() != 1 or (t.numel() and int(t.min()) < 0):
            raise ValueError(
                f"t: expected a 1-d tensor of step indices >= 0, got shape {tuple(t.shape)}"
            )
        pos = torch.arange(length, device=t.device)
        return (t.long()[:, None] - (length - 1) + pos[None, :]) >= 0
    t = np.asarray(t, dtype=np.int64)
    if t.ndim != 1 or (t.size and t.min() < 0):
        raise ValueError(f"t: expected a 1-d array of step indices >= 0, got shape {t.shape}")
    return (t[:, None] - (length - 1) + np.arange(length)[None, :]) >= 0


def shift_real_steps_first(x: Tensor, lengths: Tensor) -> Tensor:
    """Move each row's real steps (the last ``lengths[b]`` of L) to the front: ``(B, L, ...)``.

    Row b of the result is ``x[b, L-len:]``, then ``x[b, :L-len]`` (the padding, now at the back):
    a recurrence run over the first ``lengths[b]`` positions then sees only real steps.
    """
    B, L = x.shape[:2]
    pad = (L - lengths).view(B, 1)
    idx = (torch.arange(L, device=x.device).view(1, L) + pad) % L
    return x.gather(1, idx.view(B, L, *([1] * (x.dim() - 2))).expand_as(x))
