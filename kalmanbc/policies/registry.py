"""The policy registry: ``make_policy(name, obs_dim, n_actions, **hparams)`` and ``load_policy``.

The registry is :data:`kalmanbc.core.registry.REGISTERED`; this module imports the class each
entry names and checks it against the entry (its ``kind`` is the name, it takes the entry's
hyperparameter names), so the two cannot drift apart.
"""

from __future__ import annotations

import importlib
import inspect
import os
from typing import Any

from kalmanbc.core.registry import REGISTERED, PolicyName
from kalmanbc.policies.base import Policy, read_policy_file

__all__ = [
    "POLICIES",
    "hyperparameters",
    "load_policy",
    "make_policy",
    "policy_class",
]


def _registered_class(entry: PolicyName) -> type[Policy]:
    """The class of a registry entry, checked against it (ImportError when they disagree)."""
    module, _, attr = entry.class_path.partition(":")
    cls = getattr(importlib.import_module(module), attr, None)
    if not (isinstance(cls, type) and issubclass(cls, Policy)):
        raise ImportError(f"policy {entry.name!r}: {entry.class_path} is not a Policy class")
    params = inspect.signature(cls.__init__).parameters
    missing = [a for a in (entry.hidden_arg, entry.seq_len_arg) if a not in params]
    if cls.kind != entry.name or missing:
        raise ImportError(
            f"policy {entry.name!r}: {entry.class_path} has kind {cls.kind!r} and lacks the "
            f"arguments {missing} its registry entry names"
        )
    return cls


#: the registered names (:data:`kalmanbc.core.registry.POLICY_NAMES`) and their classes
POLICIES: dict[str, type[Policy]] = {p.name: _registered_class(p) for p in REGISTERED}


def policy_class(name: str) -> type[Policy]:
    """The class registered as ``name`` ("ff", "lstm", "dkf")."""
    try:
        return POLICIES[name]
    except (KeyError, TypeError):
        raise ValueError(f"policy name: expected one of {tuple(POLICIES)}, got {name!r}") from None


def hyperparameters(name: str) -> dict[str, Any]:
    """The hyperparameters of policy ``name`` and their defaults (``inspect.Parameter.empty``
    for none)."""
    return policy_class(name).hyperparameters()


def make_policy(
    name: str,
    obs_dim: int,
    n_actions: int,
    action_space: dict[str, Any] | None = None,
    **hparams: Any,
) -> Policy:
    """Build policy ``name`` for observations of dimension ``obs_dim`` and ``n_actions`` actions.

    ``action_space`` (a Box, ``{"kind": "box", "shape": [k], "low", "high"}``) gives the
    squashed-Gaussian head of continuous actions (:mod:`kalmanbc.policies.gaussian`);
    ``n_actions`` is then ``k``. Unknown hyperparameters are a ValueError listing the accepted
    ones.
    """
    cls = policy_class(name)
    if action_space is not None:
        hparams["action_space"] = action_space
    accepted = {**hyperparameters(name), "action_space": None}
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
