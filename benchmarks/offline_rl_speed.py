"""Updates per second of the offline RL learners, per encoder, on CPU with one thread.

    python benchmarks/offline_rl_speed.py --json            # the committed figures
    python benchmarks/offline_rl_speed.py --tiny --json     # CI's smoke size

Times ``learner.update`` (batch fetch included, as the training loop runs it) on synthetic
transitions shaped like Acrobot's (d = 6, 3 actions), with the network d3rlpy's anchor uses for
the FF (two hidden layers of 256; ``validation/offline_rl/d3rlpy_anchor.py``), batch 256, and
reports both the wall-clock rate and the rate per CPU second of this process (on a shared
machine the wall clock also measures the other processes). The machine's load average is in the
output.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

from kalmanbc.data import synthetic_dataset
from kalmanbc.data.transitions import TransitionWindows
from kalmanbc.training.offline_rl import OfflineRLConfig, make_learner

CASES = {
    "ff": {"hidden": 256, "hidden_layers": 2},
    "lstm": {"hidden": 32, "window": 8},
    "dkf": {"dt": 0.2, "latent_dim": 16, "window": 16, "control": True, "method": "euler"},
}


def time_case(algo: str, policy: str, steps: int, batch: int) -> dict[str, float]:
    ds = synthetic_dataset([100] * 40, obs_dim=6, n_actions=3, seed=0)
    ds.obs[:, 0] = ds.obs[:, 0] / 1e4  # the synthetic step counter, brought to scale
    ds.next_obs[:, 0] = ds.next_obs[:, 0] / 1e4
    cfg = OfflineRLConfig.from_dict({"algo": algo, "batch_size": batch})
    learner = make_learner(algo, policy, ds, dict(CASES[policy]), cfg)
    items = TransitionWindows(
        ds, learner.policy.context_length, prev_action=learner.policy.uses_prev_action
    )
    g = torch.Generator().manual_seed(0)

    def step() -> None:
        learner.update(items.get_batch(torch.randint(len(items), (batch,), generator=g).numpy()))

    for _ in range(max(2, steps // 10)):  # warm-up
        step()
    w0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        step()
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    return {"updates_per_s": steps / wall, "updates_per_cpu_s": steps / cpu, "steps": steps}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiny", action="store_true", help="a few steps (a smoke test)")
    p.add_argument("--json", action="store_true", help="print JSON")
    args = p.parse_args()
    torch.set_num_threads(1)
    steps = {"ff": 3, "lstm": 2, "dkf": 2} if args.tiny else {"ff": 300, "lstm": 100, "dkf": 40}
    results = []
    for policy in CASES:
        for algo in ("cql", "iql"):
            r = time_case(algo, policy, steps[policy], 16 if args.tiny else 256)
            results.append({"algo": algo, "encoder": policy, **r})
    out = {
        "batch_size": 16 if args.tiny else 256,
        "load_average": list(os.getloadavg()),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "results": results,
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for r in results:
            print(
                f"{r['algo']:>4} {r['encoder']:>4}: {r['updates_per_s']:8.1f} updates/s, "
                f"{r['updates_per_cpu_s']:8.1f} per CPU second"
            )
    return 0 if np.all([np.isfinite(r["updates_per_s"]) for r in results]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
