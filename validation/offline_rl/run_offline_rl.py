"""Offline RL against behavioural cloning and the behaviour policy, on D4RL-style datasets.

    python validation/offline_rl/run_offline_rl.py --seeds 0,1,2            # train and evaluate
    python validation/offline_rl/run_offline_rl.py --seeds 0,1,2 --peers --cells d3rlpy
    python validation/offline_rl/run_offline_rl.py --quick --out results/offline-rl-quick
    python validation/offline_rl/run_offline_rl.py --report --seeds 0,1,2,3,4,5,6,7,8,9
                                                  # the committed tables and plots (some cells
                                                  # have 10 seeds, most 1 or 3)

Per environment (Acrobot-v1, CartPole-v1): the datasets of ``kalmanbc collect --recipe`` (400
training and 100 held-out episodes each): ``medium`` (the early DQN checkpoint, epsilon 0.1) and
``mixed`` (``kalmanbc dataset merge random:0.5 expert:0.5``), fully observed or masked (the
velocities hidden: Acrobot's angular velocities, CartPole's two velocities). Per cell (an
environment, a dataset, full or masked observation, an algorithm, an encoder) and seed: train
(``kalmanbc train --algo bc|cql|iql --policy ff|lstm|dkf``), roll the policy out greedily on the
same 200 online episodes (seed 2) as the behaviour policy itself, and estimate its discounted
return by fitted Q evaluation on the held-out episodes (``kalmanbc evaluate --ope``). With
``--peers`` the peer's cells run too: d3rlpy's DiscreteCQL (``d3rlpy_anchor.py``, in a venv of its
own) on the same data, seeds and online episodes, so that the comparison is paired by seed.

Every run directory and its evaluation is kept under ``--work``; running the script again skips
what is done (an interrupted training resumes). ``--cells`` runs a subset (a substring of the
cell names), so two processes can share the cells; ``--report`` writes ``results.json``,
``results.md`` and ``returns.png`` / ``fqe.png`` under ``--out`` from what is there.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kalmanbc.data import load_dataset, load_expert, run_episodes
from kalmanbc.data.recipes import collect_recipe, describe_file, merge
from kalmanbc.evaluation.evaluate import evaluate
from kalmanbc.files import atomic_write_json, atomic_write_text, save_png
from kalmanbc.training import TrainConfig, train_bc
from kalmanbc.training.offline_rl import OfflineRLConfig, resume_offline, train_offline
from kalmanbc.training.offline_rl.fqe import FQEConfig

HERE = Path(__file__).resolve().parent
ENVS = {"acrobot": ("Acrobot-v1", [4, 5]), "cartpole": ("CartPole-v1", [1, 3])}
N_TRAIN, N_TEST, N_ONLINE, ONLINE_SEED = 400, 100, 200, 2
SEEDS = {"train": 0, "test": 1}

#: the encoders: the BC configurations of kalmanbc/configs where they exist (FF 2x64, the LSTM
#: of 16 units on windows of 4 as on Acrobot); the DKF takes the dataset rule
#: (kalmanbc.training.run.dataset_defaults) on windows
ENCODERS: dict[str, dict[str, Any]] = {
    "ff": {"hidden": 64, "hidden_layers": 2},
    "lstm": {"hidden": 32, "window": 8},
    "dkf": {},
    # the BC-DKF of the same cell and seed, its filter fixed: the learners train heads on its
    # belief (kalmanbc train --init RUN --freeze-encoder)
    "dkf-bc": {},
    # the DKF without the previous action as its control input: on masked Acrobot the data's
    # actions persist (a_t = a_{t-1} on 62 % of the steps) and a clone that reads a_{t-1} copies it
    "dkf-nc": {"control": False},
    "dkf-nc-bc": {},
}
#: the policy kind of an encoder that is a settings variant of another (default: its own name)
KIND: dict[str, str] = {"dkf-nc": "dkf"}
#: cloning: the FF as on Acrobot, the LSTM and the DKF as on masked CartPole (kalmanbc/configs)
BC_TRAIN: dict[str, dict[str, Any]] = {
    "ff": {"lr": 1e-3, "batch_size": 128, "epochs": 15, "patience": 4},
    "lstm": {"lr": 1e-2, "batch_size": 512, "epochs": 6, "patience": 2},
    "dkf": {"lr": 1e-2, "batch_size": 512, "epochs": 6, "patience": 3, "ema": 0.995},
    # screened on masked Acrobot (screens.json: bcdkf-v1-nocontrol): longer, smaller batches
    "dkf-nc": {"lr": 3e-3, "batch_size": 128, "epochs": 15, "patience": 4, "ema": 0.99},
}
RL_TRAIN = {"batch_size": 256, "lr": 1e-3, "tau": 0.05, "eval_every": 1_000}
RL_ALGO = {
    "cql": {"alpha": 0.5},
    "iql": {"expectile": 0.8, "beta": 3.0},
    # the IQL paper's (and CORL's) AntMaze settings, a higher expectile and a sharper policy
    # (its locomotion settings are 0.7 and 3)
    "iql-e9b10": {"expectile": 0.9, "beta": 10.0},
}
#: the learner of each of RL_ALGO's settings (a settings variant is named after its learner)
LEARNER = {"cql": "cql", "iql": "iql", "iql-e9b10": "iql"}
#: steps for the recurrent encoders (a DKF step costs about ten FF steps)
RL_STEPS = {"ff": 8_000, "lstm": 5_000, "dkf": 3_000, "dkf-bc": 8_000, "dkf-nc-bc": 8_000}
FQE = {"steps": 3_000, "n_fits": 2}

#: (env, dataset, observation, algo, encoder), in the order they run
CELLS: list[tuple[str, str, str, str, str]] = [
    *[("acrobot", "mixed", "full", a, "ff") for a in ("bc", "cql", "iql")],
    *[("cartpole", "mixed", "full", a, "ff") for a in ("bc", "cql", "iql")],
    *[("acrobot", "medium", "full", a, "ff") for a in ("bc", "cql", "iql", "iql-e9b10")],
    # the LSTM encoder of the masked cells on the full observation
    *[("acrobot", "medium", "full", a, "lstm") for a in ("bc", "iql")],
    *[("cartpole", "medium", "full", a, "ff") for a in ("bc", "cql", "iql")],
    *[
        (env, "medium", "masked", a, e)
        for env in ("acrobot", "cartpole")
        for a in ("bc", "iql", "cql")
        for e in ("dkf", "lstm")
    ],
    *[
        (env, "medium", "masked", a, "dkf-bc")
        for env in ("cartpole", "acrobot")
        for a in ("iql", "cql")
    ],
    ("acrobot", "medium", "masked", "bc", "dkf-nc"),
    *[("acrobot", "medium", "masked", a, "dkf-nc-bc") for a in ("cql", "iql")],
]
#: the peer on the same data, seeds and online episodes: d3rlpy's DiscreteCQL (its own venv,
#: d3rlpy_anchor.py), with as many updates as the FF learners; its MLP encoder is 256-256
PEERS: list[tuple[str, str, str, str, str]] = [("acrobot", "medium", "full", "d3rlpy-cql", "mlp")]
PEER_STEPS = RL_STEPS["ff"]


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def cell_name(cell: tuple[str, ...]) -> str:
    return "-".join(cell)


def mean_se(x: list[float]) -> dict[str, Any]:
    """Mean and standard error over seeds (``se`` None for one seed)."""
    a = np.asarray(x, dtype=np.float64)
    se = float(a.std(ddof=1) / math.sqrt(a.size)) if a.size > 1 else None
    return {"mean": float(a.mean()), "se": se, "n": int(a.size)}


# --------------------------------------------------------------------------- data
def datasets(work: Path, env: str, quick: bool) -> dict[str, Path]:
    """The env's datasets (made once): ``{medium,mixed}[-masked][-test]`` -> path."""
    env_id, mask = ENVS[env]
    n_train, n_test = (40, 12) if quick else (N_TRAIN, N_TEST)
    out: dict[str, Path] = {}
    for obs in ("full", "masked"):
        wrappers = [{"kind": "mask", "indices": mask}] if obs == "masked" else []
        suffix = "" if obs == "full" else "-masked"
        for split, n, seed in (("", n_train, SEEDS["train"]), ("-test", n_test, SEEDS["test"])):
            parts = {}
            for recipe in ("medium", "expert", "random"):
                path = work / "data" / f"{env}-{recipe}{suffix}{split}.npz"
                if not path.is_file():
                    log(f"collect {path.name}")
                    # expert and random are collected for the mixed dataset's halves only
                    size = n if recipe == "medium" else n // 2
                    ds = collect_recipe(env_id, recipe, size, seed=seed, wrappers=wrappers)
                    ds.save(path)
                parts[recipe] = path
            mixed = work / "data" / f"{env}-mixed{suffix}{split}.npz"
            if not mixed.is_file():
                sources = [
                    (describe_file(parts[r], load_dataset(parts[r])), 0.5, parts[r].name)
                    for r in ("random", "expert")
                ]
                merge(sources, n_episodes=n, seed=seed).save(mixed)
            out[f"medium{suffix}{split}"] = parts["medium"]
            out[f"mixed{suffix}{split}"] = mixed
    return out


