"""Train one d3rlpy learner on a kalmanbc dataset and export its greedy policy (TorchScript).

Runs inside the d3rlpy virtual environment that ``d3rlpy_anchor.py`` builds: it imports numpy,
torch and d3rlpy only, never kalmanbc (d3rlpy 2.8 pins a gymnasium that kalmanbc cannot use).

The dataset is read with numpy alone. d3rlpy's episodes are cut where a step is terminal or a
timeout, so ``terminals`` = the data's ``terminated`` and ``timeouts`` = its ``truncated``, plus the
last step of any episode that ends with neither flag (an episode cut short when it was stored),
so that no d3rlpy episode runs across two of ours. d3rlpy bootstraps from the next stored
observation and drops the last step of an episode that was not terminated (it has no successor
in its format): one transition per truncated episode.

Writes ``OUT/policy.pt`` (``save_policy``: the greedy action as a function of a (n, d) float32
observation batch; for BCQ the argmax over the actions the imitator allows) and
``OUT/train.json`` (the updates per second counting the update calls alone, per wall-clock
second and per CPU second of this process, the wall time,
the losses of the last steps, the versions).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import d3rlpy
import numpy as np
import torch


def mdp_dataset(path: Path, n_actions: int) -> tuple[d3rlpy.dataset.MDPDataset, dict[str, int]]:
    """The kalmanbc ``.npz`` at ``path`` as a discrete-action d3rlpy MDPDataset."""
    with np.load(path, allow_pickle=False) as z:
        obs = np.asarray(z["obs"], dtype=np.float32)
        action = np.asarray(z["action"], dtype=np.int64)
        reward = np.asarray(z["reward"], dtype=np.float32)
        terminated = np.asarray(z["terminated"], dtype=bool)
        truncated = np.asarray(z["truncated"], dtype=bool)
        episode = np.asarray(z["episode"], dtype=np.int64)
    last = np.ones(len(episode), dtype=bool)
    last[:-1] = episode[1:] != episode[:-1]
    if np.any((terminated | truncated) & ~last):
        raise ValueError(f"{path.name}: a step is flagged terminated/truncated inside an episode")
    # d3rlpy 2.8.1 refuses a step that is both: a terminal is the stronger end (no bootstrap).
    timeouts = last & ~terminated
    dataset = d3rlpy.dataset.MDPDataset(
        observations=obs,
        actions=action,
        rewards=reward,
        terminals=terminated.astype(np.float32),
        timeouts=timeouts.astype(np.float32),
        action_space=d3rlpy.ActionSpace.DISCRETE,
        action_size=n_actions,
    )
    counts = {
        "steps": len(obs),
        "episodes": int(last.sum()),
        "terminated_episodes": int(terminated.sum()),
        "transitions": int(dataset.transition_count),
    }
    return dataset, counts


def make_algo(args: argparse.Namespace) -> Any:
    """DiscreteCQL or DiscreteBCQ with the anchor's shared settings; the rest d3rlpy's defaults."""
    common = {
        "learning_rate": args.lr,
        "batch_size": args.batch_size,
        "gamma": args.gamma,
        "encoder_factory": d3rlpy.models.VectorEncoderFactory(
            hidden_units=[args.hidden, args.hidden]
        ),
        "target_update_interval": args.target_update_interval,
    }
    if args.algo == "cql":
        config = d3rlpy.algos.DiscreteCQLConfig(**common)
    else:
        config = d3rlpy.algos.DiscreteBCQConfig(**common)
    return config.create(device=False)  # False: the CPU


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--n-actions", type=int, required=True)
    p.add_argument("--algo", choices=("cql", "bcq"), required=True)
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--batch-size", type=int, required=True)
    p.add_argument("--hidden", type=int, required=True)
    p.add_argument("--lr", type=float, required=True)
    p.add_argument("--gamma", type=float, required=True)
    p.add_argument("--target-update-interval", type=int, required=True)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()

    torch.set_num_threads(1)
    d3rlpy.seed(args.seed)  # python, numpy and torch generators: the batches and the weights
    t_start = time.perf_counter()
    dataset, counts = mdp_dataset(args.data, args.n_actions)
    algo = make_algo(args)
    algo.build_with_dataset(dataset)

    update_seconds = update_cpu_seconds = 0.0
    tail = max(1, min(1000, args.steps // 10))  # the losses averaged over the last steps
    losses: dict[str, list[float]] = {}
    t_loop = time.perf_counter()
    for step in range(args.steps):
        batch = dataset.sample_transition_batch(args.batch_size)
        t0, c0 = time.perf_counter(), time.process_time()
        metrics = algo.update(batch)
        update_seconds += time.perf_counter() - t0
        update_cpu_seconds += time.process_time() - c0  # less sensitive to a shared machine
        if step >= args.steps - tail:
            for k, v in metrics.items():
                losses.setdefault(k, []).append(float(v))
    loop_seconds = time.perf_counter() - t_loop

    args.out.mkdir(parents=True, exist_ok=True)
    tmp = args.out / f".policy-{os.getpid()}.pt"  # save_policy picks its format by the suffix
    algo.save_policy(str(tmp))
    os.replace(tmp, args.out / "policy.pt")
    # The exported graph must act as the learner does: compare on the first stored observations.
    probe = np.asarray(dataset.episodes[0].observations[:256], dtype=np.float32)
    exported = torch.jit.load(str(args.out / "policy.pt"))(torch.from_numpy(probe)).numpy()
    agreement = float(np.mean(exported.reshape(-1) == algo.predict(probe).reshape(-1)))
    report = {
        "algo": type(algo).__name__,
        "seed": args.seed,
        "steps": args.steps,
        "config": {
            "batch_size": args.batch_size,
            "hidden_units": [args.hidden, args.hidden],
            "learning_rate": args.lr,
            "gamma": args.gamma,
            "target_update_interval": args.target_update_interval,
            "d3rlpy_config": algo.config.serialize_to_dict(),
        },
        "data": counts,
        "updates_per_second": args.steps / update_seconds,
        "updates_per_cpu_second": args.steps / update_cpu_seconds,
        "steps_per_second_with_sampling": args.steps / loop_seconds,
        "update_seconds": update_seconds,
        "update_cpu_seconds": update_cpu_seconds,
        "loop_seconds": loop_seconds,
        "wall_seconds": time.perf_counter() - t_start,
        "export_agreement": agreement,
        "final_losses": {k: float(np.mean(v)) for k, v in losses.items()},
        "loss_window_steps": tail,
        "torch_threads": torch.get_num_threads(),
        "versions": {
            "d3rlpy": d3rlpy.__version__,
            "torch": torch.__version__,
            "numpy": np.__version__,
            "python": platform.python_version(),
        },
    }
    tmp_json = args.out / f".train.json.{os.getpid()}"
    tmp_json.write_text(json.dumps(report, indent=2) + "\n")
    os.replace(tmp_json, args.out / "train.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
