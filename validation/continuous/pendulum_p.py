"""A first measurement on masked Pendulum (Pendulum-P: the angular velocity hidden).

Collect expert episodes of Pendulum-v1 with the shipped SAC expert and observation entry 2
(θ̇) masked, train FF, LSTM and DKF by behavioural cloning with quick settings (one seed each),
then evaluate each: offline on held-out test episodes (the continuous report, raw and after the
calibrator ``kalmanbc train`` chose on the validation episodes) and online (the policy's
median action, the default deployment). Writes ``results.json`` here; ``--table`` prints
``README.md``'s table of it.

    OMP_NUM_THREADS=1 nice -n 10 python validation/continuous/pendulum_p.py --work pp-work
    python validation/continuous/pendulum_p.py --table     # README.md's table of results.json

One seed, quick settings: a first look, not the issue's 10-seed measurement. Each step runs
alone (one process at a time), through the ``kalmanbc`` command line.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
EPISODES, TEST_EPISODES, ONLINE_EPISODES = 100, 20, 20
EPOCHS, BATCH = 40, 64
POLICIES = ("ff", "lstm", "dkf")


def _kbc(*args: str) -> Any:
    """Run ``python -m kalmanbc ARGS --json`` (one thread) and return its JSON output."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "kalmanbc", *args, "--json"]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
    return json.loads(out)


def table(results: dict) -> str:
    """The README's table (markdown) of ``results.json``."""
    e = results["expert_test"]
    rows = [
        "| policy | online return (mean ± SE) | test NLL raw / cal. | 90 % coverage raw / cal. "
        "| PIT error raw / cal. | MSE of the median raw / cal. | calibrator |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in POLICIES:
        r = results["policies"][name]
        raw, cal, on = r["offline_raw"], r["offline_calibrated"], r["online"]
        rows.append(
            f"| {name.upper()} | {on['mean_return']:.1f} ± {on['stderr_return']:.1f} "
            f"| {raw['nll']:.2f} / {cal['nll']:.2f} "
            f"| {raw['coverage']['0.9'][0]:.3f} / {cal['coverage']['0.9'][0]:.3f} "
            f"| {raw['pit_error']:.3f} / {cal['pit_error']:.3f} "
            f"| {raw['mse'][0]:.3f} / {cal['mse'][0]:.3f} | {r['calibrator']} |"
        )
    rows.append(
        f"| expert (SAC, on the test episodes) | {e['mean_return']:.1f} ± "
        f"{e['stderr_return']:.1f} | | | | | |"
    )
    return "\n".join(rows)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, help="folder for data and runs")
    ap.add_argument("--episodes", type=int, default=EPISODES)
    ap.add_argument("--epochs", type=int, default=EPOCHS)
    ap.add_argument("--table", action="store_true", help="print results.json's table and stop")
    args = ap.parse_args()
    if args.table:
        print(table(json.loads((HERE / "results.json").read_text())))
        return 0
    if args.work is None:
        ap.error("--work is needed to run the measurement")
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    data, test = work / "train.npz", work / "test.npz"
    t0 = time.time()
    info = _kbc(
        "collect", "--env", "Pendulum-v1", "--episodes", str(args.episodes), "--mask", "2",
        "--out", str(data), "--test-out", str(test), "--test-episodes", str(TEST_EPISODES),
        "--seed", "0", "--quiet",
    )  # fmt: skip
    results: dict = {
        "setting": "Pendulum-v1, observation entry 2 (angular velocity) masked",
        "seeds": 1,
        "episodes": args.episodes,
        "test_episodes": TEST_EPISODES,
        "online_episodes": ONLINE_EPISODES,
        "train": {"epochs": args.epochs, "batch_size": BATCH, "select": "loss", "seed": 0},
        # The expert's return on the training and on the test episodes (mean ± SE).
        "expert_train": info[0]["returns"],
        "expert_test": info[1]["returns"],
        "policies": {},
    }
    for policy in POLICIES:
        run = work / policy
        t1 = time.time()
        fit = _kbc(
            "train", str(data), "--policy", policy, "--out", str(run), "--epochs",
            str(args.epochs), "--batch-size", str(BATCH), "--select", "loss", "--seed", "0",
            "--quiet",
        )  # fmt: skip
        train_s = time.time() - t1
        ev = _kbc(
            "evaluate", str(run), "--test", str(test), "--episodes", str(ONLINE_EPISODES),
            "--quiet",
        )  # fmt: skip
        off, on = ev["offline"], ev["online"]
        results["policies"][policy] = {
            "train_seconds": round(train_s, 1),
            "best_epoch": fit.get("best_epoch"),
            "val": fit.get("best"),
            "calibrator": off["calibrator"],
            "offline_raw": {k: off["raw"][k] for k in ("nll", "coverage", "pit_error", "mse")},
            "offline_calibrated": {
                k: off["calibrated"][k] for k in ("nll", "coverage", "pit_error", "mse")
            },
            "crps_calibrated": off["calibrated"]["crps_per_dim"],
            "online": {
                k: on[k] for k in ("mean_return", "stderr_return", "n_episodes", "seed", "runner")
            },
        }
        print(policy, json.dumps(results["policies"][policy]["online"]), flush=True)
    results["seconds"] = round(time.time() - t0, 1)
    (HERE / "results.json").write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
