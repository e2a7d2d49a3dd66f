"""The policy registry, once: each policy's name, display name, class and what it calls the
common hyperparameters.

The classes live in :mod:`kalmanbc.policies` (a layer above), so an entry names its class by
``"module:Class"``; :mod:`kalmanbc.policies.registry` imports exactly these classes and checks
them against their entries (kind, hyperparameter names). The CLI's choices, the training front
end and the reproduction read the names from here without importing torch.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "DISPLAY_NAMES",
    "HIDDEN_ARG",
    "POLICY_NAMES",
    "REGISTERED",
    "SEQ_LEN_ARG",
    "PolicyName",
]


@dataclass(frozen=True)
class PolicyName:
    """One registered policy: ``name`` (files, CLI; the class's ``kind``), ``display``
    (tables), ``class_path`` (``"module:Class"``), and its own names of the common
    hyperparameters ``hidden`` (width or latent size) and ``seq_len`` (context)."""

    name: str
    display: str
    class_path: str
    hidden_arg: str
    seq_len_arg: str


REGISTERED: tuple[PolicyName, ...] = (
    PolicyName("ff", "FF", "kalmanbc.policies.ff:FFPolicy", "hidden", "frame_stack"),
    PolicyName("lstm", "LSTM", "kalmanbc.policies.lstm:LSTMPolicy", "hidden", "window"),
    PolicyName("dkf", "DKF", "kalmanbc.policies.dkf:DKFPolicy", "latent_dim", "window"),
)

#: ``("ff", "lstm", "dkf")``
POLICY_NAMES: tuple[str, ...] = tuple(p.name for p in REGISTERED)
#: ``{"ff": "FF", ...}``, for tables and plots
DISPLAY_NAMES: dict[str, str] = {p.name: p.display for p in REGISTERED}
#: the policy's own name of the common ``hidden`` hyperparameter
HIDDEN_ARG: dict[str, str] = {p.name: p.hidden_arg for p in REGISTERED}
#: the policy's own name of the common ``seq_len`` hyperparameter
SEQ_LEN_ARG: dict[str, str] = {p.name: p.seq_len_arg for p in REGISTERED}
