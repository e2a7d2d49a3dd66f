"""Continuous-action experts: SAC's squashed-Gaussian actor, trained with stable-baselines3,
shipped and loaded with torch only.

The expert's action is the actor's mean pushed through the squashing of SAC,

    u = mu(s),    a = low + (tanh(u) + 1) / 2 * (high - low),

acting on the TRUE state ``s_t`` (``a_t (k,)`` inside the Box bounds). What ships in
``kalmanbc/experts/`` is the actor's ``state_dict`` (a :class:`GaussianActor`: SB3's
``actor.latent_pi``, ``actor.mu`` and ``actor.log_std`` layer for layer) in ``sac_<env>.pt``
and a manifest ``sac_<env>.json``; loading needs neither stable-baselines3 nor its pickles.

Training (:func:`train_sac`) uses SB3's SAC with rl-baselines3-zoo's hyperparameters
(:data:`ZOO_SAC_HYPERPARAMS`, from the zoo's ``hyperparams/sac.yml``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from kalmanbc._io import atomic_write_json, load_torch, read_json, save_torch
from kalmanbc.data.experts.qnetwork import build_module, manifest_record

__all__ = [
    "ZOO_SAC_HYPERPARAMS",
    "GaussianActor",
    "GaussianExpert",
    "gaussian_expert_paths",
    "load_gaussian_actor",
    "load_gaussian_expert",
    "save_gaussian_actor",
    "train_sac",
    "train_sac_expert",
]

#: rl-baselines3-zoo ``hyperparams/sac.yml`` (DLR-RM/rl-baselines3-zoo), entries for SAC; SAC's
#: defaults otherwise (net_arch [256, 256], buffer 1e6, batch 256, tau 0.005, gamma 0.99).
ZOO_SAC_HYPERPARAMS: dict[str, dict[str, Any]] = {
    "Pendulum-v1": {"n_timesteps": 20_000, "learning_rate": 1e-3, "net_arch": [256, 256]},
}


class GaussianActor(nn.Module):
    """SAC's actor ``s (..., d) -> (mu (..., k), log_std (..., k))`` with ReLU hidden layers.

    ``latent``, ``mu`` and ``log_std`` have the layout of stable-baselines3's ``SAC.actor``
    (``latent_pi``, ``mu``, ``log_std``), so its ``state_dict`` loads directly. ``low`` and
    ``high`` (k,) are the Box bounds that :meth:`mean_action` maps ``tanh(mu)`` onto.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        low: Sequence[float],
        high: Sequence[float],
        hidden: Sequence[int] = (256, 256),
    ) -> None:
        super().__init__()
        low_a = np.asarray(low, dtype=np.float64).reshape(-1)
        high_a = np.asarray(high, dtype=np.float64).reshape(-1)
        if (
            obs_dim < 1
            or action_dim < 1
            or low_a.shape != (action_dim,)
            or high_a.shape != (action_dim,)
        ):
            raise ValueError(
                f"obs_dim, action_dim >= 1 and bounds of shape ({action_dim},) expected, got "
                f"obs_dim={obs_dim}, action_dim={action_dim}, low {low_a.shape}, "
                f"high {high_a.shape}"
            )
        if not (np.all(np.isfinite(low_a)) and np.all(np.isfinite(high_a))) or np.any(
            low_a >= high_a
        ):
            raise ValueError(f"bounds must be finite with low < high, got {low_a}, {high_a}")
        self.config = {
            "obs_dim": int(obs_dim),
            "action_dim": int(action_dim),
            "low": low_a.tolist(),
            "high": high_a.tolist(),
            "hidden": [int(h) for h in hidden],
        }
        layers: list[nn.Module] = []
        width = obs_dim
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        self.latent = nn.Sequential(*layers)
        self.mu = nn.Linear(width, action_dim)
        self.log_std = nn.Linear(width, action_dim)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.latent(obs)
        return self.mu(h), self.log_std(h)

    @torch.no_grad()
    def mean_action(self, obs: np.ndarray) -> np.ndarray:
        """``low + (tanh(mu(s)) + 1) / 2 (high - low)`` for ``obs (n, d)`` -> ``(n, k)`` float32,
        clipped into the bounds (float32 rounding of ``tanh`` near +-1 could step past them)."""
        mu, _ = self(torch.as_tensor(np.asarray(obs, dtype=np.float32)))
        low = np.asarray(self.config["low"])
        high = np.asarray(self.config["high"])
        a = low + 0.5 * (np.tanh(mu.double().numpy()) + 1.0) * (high - low)
        return np.clip(a, low, high).astype(np.float32)