def behaviour_online(work: Path, env: str, data: str, obs: str, n: int) -> dict[str, Any]:
    """The behaviour policy's own return on the online episodes (it acts on the true state)."""
    path = work / "behaviour" / f"{env}-{data}-{obs}.json"
    if path.is_file():
        return json.loads(path.read_text())
    env_id, _ = ENVS[env]
    if data == "medium":
        from kalmanbc.data.experts import EXPERTS_DIR

        expert = load_expert(env_id, epsilon=0.1, path=EXPERTS_DIR / f"dqn_{env_id}-early.pt")
        r = run_episodes(env_id, expert, n, ONLINE_SEED, record=False).returns
    else:  # mixed: half the episodes random, half the expert, as the data were drawn
        half = n // 2
        rand = load_expert(env_id, epsilon=1.0)
        r = np.concatenate(
            [
                run_episodes(env_id, rand, n, ONLINE_SEED, record=False).returns[:half],
                run_episodes(env_id, load_expert(env_id), n, ONLINE_SEED, record=False).returns[
                    half:
                ],
            ]
        )
    out = {"returns": [float(x) for x in r], **mean_se(list(r))}
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, out)
    return out


# --------------------------------------------------------------------------- one run
def run_dir(work: Path, cell: tuple[str, ...], seed: int) -> Path:
    """Where one cell's run of one seed lives (its ``evaluation.json`` once done)."""
    return work / "runs" / cell_name(cell) / f"seed{seed}"


