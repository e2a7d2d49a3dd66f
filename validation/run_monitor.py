"""The shift monitor on masked CartPole-v1: can the filter's statistics tell a changed world?

    python validation/run_monitor.py                 # the committed run (validation/monitor/)
    python validation/run_monitor.py --quick --out results/monitor-quick    # CI-sized, minutes

Steps (every intermediate lands in ``--work`` and is reused by a rerun):

1. ``kalmanbc collect --env CartPole-v1 --mask 1,3``: the shipped expert's nominal episodes.
2. ``kalmanbc train --policy dkf`` (the masked-CartPole DKF with its linear head, which
   balances the pole online) and ``--policy lstm``, on them.
3. :func:`kalmanbc.training.sysid.fit_dataset` fits the expert's first episodes a
   linear-Gaussian model (n = 4) of the observed channels (cart position, pole angle) with the
   previous action as input: the monitor's model.
4. The DKF is deployed (sliding window, greedy) in the nominal environment (calibration and test
   episodes, different seeds) and under each shift (pole length, pole and cart mass,
   observation noise, a frozen sensor); every step is recorded.
5. Per episode: the NIS of the fitted filter, the score test of the fitted filter's control
   gain (:func:`kalmanbc.evaluation.monitor.control_gain_scores`), the NIS of the DKF's filter
   as deployed, and the baselines 1 - top-1 probability of the DKF and of the LSTM. For each:
   the AUROC of shifted against nominal test episodes from the first k steps (the mean score;
   for the gain test |Z| over those steps), the alarm of the window test (w = 10) at a 1 %
   false-alarm rate per episode (over the whole episode, and over its first 50 steps)
   calibrated on the nominal calibration episodes, its false-alarm rate on the nominal test
   episodes, the detection rate and delay under each shift; and the exact-model test's
   (χ² or normal, uncalibrated) false-alarm rate.

Writes ``results.json``, ``README.md`` (the tables) and ``roc.png``, ``returns.png`` under
``--out``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kalmanbc.calibration.metrics import auroc
from kalmanbc.data import collect, load_dataset, run_episodes
from kalmanbc.data.experts import library_versions
from kalmanbc.evaluation.monitor import (
    alarm_steps,
    calibrate_threshold,
    control_gain_scores,
    dkf_nis,
    first_k_gain,
    first_k_mean,
    gain_statistic,
    model_nis,
    per_episode,
    policy_confidence,
    roc_curve,
    window_statistic,
)
from kalmanbc.files import atomic_write_json, atomic_write_text
from kalmanbc.policies import VecDeployedPolicy, load_policy
from kalmanbc.training import TrainConfig, train_bc
from kalmanbc.training.sysid import LinearGaussianModel, fit_dataset

HERE = Path(__file__).resolve().parent
ENV = "CartPole-v1"
MASK = {"kind": "mask", "indices": [1, 3]}
#: Name -> wrappers before the mask. CartPole's defaults: length 0.5 (half the pole), masspole
#: 0.1, masscart 1.0; the nominal observation has no noise.
SHIFTS: dict[str, list[dict[str, Any]]] = {
    "length=1.0": [{"kind": "physics", "params": {"length": 1.0}}],
    "length=0.25": [{"kind": "physics", "params": {"length": 0.25}}],
    "masspole=0.5": [{"kind": "physics", "params": {"masspole": 0.5}}],
    "masscart=3.0": [{"kind": "physics", "params": {"masscart": 3.0}}],
    "noise=0.01": [{"kind": "noise", "std": 0.01}],
    "noise=0.05": [{"kind": "noise", "std": 0.05}],
    "frozen angle": [{"kind": "freeze", "indices": [2]}],
    "frozen position": [{"kind": "freeze", "indices": [0]}],
}
SCORES = ("sysid_nis", "sysid_gain", "dkf_nis", "dkf_confidence", "lstm_confidence")
#: the filters' own statistics (the others are the policies' confidence baselines)
FILTER_SCORES = ("sysid_nis", "sysid_gain", "dkf_nis")
CONFIDENCE_SCORES = ("dkf_confidence", "lstm_confidence")
LABELS = {
    "sysid_nis": "NIS, fitted linear-Gaussian filter",
    "sysid_gain": "control-gain score test, fitted filter",
    "dkf_nis": "NIS, the DKF's filter",
    "dkf_confidence": "1 - top-1 probability, DKF",
    "lstm_confidence": "1 - top-1 probability, LSTM",
}
KS = (10, 25, 50)
DKF_ARGS = {
    "latent_dim": 16,
    "window": 16,
    "method": "euler",
    "control": True,
    "head_inputs": ["mean", "prediction", "obs"],
    "head_hidden": 0,
}
LSTM_ARGS = {"hidden": 32, "window": 8}

FULL = {
    "train_episodes": 400,
    "epochs": 3,
    "sysid_episodes": 40,
    "sysid_steps": 150,
    "sysid_iterations": 20,
    "calibration_episodes": 200,
    "test_episodes": 200,
    "shift_episodes": 100,
}
QUICK = {
    "train_episodes": 40,
    "epochs": 1,
    "sysid_episodes": 8,
    "sysid_steps": 60,
    "sysid_iterations": 3,
    "calibration_episodes": 30,
    "test_episodes": 30,
    "shift_episodes": 20,
}


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def train(work: Path, sizes: dict[str, int]) -> tuple[Any, Any, LinearGaussianModel]:
    data = work / "train.npz"
    if not data.is_file():
        log(f"collect {sizes['train_episodes']} nominal episodes")
        collect(ENV, sizes["train_episodes"], seed=0, wrappers=[MASK]).save(data)
    policies = {}
    for kind, args, cfg in (
        ("dkf", DKF_ARGS, TrainConfig(lr=1e-2, batch_size=512, epochs=sizes["epochs"], seed=0)),
        ("lstm", LSTM_ARGS, TrainConfig(lr=1e-2, batch_size=512, epochs=sizes["epochs"], seed=0)),
    ):
        best = work / kind / "best.pt"
        if not best.is_file():
            log(f"train the {kind}")
            train_bc(data, kind, work / kind, cfg, policy_args=args, progress=False)
        policies[kind] = load_policy(best)
    # The monitor's model is fitted to the expert's nominal episodes (the training data).
    model_path = work / "sysid.json"
    if not model_path.is_file():
        ds = load_dataset(data).subset(np.arange(sizes["sysid_episodes"]))
        log(f"fit the linear-Gaussian model on {ds.n_episodes} expert episodes")
        res = fit_dataset(
            ds,
            4,
            max_steps=sizes["sysid_steps"],
            iterations=sizes["sysid_iterations"],
            seed=0,
            log=log,
        )
        res.model.metadata["fit_seconds"] = round(res.seconds, 1)
        res.model.save(model_path)
    return policies["dkf"], policies["lstm"], LinearGaussianModel.load(model_path)


def rollout(dkf: Any, wrappers: list[dict[str, Any]], n: int, seed: int) -> Any:
    r = run_episodes(
        ENV, VecDeployedPolicy(dkf, min(n, 100)), n, seed, wrappers=wrappers, n_envs=100
    )
    return r.to_dataset({"env_id": ENV, "wrappers": wrappers, "n_actions": 2})


def scores(ds: Any, dkf: Any, lstm: Any, model: LinearGaussianModel) -> dict[str, Any]:
    """Per score: its per-step values (E, T); the gain test's as (scores, information)."""
    return {
        "sysid_nis": model_nis(model, ds),
        "sysid_gain": control_gain_scores(model, ds),
        "dkf_nis": per_episode(dkf_nis(dkf, ds), ds),
        "dkf_confidence": per_episode(1.0 - policy_confidence(dkf, ds), ds),
        "lstm_confidence": per_episode(1.0 - policy_confidence(lstm, ds), ds),
    }


