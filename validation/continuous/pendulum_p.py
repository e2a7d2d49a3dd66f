"""Behavioural cloning on Pendulum-v1, full and masked (Pendulum-P, Pendulum-V), several seeds.

Collect expert episodes of Pendulum-v1 with the shipped SAC expert (100 training, 20 test,
acting on the true state), with the setting's observation entries masked, train policies by
behavioural cloning on the squashed-Gaussian head's β-NLL (``--nll-beta``, 0.5 by default; 0 is
the plain NLL, which never learns the swing-up), then evaluate each run: offline on the test
episodes (raw and after the calibrator ``kalmanbc train`` chose on the validation episodes) and
online (the policy's own median action, the default deployment). Settings:

    full   the observation [cos θ, sin θ, θ̇] (FF only: the budget check)
    P      θ̇ masked, [cos θ, sin θ, 0]   (Pendulum-P)
    V      cos θ and sin θ masked, [0, 0, θ̇]   (Pendulum-V)

    OMP_NUM_THREADS=1 nice -n 10 python validation/continuous/pendulum_p.py --work pp-work \\
        --setting full --setting P --setting V --seeds 3
    python validation/continuous/pendulum_p.py --table     # README.md's tables of results.json

Each seed is the seed of the weights, the batches and the validation split; the data are the
same for every seed. Each step runs alone (one process at a time), through the ``kalmanbc``
command line. A run adds its settings to ``results.json`` here (a setting run again replaces
its entry).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
EPISODES, TEST_EPISODES, ONLINE_EPISODES = 100, 20, 50
EPOCHS, BATCH, WINDOW, NLL_BETA = 40, 64, 16, 0.5
#: setting -> (observation entries masked, policies, description)
SETTINGS: dict[str, tuple[str | None, tuple[str, ...], str]] = {
    "full": (None, ("ff",), "Pendulum-v1, the full observation [cos θ, sin θ, θ̇]"),
    "P": ("2", ("ff", "lstm", "dkf"), "Pendulum-P: θ̇ masked, [cos θ, sin θ, 0]"),
    "V": ("0,1", ("ff", "lstm", "dkf"), "Pendulum-V: cos θ and sin θ masked, [0, 0, θ̇]"),
}
_OFFLINE_KEYS = ("nll", "coverage", "pit_error", "mse")


def _kbc(*args: str) -> Any:
    """Run ``python -m kalmanbc ARGS --json`` (one thread) and return its JSON output."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "kalmanbc", *args, "--json"]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
    return json.loads(out)


def _mean_se(xs: list[float]) -> tuple[float, float]:
    """The mean and its standard error (sample std / √n; 0 for one value)."""
    n = len(xs)
    m = sum(xs) / n
    if n < 2:
        return m, 0.0
    return m, math.sqrt(sum((x - m) ** 2 for x in xs) / (n - 1) / n)


def _summary(runs: list[dict]) -> dict[str, Any]:
    """Across seeds: the online return, the calibrated 90 % coverage and PIT error (mean, SE)."""
    return {
        "online_return": _mean_se([r["online"]["mean_return"] for r in runs]),
        "coverage90_cal": _mean_se([r["offline_calibrated"]["coverage"]["0.9"][0] for r in runs]),
        "pit_error_cal": _mean_se([r["offline_calibrated"]["pit_error"] for r in runs]),
        "coverage90_raw": _mean_se([r["offline_raw"]["coverage"]["0.9"][0] for r in runs]),
        "pit_error_raw": _mean_se([r["offline_raw"]["pit_error"] for r in runs]),
        "train_seconds": _mean_se([r["train_seconds"] for r in runs]),
    }


def table(results: dict) -> str:
    """The README's tables (markdown) of ``results.json``, one per setting."""
    out = []
    for name in (n for n in SETTINGS if n in results["settings"]):
        res = results["settings"][name]
        e = res["expert_test"]
        n = res["seeds"]
        out += [
            f"**{res['setting']}** ({n} seed{'s' if n > 1 else ''}, {res['online_episodes']} "
            f"online episodes each, β = {res['train']['nll_beta']}):",
            "",
            "| policy | online return (mean ± SE over seeds) | per seed | 90 % coverage raw / "
            "cal. | PIT error raw / cal. | train s |",
            "|---|---|---|---|---|---|",
        ]
        for policy in (p for p in SETTINGS[name][1] if p in res["policies"]):
            pr = res["policies"][policy]
            s = pr["summary"]
            per_seed = ", ".join(f"{r['online']['mean_return']:.0f}" for r in pr["runs"])
            out.append(
                f"| {policy.upper()} | {s['online_return'][0]:.1f} ± {s['online_return'][1]:.1f} "
                f"| {per_seed} | {s['coverage90_raw'][0]:.3f} / {s['coverage90_cal'][0]:.3f} "
                f"| {s['pit_error_raw'][0]:.3f} / {s['pit_error_cal'][0]:.3f} "
                f"| {s['train_seconds'][0]:.0f} |"
            )
        out += [
            f"| expert (SAC, true state, test episodes) | {e['mean_return']:.1f} ± "
            f"{e['stderr_return']:.1f} | | | | |",
            "",
        ]
    return "\n".join(out)


