"""The LSTM baseline (thesis Algorithm 13): an LSTM encoder over the window, last output → linear.

    (h_k, c_k) = LSTM(o_k, (h_{k-1}, c_{k-1})),  (h_0, c_0) = 0,   logits = W h_L + b

Padded (mask False) steps keep (h, c) unchanged: the recurrence starts from zeros at the first
real step of the window. Since padding is at the front, each window is shifted so that its real
steps come first and the batch is run as a packed sequence, one LSTM call over the whole batch.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn
from torch.nn.utils.rnn import pack_padded_sequence

from kalmanbc.core.checks import check_positive_int
from kalmanbc.core.windows import shift_real_steps_first
from kalmanbc.policies.base import Policy

__all__ = [
    "LSTMPolicy",
]


class LSTMPolicy(Policy):
    """LSTM encoder + linear head.

    Args:
        obs_dim: d. n_actions: A.
        hidden: LSTM hidden size ("hidden nodes"; the thesis selected 16).
        num_layers: stacked LSTM layers.
        window: the training context L (used by deployment's sliding window; the thesis's
            LSTM used 4).
        seed: seed of the weight initialisation.
        action_space: a Box (continuous actions): the squashed-Gaussian head, 2k outputs.
    """

    kind = "lstm"

    def __init__(
        self,
        obs_dim: int,
        n_actions: int,
        *,
        hidden: int = 16,
        num_layers: int = 1,
        window: int = 16,
        seed: int = 0,
        action_space: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            obs_dim,
            n_actions,
            action_space=action_space,
            hidden=hidden,
            num_layers=num_layers,
            window=window,
            seed=seed,
        )
        self.hidden = check_positive_int("hidden", hidden)
        self.num_layers = check_positive_int("num_layers", num_layers)
        self.window = check_positive_int("window", window)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.encoder = nn.LSTM(obs_dim, hidden, num_layers, batch_first=True)
            self.head = nn.Linear(hidden, self.out_dim)

    @property
    def context_length(self) -> int:
        return self.window

    def forward(self, obs: Tensor, mask: Tensor, prev_action: Tensor | None = None) -> Tensor:
        """Logits (B, A) from obs (B, L, d) and mask (B, L) (front padding)."""
        return self.head(self.encode(obs, mask, prev_action))

    def encode(self, obs: Tensor, mask: Tensor, prev_action: Tensor | None = None) -> Tensor:
        """The last hidden state h_L (B, hidden) of each window, which the head reads."""
        obs, mask, _ = self.check_window(obs, mask, prev_action)
        if bool(mask.all()):
            out, _ = self.encoder(obs)
            return out[:, -1]
        lengths = mask.sum(1)
        packed = pack_padded_sequence(
            shift_real_steps_first(obs, lengths),
            lengths.cpu(),
            batch_first=True,
            enforce_sorted=False,
        )
        _, (h_n, _) = self.encoder(packed)  # h_n is returned in the original batch order
        return h_n[-1]

    def initial_state(self, batch_size: int) -> dict[str, Tensor]:
        z = torch.zeros(
            batch_size, self.num_layers, self.hidden, dtype=self._dtype(), device=self._device()
        )
        return {"h": z, "c": z.clone()}

    def forward_sequence(
        self,
        obs: Tensor,
        prev_action: Tensor | None = None,
        state: dict[str, Tensor] | None = None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """T streaming steps in one LSTM call: ``(logits (B, T, A), state after step T)``."""
        out, new_state = self.encode_sequence(obs, prev_action, state)
        return self.head(out), new_state

    def encode_sequence(
        self,
        obs: Tensor,
        prev_action: Tensor | None = None,
        state: dict[str, Tensor] | None = None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """The hidden states ``h_1..h_T (B, T, hidden)`` from ``state`` (default: zeros), and
        the state after step T."""
        B, T = self._check_sequence(obs, prev_action)
        if state is None:
            state = self.initial_state(B)
            state["steps"] = torch.zeros(B, dtype=torch.long, device=obs.device)
        h0 = state["h"].transpose(0, 1).contiguous()
        c0 = state["c"].transpose(0, 1).contiguous()
        out, (h, c) = self.encoder(obs.to(self._dtype()), (h0, c0))
        return out, {"h": h.transpose(0, 1), "c": c.transpose(0, 1), "steps": state["steps"] + T}

    def step(self, obs: Tensor, prev_action: Tensor | None = None) -> Tensor:
        obs = self.check_step(obs, prev_action)
        assert self._state is not None
        h0 = self._state["h"].transpose(0, 1).contiguous()
        c0 = self._state["c"].transpose(0, 1).contiguous()
        out, (h, c) = self.encoder(obs[:, None], (h0, c0))
        self._state["h"] = h.transpose(0, 1)
        self._state["c"] = c.transpose(0, 1)
        self._state["steps"] = self._state["steps"] + 1
        return self.head(out[:, -1])
