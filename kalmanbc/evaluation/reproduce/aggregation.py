"""Aggregation across trials: every trial's eval.json and result.json into results.json.

Every figure is the mean ± standard error ACROSS trials, ``x̄ ± s/√K`` over the K trial values
(``s`` with ddof = 1, :func:`kalmanbc.core.rollout.standard_error`): for the online return, each
trial's value is its per-episode mean over the N episodes. :func:`check_targets` states what the
reproduction is expected to show, with the measured values.
"""

from __future__ import annotations

import json
import os
import platform
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from kalmanbc import __version__
from kalmanbc.core.rollout import mean_se
from kalmanbc.data import load_dataset
from kalmanbc.evaluation.confidence import summarise_confidence
from kalmanbc.evaluation.reproduce.settings import (
    HARD_SETTING,
    LUNAR_SETTING,
    MODEL_NAMES,
    MODELS,
    Scale,
    run_paths,
)

__all__ = [
    "DECIDED_SE",
    "build_results",
    "check_targets",
    "decided",
    "drop_returns",
    "pool_bins",
]

# A target's verdict is decided when its value lies more than this many standard errors (over
# the trials) from its bound: closer, another run of the same trials (another CPU's kernels, a
# last-bit difference grown by training) may land on the other side.
DECIDED_SE = 2.0


