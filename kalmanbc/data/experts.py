"""Deep-Q-learning experts: training with stable-baselines3, shipping and loading without it.

An expert is the greedy policy of a Q-network, ``a_t = argmax_a Q(s_t, a)``, acting on the TRUE
state ``s_t`` of the environment (never on a masked or noisy observation). Training uses
stable-baselines3's DQN with the rl-baselines3-zoo hyperparameters; what ships in
``kalmanbc/experts/`` is only the Q-network's ``state_dict`` (a :class:`QNetwork`, a plain torch
MLP) and a manifest JSON, so loading an expert needs neither stable-baselines3 nor its pickles.

The epsilon-greedy version ``a_t = argmax_a Q(s_t, a)`` with probability ``1 - epsilon`` and a
uniformly random action otherwise gives medium-quality data (the thesis's Acrobot data was
sub-optimal: -172.88 per episode).
"""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from kalmanbc._io import atomic_write_json, load_torch, save_torch
from kalmanbc.data.envs import env_info
from kalmanbc.data.rollout import evaluate_policy

#: Where the shipped experts live (package data: ``experts/*.pt`` and ``experts/*.json``).
EXPERTS_DIR = Path(__file__).resolve().parent.parent / "experts"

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
    "Acrobot-v1": {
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
    },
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


@dataclass
class Expert:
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
        if not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {self.epsilon!r}")
        self.qnet.eval()
        self._rngs: dict[int, np.random.Generator] = {}

    @property
    def n_actions(self) -> int:
        return int(self.qnet.config["n_actions"])

    def reset_env(self, env_index: int, episode_seed: int) -> None:
        """A new episode with seed ``episode_seed`` starts in slot ``env_index``."""
        # A separate stream from the environment's own (which uses the same episode seed).
        self._rngs[env_index] = np.random.default_rng([int(episode_seed), 0x65707331])

    @torch.no_grad()
    def q_values(self, state: np.ndarray) -> np.ndarray:
        """``Q(s, ·)`` for a batch ``state (n, d)`` -> ``(n, A)`` float32."""
        x = torch.as_tensor(np.asarray(state, dtype=np.float32))
        return self.qnet(x).numpy()

    def act(self, state: np.ndarray, env_indices: Sequence[int] | None = None) -> np.ndarray:
        """Actions ``(n,)`` int64 for slots ``env_indices`` (default all) from ``state (n, d)``."""
        action = self.q_values(state).argmax(axis=-1).astype(np.int64)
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

    def describe(self) -> dict[str, Any]:
        """What the dataset's metadata records about this expert."""
        out: dict[str, Any] = {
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
    try:
        qnet = QNetwork(**payload["config"])
        qnet.load_state_dict(payload["state_dict"])
    except Exception as exc:  # a foreign file: say which file
        raise ValueError(f"{path} is not a kalmanbc Q-network file ({exc})") from None
    return qnet


def expert_paths(env_id: str, directory: str | Path | None = None) -> tuple[Path, Path]:
    """``(weights .pt, manifest .json)`` of the expert serving ``env_id``."""
    d = Path(directory) if directory is not None else EXPERTS_DIR
    stem = f"dqn_{expert_env_id(env_id)}"
    return d / f"{stem}.pt", d / f"{stem}.json"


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
    manifest = json.loads(manifest_path.read_text()) if manifest_path.is_file() else None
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
) -> tuple[QNetwork, float]:
    """Train SB3's DQN on the true-state ``env_id``; return ``(Q-network, seconds)``.

    ``hyperparams`` default to :func:`zoo_hyperparams`; ``total_timesteps`` overrides their
    ``n_timesteps``. The same seed gives the same network on CPU.
    """
    import gymnasium as gym
    from stable_baselines3 import DQN

    hp = zoo_hyperparams(env_id) if hyperparams is None else dict(hyperparams)
    steps = int(hp.pop("n_timesteps") if total_timesteps is None else total_timesteps)
    hp.pop("n_timesteps", None)
    net_arch = list(hp.pop("net_arch", [256, 256]))
    if steps < 1:
        raise ValueError(f"total_timesteps must be >= 1, got {steps}")
    env = gym.make(env_id)
    obs_dim = int(np.prod(env.observation_space.shape))
    n_actions = int(env.action_space.n)
    model = DQN(
        "MlpPolicy",
        env,
        seed=seed,
        verbose=0,
        device="cpu",
        policy_kwargs={"net_arch": net_arch},
        **hp,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    seconds = time.perf_counter() - t0
    qnet = QNetwork(obs_dim, n_actions, net_arch)
    qnet.net.load_state_dict(model.q_net.q_net.state_dict())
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
) -> TrainResult:
    """Train one DQN per seed until the greedy policy's mean return over ``eval_episodes``
    reaches the environment's reward threshold, or the seeds or ``budget_s`` run out.

    A new seed starts only while the elapsed time is below ``budget_s`` (a started run is
    finished). ``hyperparams`` default to the zoo's (:func:`zoo_hyperparams`). The best network
    so far is written to ``out_dir`` after every attempt, with a
    manifest that says whether it met the threshold, so an interrupted search loses nothing.
    """
    if not seeds:
        raise ValueError("seeds must not be empty")
    if budget_s <= 0:
        raise ValueError(f"budget_s must be > 0, got {budget_s}")
    train_env = expert_env_id(env_id)
    info = env_info(train_env)
    threshold = info["reward_threshold"]
    weights_path, manifest_path = expert_paths(train_env, out_dir)
    hp = zoo_hyperparams(train_env) if hyperparams is None else dict(hyperparams)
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
            manifest = json.loads(manifest_path.read_text())
            manifest["attempts"] = attempts
            atomic_write_json(manifest_path, manifest)
        if ok:
            break
    assert best is not None
    solved = threshold is not None and best[0] >= threshold
    if not solved:
        log(
            f"NO seed met the threshold {threshold} for {train_env} (best {best[0]:.2f}, seed "
            f"{best[1]}); the best network is saved but does not meet the threshold"
        )
    return TrainResult(solved, best[1], best[3], attempts, weights_path, manifest_path)
