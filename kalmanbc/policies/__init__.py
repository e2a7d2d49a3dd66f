"""Behavioural-cloning policies behind one interface: FF, LSTM and DKF.

A layer above :mod:`kalmanbc.core`, the filters and the dynamics.

``make_policy(name, obs_dim, n_actions, **hparams)`` with name "ff", "lstm" or "dkf"; each policy
is a ``torch.nn.Module`` with ``forward(obs (B, L, d), mask (B, L)) -> logits (B, A)``,
streaming ``reset(batch_size)`` / ``step(obs (B, d))``, ``config``, ``save(path)`` and
``load(path)``; :func:`load_policy` loads any kind. :class:`DeployedPolicy` deploys a policy with a
sliding window (default) or streaming, and :class:`VecDeployedPolicy` rolls it out in vectorised
environments (:func:`kalmanbc.data.run_episodes`). :mod:`kalmanbc.policies.base` has the contract.

``PolicyRunner``, ``RunnerPolicy`` and ``DKFWindow`` are the former names of
:class:`DeployedPolicy`, :class:`VecDeployedPolicy` and :class:`FilteredWindow`, kept as aliases
for one release. :func:`dkf_regression_check` checks the DKF against the classical filter, and
:func:`dkf_gaussian_head_check` its Gaussian head (they load filterpy, so they are imported on
first use).
"""

from typing import Any

from kalmanbc.policies.base import Policy, read_policy_file
from kalmanbc.policies.deployment import (
    DeployedPolicy,
    PolicyRunner,
    RunnerPolicy,
    VecDeployedPolicy,
)
from kalmanbc.policies.dkf import DKFPolicy, DKFWindow, FilteredWindow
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
    "DeployedPolicy",
    "FFPolicy",
    "FilteredWindow",
    "LSTMPolicy",
    "Policy",
    "PolicyRunner",
    "RunnerPolicy",
    "VecDeployedPolicy",
    "dkf_gaussian_head_check",
    "dkf_regression_check",
    "hyperparameters",
    "load_policy",
    "make_policy",
    "policy_class",
    "read_policy_file",
]


def __getattr__(name: str) -> Any:
    # filterpy loads only for the regression check, not with every policy import (PEP 562).
    if name == "dkf_regression_check":
        from kalmanbc.policies._regression import dkf_regression_check

        return dkf_regression_check
    if name == "dkf_gaussian_head_check":
        from kalmanbc.policies._regression import dkf_gaussian_head_check

        return dkf_gaussian_head_check
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
