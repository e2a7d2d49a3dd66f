"""The interface every policy implements, window checks, and the policy file format.

A policy is a ``torch.nn.Module`` mapping a window of observations to action logits::

    forward(obs (B, L, d) float, mask (B, L) bool, prev_action (B, L) int64 | None) -> (B, A)

or, for a Box action space of ``k`` dimensions (``action_space`` given: continuous actions), to
the ``2k`` parameters of its squashed-Gaussian head, ``(B, 2k)`` = mean and log-std
(:mod:`kalmanbc.policies.gaussian`; :meth:`Policy.actions` turns either into actions).

``mask`` is True at real steps; padding is at the FRONT only (a window from the first L-1 steps
of an episode is left-padded) and the last step is always real. ``prev_action[:, k]`` is the
action taken just before observation k (-1 where there is none: the first step of an episode,
and padding); only policies with ``uses_prev_action`` read it.

Streaming (deployment, O(1) per step): ``reset(batch_size)``, then ``step(obs (B, d),
prev_action (B,) | None) -> (B, A)`` once per environment step; ``reset_where(done (B,))``
restarts chosen environments. Streaming the first k ≤ L steps of an episode gives the same logits
as ``forward`` on the left-padded window of those k steps: padded steps leave the recurrent
state untouched.

Files: ``save(path)`` writes, atomically (:func:`kalmanbc._io.save_torch`), a torch file holding
``{"format": "kalmanbc.policy", "format_version", "kind", "config", "state_dict",
"kalmanbc_version", "torch_version", "metadata", "payload_sha256"}``; ``Policy.load(path)`` (on the
right class) or :func:`kalmanbc.policies.load_policy` reads it back, verified (the zip's CRC and
the payload's sha256, :func:`kalmanbc._io.load_torch`), and raises ``ValueError`` naming the file
on a damaged file or a file of another kind.
"""

from __future__ import annotations

import inspect
import os
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

import kalmanbc
from kalmanbc._io import load_torch, save_torch
from kalmanbc.core.checks import check_positive_int
from kalmanbc.policies.gaussian import SquashedGaussian, check_box

__all__ = [
    "FILE_FORMAT",
    "FILE_FORMAT_VERSION",
    "Policy",
    "read_policy_file",
]

FILE_FORMAT = "kalmanbc.policy"
FILE_FORMAT_VERSION = 1


