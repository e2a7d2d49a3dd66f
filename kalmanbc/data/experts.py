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
"""

from __future__ import annotations

import ast
import numbers
import platform
import re
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from kalmanbc._io import atomic_write_json, load_torch, read_json, save_torch
from kalmanbc.core.checks import check_positive_int
from kalmanbc.data.envs import env_info
from kalmanbc.data.rollout import evaluate_policy

#: Where the shipped experts live (package data: ``experts/*.pt`` and ``experts/*.json``).
EXPERTS_DIR = Path(__file__).resolve().parent.parent / "experts"
#: where :func:`train_until_solved` writes by default: ``experts/`` in the current directory,
#: never the shipped experts inside the package
USER_EXPERTS_DIR = Path("experts")
EXTRA_MESSAGE = (
    "training an expert needs stable-baselines3, the optional extra 'experts': "
    "pip install 'kalmanbc[experts]' (loading and collecting with the shipped experts do not)"
)


def require_stable_baselines3() -> Any:
    """The ``stable_baselines3`` module, or a ValueError naming the extra that installs it."""
    try:
        import stable_baselines3
    except ImportError:
        raise ValueError(EXTRA_MESSAGE) from None
    return stable_baselines3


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


class QNetwork(nn.Module):
    """MLP ``Q(s, ·): R^d -> R^A`` with ReLU hidden layers (the layout of SB3's DQN ``q_net``).

    ``forward(obs (..., d)) -> Q-values (..., A)``. The layer indices in ``net`` match
    ``DQN.q_net.q_net`` of stable-baselines3, so its ``state_dict`` loads directly.
    """

    def __init__(self, obs_dim: int, n_actions: int, hidden: Sequence[int] = (256, 256)) -> None:
        super().__init__()
        if obs_dim < 1 or n_actions < 1:
            raise ValueError(
                f"obs_dim and n_actions must be >= 1, got obs_dim={obs_dim}, n_actions={n_actions}"
            )
        self.config = {
            "obs_dim": int(obs_dim),
            "n_actions": int(n_actions),
            "hidden": [int(h) for h in hidden],
        }
        layers: list[nn.Module] = []
        width = obs_dim
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, n_actions))
        self.net = nn.Sequential(*layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


class _EpsilonGreedy:
    """Epsilon-greedy exploration with one generator per vectorised slot.

    Each slot's generator is re-seeded at every episode start by :meth:`reset_env`, so an
    episode's actions depend only on its seed (not on which slot ran it).
    """

    epsilon: float
    n_actions: int

    def _check_epsilon(self) -> None:
        if not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {self.epsilon!r}")
        self._rngs: dict[int, np.random.Generator] = {}

    def reset_env(self, env_index: int, episode_seed: int) -> None:
        """A new episode with seed ``episode_seed`` starts in slot ``env_index``."""
        # A separate stream from the environment's own (which uses the same episode seed).
        self._rngs[env_index] = np.random.default_rng([int(episode_seed), 0x65707331])

    def _explore(self, action: np.ndarray, env_indices: Sequence[int] | None) -> np.ndarray:
        """``action (n,)`` with each entry replaced, with probability epsilon, by a uniformly
        random action from its slot's generator."""
        if self.epsilon > 0.0:
            idx = range(len(action)) if env_indices is None else env_indices
            for row, i in enumerate(idx):
                rng = self._rngs.setdefault(int(i), np.random.default_rng([0, int(i)]))
                # Both draws are made every step so the stream stays aligned with the step count.
                explore = rng.random() < self.epsilon
                random_action = int(rng.integers(self.n_actions))
                if explore:
                    action[row] = random_action
        return action


@dataclass
class Expert(_EpsilonGreedy):
    """A greedy or epsilon-greedy policy over a :class:`QNetwork`, batched over environments.

    ``act(state (n, d)) -> actions (n,) int64``. With ``epsilon > 0`` each environment draws its
    exploration from its own generator, re-seeded at every episode start by
    :meth:`reset_env`, so an episode's actions depend only on its seed (not on which
    vectorised slot ran it).
    """

    qnet: QNetwork
    env_id: str
    epsilon: float = 0.0
    manifest: dict[str, Any] | None = None
    #: Experts act on the true state (see :class:`kalmanbc.data.rollout.VecPolicy`).
    uses_state: ClassVar[bool] = True

    def __post_init__(self) -> None:
        self._check_epsilon()
        self.qnet.eval()

    @property
    def n_actions(self) -> int:  # type: ignore[override]
        return int(self.qnet.config["n_actions"])

    @torch.no_grad()
    def q_values(self, state: np.ndarray) -> np.ndarray:
        """``Q(s, ·)`` for a batch ``state (n, d)`` -> ``(n, A)`` float32."""
        x = torch.as_tensor(np.asarray(state, dtype=np.float32))
        return self.qnet(x).numpy()

    def act(self, state: np.ndarray, env_indices: Sequence[int] | None = None) -> np.ndarray:
        """Actions ``(n,)`` int64 for slots ``env_indices`` (default all) from ``state (n, d)``."""
        action = self.q_values(state).argmax(axis=-1).astype(np.int64)
        return self._explore(action, env_indices)

    def describe(self) -> dict[str, Any]:
        """What the dataset's metadata records about this expert."""
        out: dict[str, Any] = {
            "kind": "dqn",
            "env_id": self.env_id,
            "epsilon": self.epsilon,
            "qnet": dict(self.qnet.config),
        }
        if self.manifest is not None:
            out["manifest"] = {
                k: self.manifest[k]
                for k in ("seed", "eval", "command", "file")
                if k in self.manifest
            }
        return out


class PolicyExpert(_EpsilonGreedy):
    """Any policy as the expert: a callable ``f(x (n, d)) -> actions (n,)`` or an object with
    the :class:`kalmanbc.data.rollout.VecPolicy` protocol (``act(x, env_indices)``, optionally
    ``reset_env(i, seed)`` and ``uses_state``), made epsilon-greedy like :class:`Expert`.

    ``x`` is the true state (a callable, or an object without ``uses_state``) or the wrapped
    observation (``uses_state = False``). The actions are checked: shape ``(n,)``, whole numbers
    in ``[0, n_actions)``; anything else is a ``ValueError`` naming the expert.
    ``name`` (e.g. ``"mymod:heuristic"``) is recorded in the dataset's metadata.
    """

    def __init__(
        self,
        policy: Any,
        env_id: str,
        n_actions: int,
        epsilon: float = 0.0,
        name: str | None = None,
    ) -> None:
        if callable(getattr(policy, "act", None)):
            self._act = policy.act
            self._takes_indices = True
            self.uses_state = bool(getattr(policy, "uses_state", True))
        elif callable(policy):
            self._act = policy
            self._takes_indices = False
            self.uses_state = True
        else:
            raise ValueError(
                "expert: expected a callable obs (n, d) -> actions (n,) or an object with "
                f"act(x, env_indices), got {type(policy).__name__}"
            )
        if not isinstance(n_actions, numbers.Integral) or n_actions < 1:
            raise ValueError(f"n_actions must be an int >= 1, got {n_actions!r}")
        self.policy = policy
        self.env_id = env_id
        self.n_actions = int(n_actions)
        self.epsilon = float(epsilon)
        self.name = name or _qualname(policy)
        self._check_epsilon()

    def reset_env(self, env_index: int, episode_seed: int) -> None:
        super().reset_env(env_index, episode_seed)
        reset = getattr(self.policy, "reset_env", None)
        if callable(reset):
            reset(env_index, episode_seed)

    def act(self, x: np.ndarray, env_indices: Sequence[int] | None = None) -> np.ndarray:
        """Actions ``(n,)`` int64 of the wrapped policy for ``x (n, d)``, then exploration."""
        n = len(x)
        if self._takes_indices:
            idx = np.arange(n) if env_indices is None else env_indices
            raw = self._act(x, idx)
        else:
            raw = self._act(x)
        a = np.asarray(raw)
        if a.shape != (n,) or not (
            np.issubdtype(a.dtype, np.integer)
            or a.dtype == np.bool_
            or (np.issubdtype(a.dtype, np.floating) and np.all(a == np.round(a)))
        ):
            raise ValueError(
                f"expert {self.name}: expected actions of shape ({n},) holding whole numbers for "
                f"states of shape {tuple(np.shape(x))}, got shape {a.shape}, dtype {a.dtype}"
            )
        action = a.astype(np.int64)
        bad = (action < 0) | (action >= self.n_actions)
        if bad.any():
            raise ValueError(
                f"expert {self.name}: actions must lie in [0, {self.n_actions}) for "
                f"{self.env_id}, got {sorted(set(action[bad].tolist()))}"
            )
        return self._explore(action, env_indices)

    def describe(self) -> dict[str, Any]:
        """What the dataset's metadata records about this expert."""
        return {
            "kind": "policy",
            "name": self.name,
            "type": _qualname(type(self.policy)),
            "env_id": self.env_id,
            "epsilon": self.epsilon,
            "uses_state": self.uses_state,
        }


def _qualname(obj: Any) -> str:
    module = getattr(obj, "__module__", None) or type(obj).__module__
    name = getattr(obj, "__qualname__", None) or type(obj).__qualname__
    return f"{module}:{name}"


_SPEC = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$")


def import_object(spec: str, what: str = "expert") -> Any:
    """The object ``attr`` of ``"module:attr"`` (``attr`` may be dotted), importing ``module``
    as :func:`kalmanbc.data.envs.import_modules` does; a ``ValueError`` naming ``what`` if the
    module does not import or lacks the attribute."""
    from kalmanbc.data.envs import import_modules

    if not isinstance(spec, str) or not _SPEC.match(spec):
        raise ValueError(f"{what}: expected MODULE:ATTR, got {spec!r}")
    module, _, attr = spec.partition(":")
    import_modules([module], what=what)
    obj: Any = sys.modules[module]
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"{what}: module {module!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj


def resolve_expert(
    expert: Any,
    env_id: str,
    obs_dim: int,
    n_actions: int,
    epsilon: float = 0.0,
) -> Expert | PolicyExpert:
    """The expert that ``collect`` and ``expert eval`` roll out for ``env_id``.

    ``expert``: ``None`` (the shipped expert), an :class:`Expert`, a path to a Q-network ``.pt``
    or a folder, ``"module:attr"`` naming a callable, a :class:`VecPolicy` object or a class of
    one (instantiated without arguments), or such a callable or object itself. A Q-network must
    map ``obs_dim -> n_actions``.
    """
    if isinstance(expert, Expert):
        policy: Expert | PolicyExpert = Expert(
            expert.qnet, env_id=env_id, epsilon=epsilon, manifest=expert.manifest
        )
    elif expert is None or isinstance(expert, Path):
        policy = load_expert(env_id, epsilon=epsilon, path=expert)
    elif isinstance(expert, str):
        if Path(expert).exists() or not _SPEC.match(expert):
            policy = load_expert(env_id, epsilon=epsilon, path=expert)
        else:
            obj = import_object(expert)
            if isinstance(obj, type):
                try:
                    obj = obj()
                except TypeError as exc:
                    raise ValueError(
                        f"expert {expert}: a class is instantiated without arguments ({exc})"
                    ) from None
            return PolicyExpert(obj, env_id, n_actions, epsilon=epsilon, name=expert)
    else:
        return PolicyExpert(expert, env_id, n_actions, epsilon=epsilon)
    q = policy.qnet.config
    if (q["obs_dim"], q["n_actions"]) != (obs_dim, n_actions):
        raise ValueError(
            f"expert: Q-network maps {q['obs_dim']} -> {q['n_actions']}, but {env_id} has "
            f"obs_dim {obs_dim} and {n_actions} actions"
        )
    return policy


# --------------------------------------------------------------------------- saving and loading
def save_qnetwork(qnet: QNetwork, path: str | Path) -> None:
    """Write ``{"config", "state_dict"}`` atomically with the payload's sha256 (tensors and plain
    values only: it loads with ``weights_only``; :func:`kalmanbc._io.save_torch`)."""
    save_torch(path, {"config": qnet.config, "state_dict": qnet.state_dict()})


def load_qnetwork(path: str | Path) -> QNetwork:
    """Read a file of :func:`save_qnetwork`, verified (:func:`kalmanbc._io.load_torch`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no Q-network file at {path}")
    payload = load_torch(path, "kalmanbc Q-network")
    if payload.get("format") == "kalmanbc.policy":  # a trained policy (best.pt), not an expert
        raise ValueError(
            f"{path} is a kalmanbc policy file, not an expert: --expert takes a Q-network "
            "(kalmanbc expert train writes them) or MODULE:ATTR"
        )
    try:
        qnet = QNetwork(**payload["config"])
        qnet.load_state_dict(payload["state_dict"])
    except Exception as exc:  # a foreign file: say which file
        raise ValueError(f"{path} is not a kalmanbc Q-network file ({exc})") from None
    return qnet


def expert_paths(env_id: str, directory: str | Path | None = None) -> tuple[Path, Path]:
    """``(weights .pt, manifest .json)`` of the expert serving ``env_id``."""
    from kalmanbc.data.envs import qualified_env_id

    d = Path(directory) if directory is not None else EXPERTS_DIR
    # Qualified, so an id registered by `--import mod` and the same id as `mod:Id` share a file.
    stem = f"dqn_{expert_file_stem(qualified_env_id(expert_env_id(env_id)))}"
    return d / f"{stem}.pt", d / f"{stem}.json"


def expert_file_stem(env_id: str) -> str:
    """``env_id`` as a portable file name: ``"mymod:Point-v0"`` -> ``"mymod_Point-v0"`` (the
    colon of ``module:Id``, a namespace's ``/`` and anything else outside ``[A-Za-z0-9._-]``
    become ``_``)."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", env_id)


