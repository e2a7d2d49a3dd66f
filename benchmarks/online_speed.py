"""Speed of online evaluation: env-steps per second, numpy vector envs against gymnasium's loop.

``evaluate_online`` of the FF, the LSTM and the DKF (the shipped configurations' policy
arguments, ``kalmanbc/configs/``) on masked CartPole-v1 (velocities hidden) and on Acrobot-v1,
each run twice in the same process: the old path, gymnasium's ``SyncVectorEnv`` of
per-environment Python objects (``vector_env="gymnasium"``) with the DKF's window covariance pass
recomputed every step (as before it was read from the DKF's cached grid), and the new one,
:class:`kalmanbc.data.vector_envs.NumpyVectorEnv` (``"numpy"``) with the cached pass. The two
are interleaved, in alternating order, ``--repeats`` times, and the figure is the ratio of the
median rates; each run also checks that both paths gave the same returns. The machine's load
average is recorded before and after (on a shared machine a ratio within one run is the figure
to trust).

The policies are trained briefly by behavioural cloning on the shipped expert's episodes (so that
the episodes are as long as a working policy makes them: 500 steps on CartPole for the DKF); with
``--quick`` (CI smoke) they are left at their random initialisation and a few episodes are run.
The DKF is deployed as trained (the sliding window) and also streamed (``dkf_stream``).

    python benchmarks/online_speed.py [--quick] [--episodes 200] [--n-envs 100] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

import kalmanbc
from kalmanbc.data import collect
from kalmanbc.evaluation.online import evaluate_online
from kalmanbc.policies import load_policy, make_policy
from kalmanbc.training import TrainConfig, train_bc

CONFIGS = Path(kalmanbc.__file__).resolve().parent / "configs"
# (env_id, config file, expert episodes to train on)
SETTINGS = (("CartPole-v1", "cartpole-v1-masked.json", 150), ("Acrobot-v1", "acrobot-v1.json", 60))
MODELS = ("ff", "lstm", "dkf")


def _policies(env_id: str, config: dict[str, Any], n_train: int, quick: bool, work: Path) -> dict:
    """``{name: (policy, mode)}``: trained on ``n_train`` expert episodes, or random with
    ``quick``; the DKF twice, as trained and streamed."""
    wrappers = config["wrappers"]
    d, A = (4, 2) if env_id.startswith("CartPole") else (6, 3)
    data = work / f"{env_id}.npz"
    if not quick:
        collect(env_id, n_train, seed=config["seeds"]["train"], wrappers=wrappers).save(data)
    out = {}
    for name in MODELS:
        model = config["models"][name]
        args = dict(model["policy_args"])
        if quick:
            if name == "dkf":
                args["dt"] = 0.02 if env_id.startswith("CartPole") else 0.2
            policy = make_policy(name, d, A, seed=0, **args)
        else:
            run = work / f"{env_id}-{name}"
            train_bc(data, name, run, TrainConfig(seed=0, **model["train"]), policy_args=args,
                     progress=False)  # fmt: skip
            policy = load_policy(run / "best.pt")
        out[name] = (policy, None)
        if name == "dkf":
            out["dkf_stream"] = (policy, "stream")
    return out


def _measure(policy: Any, mode: str | None, env_id: str, wrappers: list, args: Any) -> dict:
    """Old and new path interleaved ``args.repeats`` times: rates, their ratio, equal returns."""
    rates: dict[str, list[float]] = {"gymnasium": [], "numpy": []}
    returns: dict[str, list[float]] = {}
    steps = 0
    dkf_cache = getattr(policy, "window_covariances", None)
    for path in rates:  # warm up: the DKF's covariance grid, torch's first calls
        evaluate_online(policy, env_id, wrappers, n_episodes=1, mode=mode, vector_env=path)
    for r in range(args.repeats):
        order = ("gymnasium", "numpy") if r % 2 == 0 else ("numpy", "gymnasium")
        for path in order:
            if dkf_cache is not None:
                # The old path is the code before the numpy envs AND the DKF's window
                # covariances read from its grid: this instance recomputes them every step.
                policy.window_covariances = (lambda T: None) if path == "gymnasium" else dkf_cache
            t0 = time.perf_counter()
            rep = evaluate_online(policy, env_id, wrappers, n_episodes=args.episodes,
                                  seed=args.seed, mode=mode, n_envs=args.n_envs,
                                  vector_env=path)  # fmt: skip
            seconds = time.perf_counter() - t0
            steps = sum(rep["lengths"])
            rates[path].append(steps / seconds)
            returns[path] = rep["returns"]
    if dkf_cache is not None:
        del policy.window_covariances  # the class's method again
    old, new = statistics.median(rates["gymnasium"]), statistics.median(rates["numpy"])
    return {
        "mode": rep["runner"]["mode"],
        "env_steps": steps,
        "mean_length": steps / args.episodes,
        "old_steps_per_s": round(old),
        "new_steps_per_s": round(new),
        "speedup": round(new / old, 2),
        "speedups": [
            round(n / o, 2) for n, o in zip(rates["numpy"], rates["gymnasium"], strict=True)
        ],
        "same_returns": returns["gymnasium"] == returns["numpy"],
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", "--tiny", action="store_true", help="CI smoke: random policies")
    p.add_argument("--episodes", type=int, default=None, help="per run (200; 2 with --quick)")
    p.add_argument("--n-envs", type=int, default=100, help="environments (evaluate's default)")
    p.add_argument("--repeats", type=int, default=None, help="runs per path (3; 1 with --quick)")
    p.add_argument("--seed", type=int, default=2, help="online seed (the configs' own)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--json", action="store_true", help="(always JSON)")
    args = p.parse_args()
    args.episodes = args.episodes or (2 if args.quick else 200)
    args.repeats = args.repeats or (1 if args.quick else 3)
    torch.set_num_threads(args.threads)
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for env_id, config_file, n_train in SETTINGS:
            config = json.loads((CONFIGS / config_file).read_text())
            policies = _policies(env_id, config, n_train, args.quick, Path(tmp))
            results[config["name"]] = {
                name: _measure(policy, mode, env_id, config["wrappers"], args)
                for name, (policy, mode) in policies.items()
            }
    dkf = results["cartpole-v1-masked"]["dkf"]["speedup"]
    print(
        json.dumps(
            {
                "benchmark": "online_speed",
                "quick": args.quick,
                "episodes": args.episodes,
                "n_envs": args.n_envs,
                "repeats": args.repeats,
                "results": results,
                "targets": {"dkf_masked_cartpole_speedup": {"value": dkf, "target": 3.0,
                                                             "met": dkf >= 3.0}},
                "all_same_returns": all(r["same_returns"] for s in results.values()
                                        for r in s.values()),
                "seconds": round(time.perf_counter() - t0, 1),
                "torch_threads": torch.get_num_threads(),
                "cpu_count": os.cpu_count(),
                "load_avg_before": [round(x, 2) for x in load_before],
                "load_avg_after": [round(x, 2) for x in os.getloadavg()],
                "python": platform.python_version(),
            },
            indent=2,
        )
    )  # fmt: skip


if __name__ == "__main__":
    main()
