"""The feed-forward baseline (thesis Algorithm 12): an MLP on the current observation.

    logits = W_out · ReLU(W_h · … ReLU(W_1 [o_{t-k+1}, …, o_t] + b_1) …) + b_out

Defaults: two hidden layers of 64 ReLU units on the current observation only (``frame_stack=1``).
With ``frame_stack=k`` the input is the last k observations of the window, oldest first, padded
steps zeroed (so an episode's first steps see zeros, exactly as in streaming). The thesis's
Algorithm 12 itself is ``hidden_layers=1``.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from kalmanbc.core.checks import check_positive_int
from kalmanbc.policies.base import Policy

__all__ = [
    "FFPolicy",
]


class FFPolicy(Policy):
    """MLP on the last ``frame_stack`` observations.

    Args:
        obs_dim: d. n_actions: A (the action dimension k with ``action_space``).
        hidden: width of each hidden layer (64).
        hidden_layers: number of hidden ReLU layers (2).
        frame_stack: number of most recent observations fed in (1 = the current one).
        seed: seed of the weight initialisation (the global RNG is not touched).
        action_space: a Box (continuous actions): the squashed-Gaussian head, 2k outputs.
    """

    kind = "ff"

    def __init__(
        self,
        obs_dim: int,
        n_actions: int,
        *,
        hidden: int = 64,
        hidden_layers: int = 2,
        frame_stack: int = 1,
        seed: int = 0,
        action_space: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            obs_dim,
            n_actions,
            action_space=action_space,
            hidden=hidden,
            hidden_layers=hidden_layers,
            frame_stack=frame_stack,
            seed=seed,
        )
        check_positive_int("hidden", hidden)
        check_positive_int("hidden_layers", hidden_layers)
        self.frame_stack = check_positive_int("frame_stack", frame_stack)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            layers: list[nn.Module] = []
            width = obs_dim * frame_stack
            for _ in range(hidden_layers):
                layers += [nn.Linear(width, hidden), nn.ReLU()]
                width = hidden
            layers.append(nn.Linear(width, self.out_dim))
            self.net = nn.Sequential(*layers)

    @property
    def context_length(self) -> int:
        return self.frame_stack

    def forward(self, obs: Tensor, mask: Tensor, prev_action: Tensor | None = None) -> Tensor:
        """Logits (B, A) from the last ``frame_stack`` steps of obs (B, L, d), mask (B, L)."""
        obs, mask, _ = self.check_window(obs, mask, prev_action)
        k = self.frame_stack
        frames = obs[:, -k:] * mask[:, -k:, None].to(obs.dtype)
        if frames.shape[1] < k:  # a window shorter than the stack: the missing steps are padding
            frames = nn.functional.pad(frames, (0, 0, k - frames.shape[1], 0))
        return self.net(frames.reshape(obs.shape[0], -1))

    def head_module(self) -> nn.Module:
        return self.net[-1]

    def replace_head(self, module: nn.Module) -> None:
        self.net[-1] = module

    def initial_state(self, batch_size: int) -> dict[str, Any]:
        return {
            "frames": torch.zeros(
                batch_size,
                self.frame_stack,
                self.obs_dim,
                dtype=self._dtype(),
                device=self._device(),
            )
        }

    def step(self, obs: Tensor, prev_action: Tensor | None = None) -> Tensor:
        obs = self.check_step(obs, prev_action)
        assert self._state is not None
        frames = torch.cat([self._state["frames"][:, 1:], obs[:, None]], dim=1)
        self._state["frames"] = frames
        self._state["steps"] = self._state["steps"] + 1
        return self.net(frames.reshape(obs.shape[0], -1))