def load_expert(env_id: str, epsilon: float = 0.0, path: str | Path | None = None) -> Expert:
    """The shipped (or ``path``'s) expert for ``env_id`` as an :class:`Expert`.

    ``path`` may be a ``.pt`` file written by :func:`save_qnetwork` or a folder holding
    ``dqn_<env>.pt``; by default the package's ``kalmanbc/experts/``.
    """
    if path is not None and Path(path).suffix == ".pt":
        weights, manifest_path = Path(path), Path(path).with_suffix(".json")
    else:
        weights, manifest_path = expert_paths(env_id, path)
    if not weights.is_file():
        raise FileNotFoundError(
            f"no expert for {env_id!r} at {weights}; train one with "
            f"`kalmanbc expert train --env {expert_env_id(env_id)}`"
        )
    manifest = None
    if manifest_path.is_file() or manifest_path.is_symlink():  # a broken link is a fault too
        manifest = read_json(manifest_path, dict, "expert manifest")
        if "env_id" not in manifest or "qnet" not in manifest:
            raise ValueError(f"{manifest_path}: not an expert manifest (no env_id and qnet)")
    return Expert(load_qnetwork(weights), env_id=env_id, epsilon=epsilon, manifest=manifest)


# --------------------------------------------------------------------------- training
def library_versions() -> dict[str, str]:
    import gymnasium

    import kalmanbc

    out = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "gymnasium": gymnasium.__version__,
        "kalmanbc": kalmanbc.__version__,
    }
    try:
        import stable_baselines3

        out["stable_baselines3"] = stable_baselines3.__version__
    except ImportError:  # loading and collecting need no SB3
        pass
    return out