def data_key(cell: tuple[str, ...]) -> str:
    """The cell's training dataset in :func:`datasets`' names (``KEY-test``: its held-out one)."""
    return cell[1] + ("" if cell[2] == "full" else "-masked")


def run_cell(work: Path, cell: tuple[str, ...], seed: int, data: dict[str, Path], quick: bool):
    algo, enc = cell[3], cell[4]
    train_path, test_path = data[data_key(cell)], data[data_key(cell) + "-test"]
    run = run_dir(work, cell, seed)
    done = run / "evaluation.json"
    if done.is_file():
        return json.loads(done.read_text())
    t0 = time.perf_counter()
    args = dict(ENCODERS[enc])
    if algo == "bc":
        cfg = TrainConfig(**{**BC_TRAIN[enc], "seed": seed, **({"epochs": 2} if quick else {})})
        resume = (run / "checkpoint.pt").is_file()
        kind = KIND.get(enc, enc)
        result = train_bc(
            train_path, kind, run, cfg, policy_args=args, resume=resume, progress=False
        )
        train_info = {"best_epoch": result.best_epoch, "wall_s": result.wall_s}
    else:
        steps = 200 if quick else RL_STEPS[enc]
        cfg = OfflineRLConfig.from_dict(
            {"algo": LEARNER[algo], **RL_TRAIN, **RL_ALGO[algo], "steps": steps, "seed": seed}
            | ({"eval_every": 100, "checkpoint_every": 100} if quick else {})
        )
        if (run / "checkpoint.pt").is_file():
            result = resume_offline(run, progress=False)
        elif enc.endswith("-bc"):  # on the belief of the cell's clone (trained first if need be)
            bc = (*cell[:3], "bc", enc.removesuffix("-bc"))
            run_cell(work, bc, seed, data, quick)
            cfg = dataclasses.replace(cfg, freeze_encoder=True)
            result = train_offline(train_path, LEARNER[algo], None, run, cfg, progress=False,
                                   init=run_dir(work, bc, seed))  # fmt: skip
        else:
            result = train_offline(train_path, LEARNER[algo], enc, run, cfg, policy_args=args,
                                   progress=False)  # fmt: skip
        train_info = {
            "updates_per_s": result.updates_per_s,
            "updates_per_cpu_s": result.updates_per_cpu_s,
            "wall_s": result.wall_s,
        }
    t_train = time.perf_counter() - t0
    fqe_cfg = FQEConfig(**(FQE | ({"steps": 100, "bootstrap": 100} if quick else {})))
    report = evaluate(
        run,
        test_dataset=test_path,
        offline=False,
        online=True,
        n_episodes=12 if quick else N_ONLINE,
        seed=ONLINE_SEED,
        ope=fqe_cfg,
    )
    on, ope = report["online"], report["ope"]
    out = {
        "cell": cell_name(cell),
        "seed": seed,
        "mean_return": on["mean_return"],
        "stderr_return": on["stderr_return"],
        "returns": on["returns"],
        "discounted": {k: on["discounted"][k] for k in ("gamma", "mean", "stderr")},
        "fqe": {k: ope[k] for k in ("estimate", "interval", "level", "per_fit", "episodes")},
        "critic": report["critic"],
        "train": train_info,
        "seconds": {"train": round(t_train, 1), "total": round(time.perf_counter() - t0, 1)},
    }
    atomic_write_json(done, out)
    return out


