"""The expert's Q-network, the greedy and epsilon-greedy :class:`Expert` over it, and its files.

What ships in ``kalmanbc/experts/`` is only the Q-network's ``state_dict`` (a :class:`QNetwork`,
a plain torch MLP) and a manifest JSON, so loading an expert needs neither stable-baselines3 nor
its pickles.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from kalmanbc._io import load_torch, read_json, save_torch
from kalmanbc.data.experts.zoo import expert_env_id

#: Where the shipped experts live (package data: ``experts/*.pt`` and ``experts/*.json``).
EXPERTS_DIR = Path(__file__).resolve().parent.parent.parent / "experts"

__all__ = [
    "EXPERTS_DIR",
    "Expert",
    "QNetwork",
    "build_module",
    "expert_file_stem",
    "expert_paths",
    "load_expert",
    "load_qnetwork",
    "manifest_record",
    "save_qnetwork",
]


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
            out["manifest"] = manifest_record(self.manifest)
        return out


def manifest_record(manifest: dict[str, Any]) -> dict[str, Any]:
    """The part of an expert's manifest a dataset's metadata records (seed, eval, command, file)."""
    return {k: manifest[k] for k in ("seed", "eval", "command", "file") if k in manifest}


def build_module(cls: Any, payload: dict[str, Any], path: Path, what: str) -> Any:
    """``cls(**payload["config"])`` with ``payload["state_dict"]`` loaded; a foreign file is one
    ValueError naming ``path`` as not a ``what`` file."""
    try:
        module = cls(**payload["config"])
        module.load_state_dict(payload["state_dict"])
    except Exception as exc:  # a foreign file: say which file
        raise ValueError(f"{path} is not a {what} file ({exc})") from None
    return module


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
    return build_module(QNetwork, payload, path, "kalmanbc Q-network")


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
