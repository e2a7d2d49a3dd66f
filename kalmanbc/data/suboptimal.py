"""Sub-optimal experts: a DQN checkpoint taken early in training, at a chosen return.

The thesis's Acrobot expert scored -172.88 per episode, far from what DQN reaches (about -77
here), and the thesis claims that behavioural cloning beat it. An epsilon-greedy expert is no
test of that claim: its errors are random, and a cloned policy averages them away. An early
checkpoint's errors are systematic (a partly learned Q-function), as the thesis's expert's were.

:func:`train_to_target` trains SB3's DQN (:func:`kalmanbc.data.experts.train_dqn`, the zoo's
hyperparameters), evaluates the greedy policy every ``eval_every`` environment steps over
``eval_episodes`` episodes, and keeps the FIRST checkpoint whose mean return lies in
``[target - tolerance, target + tolerance]``; it ships it like any expert (``dqn_<name>.pt``
and a manifest with the command, seed, versions, the evaluation and every checkpoint's score).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kalmanbc._io import atomic_write_json
from kalmanbc.core.checks import check_number, check_positive_int
from kalmanbc.data.experts import (
    EXPERTS_DIR,
    Expert,
    QNetwork,
    expert_env_id,
    library_versions,
    save_qnetwork,
    train_dqn,
    zoo_hyperparams,
)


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
    from kalmanbc.data.rollout import evaluate_policy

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
