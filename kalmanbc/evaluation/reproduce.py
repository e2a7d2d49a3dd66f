"""``kalmanbc reproduce``: the thesis's experiment end to end, over independent trials.

For every setting (a gymnasium environment with its wrappers, ``kalmanbc/configs/<setting>.json``)
and every model (FF, LSTM, DKF), the pipeline runs four stages into an output directory::

    collect    the shipped expert's train and test datasets (800 / 400 episodes, different seeds)
    train      one behavioural-cloning run per trial; trial k trains with seed k (weights, batch
               order and validation split): the trials are INDEPENDENT training seeds
    evaluate   each trial's best checkpoint offline on the test dataset (accuracy, ECE, NLL,
               Brier, AUROC; raw and temperature-scaled on the validation split) and online
               (N episodes, the same N episode seeds for every trial and model: paired)
    report     results.json, results.md (the thesis's Table 4.4 beside ours), plots/*.png

Every figure is the mean ± standard error ACROSS trials, ``x̄ ± s/√K`` over the K trial values
(``s`` with ddof = 1): for the online return, each trial's value is its per-episode mean over
the N episodes.

Layout of the output directory (every file written atomically)::

    data/<setting>_{train,test}.npz (+ .json: how long the collection took)
    runs/<setting>/<model>/trial<k>/   a training run directory (kalmanbc train) + eval.json
    timings.json, results.json, results.md, plots/

Resumable: a dataset, a training run (``result.json``) or an evaluation (``eval.json``) already
there is skipped; an interrupted training run continues from its checkpoint. Work runs in a pool
of ``workers`` processes, each with one torch thread.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import platform
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from kalmanbc import __version__
from kalmanbc._io import atomic_write_bytes, atomic_write_json, atomic_write_text

SETTINGS = ("cartpole-v0", "acrobot-v1", "cartpole-v1-masked", "cartpole-v1-masked-noise")
MODELS = ("ff", "lstm", "dkf")
MODEL_NAMES = {"ff": "FF", "lstm": "LSTM", "dkf": "DKF"}
STAGES = ("collect", "train", "evaluate", "report")


@dataclass(frozen=True)
class Scale:
    """How big a run is. ``max_epochs`` caps every model's configured epochs (None: no cap)."""

    train_episodes: int = 800
    test_episodes: int = 400
    trials: int = 10
    online_episodes: int = 1000
    max_epochs: int | None = None
    online_envs: int = 250

    def __post_init__(self) -> None:
        for name in ("train_episodes", "test_episodes", "trials", "online_episodes", "online_envs"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        if self.train_episodes < 2:
            raise ValueError(
                f"train_episodes must be >= 2 (a validation split by episode), got "
                f"{self.train_episodes}"
            )
        if self.max_epochs is not None and (
            not isinstance(self.max_epochs, int) or self.max_epochs < 1
        ):
            raise ValueError(f"max_epochs must be None or an int >= 1, got {self.max_epochs!r}")


#: The thesis's setup: 800 / 400 episodes, 10 trials, 1,000 online episodes.
FULL = Scale()
#: ``--quick``: the same pipeline, smaller everywhere (under 5 minutes on 2 cores).
QUICK = Scale(
    train_episodes=200,
    test_episodes=50,
    trials=2,
    online_episodes=100,
    max_epochs=4,
    online_envs=100,
)


# --------------------------------------------------------------------------- configuration
def load_setting(name: str) -> dict[str, Any]:
    """The packaged configuration ``kalmanbc/configs/<name>.json`` of a setting."""
    if name not in SETTINGS:
        raise ValueError(f"setting must be one of {SETTINGS}, got {name!r}")
    text = resources.files("kalmanbc").joinpath("configs", f"{name}.json").read_text()
    cfg = json.loads(text)
    missing = [k for k in ("env_id", "wrappers", "seeds", "models", "title") if k not in cfg]
    if missing or set(cfg["models"]) != set(MODELS):
        raise ValueError(
            f"kalmanbc/configs/{name}.json: needs keys env_id, wrappers, seeds, models, title and "
            f"a model entry for each of {MODELS}; missing {missing}, models {sorted(cfg['models'])}"
        )
    return cfg


def _train_config(model_cfg: Mapping[str, Any], seed: int, scale: Scale) -> dict[str, Any]:
    train = dict(model_cfg.get("train") or {})
    if scale.max_epochs is not None:
        train["epochs"] = min(int(train.get("epochs", 20)), scale.max_epochs)
    train["seed"] = seed
    return train


def _paths(out: Path, setting: str, model: str | None = None, trial: int | None = None) -> Any:
    if model is None:
        return {s: out / "data" / f"{setting}_{s}.npz" for s in ("train", "test")}
    return out / "runs" / setting / model / f"trial{trial}"


def _pending_trials(
    out: Path, configs: Mapping[str, Any], models: Sequence[str], trials: int, marker: str
) -> tuple[list[tuple[str, Any, str, int, Path]], int]:
    """The (setting, config, model, trial, run_dir) whose ``marker`` file is missing, and how many
    are done already (a rerun skips them)."""
    todo, skipped = [], 0
    for s, cfg in configs.items():
        for m in models:
            for k in range(trials):
                run_dir = _paths(out, s, m, k)
                if (run_dir / marker).is_file():
                    skipped += 1
                else:
                    todo.append((s, cfg, m, k, run_dir))
    return todo, skipped


# --------------------------------------------------------------------------- stage workers
# Top-level functions: they run in spawned worker processes.
def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def _collect_task(spec: Mapping[str, Any]) -> dict[str, Any]:
    from kalmanbc.data import collect

    t0 = time.perf_counter()
    ds = collect(
        spec["env_id"],
        spec["episodes"],
        seed=spec["seed"],
        wrappers=spec["wrappers"],
        command=f"kalmanbc reproduce ({spec['setting']}, {spec['split']})",
    )
    ds.save(spec["path"])
    info = {"seconds": time.perf_counter() - t0, "transitions": ds.n_transitions}
    atomic_write_json(Path(spec["path"]).with_suffix(".json"), info)
    return info


def _train_task(spec: Mapping[str, Any]) -> dict[str, Any]:
    from kalmanbc.training import TrainConfig, train_bc

    res = train_bc(
        spec["dataset"],
        spec["model"],
        spec["run_dir"],
        TrainConfig.from_dict(spec["train"]),
        policy_args=spec["policy_args"],
        resume=True,  # continues an interrupted run; starts fresh in an empty directory
        progress=False,
    )
    return res.to_dict()


def _evaluate_task(spec: Mapping[str, Any]) -> dict[str, Any]:
    from kalmanbc.data import load_dataset
    from kalmanbc.evaluation.evaluate import evaluate_offline
    from kalmanbc.evaluation.online import evaluate_online
    from kalmanbc.policies import load_policy

    t0 = time.perf_counter()
    run_dir = Path(spec["run_dir"])
    policy = load_policy(run_dir / "best.pt")
    data = json.loads((run_dir / "config.json").read_text())["data"]
    train_ds = load_dataset(spec["train_dataset"])
    test_ds = load_dataset(spec["test_dataset"])
    offline = evaluate_offline(policy, test_ds, train_ds, data["val_episode_ids"])
    t_off = time.perf_counter() - t0
    online = {}
    for mode in spec["online_modes"]:
        online[mode] = evaluate_online(
            policy,
            spec["env_id"],
            spec["wrappers"],
            n_episodes=spec["online_episodes"],
            seed=spec["online_seed"],
            mode=mode,
            n_envs=spec["online_envs"],
        )
    out = {
        "offline": offline,
        "online": online,
        "offline_seconds": t_off,
        "seconds": time.perf_counter() - t0,
    }
    atomic_write_json(run_dir / "eval.json", out)
    return {"seconds": out["seconds"]}


def _run_stage(
    fn: Callable[[Mapping[str, Any]], dict[str, Any]],
    specs: Sequence[Mapping[str, Any]],
    workers: int,
    desc: str,
    progress: bool,
) -> None:
    """Run ``fn`` on every spec (longest first) in ``workers`` processes; a failure is raised
    after the other tasks have finished and saved their work."""
    if not specs:
        return
    from tqdm.auto import tqdm

    order = sorted(specs, key=lambda s: -float(s.get("cost", 1.0)))
    bar = tqdm(total=len(order), desc=desc, unit="task", disable=not progress)
    errors: list[str] = []
    try:
        if workers <= 1:
            _init_worker()
            for spec in order:
                fn(spec)
                bar.update(1)
        else:
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker) as pool:
                futures = {pool.submit(fn, spec): spec for spec in order}
                for fut in as_completed(futures):
                    exc = fut.exception()
                    if exc is not None:
                        errors.append(f"{futures[fut]['label']}: {type(exc).__name__}: {exc}")
                    bar.update(1)
    finally:
        bar.close()
    if errors:
        raise RuntimeError(f"{len(errors)} {desc} task(s) failed: " + "; ".join(errors))


