"""rl-baselines3-zoo's DQN hyperparameters, the experts' aliases, and zoo entries read as
kalmanbc's DQN arguments (:func:`dqn_hyperparams`)."""

from __future__ import annotations

import ast
import numbers
from collections.abc import Mapping
from typing import Any

__all__ = [
    "EXPERT_ALIASES",
    "ZOO_DQN_HYPERPARAMS",
    "dqn_hyperparams",
    "expert_env_id",
    "zoo_hyperparams",
]


# rl-baselines3-zoo's entry for Acrobot-v1, and the same values for LunarLander-v2.
_ZOO_ACROBOT_LUNARLANDER: dict[str, Any] = {
    "n_timesteps": 100_000,
    "learning_rate": 6.3e-4,
    "batch_size": 128,
    "buffer_size": 50_000,
    "learning_starts": 0,
    "gamma": 0.99,
    "target_update_interval": 250,
    "train_freq": 4,
    "gradient_steps": -1,
    "exploration_fraction": 0.12,
    "exploration_final_eps": 0.1,
    "net_arch": [256, 256],
}

#: rl-baselines3-zoo ``hyperparams/dqn.yml`` (DLR-RM/rl-baselines3-zoo), entries for DQN.
ZOO_DQN_HYPERPARAMS: dict[str, dict[str, Any]] = {
    "CartPole-v1": {
        "n_timesteps": 50_000,
        "learning_rate": 2.3e-3,
        "batch_size": 64,
        "buffer_size": 100_000,
        "learning_starts": 1000,
        "gamma": 0.99,
        "target_update_interval": 10,
        "train_freq": 256,
        "gradient_steps": 128,
        "exploration_fraction": 0.16,
        "exploration_final_eps": 0.04,
        "net_arch": [256, 256],
    },
    # The zoo tunes Acrobot-v1 and LunarLander-v2 to one set of values; LunarLander-v3 is v2 with
    # v2's bugs fixed.
    "Acrobot-v1": _ZOO_ACROBOT_LUNARLANDER,
    "LunarLander-v3": _ZOO_ACROBOT_LUNARLANDER,
}

#: Environments served by another environment's expert: CartPole-v0 has the same dynamics as
#: CartPole-v1 with a 200-step limit, so the v1 expert (balancing for 500 steps) serves both.
EXPERT_ALIASES: dict[str, str] = {"CartPole-v0": "CartPole-v1"}


def expert_env_id(env_id: str) -> str:
    """The environment whose expert serves ``env_id`` (itself unless aliased)."""
    return EXPERT_ALIASES.get(env_id, env_id)


def zoo_hyperparams(env_id: str) -> dict[str, Any]:
    """A copy of the zoo's DQN hyperparameters for ``env_id`` (or its alias)."""
    key = expert_env_id(env_id)
    if key not in ZOO_DQN_HYPERPARAMS:
        raise ValueError(
            f"env_id: no rl-baselines3-zoo DQN hyperparameters for {env_id!r}; "
            f"known: {sorted(ZOO_DQN_HYPERPARAMS)}"
        )
    hp = dict(ZOO_DQN_HYPERPARAMS[key])
    hp["net_arch"] = list(hp["net_arch"])
    return hp


# Zoo keys that configure what kalmanbc fixes itself (one environment, no wrappers, no
# normalisation), and DQN arguments that train_dqn sets.
_ZOO_UNSUPPORTED = ("env_wrapper", "normalize", "normalize_kwargs", "frame_stack", "callback",
                    "vec_env_wrapper", "env_kwargs")  # fmt: skip
_SET_BY_KALMANBC = ("env", "seed", "verbose", "device", "tensorboard_log", "_init_setup_model")


