"""Speed of dataset collection: the thesis's 800 + 400 CartPole-v1 episodes with the shipped expert.

Target: 1,200 CartPole-v1 episodes in under 60 s on 2 cores. Prints one JSON object
(``--json`` is accepted for uniformity with the other benchmarks; the output is always JSON).

    python benchmarks/collect_speed.py [--env CartPole-v1] [--episodes 1200] [--n-envs 16]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import torch

from kalmanbc.data.collect import collect


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="CartPole-v1")
    p.add_argument("--episodes", type=int, default=1200)
    p.add_argument("--n-envs", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--epsilon", type=float, default=0.0)
    p.add_argument("--mask", default=None, help="e.g. 1,3 (timed with the mask wrapper)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--json", action="store_true", help="(always JSON)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    wrappers = (
        []
        if args.mask is None
        else [{"kind": "mask", "indices": [int(i) for i in args.mask.split(",")]}]
    )
    t0 = time.perf_counter()
    ds = collect(
        args.env,
        args.episodes,
        seed=args.seed,
        wrappers=wrappers,
        epsilon=args.epsilon,
        n_envs=args.n_envs,
    )
    seconds = time.perf_counter() - t0
    s = ds.summary()
    print(
        json.dumps(
            {
                "benchmark": "collect_speed",
                "env_id": args.env,
                "episodes": s["episodes"],
                "transitions": s["transitions"],
                "n_envs": args.n_envs,
                "wrappers": wrappers,
                "epsilon": args.epsilon,
                "seconds": round(seconds, 2),
                "transitions_per_s": round(s["transitions"] / seconds),
                "mean_return": s["returns"]["mean_return"],
                "target_seconds": 60.0,
                "meets_target": seconds < 60.0,
                "torch_threads": torch.get_num_threads(),
                "cpu_count": os.cpu_count(),
                "load_avg_1min": os.getloadavg()[0],
                "python": platform.python_version(),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
