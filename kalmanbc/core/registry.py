"""The policy names, spelled once, with what each policy calls the common hyperparameters.

The classes themselves live in :mod:`kalmanbc.policies` (a layer above), whose registry maps
exactly these names to them; the CLI's choices, the training front end and the reproduction all
read the names from here.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PolicyName:
    """One registered policy: ``name`` (files, CLI), ``display`` (tables), and its own names of
    the common hyperparameters ``hidden`` (width or latent size) and ``seq_len`` (context)."""

    name: str
    display: str
    hidden_arg: str
    seq_len_arg: str


REGISTERED: tuple[PolicyName, ...] = (
    PolicyName("ff", "FF", hidden_arg="hidden", seq_len_arg="frame_stack"),
    PolicyName("lstm", "LSTM", hidden_arg="hidden", seq_len_arg="window"),
    PolicyName("dkf", "DKF", hidden_arg="latent_dim", seq_len_arg="window"),
)

#: ``("ff", "lstm", "dkf")``
POLICY_NAMES: tuple[str, ...] = tuple(p.name for p in REGISTERED)
#: ``{"ff": "FF", ...}``, for tables and plots
DISPLAY_NAMES: dict[str, str] = {p.name: p.display for p in REGISTERED}
#: the policy's own name of the common ``hidden`` hyperparameter
HIDDEN_ARG: dict[str, str] = {p.name: p.hidden_arg for p in REGISTERED}
#: the policy's own name of the common ``seq_len`` hyperparameter
SEQ_LEN_ARG: dict[str, str] = {p.name: p.seq_len_arg for p in REGISTERED}