def run_peer(work: Path, cell: tuple[str, ...], seed: int, data: dict[str, Path], quick: bool):
    """d3rlpy on the cell's data and seed (d3rlpy_anchor.py), kept as ``evaluation.json`` in the
    layout of the study's own runs (no FQE: the peer's policy is a TorchScript file)."""
    import d3rlpy_anchor  # beside this script

    run = run_dir(work, cell, seed)
    done = run / "evaluation.json"
    if done.is_file():
        return json.loads(done.read_text())
    t0 = time.perf_counter()
    peer_algo = cell[3].removeprefix("d3rlpy-")
    steps, episodes = (200, 12) if quick else (PEER_STEPS, N_ONLINE)
    argv = ["--data", str(data[data_key(cell)]), "--algos", peer_algo, "--seeds", str(seed),
            "--steps", str(steps), "--episodes", str(episodes),
            "--episode-seed", str(ONLINE_SEED), "--out", str(run / "d3rlpy")]  # fmt: skip
    if d3rlpy_anchor.main(argv) != 0:
        raise RuntimeError("d3rlpy_anchor.py failed (its error is above)")
    r = json.loads((run / "d3rlpy" / "results.json").read_text())["algos"][peer_algo]["seeds"][0]
    out = {
        "cell": cell_name(cell),
        "seed": seed,
        "mean_return": r["mean_return"],
        "stderr_return": r["stderr_return"],
        "returns": r["returns"],
        "train": {
            "updates_per_s": r["updates_per_second"],
            "updates_per_cpu_s": r["updates_per_cpu_second"],
            "wall_s": r["train_wall_seconds"],
        },
        "seconds": {"total": round(time.perf_counter() - t0, 1)},
    }
    atomic_write_json(done, out)
    return out