@dataclass
class GaussianExpert:
    """The mean action of a :class:`GaussianActor`, batched over environments (the
    :class:`~kalmanbc.core.rollout.VecPolicy` protocol): ``act(state (n, d)) -> (n, k)``."""

    actor: GaussianActor
    env_id: str
    manifest: dict[str, Any] | None = None
    #: Experts act on the true state.
    uses_state: ClassVar[bool] = True
    epsilon: ClassVar[float] = 0.0

    def __post_init__(self) -> None:
        self.actor.eval()

    def reset_env(self, env_index: int, episode_seed: int) -> None:
        """The mean action is deterministic: nothing to re-seed."""

    def act(self, state: np.ndarray, env_indices: Sequence[int] | None = None) -> np.ndarray:
        return self.actor.mean_action(state)

    def describe(self) -> dict[str, Any]:
        """What the dataset's metadata records about this expert."""
        out: dict[str, Any] = {
            "kind": "sac",
            "env_id": self.env_id,
            "action": "mean",
            "actor": dict(self.actor.config),
        }
        if self.manifest is not None:
            out["manifest"] = manifest_record(self.manifest)
        return out


# --------------------------------------------------------------------------- files
def save_gaussian_actor(actor: GaussianActor, path: str | Path) -> None:
    """Write ``{"format", "config", "state_dict"}`` atomically with its sha256 (tensors and plain
    values only, so it loads with ``weights_only``)."""
    save_torch(
        path,
        {"format": "kalmanbc.sac_actor", "config": actor.config, "state_dict": actor.state_dict()},
    )


