"""Does behavioural cloning beat a sub-optimal expert? FF, LSTM and DKF against an early DQN.

    python validation/run_suboptimal.py --seeds 0,1,2          # the committed run
    python validation/run_suboptimal.py --quick --out results/suboptimal-quick

The thesis reports that its FF and DKF "outperformed the policies their behavior was cloned
from" (Acrobot: expert -172.88 per episode, DKF -160.4). The experts here are early DQN
checkpoints at about the thesis's level (``kalmanbc expert train --target-return``, shipped in
kalmanbc/experts/ as ``dqn_Acrobot-v1-early`` and ``dqn_CartPole-v1-early``). Per environment:
collect the expert's training and test episodes, train FF, LSTM and DKF per seed (the
hyperparameters of ``kalmanbc/configs/acrobot-v1.json`` / ``cartpole-v0.json``, epochs capped
at ``--max-epochs``), and roll every policy AND the expert out on the SAME online episodes.

Writes ``results.json``, ``README.md`` (the table, and whether any model beats the expert) and
``returns.png`` under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kalmanbc.data import collect, evaluate_policy, load_expert
from kalmanbc.data.experts import EXPERTS_DIR, library_versions
from kalmanbc.evaluation.online import evaluate_online
from kalmanbc.evaluation.reproduce.settings import load_setting
from kalmanbc.files import atomic_save, atomic_write_json, atomic_write_text
from kalmanbc.policies import load_policy
from kalmanbc.training import TrainConfig, train_bc

HERE = Path(__file__).resolve().parent
SETTINGS = {
    "Acrobot-v1": {"expert": "dqn_Acrobot-v1-early.pt", "config": "acrobot-v1"},
    "CartPole-v1": {"expert": "dqn_CartPole-v1-early.pt", "config": "cartpole-v0"},
}
MODELS = ("ff", "lstm", "dkf")
NAMES = {"ff": "FF", "lstm": "LSTM", "dkf": "DKF"}


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def mean_se(x: list[float]) -> dict[str, float]:
    a = np.asarray(x, dtype=np.float64)
    se = float(a.std(ddof=1) / math.sqrt(a.size)) if a.size > 1 else float("nan")
    return {"mean": float(a.mean()), "se": se, "n": int(a.size)}


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--quick", action="store_true", help="CI-sized run (minutes)")
    p.add_argument("--seeds", default="0,1,2", help="training seeds (default 0,1,2)")
    p.add_argument("--envs", default=",".join(SETTINGS), help="environments")
    p.add_argument("--train-episodes", type=int, help="expert episodes to train on (400)")
    p.add_argument("--online-episodes", type=int, help="online episodes per policy (200)")
    p.add_argument("--max-epochs", type=int, help="cap on the configured epochs (5)")
    p.add_argument("--out", type=Path, default=HERE / "suboptimal")
    p.add_argument("--work", type=Path, help="runs and datasets (default OUT/work)")
    args = p.parse_args()
    torch.set_num_threads(1)
    seeds = [int(s) for s in args.seeds.split(",")]
    n_train = args.train_episodes or (30 if args.quick else 400)
    n_online = args.online_episodes or (20 if args.quick else 200)
    max_epochs = args.max_epochs or (1 if args.quick else 5)
    work = args.work or args.out / "work"
    t0 = time.perf_counter()
    # The command as it bears on the results (--out and --work only say where they go).
    flags = [f"--seeds {args.seeds}", f"--envs {args.envs}"] + [
        f"--{k.replace('_', '-')} {v}"
        for k, v in vars(args).items()
        if k in ("train_episodes", "online_episodes", "max_epochs") and v is not None
    ]
    results: dict[str, Any] = {
        "command": "python validation/run_suboptimal.py "
        + ("--quick " if args.quick else "")
        + " ".join(flags),
        "train_episodes": n_train,
        "online_episodes": n_online,
        "online_seed": 2,
        "max_epochs": max_epochs,
        "seeds": seeds,
        "envs": {},
        "versions": library_versions(),
    }
    for env_id in args.envs.split(","):
        t_env = time.perf_counter()
        spec = SETTINGS[env_id]
        cfg = load_setting(spec["config"])
        expert_path = EXPERTS_DIR / spec["expert"]
        expert = load_expert(env_id, path=expert_path)
        d = work / env_id
        d.mkdir(parents=True, exist_ok=True)
        data = d / "train.npz"
        if not data.is_file():
            log(f"{env_id}: collect {n_train} episodes with {spec['expert']}")
            collect(env_id, n_train, seed=0, expert=expert).save(data)
        # The expert on the very episodes the policies are evaluated on (same seeds).
        ev = evaluate_policy(expert, env_id, n_episodes=n_online, seed=2)
        entry: dict[str, Any] = {
            "expert": spec["expert"],
            "expert_manifest_eval": expert.manifest.get("eval") if expert.manifest else None,
            "expert_online": ev,
            "models": {},
        }
        for model in MODELS:
            mcfg = cfg["models"][model]
            per_seed = []
            for seed in seeds:
                run = d / f"{model}-seed{seed}"
                if not (run / "online.json").is_file():
                    log(f"{env_id}: train {model} seed {seed}")
                    train = {**mcfg["train"], "seed": seed}
                    train["epochs"] = min(int(train["epochs"]), max_epochs)
                    fit = train_bc(
                        data,
                        model,
                        run,
                        TrainConfig.from_dict(train),
                        policy_args=mcfg["policy_args"],
                        resume=True,
                        progress=False,
                    )
                    online = evaluate_online(
                        load_policy(run / "best.pt"), env_id, [], n_episodes=n_online, seed=2
                    )
                    online["val_accuracy"] = fit.to_dict()["best"]["val_accuracy"]
                    online.pop("returns", None)
                    atomic_write_json(run / "online.json", online)
                online = json.loads((run / "online.json").read_text())
                per_seed.append(
                    {
                        "seed": seed,
                        "mean_return": online["mean_return"],
                        "val_accuracy": online["val_accuracy"],
                    }
                )
            ms = mean_se([r["mean_return"] for r in per_seed])
            entry["models"][model] = {
                "per_seed": per_seed,
                "mean_return": ms,
                "minus_expert": ms["mean"] - ev["mean_return"],
                "seeds_above_expert": sum(r["mean_return"] > ev["mean_return"] for r in per_seed),
            }
        # Compute time summed over the invocations that built this environment's runs (a
        # resumed or split run reports its whole cost, not only its last part).
        spent = d / "seconds.json"
        total = (json.loads(spent.read_text())["seconds"] if spent.is_file() else 0.0) + (
            time.perf_counter() - t_env
        )
        atomic_write_json(spent, {"seconds": round(total, 1)})
        entry["seconds"] = round(total, 1)
        results["envs"][env_id] = entry
    results["wall_seconds"] = round(time.perf_counter() - t0, 1)
    results["seconds"] = round(sum(e["seconds"] for e in results["envs"].values()), 1)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "results.json", results)
    plot(results, args.out / "returns.png")
    atomic_write_text(args.out / "README.md", report(results))
    log(f"done in {results['wall_seconds']} s")
    return 0


def plot(r: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = list(r["envs"])
    fig, axes = plt.subplots(1, len(envs), figsize=(4.5 * len(envs), 3.6), squeeze=False)
    for ax, env_id in zip(axes[0], envs, strict=True):
        e = r["envs"][env_id]
        for i, m in enumerate(MODELS):
            ys = [s["mean_return"] for s in e["models"][m]["per_seed"]]
            ax.scatter(np.full(len(ys), i), ys, s=18)
            ax.errorbar(
                i + 0.15,
                e["models"][m]["mean_return"]["mean"],
                yerr=e["models"][m]["mean_return"]["se"],
                fmt="o",
                color="black",
            )
        ax.axhline(e["expert_online"]["mean_return"], color="red", ls="--", label="expert")
        ax.set_xticks(range(len(MODELS)), [NAMES[m] for m in MODELS])
        ax.set_ylabel("mean return per episode (each dot: one seed)")
        ax.set_title(f"{env_id}: early DQN expert")
        ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_save(path, lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)


def report(r: dict[str, Any]) -> str:
    lines = [
        "# Behavioural cloning against a sub-optimal expert",
        "",
        f"    {r['command']}",
        "",
        f"Compute: {r['seconds']:.0f} s on one core ("
        + ", ".join(f"{k} {e['seconds']:.0f} s" for k, e in r["envs"].items())
        + "), summed over the invocations that trained and evaluated the runs.",
        "",
        f"{r['train_episodes']} expert episodes to train on (seed 0); {len(r['seeds'])} "
        f"training seeds per model ({', '.join(map(str, r['seeds']))}); the configuration's "
        f"epochs, capped at {r['max_epochs']}; every policy and the expert rolled out on the "
        f"same {r['online_episodes']} online episodes (seed {r['online_seed']}), greedy. The "
        "comparison is paired: each seed's mean is over the very episodes the expert's is, so "
        "'beats' means by more than twice the standard error over seeds on these episodes "
        "(the expert's own standard error over episodes is in its row, for scale).",
        "",
        "| env | policy | mean return ± SE over seeds | minus the expert | seeds above the "
        "expert | per seed |",
        "|---|---|---|---|---|---|",
    ]
    verdict = []
    for env_id, e in r["envs"].items():
        ex = e["expert_online"]
        lines.append(
            f"| {env_id} | expert ({e['expert']}) | {ex['mean_return']:.2f} "
            f"(std {ex['std_return']:.1f} over episodes, SE "
            f"{ex['stderr_return']:.1f}) | | | |"
        )
        for m in MODELS:
            x = e["models"][m]
            ms = x["mean_return"]
            per = ", ".join(f"{s['mean_return']:.1f}" for s in x["per_seed"])
            lines.append(
                f"| | {NAMES[m]} | {ms['mean']:.2f} ± {ms['se']:.2f} | {x['minus_expert']:+.2f} "
                f"| {x['seeds_above_expert']} of {ms['n']} | {per} |"
            )
            beats = x["minus_expert"] > 2 * ms["se"] if ms["n"] > 1 else x["minus_expert"] > 0
            verdict.append(
                f"- {env_id}, {NAMES[m]}: {x['minus_expert']:+.2f} per episode against the "
                f"expert; {'beats it (by more than 2 SE)' if beats else 'does NOT beat it'}."
            )
    lines += ["", "## Verdict", "", *verdict, "", "![returns](returns.png)", ""]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