def pool_bins(bins: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Reliability bins of several trials pooled into one set (count-weighted means per bin)."""
    count = np.sum([np.asarray(b["count"], float) for b in bins], axis=0)

    def wsum(key: str) -> np.ndarray:
        return np.sum(
            [
                np.asarray([0.0 if x is None else x for x in b[key]]) * np.asarray(b["count"])
                for b in bins
            ],
            axis=0,
        )

    with np.errstate(invalid="ignore", divide="ignore"):
        conf, acc = wsum("confidence") / count, wsum("accuracy") / count
    return {
        "edges": list(bins[0]["edges"]),
        "count": count.astype(int).tolist(),
        "confidence": [None if c == 0 else float(x) for x, c in zip(conf, count, strict=True)],
        "accuracy": [None if c == 0 else float(x) for x, c in zip(acc, count, strict=True)],
    }


_OFFLINE_KEYS = ("accuracy", "ece", "nll", "brier", "auroc", "mean_confidence")


def _summarise_model(out: Path, setting: str, model: str, scale: Scale) -> dict[str, Any]:
    trained = json.loads((run_paths(out, setting, model, 0) / "config.json").read_text())
    evals, fits = [], []
    for k in range(scale.trials):
        run_dir = run_paths(out, setting, model, k)
        evals.append(json.loads((run_dir / "eval.json").read_text()))
        fits.append(json.loads((run_dir / "result.json").read_text()))
    offline: dict[str, Any] = {}
    for part in ("raw", "scaled"):
        offline[part] = {
            key: mean_se([e["offline"][part][key] for e in evals]) for key in _OFFLINE_KEYS
        }
        offline[part]["reliability_pooled"] = pool_bins(
            [e["offline"][part]["reliability"] for e in evals]
        )
    offline["temperature"] = mean_se([e["offline"]["temperature"] for e in evals])
    # Every calibrator, the chosen one, AURC and the probe (None for evaluations without them).
    offline["confidence"] = summarise_confidence([e["offline"].get("confidence") for e in evals])
    online: dict[str, Any] = {}
    for mode in evals[0]["online"]:
        runs = [e["online"][mode] for e in evals]
        returns = np.concatenate([np.asarray(r["returns"]) for r in runs])
        online[mode] = {
            "per_episode": mean_se([r["mean_return"] for r in runs]),
            "cumulative_reward": mean_se([r["cumulative_reward"] for r in runs]),
            "within_trial_se": mean_se([r["stderr_return"] for r in runs]),
            "min_return": float(returns.min()),
            "max_return": float(returns.max()),
            "n_episodes_per_trial": runs[0]["n_episodes"],
            "seed": runs[0]["seed"],
            "runner": runs[0]["runner"],
            "return_histogram": _histogram(returns),
            "_returns": [r["returns"] for r in runs],  # for the plots; not in results.json
        }
    return {
        # what was trained (trial 0's run directory), not what the package's config says now
        "policy_args": {k: v for k, v in trained["data"]["policy_args"].items() if k != "seed"},
        "train": {k: v for k, v in trained["train"].items() if k != "seed"},
        "offline": offline,
        "online": online,
        # the configured deployment (the first of the setting's online modes), in which the
        # offline figures were computed too; eval.json's keys are sorted, so not its first key
        "primary_mode": _primary_mode(evals[0]),
        "training": {
            "best_epoch": mean_se([f["best_epoch"] for f in fits]),
            "epochs_run": mean_se([f["epochs_run"] for f in fits]),
            "wall_s": mean_se([f["wall_s"] for f in fits]),
            "val_accuracy": mean_se([f["best"]["val_accuracy"] for f in fits]),
            "curves": [_curve(run_paths(out, setting, model, k)) for k in range(scale.trials)],
        },
        "eval_wall_s": mean_se([e["seconds"] for e in evals]),
    }


def _primary_mode(ev: Mapping[str, Any]) -> str:
    mode = ev["offline"].get("mode")
    return mode if mode in ev["online"] else next(iter(ev["online"]))


def _histogram(returns: np.ndarray, bins: int = 40) -> dict[str, list[float]]:
    lo, hi = float(returns.min()), float(returns.max())
    if hi <= lo:
        hi = lo + 1.0
    counts, edges = np.histogram(returns, bins=bins, range=(lo, hi))
    return {"edges": edges.tolist(), "counts": counts.tolist()}


def _curve(run_dir: Path) -> dict[str, list[float]]:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return {
        "epoch": [r["epoch"] for r in rows],
        "train_loss": [r["train_loss"] for r in rows],
        "val_loss": [r["val_loss"] for r in rows],
        "val_accuracy": [r["val_accuracy"] for r in rows],
    }


def _stage_compute(
    out: Path, configs: Mapping[str, Any], models: Sequence[str], scale: Scale
) -> dict[str, float]:
    """Seconds of work per stage summed over its tasks (whatever session did them)."""
    collect = 0.0
    for s in configs:
        for p in run_paths(out, s).values():
            side = p.with_suffix(".json")
            if side.is_file():
                collect += float(json.loads(side.read_text())["seconds"])
    train = evaluate = 0.0
    for s in configs:
        for m in models:
            for k in range(scale.trials):
                rd = run_paths(out, s, m, k)
                train += float(json.loads((rd / "result.json").read_text())["wall_s"])
                evaluate += float(json.loads((rd / "eval.json").read_text())["seconds"])
    return {"collect": round(collect, 1), "train": round(train, 1), "evaluate": round(evaluate, 1)}


def build_results(
    out: Path, configs: Mapping[str, Mapping[str, Any]], models: Sequence[str], scale: Scale
) -> dict[str, Any]:
    """Aggregate every trial's eval.json / result.json into results.json's content (without the
    plots and the timings); each online entry keeps ``_returns`` for the plots until
    :func:`drop_returns`."""
    settings: dict[str, Any] = {}
    for s, cfg in configs.items():
        expert = {}
        for split, p in run_paths(out, s).items():
            ds = load_dataset(p)
            r = ds.episode_returns()
            expert[split] = {
                "mean_return": float(r.mean()),
                "episodes": ds.n_episodes,
                "transitions": ds.n_transitions,
            }
        settings[s] = {
            "title": cfg["title"],
            "env_id": cfg["env_id"],
            "wrappers": cfg["wrappers"],
            "seeds": cfg["seeds"],
            "expert": expert,
            "thesis": cfg.get("thesis"),
            "notes": cfg.get("notes"),
            "models": {m: _summarise_model(out, s, m, scale) for m in models},
        }
    results: dict[str, Any] = {
        "kalmanbc_version": __version__,
        "scale": asdict(scale),
        "settings": settings,
        "stage_compute_s": _stage_compute(out, configs, models, scale),
        "machine": {
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
    }
    results["targets"] = check_targets(results)
    return results


def drop_returns(results: dict[str, Any]) -> None:
    """Remove the per-episode returns kept for the plots (they are not part of results.json)."""
    for sres in results["settings"].values():
        for mres in sres["models"].values():
            for on in mres["online"].values():
                on.pop("_returns", None)


def _online(results: Mapping[str, Any], setting: str, model: str) -> dict[str, Any] | None:
    """The per-episode mean ± SE over trials (with the trials' values) in the primary mode."""
    try:
        m = results["settings"][setting]["models"][model]
    except KeyError:
        return None
    return dict(m["online"][m["primary_mode"]]["per_episode"])


def _confidence(results: Mapping[str, Any], setting: str, model: str) -> Mapping[str, Any]:
    """The calibrators, chosen calibrator and probe summary of a model ({} where absent)."""
    try:
        m = results["settings"][setting]["models"][model]
    except KeyError:
        return {}
    return m["offline"].get("confidence") or {}


def _per_episode(results: Mapping[str, Any], setting: str, model: str) -> float | None:
    on = _online(results, setting, model)
    return None if on is None else on["mean"]


def _se(*parts: tuple[float, Mapping[str, Any] | None]) -> float | None:
    """The standard error of ``sum(c * estimate)`` for independent estimates (None if any has
    none): the uncertainty of a target's value minus its bound."""
    ses = [abs(c) * e["se"] for c, e in parts if e is not None and e.get("se") is not None]
    return float(np.sqrt(np.sum(np.square(ses)))) if len(ses) == len(parts) else None


def decided(value: float | None, bound: float | None, se: float | None) -> bool | None:
    """Whether a target's verdict stands clear of the trials' noise: its value more than two
    standard errors (``se``, of value minus bound) from its bound. None where it was not run;
    True where no standard error applies (a count, a worst seed) or the trials agree (se 0)."""
    if value is None or bound is None:
        return None
    return se is None or se == 0 or abs(value - bound) > DECIDED_SE * se


def check_targets(results: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The reproduction's targets, each with the measured value, its bound, whether it is met
    (None: not run), the standard error of value minus bound over the trials (``se``; None where
    none applies) and whether the verdict is :func:`decided` beyond two of them."""
    t: list[dict[str, Any]] = []

    def add(
        name: str,
        value: float | None,
        bound: float | None,
        met: bool | None,
        se: float | None = None,
    ) -> None:
        t.append(
            {
                "target": name,
                "value": value,
                "bound": bound,
                "met": met,
                "se": se,
                "decided": decided(value, bound, se),
            }
        )

    def ran(*onlines: Mapping[str, Any] | None) -> bool:
        return all(o is not None and o["mean"] is not None for o in onlines)

    def no_worse(name: str, a: Mapping[str, Any], b: Mapping[str, Any]) -> None:
        """a's mean no worse than b's beyond their combined standard errors."""
        bound = b["mean"] - (b["se"] + a["se"])
        add(name, a["mean"], bound, a["mean"] >= bound, _se((1, a), (-1, b)))

    def above(name: str, a: Mapping[str, Any], b: Mapping[str, Any]) -> None:
        """a's mean above b's by more than two standard errors of the difference of two
        independent means."""
        bound = b["mean"] + 2.0 * float(np.hypot(a["se"] or 0.0, b["se"] or 0.0))
        add(name, a["mean"], bound, a["mean"] > bound, _se((1, a), (-1, b)))

    for m in MODELS:
        on = _online(results, "cartpole-v0", m)
        v = _per_episode(results, "cartpole-v0", m)
        add(
            f"CartPole-v0 {MODEL_NAMES[m]} >= 199 per episode",
            v,
            199.0,
            None if v is None else v >= 199.0,
            _se((1, on)),
        )
    dkf_on, ff_on = _online(results, "acrobot-v1", "dkf"), _online(results, "acrobot-v1", "ff")
    dkf, ff = _per_episode(results, "acrobot-v1", "dkf"), _per_episode(results, "acrobot-v1", "ff")
    add(
        "Acrobot-v1 DKF >= -100 per episode",
        dkf,
        -100.0,
        None if dkf is None else dkf >= -100,
        _se((1, dkf_on)),
    )
    add(
        "Acrobot-v1 DKF >= FF per episode",
        dkf,
        ff,
        None if dkf is None or ff is None else dkf >= ff,
        _se((1, dkf_on), (-1, ff_on)),
    )
    for s, sres in results["settings"].items():
        for m, mres in sres["models"].items():
            # The chosen calibrator's test ECE; the global temperature's where an evaluation
            # reports no calibrators.
            conf = mres["offline"].get("confidence")
            if conf:
                est, how = conf["chosen_ece"], "its calibrator"
            else:
                est, how = mres["offline"]["scaled"]["ece"], "temperature scaling"
            e = est["mean"]
            add(
                f"{s} {MODEL_NAMES[m]} ECE after {how} < 0.02",
                e,
                0.02,
                None if e is None else e < 0.02,
                _se((1, est)),
            )
        cals = _confidence(results, s, "dkf").get("calibrators") or {}
        filt = [c["nll"] for n, c in cals.items() if n.startswith("uncertainty:")]
        if "temperature" in cals and filt:
            best_est = min(filt, key=lambda e: e["mean"])
            temp_est = cals["temperature"]["nll"]
            best, temp = best_est["mean"], temp_est["mean"]
            add(
                f"{s} DKF filter-based calibrator NLL <= the global temperature's",
                best,
                temp,
                best <= temp,
                _se((1, best_est), (-1, temp_est)),
            )
    v = _per_episode(results, "cartpole-v1-masked", "dkf")
    add(
        "masked CartPole-v1 DKF >= 400 per episode",
        v,
        400.0,
        None if v is None else v >= 400,
        _se((1, _online(results, "cartpole-v1-masked", "dkf"))),
    )
    for s, label in (
        ("cartpole-v1-masked", "masked CartPole-v1"),
        ("cartpole-v1-masked-noise", "masked CartPole-v1, noise 0.005"),
    ):
        dkf, lstm = _online(results, s, "dkf"), _online(results, s, "lstm")
        if dkf is None or dkf["mean"] is None:
            continue
        add(
            f"{label}: DKF >= 490 per episode",
            dkf["mean"],
            490.0,
            dkf["mean"] >= 490.0,
            _se((1, dkf)),
        )
        add(f"{label}: DKF standard error <= 5", dkf["se"], 5.0, dkf["se"] <= 5.0)
        worst = min(dkf["values"])
        add(f"{label}: DKF worst seed >= 450", worst, 450.0, worst >= 450.0)
        if ran(lstm):
            no_worse(f"{label}: DKF no worse than the LSTM (beyond their combined SE)", dkf, lstm)
    dkf, lstm = _online(results, HARD_SETTING, "dkf"), _online(results, HARD_SETTING, "lstm")
    if ran(dkf, lstm):
        title = results["settings"][HARD_SETTING].get("title", HARD_SETTING)
        above(f"{title}: DKF above the LSTM by more than 2 SE of the difference", dkf, lstm)
    # The harder, partially observed environment (run only when named): the filter should beat
    # the memoryless policy clearly and be at least the generic recurrent one.
    dkf, ff, lstm = (_online(results, LUNAR_SETTING, m) for m in ("dkf", "ff", "lstm"))
    if ran(dkf, ff):
        title = results["settings"][LUNAR_SETTING].get("title", LUNAR_SETTING)
        above(f"{title}: DKF above the FF by more than 2 SE of the difference", dkf, ff)
    if ran(dkf, lstm):
        title = results["settings"][LUNAR_SETTING].get("title", LUNAR_SETTING)
        no_worse(f"{title}: DKF no worse than the LSTM (beyond their combined SE)", dkf, lstm)
    r2s = _confidence(results, "cartpole-v1-masked", "dkf").get("probe_r2") or {}
    for comp, name in (("s1", "cart velocity"), ("s3", "pole angular velocity")):
        # the probe names CartPole's state components; unnamed ones are s0, s1, ...
        est = r2s.get(name) or r2s.get(comp) or {}
        r2 = est.get("mean")
        if r2 is not None:
            add(
                f"masked CartPole-v1 DKF probe R² of the {name} ({comp}) >= 0.9",
                r2,
                0.9,
                r2 >= 0.9,
                _se((1, est)),
            )
    dkf, ff = _online(results, "acrobot-v1", "dkf"), _online(results, "acrobot-v1", "ff")
    if ran(dkf, ff):
        no_worse("Acrobot-v1 DKF no worse than the FF (beyond their combined SE)", dkf, ff)
    for s, sres in results["settings"].items():
        online = (sres["models"].get("dkf") or {}).get("online") or {}
        if "window" in online and "stream" in online:
            w, st = online["window"]["per_episode"], online["stream"]["per_episode"]
            add(
                f"{s} DKF streamed within one SE of (or above) its window mode",
                st["mean"],
                w["mean"] - st["se"],
                st["mean"] >= w["mean"] - st["se"],
                _se((1, st), (-1, w)),
            )
    dkf_on = _online(results, "cartpole-v1-masked-noise", "dkf")
    ff_on = _online(results, "cartpole-v1-masked-noise", "ff")
    dkf = _per_episode(results, "cartpole-v1-masked-noise", "dkf")
    ff = _per_episode(results, "cartpole-v1-masked-noise", "ff")
    add(
        "masked CartPole-v1, noise 0.005: DKF >= 3 x FF per episode",
        dkf,
        None if ff is None else 3 * ff,
        None if dkf is None or ff is None else dkf >= 3 * ff,
        _se((1, dkf_on), (-3, ff_on)),
    )
    return t