def _run_setting(name: str, work: Path, args: argparse.Namespace) -> dict[str, Any]:
    mask, policies, desc = SETTINGS[name]
    work.mkdir(parents=True, exist_ok=True)
    data, test = work / "train.npz", work / "test.npz"
    t0 = time.time()
    info = _kbc(
        "collect", "--env", "Pendulum-v1", "--episodes", str(args.episodes), *(
            ["--mask", mask] if mask else []
        ), "--out", str(data), "--test-out", str(test), "--test-episodes", str(TEST_EPISODES),
        "--seed", "0", "--quiet",
    )  # fmt: skip
    res: dict[str, Any] = {
        "setting": desc,
        "mask": mask,
        "seeds": args.seeds,
        "episodes": args.episodes,
        "test_episodes": TEST_EPISODES,
        "online_episodes": args.online_episodes,
        "train": {
            "epochs": args.epochs,
            "batch_size": BATCH,
            "patience": 5,
            "select": "loss",
            "nll_beta": args.nll_beta,
            "window": WINDOW,
            "data_seed": 0,
        },
        "expert_train": info[0]["returns"],
        "expert_test": info[1]["returns"],
        "policies": {},
    }
    for policy in policies:
        runs = []
        for seed in range(args.seeds):
            run = work / f"{policy}-seed{seed}"
            window = [] if policy == "ff" else ["--seq-len", str(WINDOW)]
            t1 = time.time()
            fit = _kbc(
                "train", str(data), "--policy", policy, *window, "--out", str(run),
                "--epochs", str(args.epochs), "--batch-size", str(BATCH), "--select", "loss",
                "--nll-beta", str(args.nll_beta), "--seed", str(seed), "--quiet",
            )  # fmt: skip
            train_s = time.time() - t1
            ev = _kbc(
                "evaluate", str(run), "--test", str(test), "--episodes",
                str(args.online_episodes), "--quiet",
            )  # fmt: skip
            off, on = ev["offline"], ev["online"]
            r = {
                "seed": seed,
                "train_seconds": round(train_s, 1),
                "best_epoch": fit.get("best_epoch"),
                "calibrator": off["calibrator"],
                "offline_raw": {k: off["raw"][k] for k in _OFFLINE_KEYS},
                "offline_calibrated": {k: off["calibrated"][k] for k in _OFFLINE_KEYS},
                "online": {
                    k: on[k]
                    for k in ("mean_return", "stderr_return", "n_episodes", "seed", "runner")
                },
            }
            runs.append(r)
            print(name, policy, seed, round(on["mean_return"], 1), f"{train_s:.0f}s", flush=True)
        res["policies"][policy] = {"runs": runs, "summary": _summary(runs)}
    res["seconds"] = round(time.time() - t0, 1)
    res["load_average_after"] = os.getloadavg()
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, help="folder for data and runs")
    ap.add_argument("--setting", action="append", choices=sorted(SETTINGS), default=[])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=EPISODES)
    ap.add_argument("--epochs", type=int, default=EPOCHS)
    ap.add_argument("--online-episodes", type=int, default=ONLINE_EPISODES)
    ap.add_argument("--nll-beta", type=float, default=NLL_BETA)
    ap.add_argument("--table", action="store_true", help="print results.json's tables and stop")
    args = ap.parse_args()
    path = HERE / "results.json"
    if args.table:
        print(table(json.loads(path.read_text())))
        return 0
    if args.work is None or not args.setting:
        ap.error("--work and at least one --setting are needed to run the measurement")
    results = json.loads(path.read_text()) if path.exists() else {}
    results.setdefault("settings", {})
    for name in args.setting:
        results["settings"][name] = _run_setting(name, args.work / name, args)
        path.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    print(table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