# --------------------------------------------------------------------------- the pipeline
def _check_dataset(
    path: Path, env_id: str, wrappers: list[dict[str, Any]], episodes: int, seed: int
) -> bool:
    """True if ``path`` holds the dataset asked for; ValueError if it holds another one."""
    if not path.is_file():
        return False
    from kalmanbc.data import load_dataset

    meta = load_dataset(path).metadata
    want = {"env_id": env_id, "wrappers": wrappers, "n_episodes": episodes, "seed": seed}
    got = {k: meta.get(k) for k in want}
    if got != want:
        raise ValueError(
            f"{path} holds a dataset with {got}, this run needs {want}: use another --out "
            "(or delete the file)"
        )
    return True


def reproduce(
    out_dir: str | Path,
    scale: Scale = FULL,
    settings: Sequence[str] = SETTINGS,
    models: Sequence[str] = MODELS,
    workers: int = 2,
    progress: bool = True,
    command: str | None = None,
) -> dict[str, Any]:
    """Run (or resume) the pipeline into ``out_dir``; return the results (also results.json)."""
    if isinstance(settings, str) or not settings or any(s not in SETTINGS for s in settings):
        raise ValueError(f"settings must be a non-empty list from {SETTINGS}, got {settings!r}")
    if isinstance(models, str) or not models or any(m not in MODELS for m in models):
        raise ValueError(f"models must be a non-empty list from {MODELS}, got {models!r}")
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    from kalmanbc.data import validate_wrappers

    out = Path(out_dir)
    configs = {s: load_setting(s) for s in settings}
    for cfg in configs.values():
        cfg["wrappers"] = validate_wrappers(cfg["wrappers"])
    out.mkdir(parents=True, exist_ok=True)
    session: dict[str, Any] = {"started": time.strftime("%Y-%m-%d %H:%M:%S"), "stages": {}}
    t_all = time.perf_counter()

    def timed(stage: str, n_todo: int, n_done: int, run: Callable[[], None]) -> None:
        t0 = time.perf_counter()
        run()
        session["stages"][stage] = {
            "wall_s": round(time.perf_counter() - t0, 2),
            "tasks_run": n_todo,
            "tasks_skipped": n_done,
        }

    # 1. collect
    specs, skipped = [], 0
    for s, cfg in configs.items():
        for split, n in (("train", scale.train_episodes), ("test", scale.test_episodes)):
            path = _paths(out, s)[split]
            seed = int(cfg["seeds"][split])
            if _check_dataset(path, cfg["env_id"], cfg["wrappers"], n, seed):
                skipped += 1
                continue
            specs.append(
                {
                    "label": f"{s}/{split}",
                    "setting": s,
                    "split": split,
                    "env_id": cfg["env_id"],
                    "wrappers": cfg["wrappers"],
                    "episodes": n,
                    "seed": seed,
                    "path": str(path),
                    "cost": n * float(cfg.get("cost", 1.0)),
                }
            )
    timed(
        "collect",
        len(specs),
        skipped,
        lambda: _run_stage(_collect_task, specs, workers, "collect", progress),
    )

    # 2. train
    todo, skipped = _pending_trials(out, configs, models, scale.trials, "result.json")
    train_specs = [
        {
            "label": f"{s}/{m}/trial{k}",
            "dataset": str(_paths(out, s)["train"]),
            "model": m,
            "run_dir": str(run_dir),
            "train": _train_config(cfg["models"][m], k, scale),
            "policy_args": dict(cfg["models"][m].get("policy_args") or {}),
            "cost": float(cfg.get("cost", 1.0)) * float(cfg["models"][m].get("cost", 1.0)),
        }
        for s, cfg, m, k, run_dir in todo
    ]
    timed(
        "train",
        len(train_specs),
        skipped,
        lambda: _run_stage(_train_task, train_specs, workers, "train", progress),
    )

    # 3. evaluate
    todo, skipped = _pending_trials(out, configs, models, scale.trials, "eval.json")
    eval_specs = []
    for s, cfg, m, k, run_dir in todo:
        mcfg = cfg["models"][m]
        eval_specs.append(
            {
                "label": f"{s}/{m}/trial{k}",
                "run_dir": str(run_dir),
                "train_dataset": str(_paths(out, s)["train"]),
                "test_dataset": str(_paths(out, s)["test"]),
                "env_id": cfg["env_id"],
                "wrappers": cfg["wrappers"],
                "online_seed": int(cfg["seeds"]["online"]),
                "online_episodes": scale.online_episodes,
                "online_envs": scale.online_envs,
                "online_modes": list(mcfg.get("online_modes") or ["window"]),
                "cost": float(cfg.get("cost", 1.0)) * float(mcfg.get("eval_cost", 1.0)),
            }
        )
    timed(
        "evaluate",
        len(eval_specs),
        skipped,
        lambda: _run_stage(_evaluate_task, eval_specs, workers, "evaluate", progress),
    )

    # 4. report
    results: dict[str, Any] = {}

    def report() -> None:
        results.update(build_results(out, configs, models, scale))

    timed("report", 1, 0, report)
    session["wall_s"] = round(time.perf_counter() - t_all, 2)
    session["workers"] = workers
    session["command"] = command
    timings_path = out / "timings.json"
    timings = json.loads(timings_path.read_text()) if timings_path.is_file() else []
    timings.append(session)
    atomic_write_json(timings_path, timings)
    results["timings"] = {"this_session": session, "sessions": timings}
    results["command"] = command
    atomic_write_json(out / "results.json", results)
    atomic_write_text(out / "results.md", render_markdown(results))
    return results