def statistic(name: str, values: Any, window: int, m: int | None, alpha: float) -> np.ndarray:
    """The alarm statistic (E, T) of score ``name`` (1: the exact-model test's threshold)."""
    if name == "sysid_gain":
        return gain_statistic(*values, window, alpha)
    return window_statistic(values, window, m, alpha)


def first_k(name: str, values: Any, k: int) -> np.ndarray:
    """The per-episode score (E,) from the first k steps that the AUROC ranks."""
    if name == "sysid_gain":
        return np.abs(first_k_gain(*values, k))
    return first_k_mean(values, k)


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--quick", action="store_true", help="CI-sized run (minutes)")
    p.add_argument("--out", type=Path, default=HERE / "monitor")
    p.add_argument("--work", type=Path, help="intermediate files (default OUT/work, not committed)")
    p.add_argument("--alpha", type=float, default=0.01, help="false-alarm rate (0.01)")
    p.add_argument("--window", type=int, default=10, help="window of the test (10)")
    args = p.parse_args()
    torch.set_num_threads(1)
    sizes = QUICK if args.quick else FULL
    work = args.work or args.out / "work"
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    # what a rerun takes from --work instead of computing it again
    reused = [
        name
        for name, path in (
            ("data", "train.npz"),
            ("dkf", "dkf/best.pt"),
            ("lstm", "lstm/best.pt"),
            ("sysid", "sysid.json"),
        )
        if (work / path).is_file()
    ]
    dkf, lstm, model = train(work, sizes)

    conditions = {
        "nominal (calibration)": ([MASK], sizes["calibration_episodes"], 100),
        "nominal (test)": ([MASK], sizes["test_episodes"], 101),
        **{
            name: ([*w, MASK], sizes["shift_episodes"], 200 + i)
            for i, (name, w) in enumerate(SHIFTS.items())
        },
    }
    data: dict[str, dict[str, Any]] = {}
    for name, (wrappers, n, seed) in conditions.items():
        log(f"deploy the DKF: {name}, {n} episodes")
        ds = rollout(dkf, wrappers, n, seed)
        data[name] = {"returns": ds.episode_returns(), "scores": scores(ds, dkf, lstm, model)}

    alpha, w = args.alpha, args.window
    test = data["nominal (test)"]
    nominal_return = float(test["returns"].mean())
    # The χ² dimension of each NIS: the filter's observation dimension (None: not a NIS).
    dims = {"sysid_nis": model.m, "dkf_nis": dkf.obs_dim}
    stats = {
        s: {c: statistic(s, d["scores"][s], w, dims.get(s), alpha) for c, d in data.items()}
        for s in SCORES
    }
    # Alarms over the whole episode, and over its first H = max(KS) steps only (the target's
    # horizon: a per-episode false-alarm rate over those steps).
    horizons = {"episode": None, f"first {max(KS)} steps": max(KS)}
    thresholds = {
        h: {s: calibrate_threshold(stats[s]["nominal (calibration)"], alpha, hz) for s in SCORES}
        for h, hz in horizons.items()
    }
    results: dict[str, Any] = {
        "command": "python validation/run_monitor.py" + (" --quick" if args.quick else ""),
        "sizes": sizes,
        "alpha": alpha,
        "window": w,
        "ks": list(KS),
        "nominal_return": nominal_return,
        "sysid": {
            "state_dim": model.n,
            "channels": model.channels,
            **{k: model.metadata.get(k) for k in ("log_likelihood_per_observation", "fit_seconds")},
        },
        "thresholds": thresholds,
        "false_alarm_rate": {
            h: {
                s: {
                    "calibrated": float(
                        (alarm_steps(stats[s]["nominal (test)"], thresholds[h][s], hz) >= 0).mean()
                    ),
                    "chi2": None
                    if s not in FILTER_SCORES
                    else float((alarm_steps(stats[s]["nominal (test)"], 1.0, hz) >= 0).mean()),
                }
                for s in SCORES
            }
            for h, hz in horizons.items()
        },
        "nominal_mean_nis": {s: float(np.nanmean(test["scores"][s])) for s in dims},
        "shifts": {},
        "versions": library_versions(),
    }
    for name in SHIFTS:
        d = data[name]
        ret = float(d["returns"].mean())
        entry: dict[str, Any] = {
            "wrappers": conditions[name][0],
            "mean_return": ret,
            "return_cost": 1.0 - ret / nominal_return,
            "mean_length": float(np.mean(np.sum(~np.isnan(d["scores"]["sysid_nis"]), 1))),
        }
        for s in SCORES:
            au = {
                str(k): auroc(first_k(s, d["scores"][s], k), first_k(s, test["scores"][s], k))
                for k in KS
            }
            entry[s] = {
                "auroc": au,
                # The best of both directions, chosen after the fact: an upper bound for a
                # score whose direction under a shift is not known in advance.
                "auroc_either_direction": {k: max(a, 1.0 - a) for k, a in au.items()},
                "alarm": {},
            }
            for h, hz in horizons.items():
                steps = alarm_steps(stats[s][name], thresholds[h][s], hz)
                fired = steps >= 0
                entry[s]["alarm"][h] = {
                    "detection_rate": float(fired.mean()),
                    # Steps observed until the alarm (the shift is present from the first step).
                    "median_delay": float(np.median(steps[fired] + 1)) if fired.any() else None,
                    "mean_delay": float(np.mean(steps[fired] + 1)) if fired.any() else None,
                }
        # the best of the policies' confidence baselines, in its better direction, and of the
        # filters' statistics (what the target compares)
        entry["best_confidence_auroc"] = {
            str(k): max(entry[s]["auroc_either_direction"][str(k)] for s in CONFIDENCE_SCORES)
            for k in KS
        }
        entry["best_filter_auroc"] = {
            str(k): max(entry[s]["auroc"][str(k)] for s in FILTER_SCORES) for k in KS
        }
        results["shifts"][name] = entry
    results["wall_seconds"] = round(time.perf_counter() - t0, 1)
    results["reused"] = reused
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "results.json", results)
    plot(data, test, args.out)
    atomic_write_text(args.out / "README.md", report(results))
    log(f"done in {results['wall_seconds']} s: {args.out}")
    return 0


