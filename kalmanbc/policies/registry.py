"""The policy registry: ``make_policy(name, obs_dim, n_actions, **hparams)`` and ``load_policy``.

The names are :data:`kalmanbc.core.registry.POLICY_NAMES`; this module maps them to the classes.
"""

from __future__ import annotations

import inspect
import os
from typing import Any

from kalmanbc.core.registry import POLICY_NAMES
from kalmanbc.policies.base import Policy, read_policy_file
from kalmanbc.policies.dkf import DKFPolicy
from kalmanbc.policies.ff import FFPolicy
from kalmanbc.policies.lstm import LSTMPolicy

#: the registered names (:data:`kalmanbc.core.registry.POLICY_NAMES`) and their classes
POLICIES: dict[str, type[Policy]] = {
    cls.kind: cls for cls in (FFPolicy, LSTMPolicy, DKFPolicy) if cls.kind in POLICY_NAMES
}
if tuple(POLICIES) != POLICY_NAMES:  # a class was renamed or a name added without its class
    raise ImportError(f"policy classes {tuple(POLICIES)} do not match the names {POLICY_NAMES}")


def policy_class(name: str) -> type[Policy]:
    """The class registered as ``name`` ("ff", "lstm", "dkf")."""
    try:
        return POLICIES[name]
    except (KeyError, TypeError):
        raise ValueError(f"policy name: expected one of {tuple(POLICIES)}, got {name!r}") from None


def hyperparameters(name: str) -> dict[str, Any]:
    """The hyperparameters of policy ``name`` and their defaults (``inspect.Parameter.empty``
    for none)."""
    sig = inspect.signature(policy_class(name).__init__)
    return {
        k: p.default for k, p in sig.parameters.items() if k not in ("self", "obs_dim", "n_actions")
    }


def make_policy(name: str, obs_dim: int, n_actions: int, **hparams: Any) -> Policy:
    """Build policy ``name`` for observations of dimension ``obs_dim`` and ``n_actions`` actions.

    Unknown hyperparameters are a ValueError listing the accepted ones.
    """
    cls = policy_class(name)
    accepted = hyperparameters(name)
    unknown = sorted(set(hparams) - set(accepted))
    if unknown:
        raise ValueError(
            f"hparams: {name!r} policy does not take {unknown}; it accepts {sorted(accepted)}"
        )
    return cls(obs_dim, n_actions, **hparams)


def load_policy(path: str | os.PathLike[str]) -> Policy:
    """Load any policy file written by ``Policy.save``, dispatching on the stored kind."""
    kind = read_policy_file(path)["kind"]
    if kind not in POLICIES:
        raise ValueError(f"{path}: unknown policy kind {kind!r}; expected one of {tuple(POLICIES)}")
    return POLICIES[kind].load(path)
