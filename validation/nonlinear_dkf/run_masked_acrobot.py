"""A first measurement of the non-linear DKF on masked Acrobot (both angular velocities hidden):
the linear DKF against ``dynamics=mlp filter=ekf``, the same data, budget and seeds.

Protocol (the quick scale: 200 training, 50 test, 100 online episodes): collect with the
packaged expert, then per seed train each DKF with the dataset-derived defaults (n = 24, window
16, control, residual head; kalmanbc.training.run.dataset_defaults) at one shared budget
(8 epochs, batch 128, lr 3e-3, patience 5), then ``kalmanbc evaluate`` (test accuracy, the
linear probe's R² of the masked velocities from the filtered mean, 100 online episodes in the
deployment's window mode). One process at a time, one thread. Results: results.json here,
mean ± SE over seeds (SE = sample std / √seeds).

    OMP_NUM_THREADS=1 nice -n 10 python validation/nonlinear_dkf/run_masked_acrobot.py \
        --work /tmp/nldkf --seeds 0,1,2
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
VARIANTS = {
    "linear": [],
    "mlp-ekf": ["--policy-arg", "dynamics=mlp", "--policy-arg", "filter=ekf"],
    "mlp-ukf": ["--policy-arg", "dynamics=mlp", "--policy-arg", "filter=ukf"],
}
TRAIN = ["--epochs", "8", "--batch-size", "128", "--lr", "3e-3", "--patience", "5"]


def _cli(*args: str) -> str:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "kalmanbc", *args]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
    return out.stdout


def _mean_se(values: list[float]) -> dict[str, float]:
    se = statistics.stdev(values) / len(values) ** 0.5 if len(values) > 1 else float("nan")
    return {"mean": statistics.fmean(values), "se": se, "values": values}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    train, test = work / "train.npz", work / "test.npz"
    if not test.exists():
        _cli(
            "collect",
            "--env",
            "Acrobot-v1",
            "--mask",
            "4,5",
            "--episodes",
            "200",
            "--out",
            str(train),
            "--test-out",
            str(test),
            "--test-episodes",
            "50",
            "--quiet",
        )
    runs = {}
    for seed in seeds:
        for name in args.variants.split(","):
            run = work / f"{name}-{seed}"
            report = run / "evaluate.json"
            if not report.exists():
                t0 = time.time()
                if not (run / "best.pt").exists():
                    _cli(
                        "train",
                        str(train),
                        "--policy",
                        "dkf",
                        "--seed",
                        str(seed),
                        *TRAIN,
                        *VARIANTS[name],
                        "--out",
                        str(run),
                        "--quiet",
                    )
                t1 = time.time()
                rep = json.loads(
                    _cli(
                        "evaluate",
                        str(run),
                        "--test",
                        str(test),
                        "--episodes",
                        "100",
                        "--json",
                        "--quiet",
                    )
                )
                rep["_seconds"] = {"train": t1 - t0, "evaluate": time.time() - t1}
                report.write_text(json.dumps(rep))
            runs[(name, seed)] = json.loads(report.read_text())
            print(name, seed, "done", flush=True)
    (HERE / "results.json").write_text(json.dumps(_summary(runs, seeds), indent=1) + "\n")


def _summary(runs: dict, seeds: list[int]) -> dict:
    """Per variant and seed: online return, test accuracy, probe R² of the masked velocities,
    seconds; over seeds mean ± SE, and the paired difference of each variant from the linear."""
    per: dict[str, dict[str, list[float]]] = {}
    for (name, _seed), rep in sorted(runs.items(), key=lambda kv: (kv[0][0], kv[0][1])):
        r2 = rep["offline"]["confidence"]["probe"]["r2"]
        row = per.setdefault(name, {})
        for key, value in (
            ("online_return", rep["online"]["mean_return"]),
            ("test_accuracy", rep["offline"]["raw"]["accuracy"]),
            ("probe_r2_theta1_velocity", r2["θ1 velocity"]),
            ("probe_r2_theta2_velocity", r2["θ2 velocity"]),
            ("train_seconds", rep["_seconds"]["train"]),
        ):
            row.setdefault(key, []).append(value)
    out = {
        "setting": "Acrobot-v1, angular velocities masked (--mask 4,5); 200 train, 50 test, "
        "100 online episodes (window mode, seed 20000)",
        "train": " ".join(TRAIN),
        "seeds": seeds,
        "variants": {name: {k: _mean_se(v) for k, v in row.items()} for name, row in per.items()},
    }
    base = per.get("linear")
    for name, row in per.items():
        if name != "linear" and base is not None:
            out["variants"][name]["minus_linear"] = {
                k: _mean_se([a - b for a, b in zip(row[k], base[k], strict=True)]) for k in row
            }
    return out


if __name__ == "__main__":
    main()