def load_gaussian_actor(path: str | Path) -> GaussianActor:
    """Read a file of :func:`save_gaussian_actor`, verified."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no SAC actor file at {path}")
    payload = load_torch(path, "kalmanbc SAC actor")
    if payload.get("format") != "kalmanbc.sac_actor":
        raise ValueError(
            f"{path} is not a kalmanbc SAC actor file (format {payload.get('format')!r}); "
            "kalmanbc expert train --env <continuous env> writes them"
        )
    return build_module(GaussianActor, payload, path, "kalmanbc SAC actor")


def gaussian_expert_paths(env_id: str, directory: str | Path | None = None) -> tuple[Path, Path]:
    """``(weights .pt, manifest .json)`` of the SAC expert serving ``env_id``."""
    from kalmanbc.data.envs import qualified_env_id
    from kalmanbc.data.experts.qnetwork import EXPERTS_DIR, expert_file_stem

    d = Path(directory) if directory is not None else EXPERTS_DIR
    stem = f"sac_{expert_file_stem(qualified_env_id(env_id))}"
    return d / f"{stem}.pt", d / f"{stem}.json"


def load_gaussian_expert(env_id: str, path: str | Path | None = None) -> GaussianExpert:
    """The shipped (or ``path``'s: a ``.pt`` file or a folder of ``sac_<env>.pt``) SAC expert."""
    if path is not None and Path(path).suffix == ".pt":
        weights, manifest_path = Path(path), Path(path).with_suffix(".json")
    else:
        weights, manifest_path = gaussian_expert_paths(env_id, path)
    if not weights.is_file():
        raise FileNotFoundError(
            f"no expert for {env_id!r} at {weights}; train one with "
            f"`kalmanbc expert train --env {env_id}`"
        )
    manifest = None
    if manifest_path.is_file() or manifest_path.is_symlink():
        manifest = read_json(manifest_path, dict, "expert manifest")
        if "env_id" not in manifest or "actor" not in manifest:
            raise ValueError(f"{manifest_path}: not a SAC expert manifest (no env_id and actor)")
    return GaussianExpert(load_gaussian_actor(weights), env_id=env_id, manifest=manifest)


# --------------------------------------------------------------------------- training
def _sac_hyperparams(env_id: str, hyperparams: dict[str, Any] | None) -> dict[str, Any]:
    if hyperparams is not None:
        return dict(hyperparams)
    if env_id not in ZOO_SAC_HYPERPARAMS:
        raise ValueError(
            f"env_id: no rl-baselines3-zoo SAC hyperparameters for {env_id!r}; "
            f"known: {sorted(ZOO_SAC_HYPERPARAMS)}"
        )
    hp = dict(ZOO_SAC_HYPERPARAMS[env_id])
    hp["net_arch"] = list(hp["net_arch"])
    return hp


def train_sac(
    env_id: str,
    seed: int,
    total_timesteps: int | None = None,
    hyperparams: dict[str, Any] | None = None,
) -> tuple[GaussianActor, float]:
    """Train SB3's SAC on the true-state ``env_id``; return ``(actor, seconds)``.

    ``hyperparams`` default to :data:`ZOO_SAC_HYPERPARAMS`; ``total_timesteps`` overrides their
    ``n_timesteps``. The same seed gives the same actor on CPU.
    """
    from kalmanbc.data.envs import gym_make
    from kalmanbc.data.experts.train import require_stable_baselines3

    SAC = require_stable_baselines3().SAC
    hp = _sac_hyperparams(env_id, hyperparams)
    steps = int(hp.pop("n_timesteps") if total_timesteps is None else total_timesteps)
    hp.pop("n_timesteps", None)
    net_arch = [int(h) for h in hp.pop("net_arch", [256, 256])]
    if steps < 1:
        raise ValueError(f"total_timesteps must be >= 1, got {steps}")
    env = gym_make(env_id)
    space = env.action_space
    try:
        model = SAC(
            "MlpPolicy",
            env,
            seed=seed,
            verbose=0,
            device="cpu",
            policy_kwargs={"net_arch": net_arch},
            **hp,
        )
    except TypeError as exc:
        env.close()
        raise ValueError(f"hyperparams: stable_baselines3.SAC rejects them ({exc})") from None
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    seconds = time.perf_counter() - t0
    actor = GaussianActor(
        int(np.prod(env.observation_space.shape)),
        int(np.prod(space.shape)),
        space.low.tolist(),
        space.high.tolist(),
        net_arch,
    )
    actor.latent.load_state_dict(model.actor.latent_pi.state_dict())
    actor.mu.load_state_dict(model.actor.mu.state_dict())
    actor.log_std.load_state_dict(model.actor.log_std.state_dict())
    # The copy must act as SB3's deterministic policy does, or the shipped file is not the expert.
    probe = np.stack([env.observation_space.sample() for _ in range(64)]).astype(np.float32)
    sb3_action, _ = model.predict(probe, deterministic=True)
    gap = float(np.abs(actor.mean_action(probe) - sb3_action).max())
    env.close()
    if gap > 1e-4:
        raise RuntimeError(f"the copied actor differs from SB3's deterministic policy by {gap}")
    return actor, seconds


def train_sac_expert(
    env_id: str,
    seed: int = 0,
    out_dir: str | Path | None = None,
    eval_episodes: int = 100,
    eval_seed: int = 10_000,
    total_timesteps: int | None = None,
    hyperparams: dict[str, Any] | None = None,
    command: str | None = None,
    log: Callable[[str], None] = print,
) -> tuple[Path, Path, dict[str, float]]:
    """Train one SAC (:func:`train_sac`), evaluate its mean action over ``eval_episodes``
    episodes (seed ``eval_seed``), and write ``sac_<env>.pt`` and its manifest to ``out_dir``
    (default ``./experts``). Returns ``(weights, manifest, evaluation)``."""
    from kalmanbc.data.envs import env_info
    from kalmanbc.data.experts.train import USER_EXPERTS_DIR, library_versions
    from kalmanbc.data.rollout import evaluate_policy

    info = env_info(env_id)
    hp = _sac_hyperparams(env_id, hyperparams)
    if total_timesteps is not None:
        hp["n_timesteps"] = int(total_timesteps)
    log(f"training SAC on {env_id} with seed {seed} ...")
    actor, seconds = train_sac(env_id, seed, hyperparams=hp)
    ev = evaluate_policy(
        GaussianExpert(actor, env_id), env_id, n_episodes=eval_episodes, seed=eval_seed
    )
    log(
        f"  seed {seed}: mean return {ev['mean_return']:.2f} ± {ev['std_return']:.2f} over "
        f"{eval_episodes} episodes ({seconds:.0f} s)"
    )
    weights, manifest_path = gaussian_expert_paths(
        env_id, USER_EXPERTS_DIR if out_dir is None else out_dir
    )
    save_gaussian_actor(actor, weights)
    load_torch(weights, "kalmanbc SAC actor")  # read back what was written
    atomic_write_json(
        manifest_path,
        {
            "env_id": info["env_id"],
            "serves": [info["env_id"]],
            "algorithm": "stable_baselines3.SAC",
            "action": "mean (tanh of the actor's mean, scaled to the bounds)",
            "hyperparams": hp,
            "seed": seed,
            "train_seconds": round(seconds, 1),
            "eval": {"episodes": eval_episodes, "seed": eval_seed, **ev},
            "reward_threshold": info["reward_threshold"],
            "command": command,
            "versions": library_versions(),
            "file": weights.name,
            "actor": actor.config,
        },
    )
    return weights, manifest_path, ev
