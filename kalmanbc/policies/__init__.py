"""Behavioural-cloning policies behind one interface: FF, LSTM and DKF.

A layer above :mod:`kalmanbc.core`, the filters and the dynamics.

``make_policy(name, obs_dim, n_actions, **hparams)`` with name "ff", "lstm" or "dkf"; each policy
is a ``torch.nn.Module`` with ``forward(obs (B, L, d), mask (B, L)) -> logits (B, A)``,
streaming ``reset(batch_size)`` / ``step(obs (B, d))``, ``config``, ``save(path)`` and
``load(path)``; :func:`load_policy` loads any kind. :class:`PolicyRunner` deploys a policy with a
sliding window (default) or streaming, and :class:`RunnerPolicy` rolls it out in vectorised
environments (:func:`kalmanbc.data.run_episodes`). :mod:`kalmanbc.policies.base` has the contract.
"""

from kalmanbc.policies.base import Policy, read_policy_file
from kalmanbc.policies.deployment import PolicyRunner, RunnerPolicy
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
    "RunnerPolicy",
    "hyperparameters",
    "load_policy",
    "make_policy",
    "policy_class",
    "read_policy_file",
]