# --------------------------------------------------------------------------- report
def spearman(a: list[float], b: list[float]) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


def report(work: Path, out: Path, seeds: list[int], quick: bool) -> dict[str, Any]:
    cells, fqe_rows = {}, []
    for cell in CELLS + PEERS:
        runs = []
        for s in seeds:
            p = run_dir(work, cell, s) / "evaluation.json"
            if p.is_file():
                runs.append(json.loads(p.read_text()))
        if not runs:
            continue
        env, dname, obs = cell[:3]
        beh = behaviour_online(work, env, dname, obs, 12 if quick else N_ONLINE)
        means = [r["mean_return"] for r in runs]
        row = {
            "cell": cell_name(cell),
            "env": ENVS[env][0],
            "data": dname,
            "obs": obs,
            "algo": cell[3],
            "encoder": cell[4],
            # the clone it is paired with: of the same encoder (the frozen belief's own BC-DKF)
            "bc_cell": cell_name((*cell[:3], "bc", cell[4].removesuffix("-bc"))),
            "group": cell_name(cell[:3]),
            "seeds": [r["seed"] for r in runs],
            "per_seed": means,
            "return": mean_se(means),
            "minus_behaviour": mean_se([m - beh["mean"] for m in means]),
            "behaviour": {k: beh[k] for k in ("mean", "se")},
            "updates_per_s": mean_se([r["train"].get("updates_per_s", float("nan")) for r in runs]),
            "updates_per_cpu_s": mean_se(
                [r["train"].get("updates_per_cpu_s", float("nan")) for r in runs]
            ),
        }
        cells[row["cell"]] = row
        for r in runs:
            if "fqe" not in r:  # a peer's run
                continue
            lo, hi = r["fqe"]["interval"]
            fqe_rows.append(
                {
                    "cell": row["cell"],
                    "seed": r["seed"],
                    "estimate": r["fqe"]["estimate"],
                    "interval": [lo, hi],
                    "online_discounted": r["discounted"]["mean"],
                    "online_return": r["mean_return"],
                    "covered": bool(lo <= r["discounted"]["mean"] <= hi),
                }
            )
    # Paired against BC of the same encoder and against the peer of the same data (same seeds,
    # same episodes).
    peers = {cell_name(p[:3]): cell_name(p) for p in PEERS}
    for row in cells.values():
        if row["algo"] != "bc" and row["bc_cell"] in cells:
            row["minus_bc"] = paired(row, cells[row["bc_cell"]])
        peer = peers.get(row["group"])
        if peer in cells and peer != row["cell"]:
            row["minus_peer"] = paired(row, cells[peer])
            row["peer_cell"] = peer
    ope = {}
    if len(fqe_rows) >= 3:
        ope = {
            "spearman_discounted": spearman(
                [r["estimate"] for r in fqe_rows], [r["online_discounted"] for r in fqe_rows]
            ),
            "spearman_return": spearman(
                [r["estimate"] for r in fqe_rows], [r["online_return"] for r in fqe_rows]
            ),
            "coverage": float(np.mean([r["covered"] for r in fqe_rows])),
            "runs": len(fqe_rows),
            # Pooled over environments, the ranking is mostly Acrobot's negative returns below
            # CartPole's positive ones; within one environment is the test that matters.
            "spearman_within_env": {
                env_id: spearman(
                    [r["estimate"] for r in rows], [r["online_discounted"] for r in rows]
                )
                for env_id in sorted({cells[r["cell"]]["env"] for r in fqe_rows})
                if len(rows := [r for r in fqe_rows if cells[r["cell"]]["env"] == env_id]) >= 3
            },
        }
    results = {"cells": cells, "ope": ope, "fqe_runs": fqe_rows, "seeds": seeds,
               "settings": {"n_train": N_TRAIN, "n_test": N_TEST, "n_online": N_ONLINE,
                            "online_seed": ONLINE_SEED, "encoders": ENCODERS, "bc": BC_TRAIN,
                            "rl": RL_TRAIN, "rl_algo": RL_ALGO, "rl_steps": RL_STEPS, "fqe": FQE},
               "quick": quick}  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "results.json", results)
    atomic_write_text(out / "results.md", markdown(results))
    plot(results, out)
    return results


