"""Behavioural-cloning policies behind one interface (layer 3): FF, LSTM and DKF.

``make_policy(name, obs_dim, n_actions, **hparams)`` with name "ff", "lstm" or "dkf"; each policy
is a ``torch.nn.Module`` with ``forward(obs (B, L, d), mask (B, L)) -> logits (B, A)``,
streaming ``reset(batch_size)`` / ``step(obs (B, d))``, ``config``, ``save(path)`` and
``load(path)``; :func:`load_policy` loads any kind. :class:`PolicyRunner` deploys a policy with a
sliding window (default) or streaming. See :mod:`kalmanbc.policies.base` for the contract.
"""

from kalmanbc.policies.base import Policy, read_policy_file
from kalmanbc.policies.deployment import PolicyRunner
from kalmanbc.policies.dkf import DKFPolicy, DKFWindow
from kalmanbc.policies.ff import FFPolicy
from kalmanbc.policies.lstm import LSTMPolicy
from kalmanbc.policies.registry import (
    POLICIES,
    hyperparameters,
    load_policy,
    make_policy,
    policy_class,
)

__all__ = [
    "POLICIES",
    "DKFPolicy",
    "DKFWindow",
    "FFPolicy",
    "LSTMPolicy",
    "Policy",
    "PolicyRunner",
    "hyperparameters",
    "load_policy",
    "make_policy",
    "policy_class",
    "read_policy_file",
]
