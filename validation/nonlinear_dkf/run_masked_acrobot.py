"""A first measurement of the non-linear DKF on masked Acrobot (both angular velocities hidden):
the linear DKF against ``dynamics=mlp`` with ``filter=ekf`` and ``filter=ukf``, the same data,
budget and seeds.

Protocol (the quick scale: 200 training, 50 test, 100 online episodes): collect with the
packaged expert, then per seed train each DKF with the dataset-derived defaults (n = 24, window
16, control, residual head; kalmanbc.training.run.dataset_defaults) at one shared budget
(8 epochs, batch 128, lr 3e-3, patience 5), then ``kalmanbc evaluate`` (test accuracy, the
linear probe's R² of the masked velocities from the filtered mean, 100 online episodes in the
deployment's window mode). One process at a time, one thread. Results: results.json here,
mean ± SE over seeds (SE = sample std / √seeds).

    OMP_NUM_THREADS=1 nice -n 10 python validation/nonlinear_dkf/run_masked_acrobot.py \
        --work WORKDIR --seeds 0,1,2 --variants linear,mlp-ekf,mlp-ukf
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
    "ode-ekf": ["--policy-arg", "dynamics=ode", "--policy-arg", "filter=ekf"],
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
    parser.add_argument(
        "--summarise-only", action="store_true", help="no training: summarise the finished runs"
    )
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
            if args.summarise_only and not report.exists():
                continue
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
    (HERE / "results.json").write_text(json.dumps(_summary(runs), indent=1) + "\n")


def _figures(rep: dict) -> dict[str, float]:
    r2 = rep["offline"]["confidence"]["probe"]["r2"]
    return {
        "online_return": rep["online"]["mean_return"],
        "test_accuracy": rep["offline"]["raw"]["accuracy"],
        "probe_r2_theta1_velocity": r2["θ1 velocity"],
        "probe_r2_theta2_velocity": r2["θ2 velocity"],
        "train_seconds": rep["_seconds"]["train"],
    }


def _summary(runs: dict) -> dict:
    """Per variant: its seeds, and over them mean ± SE of the online return, test accuracy,
    probe R² of the masked velocities and training seconds; and the paired difference of each
    variant from the linear DKF over the seeds both have."""
    figs = {key: _figures(rep) for key, rep in runs.items()}
    names = sorted({name for name, _ in figs}, key=list(VARIANTS).index)
    out: dict = {
        "setting": "Acrobot-v1, angular velocities masked (--mask 4,5); 200 train, 50 test, "
        "100 online episodes (window mode, seed 20000)",
        "train": " ".join(TRAIN),
        "variants": {},
    }
    for name in names:
        seeds = sorted(s for n, s in figs if n == name)
        row = {"seeds": seeds}
        row |= {k: _mean_se([figs[name, s][k] for s in seeds]) for k in figs[name, seeds[0]]}
        both = [s for s in seeds if ("linear", s) in figs]
        if name != "linear" and both:
            row["minus_linear"] = {
                k: _mean_se([figs[name, s][k] - figs["linear", s][k] for s in both])
                for k in figs[name, both[0]]
            }
        out["variants"][name] = row
    return out


if __name__ == "__main__":
    main()
