"""Training experts with stable-baselines3's DQN: until solved, or to a chosen return.

:func:`train_dqn` trains one DQN with the zoo's hyperparameters (:mod:`kalmanbc.data.experts.zoo`)
and returns its Q-network; :func:`train_until_solved` searches seeds until the greedy policy
reaches the environment's reward threshold and ships the best network with a manifest.

Sub-optimal experts: a DQN checkpoint taken early in training, at a chosen return.

The thesis's Acrobot expert scored -172.88 per episode, far from what DQN reaches (about -77
here), and the thesis claims that behavioural cloning beat it. An epsilon-greedy expert is no
test of that claim: its errors are random, and a cloned policy averages them away. An early
checkpoint's errors are systematic (a partly learned Q-function), as the thesis's expert's were.

:func:`train_to_target` trains SB3's DQN (:func:`train_dqn`, the zoo's hyperparameters),
evaluates the greedy policy every ``eval_every`` environment steps over ``eval_episodes``
episodes, and keeps the FIRST checkpoint whose mean return lies in
``[target - tolerance, target + tolerance]``; it ships it like any expert (``dqn_<name>.pt``
and a manifest with the command, seed, versions, the evaluation and every checkpoint's score).
"""

from __future__ import annotations

import numbers
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kalmanbc._io import atomic_write_json, read_json
from kalmanbc.core.checks import check_number, check_positive_int
from kalmanbc.data.envs import env_info
from kalmanbc.data.experts.qnetwork import (
    EXPERTS_DIR,
    Expert,
    QNetwork,
    expert_paths,
    save_qnetwork,
)
from kalmanbc.data.experts.zoo import (
    EXPERT_ALIASES,
    dqn_hyperparams,
    expert_env_id,
    zoo_hyperparams,
)
from kalmanbc.data.rollout import evaluate_policy

#: where :func:`train_until_solved` writes by default: ``experts/`` in the current directory,
#: never the shipped experts inside the package
USER_EXPERTS_DIR = Path("experts")
EXTRA_MESSAGE = (
    "training an expert needs stable-baselines3, the optional extra 'experts': "
    "pip install 'kalmanbc[experts]' (loading and collecting with the shipped experts do not)"
)

__all__ = [
    "EXTRA_MESSAGE",
    "USER_EXPERTS_DIR",
    "TargetResult",
    "TrainResult",
    "library_versions",
    "require_stable_baselines3",
    "train_dqn",
    "train_to_target",
    "train_until_solved",
]


def require_stable_baselines3() -> Any:
    """The ``stable_baselines3`` module, or a ValueError naming the extra that installs it."""
    try:
        import stable_baselines3
    except ImportError:
        raise ValueError(EXTRA_MESSAGE) from None
    return stable_baselines3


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


# --------------------------------------------------------------------------- sub-optimal experts
@dataclass
class TargetResult:
    """The outcome of :func:`train_to_target`: ``found`` is False when no checkpoint of any seed
    landed in the band (nothing is written then)."""

    found: bool
    seed: int | None
    timesteps: int | None
    eval: dict[str, float] | None
    checkpoints: list[dict[str, Any]]
    weights_path: Path | None
    manifest_path: Path | None


def train_to_target(
    env_id: str,
    target: float,
    tolerance: float,
    seeds: Sequence[int] = (0,),
    eval_every: int = 1000,
    eval_episodes: int = 100,
    eval_seed: int = 10_000,
    total_timesteps: int | None = None,
    out_dir: str | Path | None = None,
    name: str | None = None,
    command: str | None = None,
    evaluate: Callable[[QNetwork], dict[str, float]] | None = None,
    log: Callable[[str], None] = print,
) -> TargetResult:
    """Train DQN per seed until an evaluated checkpoint's mean return is within ``tolerance``
    of ``target``; save it as ``out_dir/dqn_<name>.pt`` (+ ``.json``), ``name`` defaulting to
    ``<env>-target<target>``.

    ``evaluate(qnet) -> {"mean_return", ...}`` defaults to the greedy policy over
    ``eval_episodes`` episodes with seed ``eval_seed``
    (:func:`kalmanbc.data.rollout.evaluate_policy`).
    """
    check_number("tolerance", tolerance)
    check_positive_int("eval_every", eval_every)
    if not seeds:
        raise ValueError("seeds: expected at least one seed, got none")
    train_env = expert_env_id(env_id)
    hp = zoo_hyperparams(train_env)
    if total_timesteps is not None:
        hp["n_timesteps"] = int(total_timesteps)
    stem = name or f"{train_env}-target{target:g}"
    d = Path(out_dir) if out_dir is not None else EXPERTS_DIR
    weights_path, manifest_path = d / f"dqn_{stem}.pt", d / f"dqn_{stem}.json"

    if evaluate is None:

        def evaluate(qnet: QNetwork) -> dict[str, float]:
            return evaluate_policy(
                Expert(qnet, train_env), train_env, n_episodes=eval_episodes, seed=eval_seed
            )

    checkpoints: list[dict[str, Any]] = []
    for seed in seeds:
        hit: dict[str, Any] = {}

        def on_checkpoint(
            qnet: QNetwork, timesteps: int, seed: int = seed, hit: dict[str, Any] = hit
        ) -> bool:
            ev = evaluate(qnet)
            checkpoints.append({"seed": seed, "timesteps": timesteps, **ev})
            inside = abs(ev["mean_return"] - target) <= tolerance
            log(
                f"  seed {seed}, {timesteps} steps: mean return {ev['mean_return']:.2f}"
                f"{'  <- in the band' if inside else ''}"
            )
            if inside:
                hit.update(qnet=qnet, timesteps=timesteps, eval=ev)
            return inside

        log(f"training DQN on {train_env} with seed {seed} (target {target} ± {tolerance}) ...")
        _, seconds = train_dqn(
            train_env, seed, hyperparams=hp, on_checkpoint=on_checkpoint, check_every=eval_every
        )
        if not hit:
            log(f"  seed {seed}: no checkpoint in the band ({seconds:.0f} s)")
            continue
        save_qnetwork(hit["qnet"], weights_path)
        atomic_write_json(
            manifest_path,
            {
                "env_id": train_env,
                "serves": [train_env],
                "algorithm": "stable_baselines3.DQN",
                "kind": "early checkpoint",
                "hyperparams": hp,
                "seed": seed,
                "timesteps": hit["timesteps"],
                "train_seconds": round(seconds, 1),
                "target_return": target,
                "tolerance": tolerance,
                "eval_every": eval_every,
                "eval": {"episodes": eval_episodes, "seed": eval_seed, **hit["eval"]},
                "checkpoints": checkpoints,
                "command": command,
                "versions": library_versions(),
                "file": weights_path.name,
                "qnet": hit["qnet"].config,
            },
        )
        return TargetResult(
            True, seed, hit["timesteps"], hit["eval"], checkpoints, weights_path, manifest_path
        )
    log(f"NO checkpoint of seeds {list(seeds)} scored {target} ± {tolerance}; nothing written")
    return TargetResult(False, None, None, None, checkpoints, None, None)