class Policy(nn.Module):
    """Base class: config bookkeeping, window checks, streaming state, save/load."""

    kind: ClassVar[str] = ""
    uses_prev_action: bool = False
    #: every subclass with a ``kind``, filled as the classes are defined (so that
    #: :meth:`load` dispatches on a file's kind without importing the registry above it)
    _kinds: ClassVar[dict[str, type[Policy]]] = {}

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.kind:
            Policy._kinds[cls.kind] = cls

    def __init__(
        self,
        obs_dim: int,
        n_actions: int,
        action_space: dict[str, Any] | None = None,
        **config: Any,
    ) -> None:
        super().__init__()
        self.obs_dim = check_positive_int("obs_dim", obs_dim)
        self.n_actions = check_positive_int("n_actions", n_actions)
        #: the squashed-Gaussian head of a Box action space, None for discrete actions
        self.gaussian: SquashedGaussian | None = None
        if action_space is not None:
            self.gaussian = SquashedGaussian(action_space)
            if self.gaussian.k != n_actions:
                raise ValueError(
                    f"n_actions: with a Box action space it is the action dimension "
                    f"{self.gaussian.k}, got {n_actions}"
                )
            config = {"action_space": check_box(action_space), **config}
        elif n_actions < 2:
            raise ValueError(f"n_actions: expected at least 2 discrete actions, got {n_actions}")
        self._config: dict[str, Any] = {"obs_dim": obs_dim, "n_actions": n_actions, **config}
        self._state: dict[str, Tensor] | None = None
        self.metadata: dict[str, Any] = {}

    # ------------------------------------------------------------------ properties
    @classmethod
    def hyperparameters(cls) -> dict[str, Any]:
        """The constructor's keyword arguments and their defaults (``inspect.Parameter.empty``
        for none), beyond ``obs_dim`` and ``n_actions``."""
        sig = inspect.signature(cls.__init__)
        return {
            k: p.default
            for k, p in sig.parameters.items()
            if k not in ("self", "obs_dim", "n_actions", "action_space")
            and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
        }

    @property
    def config(self) -> dict[str, Any]:
        """The constructor's arguments (JSON-able): ``type(self)(**config)`` rebuilds it."""
        return dict(self._config)

    @property
    def continuous(self) -> bool:
        """Whether the actions are continuous (the squashed-Gaussian head)."""
        return self.gaussian is not None

    @property
    def out_dim(self) -> int:
        """The last layer's width: ``n_actions`` logits, or ``2k`` (mean and log-std) for a
        Box of ``k`` dimensions."""
        return self.n_actions if self.gaussian is None else self.gaussian.out_dim

    def actions(
        self, out: Tensor, sample: bool = False, generator: torch.Generator | None = None
    ) -> Tensor:
        """The actions of outputs ``out (..., out_dim)``: the greedy ``argmax`` (discrete,
        int64 ``(...,)``) or the squashed mean (continuous, ``(..., k)``); with ``sample`` a draw
        from the Gaussian (``generator`` seeds it; continuous only)."""
        if self.gaussian is None:
            if sample:
                raise ValueError("sample: drawing actions is for continuous policies")
            return out.argmax(-1)
        return self.gaussian.sample(out, generator) if sample else self.gaussian.mean_action(out)

    @property
    def context_length(self) -> int:
        """The window length L the policy is meant to see (the training context)."""
        raise NotImplementedError

    def _dtype(self) -> torch.dtype:
        return next(self.parameters()).dtype

    def _device(self) -> torch.device:
        return next(self.parameters()).device

    # ------------------------------------------------------------------ the head
    def head_module(self) -> nn.Module:
        """The last layer(s), from the features to the outputs: everything below it is the
        encoder (the belief a learner may keep fixed, :mod:`kalmanbc.training.offline_rl`).
        Its input is what the policy acts on, its output the logits (or values)."""
        return self.head

    def replace_head(self, module: nn.Module) -> None:
        """Put ``module`` in the head's place (``nn.Identity()`` makes the policy output its
        features)."""
        self.head = module

    # ------------------------------------------------------------------ input checks
    def check_window(
        self, obs: Tensor, mask: Tensor, prev_action: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """Validate a window batch against the contract; return obs in the policy's dtype.

        Raises ValueError naming the argument, the expected and the given shape or value.
        """
        if not isinstance(obs, Tensor) or obs.dim() != 3 or obs.shape[-1] != self.obs_dim:
            got = tuple(obs.shape) if isinstance(obs, Tensor) else type(obs).__name__
            raise ValueError(f"obs: expected a tensor shaped (B, L, {self.obs_dim}), got {got}")
        if not obs.is_floating_point():
            raise ValueError(f"obs: expected a floating-point tensor, got dtype {obs.dtype}")
        B, L = obs.shape[:2]
        if B < 1 or L < 1:
            raise ValueError(f"obs: expected B >= 1 and L >= 1, got shape {tuple(obs.shape)}")
        if not isinstance(mask, Tensor) or mask.shape != (B, L) or mask.dtype != torch.bool:
            got = (
                f"{tuple(mask.shape)} {mask.dtype}"
                if isinstance(mask, Tensor)
                else type(mask).__name__
            )
            raise ValueError(f"mask: expected a bool tensor shaped ({B}, {L}), got {got}")
        if not bool(mask[:, -1].all()):
            raise ValueError(
                "mask: expected the last step of every window to be real (True), "
                f"got False in {int((~mask[:, -1]).sum())} window(s)"
            )
        if L > 1 and not bool((mask[:, 1:] >= mask[:, :-1]).all()):
            raise ValueError(
                "mask: expected padding at the front only (False...False True...True)"
                ", got a False after a True"
            )
        if prev_action is not None:
            if (
                not isinstance(prev_action, Tensor)
                or prev_action.shape != (B, L)
                or prev_action.dtype != torch.int64
            ):
                got = (
                    f"{tuple(prev_action.shape)} {prev_action.dtype}"
                    if isinstance(prev_action, Tensor)
                    else type(prev_action).__name__
                )
                raise ValueError(
                    f"prev_action: expected an int64 tensor shaped ({B}, {L}), got {got}"
                )
            self._check_action_values(prev_action)
        elif self.uses_prev_action:
            raise ValueError(
                "prev_action: this policy uses the previous action (control input); "
                f"expected an int64 tensor shaped ({B}, {L}), got None"
            )
        if not torch.isfinite(obs).all():
            raise ValueError("obs: expected finite values, got NaN or inf")
        return obs.to(self._dtype()), mask, prev_action

    def check_step(self, obs: Tensor, prev_action: Tensor | None = None) -> Tensor:
        """Validate one streaming step; return obs in the policy's dtype."""
        if self._state is None:
            raise ValueError("step: call reset(batch_size) before the first step")
        B = self._batch_size
        if not isinstance(obs, Tensor) or obs.shape != (B, self.obs_dim):
            got = tuple(obs.shape) if isinstance(obs, Tensor) else type(obs).__name__
            raise ValueError(
                f"obs: expected a tensor shaped ({B}, {self.obs_dim}) (the batch "
                f"size given to reset), got {got}"
            )
        if not obs.is_floating_point() or not bool(torch.isfinite(obs).all()):
            raise ValueError("obs: expected finite floating-point values")
        if prev_action is not None:
            if (
                not isinstance(prev_action, Tensor)
                or prev_action.shape != (B,)
                or prev_action.dtype != torch.int64
            ):
                got = (
                    f"{tuple(prev_action.shape)} {prev_action.dtype}"
                    if isinstance(prev_action, Tensor)
                    else type(prev_action).__name__
                )
                raise ValueError(f"prev_action: expected an int64 tensor shaped ({B},), got {got}")
            self._check_action_values(prev_action)
        elif self.uses_prev_action:
            raise ValueError(
                "prev_action: this policy uses the previous action (control input); "
                f"expected an int64 tensor shaped ({B},) (-1 for none), got None"
            )
        return obs.to(self._dtype())

    def _check_action_values(self, a: Tensor) -> None:
        if a.numel() and (int(a.min()) < -1 or int(a.max()) >= self.n_actions):
            raise ValueError(
                f"prev_action: expected values in [-1, {self.n_actions - 1}] "
                f"(-1 = none), got range [{int(a.min())}, {int(a.max())}]"
            )

    # ------------------------------------------------------------------ streaming
    def initial_state(self, batch_size: int) -> dict[str, Tensor]:
        """The streaming state of ``batch_size`` fresh episodes; every tensor is batch-first."""
        raise NotImplementedError

    @property
    def _batch_size(self) -> int:
        assert self._state is not None
        return self._state["steps"].shape[0]

    def reset(self, batch_size: int) -> None:
        """Start ``batch_size`` new episodes for :meth:`step`."""
        check_positive_int("batch_size", batch_size)
        state = self.initial_state(batch_size)
        state["steps"] = torch.zeros(batch_size, dtype=torch.long, device=self._device())
        self._state = state

    def reset_where(self, done: Tensor) -> None:
        """Restart the episodes where ``done`` (B,) bool is True; the others keep their state."""
        if self._state is None:
            raise ValueError("reset_where: call reset(batch_size) first")
        B = self._batch_size
        if not isinstance(done, Tensor) or done.shape != (B,) or done.dtype != torch.bool:
            got = (
                f"{tuple(done.shape)} {done.dtype}"
                if isinstance(done, Tensor)
                else type(done).__name__
            )
            raise ValueError(f"done: expected a bool tensor shaped ({B},), got {got}")
        fresh = self.initial_state(B)
        fresh["steps"] = torch.zeros_like(self._state["steps"])
        for key, value in self._state.items():
            d = done.view(B, *([1] * (value.dim() - 1)))
            self._state[key] = torch.where(d, fresh[key], value)

    def step(self, obs: Tensor, prev_action: Tensor | None = None) -> Tensor:
        """Logits (B, A) for the next observation of each episode; O(1) per step."""
        raise NotImplementedError

    def forward_sequence(
        self,
        obs: Tensor,
        prev_action: Tensor | None = None,
        state: dict[str, Tensor] | None = None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Stream T steps at once: ``(logits (B, T, A), state after step T)``, differentiable.

        ``obs (B, T, d)``, ``prev_action (B, T)`` (with a control input), ``state`` a streaming
        state (default: B fresh episodes). Equal to ``T`` calls of :meth:`step` from ``state``;
        the trainer detaches the returned state between chunks (truncated backpropagation through
        time). This default runs :meth:`step` in a loop; recurrent policies override it with one
        call over the sequence. It leaves the policy's own streaming state untouched.
        """
        B, T = self._check_sequence(obs, prev_action)
        saved = self._state
        try:
            if state is None:
                self.reset(B)
            else:
                self._state = dict(state)
            out = [
                self.step(obs[:, j], None if prev_action is None else prev_action[:, j])
                for j in range(T)
            ]
            new_state = dict(self._state)  # type: ignore[arg-type]
        finally:
            self._state = saved
        return torch.stack(out, 1), new_state

    def forward_sequence_aux(
        self,
        obs: Tensor,
        prev_action: Tensor | None = None,
        state: dict[str, Tensor] | None = None,
    ) -> tuple[Tensor, dict[str, Tensor], Tensor | None]:
        """:meth:`forward_sequence` and a per-step auxiliary training loss ``(B, T)`` that the
        trainer adds to the cross-entropy at real steps (None: none, this default)."""
        return (*self.forward_sequence(obs, prev_action, state), None)

    def _check_sequence(self, obs: Tensor, prev_action: Tensor | None) -> tuple[int, int]:
        """Check a sequence batch (the window contract with every step real); return (B, T)."""
        if not isinstance(obs, Tensor) or obs.dim() != 3:
            got = tuple(obs.shape) if isinstance(obs, Tensor) else type(obs).__name__
            raise ValueError(f"obs: expected a tensor shaped (B, T, {self.obs_dim}), got {got}")
        B, T = obs.shape[:2]
        self.check_window(obs, torch.ones(B, T, dtype=torch.bool, device=obs.device), prev_action)
        return B, T

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike[str], metadata: dict[str, Any] | None = None) -> None:
        """Write the policy (kind, hyperparameters, weights, library version) atomically.

        ``metadata`` (JSON-like: dicts, lists, str, numbers, bool, None) is stored alongside and
        comes back as ``policy.metadata``.
        """
        blob = {
            "format": FILE_FORMAT,
            "format_version": FILE_FORMAT_VERSION,
            "kind": self.kind,
            "config": self.config,
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
            "kalmanbc_version": kalmanbc.__version__,
            "torch_version": str(torch.__version__),
            "metadata": dict(metadata if metadata is not None else self.metadata),
        }
        save_torch(path, blob)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Policy:
        """Read a file written by :meth:`save`; ValueError if it is corrupted or of another kind."""
        blob = read_policy_file(path)
        if cls.kind and blob["kind"] != cls.kind:
            raise ValueError(
                f"{path}: expected a policy file of kind {cls.kind!r}, got kind {blob['kind']!r}"
            )
        klass = cls if cls.kind else Policy._kinds.get(blob["kind"])
        if klass is None:
            raise ValueError(
                f"{path}: unknown policy kind {blob['kind']!r}; expected one of "
                f"{tuple(Policy._kinds)}"
            )
        try:
            policy = klass(**blob["config"])
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"{path}: the stored hyperparameters do not build a {blob['kind']!r} policy: {exc}"
            ) from None
        try:
            policy.load_state_dict(blob["state_dict"])
        except (RuntimeError, KeyError) as exc:
            raise ValueError(
                f"{path}: the stored weights do not fit a {blob['kind']!r} policy "
                f"with these hyperparameters: {exc}"
            ) from None
        policy.metadata = dict(blob.get("metadata") or {})
        policy.metadata.setdefault("kalmanbc_version", blob["kalmanbc_version"])
        return policy


def read_policy_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The checked contents of a policy file (no module is built); ValueError if unreadable."""
    blob = load_torch(path, "kalmanbc policy")
    if blob.get("format") != FILE_FORMAT:
        raise ValueError(
            f"{path}: not a kalmanbc policy file (expected format {FILE_FORMAT!r}, "
            f"got {blob.get('format') if isinstance(blob, dict) else type(blob)!r})"
        )
    if blob.get("format_version") != FILE_FORMAT_VERSION:
        raise ValueError(
            f"{path}: expected policy file format version {FILE_FORMAT_VERSION}, "
            f"got {blob.get('format_version')!r}"
        )
    missing = [k for k in ("kind", "config", "state_dict", "kalmanbc_version") if k not in blob]
    if missing:
        raise ValueError(f"{path}: policy file lacks the entries {missing}")
    if not isinstance(blob["config"], dict) or not isinstance(blob["state_dict"], dict):
        raise ValueError(f"{path}: policy file has a malformed config or state_dict")
    return blob