def train_dqn(
    env_id: str,
    seed: int,
    total_timesteps: int | None = None,
    hyperparams: dict[str, Any] | None = None,
    on_checkpoint: Callable[[QNetwork, int], bool] | None = None,
    check_every: int = 1000,
) -> tuple[QNetwork, float]:
    """Train SB3's DQN on the true-state ``env_id``; return ``(Q-network, seconds)``.

    ``hyperparams`` default to :func:`zoo_hyperparams`; ``total_timesteps`` overrides their
    ``n_timesteps``. The same seed gives the same network on CPU. ``on_checkpoint(qnet,
    timesteps)``, called every ``check_every`` environment steps with a copy of the current
    Q-network, stops the training (and that network is returned) when it returns True.
    """
    DQN = require_stable_baselines3().DQN

    from kalmanbc.data.envs import gym_make

    hp = dqn_hyperparams(zoo_hyperparams(env_id) if hyperparams is None else hyperparams)
    if total_timesteps is None and "n_timesteps" not in hp:
        raise ValueError("hyperparams must contain 'n_timesteps' unless total_timesteps is given")
    steps = int(hp.pop("n_timesteps") if total_timesteps is None else total_timesteps)
    hp.pop("n_timesteps", None)
    net_arch = list(hp.pop("net_arch"))
    if steps < 1:
        raise ValueError(f"total_timesteps must be >= 1, got {steps}")
    env = gym_make(env_id)
    obs_dim = int(np.prod(env.observation_space.shape))
    n_actions = int(env.action_space.n)
    try:
        model = DQN(
            "MlpPolicy",
            env,
            seed=seed,
            verbose=0,
            device="cpu",
            policy_kwargs={"net_arch": net_arch},
            **hp,
        )
    except TypeError as exc:  # an argument DQN does not take
        env.close()
        raise ValueError(f"hyperparams: stable_baselines3.DQN rejects them ({exc})") from None

    def snapshot() -> QNetwork:
        qnet = QNetwork(obs_dim, n_actions, net_arch)
        qnet.net.load_state_dict(model.q_net.q_net.state_dict())
        return qnet

    callback = None
    if on_checkpoint is not None:
        from stable_baselines3.common.callbacks import BaseCallback

        check_positive_int("check_every", check_every)

        class _Checkpoints(BaseCallback):
            def _on_step(self) -> bool:
                if self.num_timesteps % check_every:
                    return True
                return not on_checkpoint(snapshot(), int(self.num_timesteps))

        callback = _Checkpoints()
    # A logger with no outputs: stable-baselines3's default one makes an empty directory in the
    # system's temporary folder at every learn(), even with nothing to log.
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, callback=callback)
    seconds = time.perf_counter() - t0
    qnet = snapshot()
    env.close()
    return qnet, seconds