def dqn_hyperparams(hyperparams: Mapping[str, Any]) -> dict[str, Any]:
    """An rl-baselines3-zoo DQN entry, as ``hyperparams/dqn.yml`` writes it, in kalmanbc's form
    ``{"n_timesteps": int, "net_arch": [...], <other DQN arguments>}``.

    Accepted as the zoo writes them: ``policy: MlpPolicy`` (the only policy a Q-network file can
    hold), ``policy_kwargs`` as a dict or as the zoo's string ``"dict(net_arch=[256, 256])"``,
    ``n_timesteps: 5e4`` (a float), ``n_envs: 1``. Anything kalmanbc cannot honour (another
    policy, wrappers, normalisation, ``policy_kwargs`` other than ``net_arch``, schedule strings
    such as ``lin_1e-3``) is a ``ValueError`` naming the key, before any training.
    """
    if not isinstance(hyperparams, Mapping):
        raise ValueError(
            f"hyperparams must be a mapping of DQN arguments, got {type(hyperparams).__name__}"
        )
    hp = dict(hyperparams)
    policy = hp.pop("policy", "MlpPolicy")
    if policy != "MlpPolicy":
        raise ValueError(f"hyperparams['policy']: kalmanbc trains 'MlpPolicy', got {policy!r}")
    kwargs = hp.pop("policy_kwargs", None)
    if isinstance(kwargs, str):
        kwargs = _parse_zoo_dict(kwargs)
    if kwargs is not None:
        if not isinstance(kwargs, Mapping):
            raise ValueError(
                f"hyperparams['policy_kwargs'] must be a dict, got {type(kwargs).__name__}"
            )
        other = sorted(set(kwargs) - {"net_arch"})
        if other:
            raise ValueError(
                f"hyperparams['policy_kwargs']: only net_arch is supported (the Q-network is a "
                f"ReLU MLP), got {other}"
            )
        if "net_arch" in kwargs:
            if "net_arch" in hp and list(hp["net_arch"]) != list(kwargs["net_arch"]):
                raise ValueError(
                    f"hyperparams: net_arch {hp['net_arch']} and policy_kwargs net_arch "
                    f"{kwargs['net_arch']} differ"
                )
            hp["net_arch"] = kwargs["net_arch"]
    n_envs = hp.pop("n_envs", 1)
    if n_envs != 1:
        raise ValueError(f"hyperparams['n_envs']: kalmanbc trains on 1 environment, got {n_envs}")
    bad = [k for k in (*_ZOO_UNSUPPORTED, *_SET_BY_KALMANBC) if k in hp]
    if bad:
        raise ValueError(f"hyperparams: keys {bad} are not supported (kalmanbc sets or lacks them)")
    if "n_timesteps" in hp:
        n = hp["n_timesteps"]
        if not isinstance(n, numbers.Real) or isinstance(n, bool) or n < 1 or n != int(n):
            raise ValueError(f"hyperparams['n_timesteps'] must be a whole number >= 1, got {n!r}")
        hp["n_timesteps"] = int(n)
    arch = hp.get("net_arch", [256, 256])
    if not isinstance(arch, (list, tuple)) or not all(
        isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in arch
    ):
        raise ValueError(f"hyperparams['net_arch'] must be a list of ints >= 1, got {arch!r}")
    hp["net_arch"] = [int(h) for h in arch]
    for k, v in hp.items():
        if isinstance(v, str):
            raise ValueError(
                f"hyperparams[{k!r}] = {v!r}: strings (zoo schedules such as lin_1e-3) are not "
                "supported; give a number"
            )
    return hp


def _parse_zoo_dict(text: str) -> dict[str, Any]:
    """``"dict(net_arch=[256, 256])"`` (the zoo's policy_kwargs) -> ``{"net_arch": [256, 256]}``,
    literals only (no code is run)."""
    try:
        node = ast.parse(text.strip(), mode="eval").body
        if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)):
            raise ValueError
        if node.func.id != "dict" or node.args:
            raise ValueError
        return {kw.arg: ast.literal_eval(kw.value) for kw in node.keywords if kw.arg}
    except (SyntaxError, ValueError):
        raise ValueError(
            f"hyperparams['policy_kwargs']: expected a dict or the zoo's 'dict(net_arch=[...])' "
            f"with literal values, got {text!r}"
        ) from None