def plot(data: dict[str, dict[str, Any]], test: dict[str, Any], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kalmanbc.files import atomic_save

    k = max(KS)
    names = list(SHIFTS)
    cols = 4
    rows = (len(names) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.8 * rows), squeeze=False)
    for ax, name in zip(axes.ravel(), names, strict=False):
        for s in SCORES:
            pos = first_k(s, data[name]["scores"][s], k)
            neg = first_k(s, test["scores"][s], k)
            fpr, tpr = roc_curve(pos, neg)
            ax.plot(fpr, tpr, label=f"{LABELS[s]} ({auroc(pos, neg):.2f})")
        ax.plot([0, 1], [0, 1], color="grey", lw=0.5, ls="--")
        ax.set_title(f"{name}: first {k} steps", fontsize=10)
        ax.set_xlabel("false-positive rate (nominal)")
        ax.set_ylabel("true-positive rate (shifted)")
        ax.legend(fontsize=6, loc="lower right")
    for ax in axes.ravel()[len(names) :]:
        ax.axis("off")
    fig.tight_layout()
    atomic_save(out / "roc.png", lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 3.8))
    labels = ["nominal", *names]
    rets = [test["returns"], *[data[n]["returns"] for n in names]]
    ax.boxplot(rets, showmeans=True)
    ax.set_xticks(range(1, len(labels) + 1), labels, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("return per episode (DKF deployed)")
    ax.set_title("Masked CartPole-v1: the DKF's return under each shift")
    fig.tight_layout()
    atomic_save(out / "returns.png", lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)


def report(r: dict[str, Any]) -> str:
    ks = r["ks"]
    hs = list(r["false_alarm_rate"])
    lines = [
        "# The shift monitor on masked CartPole-v1",
        "",
        f"    {r['command']}        # {r['wall_seconds']} s, 1 torch thread, a shared machine"
        + (
            f" (reusing from its work directory: {', '.join(r['reused'])}; the fit took "
            f"{r['sysid']['fit_seconds']} s)"
            if r.get("reused")
            else ""
        ),
        "",
        "The shipped expert's nominal episodes (cart and pole velocities masked) train a DKF and "
        "an LSTM (`kalmanbc train`, 3 epochs). The DKF is deployed (greedy, sliding window of "
        "16); the expert's first nominal episodes fit the monitor's linear-Gaussian model (n = 4, "
        "the previous action as input) of the observed cart position and pole angle by maximum "
        "likelihood. The DKF is then deployed in the nominal environment (calibration and test "
        "episodes, different seeds) and under each shift. Scores per step: the NIS of the "
        "fitted filter, the score test of its control gain (does an action do what the model "
        "says?), the NIS of the DKF's own filter (as deployed), and the baselines "
        "1 - top-1 probability of the DKF and of the LSTM on the same observations. Sizes: "
        f"`{json.dumps(r['sizes'])}`.",
        "",
        f"Nominal return {r['nominal_return']:.1f} per episode. Alarm: the window test "
        f"(w = {r['window']}) with its threshold calibrated so that {r['alpha']:.0%} of the "
        "nominal calibration episodes alarm, over the whole episode or over its first "
        f"{max(ks)} steps.",
        "",
        "False alarms on the nominal test episodes:",
        "",
        "| score | "
        + " | ".join(f"calibrated, {h} | χ² or normal (exact-model theory), {h}" for h in hs)
        + " |",
        "|---|" + "---|" * (2 * len(hs)),
    ]
    for s in SCORES:
        cells = []
        for h in hs:
            fa = r["false_alarm_rate"][h][s]
            cells += [
                f"{fa['calibrated']:.1%}",
                "n/a" if fa["chi2"] is None else f"{fa['chi2']:.1%}",
            ]
        lines.append(f"| {LABELS[s]} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Mean NIS per step on nominal test episodes (χ² theory: the observation dimension, "
        f"{len(r['sysid']['channels'])} for the fitted filter, 4 for "
        "the DKF's): "
        + ", ".join(f"{LABELS[s]} {v:.3g}" for s, v in r["nominal_mean_nis"].items())
        + ".",
        "",
        "AUROC of shifted against nominal test episodes from the mean score over the first k "
        "steps (the gain test: |Z| over them; in brackets: the better of the two directions, "
        "chosen after the fact); "
        "detection rate and median delay (steps observed until the alarm) at the calibrated "
        f"{r['alpha']:.0%} false-alarm rate:",
        "",
        "| shift | return (cost) | score | "
        + " | ".join(f"AUROC k={k}" for k in ks)
        + " | "
        + " | ".join(f"detected, {h} | delay, {h}" for h in hs)
        + " |",
        "|---|---|---|" + "---|" * (len(ks) + 2 * len(hs)),
    ]
    for name, e in r["shifts"].items():
        first = True
        for s in SCORES:
            x = e[s]
            head = f"{name} | {e['mean_return']:.1f} ({e['return_cost']:.0%})" if first else " | "
            cells = [
                f"{x['auroc'][str(k)]:.3f} ({x['auroc_either_direction'][str(k)]:.2f})" for k in ks
            ]
            for h in hs:
                al = x["alarm"][h]
                delay = "-" if al["median_delay"] is None else f"{al['median_delay']:.0f}"
                cells += [f"{al['detection_rate']:.0%}", delay]
            lines.append(f"| {head} | {LABELS[s]} | " + " | ".join(cells) + " |")
            first = False
    lines += ["", "![ROC curves](roc.png)", "", "![returns](returns.png)", ""]
    lines += target_lines(r)
    return "\n".join(lines) + "\n"


def target_lines(r: dict[str, Any]) -> list[str]:
    """The target: AUROC >= 0.95 within 50 steps for every shift costing > 10 % of the return,
    and above the confidence baselines."""
    out = [
        "## Target",
        "",
        "AUROC >= 0.95 within 50 steps for every shift that costs the policy more than 10 % of "
        "its return, above the confidence baselines (taken in their better direction).",
        "",
    ]
    k = str(max(r["ks"]))
    for name, e in r["shifts"].items():
        if e["return_cost"] <= 0.10:
            out.append(f"- {name}: costs {e['return_cost']:.0%} of the return (not a target).")
            continue
        best_nis, best_conf = e["best_filter_auroc"][k], e["best_confidence_auroc"][k]
        met = best_nis >= 0.95 and best_nis > best_conf
        out.append(
            f"- {name}: costs {e['return_cost']:.0%}; best filter statistic's AUROC at k={k} "
            f"{best_nis:.3f}, "
            f"best confidence baseline {best_conf:.3f}: {'met' if met else 'NOT met'}."
        )
    return out


if __name__ == "__main__":
    raise SystemExit(main())