@dataclass
class TrainResult:
    """The outcome of :func:`train_until_solved`."""

    solved: bool
    best_seed: int | None
    best_eval: dict[str, float] | None
    attempts: list[dict[str, Any]]
    weights_path: Path | None
    manifest_path: Path | None


def train_until_solved(
    env_id: str,
    seeds: Sequence[int] = (0, 1, 2, 3, 4),
    budget_s: float = 3600.0,
    eval_episodes: int = 100,
    eval_seed: int = 10_000,
    out_dir: str | Path | None = None,
    total_timesteps: int | None = None,
    command: str | None = None,
    hyperparams: dict[str, Any] | None = None,
    evaluate: Callable[[QNetwork], dict[str, float]] | None = None,
    log: Callable[[str], None] = print,
    threshold: float | None = None,
) -> TrainResult:
    """Train one DQN per seed until the greedy policy's mean return over ``eval_episodes``
    reaches ``threshold`` (default: the environment's ``reward_threshold``), or the seeds or
    ``budget_s`` run out.

    A new seed starts only while the elapsed time is below ``budget_s`` (a started run is
    finished). ``hyperparams`` default to the zoo's (:func:`zoo_hyperparams`) and may be a zoo
    entry as the zoo writes it (:func:`dqn_hyperparams`). An environment without a
    ``reward_threshold`` needs ``threshold``, else no seed can count as solved. The best network
    so far is written to ``out_dir`` (default :data:`USER_EXPERTS_DIR`, ``./experts``) after
    every attempt, with a manifest that says whether it met the threshold, so an interrupted
    search loses nothing. Without stable-baselines3 (the extra ``experts``), a ValueError that
    says so, before any work.
    """
    if not seeds:
        raise ValueError("seeds must not be empty")
    if budget_s <= 0:
        raise ValueError(f"budget_s must be > 0, got {budget_s}")
    if threshold is not None and (
        not isinstance(threshold, numbers.Real) or not np.isfinite(threshold)
    ):
        raise ValueError(f"threshold must be a finite number, got {threshold!r}")
    train_env = expert_env_id(env_id)
    info = env_info(train_env)
    threshold_source = "argument" if threshold is not None else "env"
    threshold = info["reward_threshold"] if threshold is None else float(threshold)
    require_stable_baselines3()
    weights_path, manifest_path = expert_paths(
        train_env, USER_EXPERTS_DIR if out_dir is None else out_dir
    )
    hp = dqn_hyperparams(zoo_hyperparams(train_env) if hyperparams is None else hyperparams)
    if "n_timesteps" not in hp and total_timesteps is None:
        raise ValueError("hyperparams must contain 'n_timesteps' unless total_timesteps is given")
    if total_timesteps is not None:
        hp["n_timesteps"] = int(total_timesteps)

    if evaluate is None:

        def evaluate(qnet: QNetwork) -> dict[str, float]:
            return evaluate_policy(
                Expert(qnet, train_env), train_env, n_episodes=eval_episodes, seed=eval_seed
            )

    t_start = time.perf_counter()
    attempts: list[dict[str, Any]] = []
    best: tuple[float, int, QNetwork, dict[str, float], float] | None = None
    for seed in seeds:
        elapsed = time.perf_counter() - t_start
        if elapsed >= budget_s:
            log(f"budget of {budget_s:.0f} s spent after {len(attempts)} seed(s); stopping")
            break
        log(f"training DQN on {train_env} with seed {seed} ...")
        qnet, seconds = train_dqn(train_env, seed, hyperparams=hp)
        ev = evaluate(qnet)
        attempt = {"seed": seed, "train_seconds": round(seconds, 1), **ev}
        attempts.append(attempt)
        ok = threshold is not None and ev["mean_return"] >= threshold
        log(
            f"  seed {seed}: mean return {ev['mean_return']:.2f} ± {ev['std_return']:.2f} over "
            f"{eval_episodes} episodes ({seconds:.0f} s); threshold {threshold}: "
            f"{'met' if ok else 'NOT met'}"
        )
        if best is None or ev["mean_return"] > best[0]:
            best = (ev["mean_return"], seed, qnet, ev, seconds)
            save_qnetwork(qnet, weights_path)
            manifest = {
                "env_id": train_env,
                "serves": sorted(
                    [train_env, *[k for k, v in EXPERT_ALIASES.items() if v == train_env]]
                ),
                "algorithm": "stable_baselines3.DQN",
                "hyperparams": hp,
                "seed": seed,
                "train_seconds": round(seconds, 1),
                "eval": {"episodes": eval_episodes, "seed": eval_seed, **ev},
                "reward_threshold": threshold,
                "threshold_source": threshold_source,
                "meets_threshold": bool(ok),
                "attempts": attempts,
                "command": command,
                "versions": library_versions(),
                "file": weights_path.name,
                "qnet": qnet.config,
            }
            atomic_write_json(manifest_path, manifest)
        else:
            # Keep the attempt log complete even when this seed was not the best.
            manifest = read_json(manifest_path, dict, "expert manifest")
            manifest["attempts"] = attempts
            atomic_write_json(manifest_path, manifest)
        if ok:
            break
    assert best is not None
    solved = threshold is not None and best[0] >= threshold
    if not solved:
        hint = "" if threshold is not None else f" ({train_env} has none: pass a threshold)"
        log(
            f"NO seed met the threshold {threshold}{hint} for {train_env} (best {best[0]:.2f}, "
            f"seed {best[1]}); the best network is saved but does not meet the threshold"
        )
    return TrainResult(solved, best[1], best[3], attempts, weights_path, manifest_path)