# --------------------------------------------------------------------------- aggregation
def mean_se(values: Sequence[float | None]) -> dict[str, Any]:
    """``{"mean", "se", "n", "values"}`` over the trials (None values are left out)."""
    from kalmanbc.evaluation.online import standard_error

    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    if not v:
        return {"mean": None, "se": None, "n": 0, "values": []}
    return {"mean": float(np.mean(v)), "se": standard_error(v), "n": len(v), "values": v}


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
    trained = json.loads((_paths(out, setting, model, 0) / "config.json").read_text())
    evals, fits = [], []
    for k in range(scale.trials):
        run_dir = _paths(out, setting, model, k)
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
        "primary_mode": next(iter(evals[0]["online"])),
        "training": {
            "best_epoch": mean_se([f["best_epoch"] for f in fits]),
            "epochs_run": mean_se([f["epochs_run"] for f in fits]),
            "wall_s": mean_se([f["wall_s"] for f in fits]),
            "val_accuracy": mean_se([f["best"]["val_accuracy"] for f in fits]),
            "curves": [_curve(_paths(out, setting, model, k)) for k in range(scale.trials)],
        },
        "eval_wall_s": mean_se([e["seconds"] for e in evals]),
    }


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
        for p in _paths(out, s).values():
            side = p.with_suffix(".json")
            if side.is_file():
                collect += float(json.loads(side.read_text())["seconds"])
    train = evaluate = 0.0
    for s in configs:
        for m in models:
            for k in range(scale.trials):
                rd = _paths(out, s, m, k)
                train += float(json.loads((rd / "result.json").read_text())["wall_s"])
                evaluate += float(json.loads((rd / "eval.json").read_text())["seconds"])
    return {"collect": round(collect, 1), "train": round(train, 1), "evaluate": round(evaluate, 1)}


