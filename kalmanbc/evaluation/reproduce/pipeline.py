"""The reproduction's pipeline: collect, train, evaluate, then aggregate and report.

For every setting and every model (FF, LSTM, DKF) it runs four stages into an output directory::

    collect    the shipped expert's train and test datasets (800 / 400 episodes, different seeds)
    train      one behavioural-cloning run per trial; trial k trains with seed k (weights, batch
               order and validation split): the trials are INDEPENDENT training seeds
    evaluate   each trial's best checkpoint offline on the test dataset (accuracy, ECE, NLL,
               Brier, AUROC; raw and temperature-scaled on the validation split) and online
               (N episodes, the same N episode seeds for every trial and model: paired)
    report     results.json (:mod:`.aggregation`), results.md and plots/*.png (:mod:`.report`)

Layout of the output directory (every file written atomically)::

    data/<setting>_{train,test}.npz (+ .json: how long the collection took)
    runs/<setting>/<model>/trial<k>/   a training run directory (kalmanbc train) + eval.json
    timings.json, results.json, results.md, plots/

Resumable: a dataset, a training run (``result.json``) or an evaluation (``eval.json``) already
there is skipped; an interrupted training run continues from its checkpoint. Work runs in a pool
of ``workers`` processes, each with one torch thread (:func:`kalmanbc.core.workers.init_worker`),
or as Ray tasks on a local or remote Ray cluster (``backend="ray"``, ``address``;
:func:`kalmanbc.core.parallel.run_tasks`), whose workers write into the same directory (the paths
are made absolute; on a cluster every node must see them, e.g. on a shared file system). Each
task's files are written as it ends, so resuming is the same for both backends.
A marker that does not parse as what it should hold (a damaged ``eval.json``, ``result.json``,
``metrics.jsonl``, ``config.json`` or collection record) does not count: the task is redone and a
line on stderr names the file. The whole run holds the output directory's lock
(:func:`kalmanbc._io.directory_lock`), so two reproductions never write into one directory.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from kalmanbc._io import atomic_write_json, atomic_write_text, check_writable, directory_lock
from kalmanbc.core.checks import check_names
from kalmanbc.core.parallel import check_backend, run_tasks
from kalmanbc.core.progress import progress_bar
from kalmanbc.data import collect, load_dataset, validate_wrappers
from kalmanbc.evaluation.evaluate import evaluate_offline
from kalmanbc.evaluation.online import evaluate_online
from kalmanbc.evaluation.reproduce.aggregation import build_results, drop_returns
from kalmanbc.evaluation.reproduce.report import render_markdown, write_plots
from kalmanbc.evaluation.reproduce.settings import (
    ALL_SETTINGS,
    FULL,
    MODELS,
    SETTINGS,
    Scale,
    load_setting,
    run_paths,
)
from kalmanbc.policies import load_policy
from kalmanbc.training import TrainConfig, train_bc
from kalmanbc.training.fit import read_run_config

__all__ = [
    "marker_problem",
    "reproduce",
]


# --------------------------------------------------------------------------- configuration
def _train_config(model_cfg: Mapping[str, Any], seed: int, scale: Scale) -> dict[str, Any]:
    train = dict(model_cfg.get("train") or {})
    if scale.max_epochs is not None:
        train["epochs"] = min(int(train.get("epochs", 20)), scale.max_epochs)
    train["seed"] = seed
    return train


def _pending_trials(
    out: Path, configs: Mapping[str, Any], models: Sequence[str], trials: int, marker: str
) -> tuple[list[tuple[str, Any, str, int, Path]], int]:
    """The (setting, config, model, trial, run_dir) whose ``marker`` file is missing, and how many
    are done already (a rerun skips them)."""
    todo, skipped = [], 0
    for s, cfg in configs.items():
        for m in models:
            for k in range(trials):
                run_dir = run_paths(out, s, m, k)
                problem = marker_problem(run_dir, marker)
                if problem is None:
                    skipped += 1
                    continue
                if problem != "missing":
                    _say(f"redoing {s}/{m}/trial{k}: {problem}")
                todo.append((s, cfg, m, k, run_dir))
    return todo, skipped


def _say(line: str) -> None:
    print(f"kalmanbc reproduce: {line}", file=sys.stderr)


def _read_json(path: Path, kind: type, keys: Sequence[str]) -> Any:
    """The JSON in ``path`` if it is a ``kind`` holding ``keys``; ValueError saying why not."""
    try:
        obj = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"not valid JSON ({exc})") from None
    if not isinstance(obj, kind):
        raise ValueError(f"expected a JSON {kind.__name__}, got {type(obj).__name__}")
    missing = [k for k in keys if k not in obj]
    if missing:
        raise ValueError(f"lacks {', '.join(missing)}")
    return obj


_RESULT_KEYS = ("best_epoch", "best", "epochs_run", "stopped_early", "wall_s")
_METRICS_KEYS = ("epoch", "train_loss", "val_loss", "val_accuracy")
_EVAL_KEYS = ("offline", "online", "seconds")


def marker_problem(run_dir: Path, marker: str) -> str | None:
    """``None`` if the task that writes ``marker`` (``result.json``: training, ``eval.json``:
    evaluation) is done in ``run_dir``; ``"missing"`` if it has not run; otherwise what is broken
    (the file's name and why). A training counts as done when ``config.json``, ``result.json``
    and every line of ``metrics.jsonl`` parse as what they hold."""
    if not (run_dir / marker).is_file():
        return "missing"
    names = (
        ("config.json", "result.json", "metrics.jsonl") if marker == "result.json" else (marker,)
    )
    for name in names:
        path = run_dir / name
        try:
            if name == "config.json":
                read_run_config(run_dir)
            elif name == "result.json":
                _read_json(path, dict, _RESULT_KEYS)
            elif name == "eval.json":
                ev = _read_json(path, dict, _EVAL_KEYS)
                if not isinstance(ev["offline"], dict) or not isinstance(ev["online"], dict):
                    raise ValueError("offline or online is not an object")
            else:
                lines = path.read_text().splitlines()
                if not lines:
                    raise ValueError("empty")
                for i, line in enumerate(lines, 1):
                    try:
                        row = json.loads(line)
                    except json.JSONDecodeError as exc:
                        raise ValueError(f"line {i} is not valid JSON ({exc})") from None
                    if not isinstance(row, dict) or any(k not in row for k in _METRICS_KEYS):
                        raise ValueError(f"line {i} is not an epoch record")
        except (ValueError, OSError) as exc:
            text = str(exc).removeprefix(f"{path}: ")
            return f"{name} is damaged ({text})"
    return None


# --------------------------------------------------------------------------- stage workers
# Top-level functions: they run in spawned worker processes.
def _collect_task(spec: Mapping[str, Any]) -> dict[str, Any]:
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
    t0 = time.perf_counter()
    run_dir = Path(spec["run_dir"])
    policy = load_policy(run_dir / "best.pt")
    data = read_run_config(run_dir)["data"]
    train_ds = load_dataset(spec["train_dataset"])
    test_ds = load_dataset(spec["test_dataset"])
    # Offline as deployed: in the first online mode.
    # The chosen calibrator goes into the run directory (calibrator.json), as with evaluate.
    offline = evaluate_offline(
        policy,
        test_ds,
        train_ds,
        data["val_episode_ids"],
        mode=spec["online_modes"][0],
        run_dir=run_dir,
    )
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
    backend: str = "process",
    address: str | None = None,
) -> None:
    """Run ``fn`` on every spec (longest first) on ``workers`` processes or Ray tasks; a failure
    is raised after the other tasks have finished and saved their work."""
    if not specs:
        return
    order = sorted(specs, key=lambda s: -float(s.get("cost", 1.0)))
    errors: list[str] = []
    kinds: list[str] = []
    with progress_bar(len(order), desc, unit="task", enabled=progress) as bar:
        for spec, _, exc in run_tasks(fn, order, workers, backend, address):
            if exc is not None:
                errors.append(f"{spec['label']}: {type(exc).__name__}: {exc}")
                kinds.append(type(exc).__name__)
            bar.update(1)
    if errors:
        message = f"{len(errors)} {desc} task(s) failed: " + "; ".join(errors)
        # Faults of the inputs or the disk stay ValueErrors (one line from the command); any
        # other failure is a bug and says so.
        if all(kind in _EXPECTED for kind in kinds):
            raise ValueError(message)
        raise RuntimeError(message)


_EXPECTED = {"ValueError", "FileNotFoundError", "PermissionError", "OSError", "TrainingDiverged"}


# --------------------------------------------------------------------------- the pipeline
def _check_dataset(
    path: Path, env_id: str, wrappers: list[dict[str, Any]], episodes: int, seed: int
) -> bool:
    """True if ``path`` holds the dataset asked for (and its collection record); ValueError if it
    holds another one."""
    if not path.is_file():
        return False
    side = path.with_suffix(".json")
    try:
        _read_json(side, dict, ("seconds",))
    except (ValueError, OSError) as exc:
        _say(f"collecting {path.name} again: {side.name} is damaged or missing ({exc})")
        return False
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
    backend: str = "process",
    address: str | None = None,
) -> dict[str, Any]:
    """Run (or resume) the pipeline into ``out_dir``; return the results (also results.json).

    ``workers``, ``backend`` (``"process"`` or ``"ray"``) and ``address`` (a Ray cluster) as in
    :func:`kalmanbc.core.parallel.run_tasks`. ``out_dir`` is checked for writing before any
    work and locked for the whole run.
    """
    settings = check_names("settings", settings, ALL_SETTINGS)
    models = check_names("models", models, MODELS)
    check_backend(backend, workers, address)  # a missing Ray fails here, before any work
    # Ray workers may start elsewhere than this process's working directory.
    out = Path(out_dir).resolve() if backend == "ray" else Path(out_dir)
    check_writable(out, "out_dir", directory=True)
    configs = {s: load_setting(s) for s in settings}
    for cfg in configs.values():
        cfg["wrappers"] = validate_wrappers(cfg["wrappers"])
    with directory_lock(out, "kalmanbc reproduce"):
        session: dict[str, Any] = {"started": time.strftime("%Y-%m-%d %H:%M:%S"), "stages": {}}
        t_all = time.perf_counter()
        session.update(workers=workers, backend=backend, command=command)
        try:
            results = _run_stages(out, configs, scale, models, workers, progress, backend,
                                  address, session)  # fmt: skip
        except BaseException as exc:
            # An interrupted or failed session is recorded too (its finished tasks are kept
            # and skipped by the next one), with the stage it stopped in and why.
            session["error"] = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
            _record_session(out, session, t_all)
            raise
        timings = _record_session(out, session, t_all)
        results["timings"] = {"this_session": session, "sessions": timings}
        results["command"] = command
        atomic_write_json(out / "results.json", results)
        atomic_write_text(out / "results.md", render_markdown(results))
        return results


def _record_session(out: Path, session: dict[str, Any], t_all: float) -> list[Any]:
    """Append ``session`` (its wall time now set) to ``out/timings.json``; all sessions."""
    session["wall_s"] = round(time.perf_counter() - t_all, 2)
    timings_path = out / "timings.json"
    timings: list[Any] = []
    if timings_path.is_file():
        try:
            timings = _read_json(timings_path, list, ())
        except ValueError as exc:
            _say(f"starting {timings_path.name} afresh: the old one is damaged ({exc})")
    timings.append(session)
    atomic_write_json(timings_path, timings)
    return timings


def _run_stages(
    out: Path,
    configs: dict[str, dict[str, Any]],
    scale: Scale,
    models: Sequence[str],
    workers: int,
    progress: bool,
    backend: str,
    address: str | None,
    session: dict[str, Any],
) -> dict[str, Any]:
    """Collect, train, evaluate, report; each stage's time and task counts into
    ``session["stages"]`` (a stage that raises is recorded with ``"failed": True``)."""

    def run_stage(
        fn: Callable[[Mapping[str, Any]], dict[str, Any]], specs: list, desc: str
    ) -> None:
        _run_stage(fn, specs, workers, desc, progress, backend, address)

    def timed(stage: str, n_todo: int, n_done: int, run: Callable[[], None]) -> None:
        t0 = time.perf_counter()
        entry = session["stages"][stage] = {"tasks_run": n_todo, "tasks_skipped": n_done}
        try:
            run()
        except BaseException:
            entry["failed"] = True
            raise
        finally:
            entry["wall_s"] = round(time.perf_counter() - t0, 2)

    # 1. collect
    specs, skipped = [], 0
    for s, cfg in configs.items():
        for split, n in (("train", scale.train_episodes), ("test", scale.test_episodes)):
            path = run_paths(out, s)[split]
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
        lambda: run_stage(_collect_task, specs, "collect"),
    )

    # 2. train
    todo, skipped = _pending_trials(out, configs, models, scale.trials, "result.json")
    train_specs = [
        {
            "label": f"{s}/{m}/trial{k}",
            "dataset": str(run_paths(out, s)["train"]),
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
        lambda: run_stage(_train_task, train_specs, "train"),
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
                "train_dataset": str(run_paths(out, s)["train"]),
                "test_dataset": str(run_paths(out, s)["test"]),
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
        lambda: run_stage(_evaluate_task, eval_specs, "evaluate"),
    )

    # 4. report
    results: dict[str, Any] = {}

    def report() -> None:
        results.update(build_results(out, configs, models, scale))
        results["plots"] = write_plots(out / "plots", results)
        drop_returns(results)

    timed("report", 1, 0, report)
    return results
