"""Offline reinforcement learning on the encoders' belief: learners that can beat the data.

Behavioural cloning (:func:`kalmanbc.training.train_bc`) is at best as good as the policy that
made the data. These learners use the rewards the datasets carry:

* :mod:`~.cql`: discrete CQL, a double DQN with the conservative penalty;
* :mod:`~.iql`: discrete IQL, an expectile value, a TD-fitted Q and an AWR-extracted policy;
* :mod:`~.fqe`: fitted Q evaluation of any trained policy on held-out episodes, the estimate of
  its online return before it is deployed;

each with an FF, LSTM or DKF encoder of the observation history (any kalmanbc policy, its outputs
read as values), on transitions cut as the policy's training windows or as whole episodes
(:mod:`kalmanbc.data.transitions`). :func:`train_offline` goes from a dataset file to a run
directory that ``kalmanbc evaluate``, ``shift`` and ``monitor`` read as they read a clone's.
"""

from kalmanbc.training.offline_rl.config import (
    ALGOS,
    CQLConfig,
    IQLConfig,
    OfflineRLConfig,
    config_class,
)
from kalmanbc.training.offline_rl.cql import CQL
from kalmanbc.training.offline_rl.iql import IQL
from kalmanbc.training.offline_rl.loop import OfflineResult, fit_offline
from kalmanbc.training.offline_rl.run import (
    check_rl_inputs,
    make_learner,
    resume_offline,
    train_offline,
)

__all__ = [
    "ALGOS",
    "CQL",
    "IQL",
    "CQLConfig",
    "IQLConfig",
    "OfflineRLConfig",
    "OfflineResult",
    "check_rl_inputs",
    "config_class",
    "fit_offline",
    "make_learner",
    "resume_offline",
    "train_offline",
]
