"""Deep-Q-learning experts: training with stable-baselines3, shipping and loading without it.

An expert is the greedy policy of a Q-network, ``a_t = argmax_a Q(s_t, a)``, acting on the TRUE
state ``s_t`` of the environment (never on a masked or noisy observation). Training uses
stable-baselines3's DQN with the rl-baselines3-zoo hyperparameters; what ships in
``kalmanbc/experts/`` is only the Q-network's ``state_dict`` (a :class:`QNetwork`, a plain torch
MLP) and a manifest JSON, so loading an expert needs neither stable-baselines3 nor its pickles.

The epsilon-greedy version ``a_t = argmax_a Q(s_t, a)`` with probability ``1 - epsilon`` and a
uniformly random action otherwise gives medium-quality data (the thesis's Acrobot data was
sub-optimal: -172.88 per episode).

Any other policy can be the expert too (:class:`PolicyExpert`, built by :func:`resolve_expert`):
a function ``f(s (n, d)) -> actions (n,)`` of the true states, or an object with the
:class:`kalmanbc.data.rollout.VecPolicy` protocol, given as itself or as ``"module:attr"``.

* :mod:`~kalmanbc.data.experts.zoo`: the rl-baselines3-zoo hyperparameters and the aliases.
* :mod:`~kalmanbc.data.experts.qnetwork`: :class:`QNetwork`, :class:`Expert` and their files.
* :mod:`~kalmanbc.data.experts.resolve`: :class:`PolicyExpert` and :func:`resolve_expert`.
* :mod:`~kalmanbc.data.experts.gaussian`: continuous actions: SAC's actor, its files and
  training (the mean action ``tanh(mu(s))`` scaled to the Box bounds).
* :mod:`~kalmanbc.data.experts.train`: SB3 training, until solved (:func:`train_until_solved`)
  or to a chosen sub-optimal return (:func:`train_to_target`).

The names below are re-exported from those submodules.
"""

from kalmanbc.data.experts.gaussian import (
    ZOO_SAC_HYPERPARAMS,
    GaussianActor,
    GaussianExpert,
    load_gaussian_expert,
    train_sac_expert,
)
from kalmanbc.data.experts.qnetwork import (
    EXPERTS_DIR,
    Expert,
    QNetwork,
    expert_file_stem,
    expert_paths,
    load_expert,
    load_qnetwork,
    save_qnetwork,
)
from kalmanbc.data.experts.resolve import PolicyExpert, import_object, resolve_expert
from kalmanbc.data.experts.train import (
    EXTRA_MESSAGE,
    USER_EXPERTS_DIR,
    TargetResult,
    TrainResult,
    library_versions,
    require_stable_baselines3,
    train_dqn,
    train_to_target,
    train_until_solved,
)
from kalmanbc.data.experts.zoo import (
    EXPERT_ALIASES,
    ZOO_DQN_HYPERPARAMS,
    dqn_hyperparams,
    expert_env_id,
    zoo_hyperparams,
)

__all__ = [
    "EXPERTS_DIR",
    "EXPERT_ALIASES",
    "EXTRA_MESSAGE",
    "USER_EXPERTS_DIR",
    "ZOO_DQN_HYPERPARAMS",
    "ZOO_SAC_HYPERPARAMS",
    "Expert",
    "GaussianActor",
    "GaussianExpert",
    "PolicyExpert",
    "QNetwork",
    "TargetResult",
    "TrainResult",
    "dqn_hyperparams",
    "expert_env_id",
    "expert_file_stem",
    "expert_paths",
    "import_object",
    "library_versions",
    "load_expert",
    "load_gaussian_expert",
    "load_qnetwork",
    "require_stable_baselines3",
    "resolve_expert",
    "save_qnetwork",
    "train_dqn",
    "train_sac_expert",
    "train_to_target",
    "train_until_solved",
    "zoo_hyperparams",
]