def build_results(
    out: Path, configs: Mapping[str, Mapping[str, Any]], models: Sequence[str], scale: Scale
) -> dict[str, Any]:
    """Aggregate every trial's eval.json / result.json; write the plots; return results.json's
    content (without the timings)."""
    from kalmanbc.data import load_dataset

    settings: dict[str, Any] = {}
    for s, cfg in configs.items():
        expert = {}
        for split, p in _paths(out, s).items():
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
    results["plots"] = write_plots(out / "plots", results)
    for sres in settings.values():
        for mres in sres["models"].values():
            for on in mres["online"].values():
                del on["_returns"]
    return results


# --------------------------------------------------------------------------- targets
def _per_episode(results: Mapping[str, Any], setting: str, model: str) -> float | None:
    try:
        m = results["settings"][setting]["models"][model]
    except KeyError:
        return None
    return m["online"][m["primary_mode"]]["per_episode"]["mean"]


def check_targets(results: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Issue 5's targets, each with the measured value and whether it is met (None: not run)."""
    t: list[dict[str, Any]] = []

    def add(name: str, value: float | None, bound: float | None, met: bool | None) -> None:
        t.append({"target": name, "value": value, "bound": bound, "met": met})

    for m in MODELS:
        v = _per_episode(results, "cartpole-v0", m)
        add(
            f"CartPole-v0 {MODEL_NAMES[m]} >= 199 per episode",
            v,
            199.0,
            None if v is None else v >= 199.0,
        )
    dkf, ff = _per_episode(results, "acrobot-v1", "dkf"), _per_episode(results, "acrobot-v1", "ff")
    add("Acrobot-v1 DKF >= -100 per episode", dkf, -100.0, None if dkf is None else dkf >= -100)
    add(
        "Acrobot-v1 DKF >= FF per episode",
        dkf,
        ff,
        None if dkf is None or ff is None else dkf >= ff,
    )
    for s, sres in results["settings"].items():
        for m, mres in sres["models"].items():
            e = mres["offline"]["scaled"]["ece"]["mean"]
            add(
                f"{s} {MODEL_NAMES[m]} ECE after temperature scaling < 0.02",
                e,
                0.02,
                None if e is None else e < 0.02,
            )
    v = _per_episode(results, "cartpole-v1-masked", "dkf")
    add("masked CartPole-v1 DKF >= 400 per episode", v, 400.0, None if v is None else v >= 400)
    dkf = _per_episode(results, "cartpole-v1-masked-noise", "dkf")
    ff = _per_episode(results, "cartpole-v1-masked-noise", "ff")
    add(
        "masked CartPole-v1, noise 0.005: DKF >= 3 x FF per episode",
        dkf,
        None if ff is None else 3 * ff,
        None if dkf is None or ff is None else dkf >= 3 * ff,
    )
    return t


# --------------------------------------------------------------------------- plots
_COLORS = {"ff": "tab:blue", "lstm": "tab:orange", "dkf": "tab:green"}


def _figure(ncols: int, width: float = 4.6, height: float = 3.8) -> tuple[Any, Any]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(1, ncols, squeeze=False)[0]


def _save_png(fig: Any, path: Path) -> None:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    atomic_write_bytes(path, buf.getvalue())


def write_plots(plot_dir: Path, results: Mapping[str, Any]) -> dict[str, list[str]]:
    """Per setting: reliability diagrams (one per model, raw and scaled, pooled over trials),
    learning curves and return distributions. Returns the file names by kind."""
    from kalmanbc.evaluation.metrics import plot_reliability_diagram

    names: dict[str, list[str]] = {"reliability": [], "learning_curves": [], "returns": []}
    for s, sres in results["settings"].items():
        models = sres["models"]
        for m, mres in models.items():
            t = mres["offline"]["temperature"]["mean"]
            path = plot_dir / f"reliability_{s}_{m}.png"
            plot_reliability_diagram(
                path,
                {
                    "raw": mres["offline"]["raw"]["reliability_pooled"],
                    f"scaled (mean T {t:.2f})": mres["offline"]["scaled"]["reliability_pooled"],
                },
                title=f"{sres['title']}: {MODEL_NAMES[m]}, test set, all trials pooled",
            )
            names["reliability"].append(path.name)
        # learning curves: validation accuracy and loss per epoch, each trial thin, mean thick
        fig, axes = _figure(2)
        for m, mres in models.items():
            curves = mres["training"]["curves"]
            for key, ax in zip(("val_accuracy", "val_loss"), axes, strict=True):
                for i, c in enumerate(curves):
                    ax.plot(
                        c["epoch"],
                        c[key],
                        color=_COLORS[m],
                        alpha=0.25,
                        linewidth=0.8,
                        label=MODEL_NAMES[m] if i == 0 else None,
                    )
                n = min(len(c["epoch"]) for c in curves)
                mean = np.mean([c[key][:n] for c in curves], axis=0)
                ax.plot(range(n), mean, color=_COLORS[m], linewidth=2)
        axes[0].set(xlabel="epoch", ylabel="validation accuracy", title=sres["title"])
        axes[1].set(xlabel="epoch", ylabel="validation NLL", title="thin: trials, thick: mean")
        axes[0].legend(fontsize=8)
        path = plot_dir / f"learning_curves_{s}.png"
        _save_png(fig, path)
        names["learning_curves"].append(path.name)
        # return distributions: per-episode returns of every trial pooled
        fig, axes = _figure(len(models), width=3.6)
        for ax, (m, mres) in zip(axes, models.items(), strict=True):
            on = mres["online"][mres["primary_mode"]]
            returns = np.concatenate([np.asarray(r) for r in on["_returns"]])
            ax.hist(returns, bins=40, color=_COLORS[m], alpha=0.8)
            pe = on["per_episode"]
            ax.set(
                xlabel="episode return",
                ylabel="episodes (all trials)",
                title=f"{MODEL_NAMES[m]}: {pe['mean']:.1f} ± {pe['se']:.2f}",
            )
        fig.suptitle(f"{sres['title']}: online returns ({mres['primary_mode']} mode)")
        path = plot_dir / f"returns_{s}.png"
        _save_png(fig, path)
        names["returns"].append(path.name)
    return names


# --------------------------------------------------------------------------- markdown
def _fmt(ms: Mapping[str, Any] | None, digits: int = 4) -> str:
    if ms is None or ms.get("mean") is None:
        return "n/a"
    return f"{ms['mean']:.{digits}f} ± {ms['se']:.{digits}f}"


def _fmt_reward(ms: Mapping[str, Any]) -> str:
    return f"{ms['mean']:.0f} ± {ms['se']:.0f}"


def render_markdown(results: Mapping[str, Any]) -> str:
    """results.md: Table 4.4 beside ours, the full tables, the targets, timings and plots."""
    sc = results["scale"]
    lines = [
        "# `kalmanbc reproduce`: results",
        "",
        f"kalmanbc {results['kalmanbc_version']}; command: `{results.get('command') or 'n/a'}`.",
        f"Scale: {sc['train_episodes']} train / {sc['test_episodes']} test expert episodes per "
        f"setting, {sc['trials']} independent training seeds (trials) per model, "
        f"{sc['online_episodes']} online episodes per trial"
        + (f", epochs capped at {sc['max_epochs']}" if sc["max_epochs"] else "")
        + ".",
        "",
        "Every figure is **mean ± standard error across the trials** (trial k trains with seed k: "
        "weights, batch order and validation split); for the online return a trial's value is its "
        "mean over the episodes. The thesis's Table 4.4 (its lines 950-966) shows `± 00` for "
        "accuracy and ECE because one model was evaluated ten times; ours are independent "
        "trainings. ECE: 15 equal-width bins `(lo, hi]` of the top-1 confidence; 'scaled' = "
        "after temperature scaling fitted on each trial's validation split. Online: greedy "
        "actions, batched over vectorised environments built with the dataset's wrappers; the "
        "mode is in the tables: `window` = the last L observations through `forward()`, "
        "left-padded at an episode's start exactly as in training; `stream` = the recurrent "
        "state carried by `step()`. Every trial and model plays the same episodes (the same "
        "reset seeds, recorded in each trial's eval.json).",
        "",
    ]
    st = results["settings"]
    # --- Table 4.4 beside ours
    lines += ["## Table 4.4, the thesis beside ours", ""]
    lines += [
        "| Env | Model | Accuracy (thesis) | Accuracy (ours) | ECE (thesis) | ECE raw (ours) | "
        "ECE scaled (ours) | Cum. reward (thesis) | Cum. reward (ours) | Per episode (thesis) "
        "| Per episode (ours) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in ("cartpole-v0", "acrobot-v1"):
        if s not in st:
            continue
        thesis = (st[s].get("thesis") or {}).get("rows", {})
        for m, mres in st[s]["models"].items():
            th = thesis.get(m)
            on = mres["online"][mres["primary_mode"]]
            lines.append(
                f"| {st[s]['env_id']} | {MODEL_NAMES[m]} | "
                + (f"{th['accuracy']:.4f} ± 00" if th else "n/a")
                + f" | {_fmt(mres['offline']['raw']['accuracy'])} | "
                + (f"{th['ece']:.4f} ± 00" if th else "n/a")
                + f" | {_fmt(mres['offline']['raw']['ece'])} | "
                f"{_fmt(mres['offline']['scaled']['ece'])} | "
                + (f"{th['cumulative_reward']:.0f}" if th else "n/a")
                + f" | {_fmt_reward(on['cumulative_reward'])} | "
                + (f"{th['per_episode']:.2f} ± {th['per_episode_se']}" if th else "n/a")
                + f" | {_fmt(on['per_episode'], 2)} |"
            )
    lines += ["", *_comparison_text(results), ""]
    # --- all settings, all figures
    lines += ["## Every setting, every figure", ""]
    for sres in st.values():
        ex = sres["expert"]
        lines += [
            f"### {sres['title']}",
            "",
            f"`{sres['env_id']}`, wrappers `{json.dumps(sres['wrappers'])}`; expert return per "
            f"episode: train {ex['train']['mean_return']:.2f} ({ex['train']['episodes']} "
            f"episodes, {ex['train']['transitions']} steps), test {ex['test']['mean_return']:.2f}"
            f"; seeds {json.dumps(sres['seeds'])}.",
            "",
            "| Model | Accuracy | ECE raw | ECE scaled | NLL raw | NLL scaled | Brier raw | "
            "AUROC | T | Online per episode | Cum. reward | Min episode | Mode |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for m, mres in sres["models"].items():
            off = mres["offline"]
            for mode, on in mres["online"].items():
                lines.append(
                    f"| {MODEL_NAMES[m]} | {_fmt(off['raw']['accuracy'])} | "
                    f"{_fmt(off['raw']['ece'])} | {_fmt(off['scaled']['ece'])} | "
                    f"{_fmt(off['raw']['nll'])} | {_fmt(off['scaled']['nll'])} | "
                    f"{_fmt(off['raw']['brier'])} | {_fmt(off['raw']['auroc'])} | "
                    f"{_fmt(off['temperature'], 3)} | {_fmt(on['per_episode'], 2)} | "
                    f"{_fmt_reward(on['cumulative_reward'])} | {on['min_return']:.0f} | "
                    f"{mode}"
                    + (f" (L={on['runner']['window']})" if on["runner"]["window"] else "")
                    + " |"
                )
        lines += [""]
        lines += ["Hyperparameters (kalmanbc/configs): "]
        for m, mres in sres["models"].items():
            tr = mres["training"]
            lines.append(
                f"- {MODEL_NAMES[m]}: policy `{json.dumps(mres['policy_args'])}`, training "
                f"`{json.dumps(mres['train'])}`; best epoch {_fmt(tr['best_epoch'], 1)} of "
                f"{_fmt(tr['epochs_run'], 1)}, {_fmt(tr['wall_s'], 1)} s per training, "
                f"{_fmt(mres['eval_wall_s'], 1)} s per evaluation"
            )
        if sres.get("notes"):
            lines += ["", sres["notes"]]
        lines += [""]
    # --- targets
    lines += [
        "## Issue 5's targets",
        "",
        "| Target | Measured | Bound | Met |",
        "|---|---|---|---|",
    ]
    for t in results["targets"]:
        v = "n/a" if t["value"] is None else f"{t['value']:.4g}"
        b = "n/a" if t["bound"] is None else f"{t['bound']:.4g}"
        met = {True: "yes", False: "**no**", None: "not run"}[t["met"]]
        lines.append(f"| {t['target']} | {v} | {b} | {met} |")
    # --- timings
    sessions = results.get("timings", {}).get("sessions", [])
    lines += ["", "## Wall time", ""]
    if sessions:
        lines += [
            "Per session of `kalmanbc reproduce` on this output directory (a rerun skips the "
            "tasks a previous session finished: `run / skipped` tasks per stage):",
            "",
            "| Session started | Workers | Total (s) | "
            + " | ".join(f"{st} (s, run / skipped)" for st in STAGES)
            + " |",
            "|---|---|---|" + "---|" * len(STAGES),
        ]
        for ses in sessions:
            cells = []
            for st in STAGES:
                v = ses.get("stages", {}).get(st)
                cells.append(
                    "n/a"
                    if v is None
                    else f"{v['wall_s']:.1f} ({v['tasks_run']} / {v['tasks_skipped']})"
                )
            lines.append(
                f"| {ses.get('started')} | {ses.get('workers')} | {ses.get('wall_s', 0):.0f} | "
                + " | ".join(cells)
                + " |"
            )
    comp = results.get("stage_compute_s", {})
    lines += [
        "",
        "Work summed over tasks (seconds of one core, whatever session ran them): "
        + ", ".join(f"{k} {v:.0f} s" for k, v in comp.items())
        + ".",
        "",
        "## Plots",
        "",
    ]
    for kind, files in results.get("plots", {}).items():
        lines.append(
            f"- {kind.replace('_', ' ')}: " + ", ".join(f"[{f}](plots/{f})" for f in files)
        )
    lines.append("")
    return "\n".join(lines)


def _comparison_text(results: Mapping[str, Any]) -> list[str]:
    """Where our Table 4.4 differs from the thesis's, in words (values filled in)."""
    st = results["settings"]
    out = ["**Where they differ, and why.**", ""]
    for s in ("cartpole-v0", "acrobot-v1"):
        if s not in st:
            continue
        thesis = (st[s].get("thesis") or {}).get("rows", {})
        for m, mres in st[s]["models"].items():
            th = thesis.get(m)
            if not th:
                continue
            on = mres["online"][mres["primary_mode"]]["per_episode"]["mean"]
            acc = mres["offline"]["raw"]["accuracy"]["mean"]
            ece = mres["offline"]["raw"]["ece"]["mean"]
            d_on = on - th["per_episode"]
            out.append(
                f"- {st[s]['env_id']} {MODEL_NAMES[m]}: online {on:.2f} per episode against the "
                f"thesis's {th['per_episode']:.2f} ({'+' if d_on >= 0 else ''}{d_on:.2f}); "
                f"accuracy {acc:.4f} against {th['accuracy']:.4f}; raw ECE {ece:.4f} against "
                f"{th['ece']:.4f}."
            )
    out += [
        "",
        "- **ECE.** Every ECE of the thesis's Table 4.4 (0.196-0.397) is larger than one minus "
        "its accuracy, which only a strongly *under*-confident model can produce; the values "
        "match a softmax applied twice (top-1 confidence capped at e/(e+1) = 0.731 for two "
        "actions and e/(e+2) = 0.576 for three), see docs/metrics.md. "
        + _ece_range_text(st)
        + " So the thesis's ECE column says little about calibration, and its ranking by ECE "
        "mostly tracks accuracy.",
        "- **± 00.** The thesis evaluated one trained model ten times on the same test set, so its "
        "accuracy and ECE have no spread; ours are spread over independent training seeds.",
        "- **Online return.** CartPole-v0 caps an episode at 200 steps, so 200 per episode is the "
        "maximum, and Acrobot-v1 at 500 steps (-500). The thesis's code is not available, so the "
        "causes of the differences in online return can only be listed, not measured: its "
        "expert (ours, a DQN trained by `kalmanbc expert train` until it met the reward "
        "threshold, scores "
        + _expert_text(st)
        + "), its model sizes and training (ours: kalmanbc/configs, early stopping on validation "
        "accuracy), and its deployment of the sequence models (ours feed the policy exactly the "
        "windows it was trained on, left-padded at an episode's start; a mismatch there costs the "
        "LSTM and the DKF online return while leaving the test accuracy untouched).",
    ]
    return out


def _expert_text(st: Mapping[str, Any]) -> str:
    parts = [
        f"{st[s]['expert']['test']['mean_return']:.2f} per episode on {st[s]['env_id']}'s test "
        "episodes"
        for s in ("cartpole-v0", "acrobot-v1")
        if s in st
    ]
    return " and ".join(parts) if parts else "n/a"


def _ece_range_text(st: Mapping[str, Any]) -> str:
    """'Ours: raw ECE a-b, after temperature scaling c-d' over the Table 4.4 rows."""
    raw, scaled = [], []
    for s in ("cartpole-v0", "acrobot-v1"):
        for mres in st.get(s, {}).get("models", {}).values():
            raw.append(mres["offline"]["raw"]["ece"]["mean"])
            scaled.append(mres["offline"]["scaled"]["ece"]["mean"])
    if not raw:
        return ""
    return (
        f"Our models, trained with the cross-entropy and tested on held-out episodes of the same "
        f"expert, have a raw ECE of {min(raw):.4f}-{max(raw):.4f} on these rows and "
        f"{min(scaled):.4f}-{max(scaled):.4f} after temperature scaling, against the thesis's "
        "0.196-0.397."
    )


def results_summary(results: Mapping[str, Any]) -> str:
    """A few lines for the terminal: each model's headline figures and the targets."""
    lines = []
    for s, sres in results["settings"].items():
        for m, mres in sres["models"].items():
            on = mres["online"][mres["primary_mode"]]["per_episode"]
            lines.append(
                f"{s:<26} {MODEL_NAMES[m]:<5} acc {_fmt(mres['offline']['raw']['accuracy'])}  "
                f"ECE {_fmt(mres['offline']['raw']['ece'])} -> "
                f"{_fmt(mres['offline']['scaled']['ece'])}  online {_fmt(on, 2)}"
            )
    met = sum(1 for t in results["targets"] if t["met"])
    run = sum(1 for t in results["targets"] if t["met"] is not None)
    lines.append(f"targets met: {met} of {run} that apply to this run")
    return "\n".join(lines)


def scale_from(quick: bool, **overrides: Any) -> Scale:
    """``FULL`` or ``QUICK`` with the given fields replaced (None values are ignored)."""
    base = QUICK if quick else FULL
    given = {k: v for k, v in overrides.items() if v is not None}
    return replace(base, **given)