def paired(row: dict[str, Any], other: dict[str, Any]) -> dict[str, Any] | None:
    """Mean ± SE over the seeds both have of ``row``'s return minus ``other``'s."""
    d = [
        row["per_seed"][row["seeds"].index(s)] - other["per_seed"][other["seeds"].index(s)]
        for s in row["seeds"]
        if s in other["seeds"]
    ]
    return mean_se(d) if d else None


def _fmt(x: dict[str, Any] | None, digits: int = 1, sign: str = "+") -> str:
    if not x or "mean" not in x:
        return ""
    se = "" if x["se"] is None else f" ± {x['se']:.{digits}f}"
    return f"{x['mean']:{sign}.{digits}f}{se}"


def _spreads(runs: list[dict[str, Any]], cells: dict[str, Any]) -> dict[str, tuple]:
    """Per environment: the FQE estimates and the online discounted returns of its runs."""
    out: dict[str, tuple[list[float], list[float]]] = {}
    for r in runs:
        e, d = out.setdefault(cells[r["cell"]]["env"], ([], []))
        e.append(r["estimate"])
        d.append(r["online_discounted"])
    return dict(sorted(out.items()))


def markdown(res: dict[str, Any]) -> str:
    lines = [
        "# Offline RL on the filter's belief: results",
        "",
        "    python validation/offline_rl/run_offline_rl.py --seeds "
        + ",".join(map(str, res["seeds"])),
        "",
        f"Per cell: up to {len(res['seeds'])} training seeds (the 'seeds' column); every "
        "policy and the behaviour policy "
        f"rolled out greedily on the same {res['settings']['n_online']} online episodes (seed "
        f"{res['settings']['online_seed']}); mean ± standard error over seeds. 'minus behaviour' "
        "and 'minus BC' are paired differences (the same episodes; BC of the same encoder and "
        "seed), and so is 'minus the peer' (d3rlpy's DiscreteCQL on the same data and seed).",
        "",
        "| env | data | obs | algo | encoder | seeds | return | minus behaviour | minus BC | "
        "minus the peer | behaviour | per seed |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["cells"].values():
        lines.append(
            f"| {r['env']} | {r['data']} | {r['obs']} | {r['algo'].upper()} | "
            f"{r['encoder'].upper()} | {r['return']['n']} | {_fmt(r['return'], sign='')} | "
            f"{_fmt(r['minus_behaviour'])} | {_fmt(r.get('minus_bc'))} | "
            f"{_fmt(r.get('minus_peer'))} | "
            f"{r['behaviour']['mean']:.1f} | {', '.join(f'{x:.1f}' for x in r['per_seed'])} |"
        )
    if res["ope"]:
        o = res["ope"]
        lines += [
            "",
            "## Off-policy evaluation (FQE on the 100 held-out episodes)",
            "",
            f"Over {o['runs']} trained policies: Spearman rank correlation of the FQE estimate "
            f"with the online discounted return {o['spearman_discounted']:.2f}, with the online "
            f"return {o['spearman_return']:.2f}; the 90 % interval covers the online discounted "
            f"return in {o['coverage']:.0%} of the runs. Within one environment the Spearman "
            "correlation with the online discounted return is "
            + ", ".join(f"{v:.2f} ({k})" for k, v in o.get("spearman_within_env", {}).items())
            + ". The estimates spread far less than the online values do ("
            + "; ".join(
                f"{k}: FQE {min(e):.1f} to {max(e):.1f}, online {min(d):.1f} to {max(d):.1f}"
                for k, (e, d) in _spreads(res["fqe_runs"], res["cells"]).items()
            )
            + "): they stay near the data's own value, and the interval (a bootstrap over "
            "episodes and fits) holds the sampling spread only, not that bias.",
        ]
    lines += ["", "![returns](returns.png)", "", "![fqe](fqe.png)", ""]
    return "\n".join(lines)


def plot(res: dict[str, Any], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(res["cells"].values())
    if not rows:
        return
    fig, ax = plt.subplots(figsize=(10, 0.35 * len(rows) + 1.5))
    y = np.arange(len(rows))
    ax.errorbar([r["return"]["mean"] for r in rows], y,
                xerr=[r["return"]["se"] or 0.0 for r in rows], fmt="o", label="policy")  # fmt: skip
    ax.scatter([r["behaviour"]["mean"] for r in rows], y, marker="|", s=200, c="k",
               label="behaviour policy")  # fmt: skip
    ax.set_yticks(y, [r["cell"] for r in rows], fontsize=7)
    ax.set_xlabel("return per episode (mean ± SE over seeds)")
    ax.legend(loc="lower right")
    fig.tight_layout()
    save_png(fig, out / "returns.png")
    plt.close(fig)
    if res["fqe_runs"]:
        fig, ax = plt.subplots(figsize=(5, 5))
        f = res["fqe_runs"]
        ax.errorbar(
            [r["online_discounted"] for r in f],
            [r["estimate"] for r in f],
            yerr=np.abs(np.array([r["interval"] for r in f]).T - [r["estimate"] for r in f]),
            fmt="o",
            alpha=0.6,
        )
        lo = min(min(r["interval"][0] for r in f), min(r["online_discounted"] for r in f))
        hi = max(max(r["interval"][1] for r in f), max(r["online_discounted"] for r in f))
        lim = [lo, hi]
        ax.plot(lim, lim, "k--", lw=1)
        ax.set_xlabel("online discounted return")
        ax.set_ylabel("FQE estimate (90 % interval)")
        fig.tight_layout()
        save_png(fig, out / "fqe.png")
        plt.close(fig)


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--quick", action="store_true", help="CI-sized run (minutes)")
    p.add_argument("--seeds", default="0,1,2", help="training seeds (0,1,2)")
    p.add_argument("--cells", default="", help="comma-separated substrings of the cells to run")
    p.add_argument("--report", action="store_true", help="only write the report")
    p.add_argument("--out", type=Path, default=HERE)
    p.add_argument("--work", type=Path, help="datasets and runs (default OUT/work)")
    p.add_argument(
        "--peers", action="store_true", help="run the peers' cells too (d3rlpy, in its own venv)"
    )
    args = p.parse_args()
    torch.set_num_threads(1)
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.quick and args.seeds == p.get_default("seeds"):
        seeds = [0]
    work = args.work or args.out / "work"
    wanted = [c for c in args.cells.split(",") if c]
    cells = [c for c in CELLS + (PEERS if args.peers else [])
             if not wanted or any(w in cell_name(c) for w in wanted)]  # fmt: skip
    if args.quick:  # every algorithm and encoder once, on CartPole (short random episodes)
        cells = [c for c in cells if c[0] == "cartpole" and c[1] == "medium"]
    if not args.report:
        data = {env: datasets(work, env, args.quick) for env in {c[0] for c in cells}}
        for cell in cells:
            for seed in seeds:
                t0 = time.perf_counter()
                run = run_peer if cell in PEERS else run_cell
                try:
                    r = run(work, cell, seed, data[cell[0]], args.quick)
                except (ValueError, RuntimeError) as exc:  # a refused resume, a failed peer
                    print(f"error: {cell_name(cell)} seed {seed}: {exc}", flush=True)
                    return 1
                fqe = (f"; FQE {r['fqe']['estimate']:.1f} vs online discounted "
                       f"{r['discounted']['mean']:.1f}" if "fqe" in r else "")  # fmt: skip
                log(
                    f"{cell_name(cell)} seed {seed}: {r['mean_return']:.1f} ± "
                    f"{r['stderr_return']:.1f}{fqe} ({time.perf_counter() - t0:.0f} s)"
                )
    res = report(work, args.out, seeds, args.quick)
    log(f"{len(res['cells'])} cells reported to {args.out / 'results.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
