"""``kalmanbc train`` and ``kalmanbc tune``: the training subcommands."""

from __future__ import annotations

import argparse
import inspect
import shlex
import sys

from kalmanbc.cli._common import (
    add_backend_args,
    add_dataclass_options,
    add_json_arg,
    add_quiet_arg,
    dataclass_values,
    policy_arg,
    print_json,
    shown_value,
)
from kalmanbc.core.registry import POLICY_NAMES

__all__ = [
    "ALGO_NAMES",
    "BC_ONLY",
    "RL_OPTIONS",
    "RUN_FILES",
    "SHARED_OPTIONS",
    "TRAIN_OPTIONS",
    "add_train",
    "add_tune",
]

ALGO_NAMES = ("bc", "cql", "iql")

#: the TrainConfig fields the command line sets (eval_batch_size is an internal knob)
TRAIN_OPTIONS = (
    "epochs",
    "batch_size",
    "patience",
    "select",
    "grad_clip",
    "seed",
    "checkpoint_every",
    "unit",
    "tbptt",
    "ema",
    "nll_beta",
)


def _add_training_args(p: argparse.ArgumentParser, defaults: dict[str, object] | None) -> None:
    """The options `train` and `tune` share, from TrainConfig's fields; absent = its default
    (or ``defaults``)."""
    from kalmanbc.training import TrainConfig, train_bc

    g = p.add_argument_group("training (kalmanbc.training.TrainConfig)")
    if defaults is None:  # train: one learning rate; tune: a grid of them
        add_dataclass_options(g, TrainConfig, ("lr",))
    add_dataclass_options(g, TrainConfig, TRAIN_OPTIONS, defaults=defaults)
    split = inspect.signature(train_bc).parameters
    g.add_argument(
        "--val-fraction",
        type=float,
        help=f"share of episodes for validation ({split['val_fraction'].default})",
    )
    g.add_argument("--split-seed", type=int, help="seed of the validation split (--seed)")
    g.add_argument(
        "--policy-arg",
        type=policy_arg,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra policy constructor argument, repeatable, "
        "e.g. ode_depth=3 (see kalmanbc.policies)",
    )
    add_quiet_arg(p)
    add_json_arg(p)


#: offline RL's own options (kalmanbc.training.offline_rl's config dataclasses): the class that
#: declares each field
RL_OPTIONS = {
    "steps": "OfflineRLConfig",
    "gamma": "OfflineRLConfig",
    "tau": "OfflineRLConfig",
    "eval_every": "OfflineRLConfig",
    "alpha": "CQLConfig",
    "expectile": "IQLConfig",
    "beta": "IQLConfig",
    "max_weight": "IQLConfig",
    "freeze_encoder": "OfflineRLConfig",
}
#: the options behavioural cloning and offline RL share (each algorithm's own default applies)
SHARED_OPTIONS = ("lr", "batch_size", "seed", "grad_clip", "checkpoint_every", "unit")
#: behavioural cloning's own options
BC_ONLY = tuple(n for n in ("lr", *TRAIN_OPTIONS) if n not in SHARED_OPTIONS)


def _add_rl_args(p: argparse.ArgumentParser) -> None:
    from kalmanbc.training import offline_rl

    g = p.add_argument_group(
        "offline RL (--algo cql|iql; kalmanbc.training.offline_rl.CQLConfig / IQLConfig)",
        "--lr, --batch-size, --seed, --grad-clip, --checkpoint-every and --unit apply too, with "
        "the learners' defaults: lr 3e-4, batch 256 transitions, grad clip 10, checkpoint "
        "every 2000 steps",
    )
    g.add_argument(
        "--init",
        metavar="RUN",
        help="start every network from this trained run's policy (its best.pt) or policy file: "
        "its encoder, a new head; the architecture is that policy's (--policy may be left out)",
    )
    for name, cls in RL_OPTIONS.items():
        add_dataclass_options(g, getattr(offline_rl, cls), (name,))


def _rl_config(args: argparse.Namespace) -> object:
    from kalmanbc.training.offline_rl import config_class

    cls = config_class(args.algo)
    own = {f for f, c in RL_OPTIONS.items() if c in ("OfflineRLConfig", cls.__name__)}
    foreign = [n for n in (*BC_ONLY, *(set(RL_OPTIONS) - own)) if getattr(args, n) is not None]
    if foreign:
        flags = ", ".join("--" + n.replace("_", "-") for n in sorted(foreign))
        raise ValueError(f"--algo {args.algo} does not take {flags}")
    return cls(**dataclass_values(args, cls, (*SHARED_OPTIONS, *sorted(own))))


def _train_config(args: argparse.Namespace, **overrides: object) -> object:
    from kalmanbc.training import TrainConfig

    return TrainConfig(**dataclass_values(args, TrainConfig, TRAIN_OPTIONS, **overrides))


def _split_options(args: argparse.Namespace) -> dict[str, object]:
    out: dict[str, object] = {"split_seed": args.split_seed}
    if args.val_fraction is not None:
        out["val_fraction"] = args.val_fraction
    return out


def add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train a policy by behavioural cloning on a dataset (or resume a run)",
        description="Train an FF, LSTM or DKF policy by behavioural cloning (Adam, cross-entropy, "
        "early stopping on a validation split BY EPISODE) on a dataset from `kalmanbc collect`. "
        "Writes a run directory: config.json, metrics.jsonl, checkpoint.pt, best.pt, last.pt, "
        "result.json. `kalmanbc train --resume RUN` continues an interrupted run from its last "
        "checkpoint (mid-epoch included) and ends with the same weights as an uninterrupted run.",
    )
    p.add_argument("dataset", nargs="?", help="dataset file (.npz) written by kalmanbc collect")
    p.add_argument("--policy", choices=POLICY_NAMES, help="policy to train (the encoder)")
    p.add_argument(
        "--algo",
        choices=ALGO_NAMES,
        help="bc: behavioural cloning (default); cql, iql: offline RL on the rewards, the "
        "policy's network as the encoder of the observation history",
    )
    p.add_argument(
        "--out", help="run directory to create (default runs/[<algo>-]<policy>-seed<seed>)"
    )
    p.add_argument("--resume", metavar="RUN", help="continue the run in RUN (no other options)")
    p.add_argument("--hidden", type=int, help="hidden size: FF/LSTM width, DKF latent dimension")
    p.add_argument("--seq-len", type=int, help="window length L (FF frame stack, LSTM/DKF window)")
    _add_training_args(p, defaults=None)
    _add_rl_args(p)
    p.set_defaults(func=_run_train)


#: the files a run directory holds (kalmanbc.training.fit writes them)
RUN_FILES = ("config.json", "metrics.jsonl", "checkpoint.pt", "best.pt", "last.pt", "result.json")


def _check_not_written(dataset: str, out: str, names: tuple[str, ...], grid: str | None = None):
    """Before any work: none of the files written into ``out`` is the dataset (or grid) read."""
    from pathlib import Path

    from kalmanbc._io import check_distinct

    check_distinct(
        {f"--out's {n}": Path(out) / n for n in names},
        {"the dataset": dataset, "--grid": grid},
    )


def _resume_hint(out: str) -> object:
    """What Ctrl-C says: how to resume, once the run has its config.json (before, rerun)."""
    from pathlib import Path

    def hint() -> str | None:
        if (Path(out) / "config.json").is_file():
            return f"resume with: kalmanbc train --resume {shlex.quote(str(out))}"
        return None

    return hint


def _print_fit(result: object, as_json: bool) -> None:
    summary = result.to_dict()
    if as_json:
        print_json(summary)
        return
    best = summary["best"]
    if "val_accuracy" in best:
        figures = (
            f"validation accuracy {best['val_accuracy']:.4f}, loss {best['val_loss']:.4f}, "
            f"ECE {best['val_ece']:.4f}"
        )
    else:  # continuous actions: the Gaussian head's NLL and its mean action's error
        figures = (
            f"validation NLL {best['val_loss']:.4f}, mean-action MSE {best['val_mse']:.4f}, "
            f"MAE {best['val_mae']:.4f}"
        )
    print(
        f"{summary['run_dir']}: best epoch {summary['best_epoch']} of {summary['epochs_run']}"
        f"{' (stopped early)' if summary['stopped_early'] else ''}: {figures}; "
        f"{summary['wall_s']:.1f} s"
    )
    if "val_accuracy" not in best:  # a continuous run: the calibrator training chose
        from pathlib import Path

        from kalmanbc.calibration.continuous import load_continuous_calibrator
        from kalmanbc.calibration.selection import CALIBRATOR_FILE

        path = Path(summary["run_dir"]) / CALIBRATOR_FILE
        if path.is_file():
            cal = load_continuous_calibrator(path).describe()
            print(f"calibrator chosen on the validation episodes: {cal}, written to {path}")
    if summary["best_epoch"] == summary["epochs_run"] - 1 and summary["epochs_run"] > 1:
        print(
            "note: the best epoch was the last one: validation was still improving, so more "
            "--epochs may help (kalmanbc train --resume does not extend a finished run)"
        )


def _print_offline(result: object, as_json: bool) -> None:
    summary = result.to_dict()
    if as_json:
        print_json(summary)
        return
    final = summary["final"]
    val = {k[len("val_") :].replace("_", " "): v for k, v in final.items() if k.startswith("val_")}
    figures = ", ".join(f"{k} {v:.4g}" for k, v in val.items())
    print(
        f"{summary['run_dir']}: {summary['algo']}, {summary['steps']} steps "
        f"({summary['updates_per_s']:.0f} updates/s); validation: {figures}; "
        f"{summary['wall_s']:.1f} s"
    )


def _run_train(args: argparse.Namespace) -> int:
    from kalmanbc.training.run import resume_bc, train_bc

    if args.resume:
        names = ("dataset", "policy", "algo", "out", "hidden", "seq_len", *BC_ONLY)
        names += (*SHARED_OPTIONS, *RL_OPTIONS, "init", "val_fraction", "split_seed")
        given = [n for n in dict.fromkeys(names) if getattr(args, n) is not None] + (
            ["policy_arg"] if args.policy_arg else []
        )
        if given:
            raise ValueError(f"--resume takes its settings from RUN/config.json; drop {given}")
        args.on_interrupt = _resume_hint(args.resume)
        from kalmanbc.training.rundir import read_run_config

        if read_run_config(args.resume)["train"].get("algo") in ALGO_NAMES[1:]:
            from kalmanbc.training.offline_rl import resume_offline

            _print_offline(resume_offline(args.resume, progress=not args.quiet), args.json)
            return 0
        result = resume_bc(args.resume, progress=not args.quiet)
    else:
        algo = args.algo or "bc"
        if args.dataset is None or (args.policy is None and (algo == "bc" or not args.init)):
            raise ValueError(
                f"give a DATASET and --policy {'|'.join(POLICY_NAMES)} (or --resume RUN)"
            )
        if algo != "bc":
            from kalmanbc.training.offline_rl import train_offline

            cfg = _rl_config(args)
            out = args.out or f"runs/{algo}-{args.policy or 'init'}-seed{cfg.seed}"
            _check_not_written(args.dataset, out, RUN_FILES)
            args.on_interrupt = _resume_hint(out)
            result = train_offline(
                args.dataset,
                algo,
                args.policy,
                out,
                cfg,
                hidden=args.hidden,
                seq_len=args.seq_len,
                policy_args=dict(args.policy_arg),
                progress=not args.quiet,
                init=args.init,
                **_split_options(args),
            )
            _print_offline(result, args.json)
            return 0
        foreign = [n for n in (*RL_OPTIONS, "init") if getattr(args, n) is not None]
        if foreign:
            flags = ", ".join("--" + n.replace("_", "-") for n in foreign)
            raise ValueError(f"{flags}: offline RL options, for --algo cql|iql (not bc)")
        train = _train_config(args, lr=args.lr)
        out = args.out or f"runs/{args.policy}-seed{train.seed}"
        _check_not_written(args.dataset, out, RUN_FILES)
        args.on_interrupt = _resume_hint(out)
        result = train_bc(
            args.dataset,
            args.policy,
            out,
            train,
            hidden=args.hidden,
            seq_len=args.seq_len,
            policy_args=dict(args.policy_arg),
            progress=not args.quiet,
            **_split_options(args),
        )
    _print_fit(result, args.json)
    return 0


def add_tune(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tune",
        help="grid search of learning rate x hidden size x sequence length",
        description="The thesis's hyperparameter search (Algorithm 14): every combination of "
        "learning rate, hidden size and sequence length trains for a few epochs; configurations "
        "are ranked by validation accuracy, then lowest validation loss. Runs configurations in "
        "parallel processes (--workers) or on a Ray cluster (--backend ray, extra "
        "kalmanbc[ray]). Writes OUT/tune.json as each configuration ends (its score, or its "
        "error: a failed configuration does not stop the others) and OUT/trials/<config>/; "
        "running it again skips the configurations already scored, retries the failed ones and "
        "resumes interrupted ones.",
    )
    p.add_argument("dataset", help="dataset file (.npz) written by kalmanbc collect")
    p.add_argument("--policy", choices=POLICY_NAMES, default="lstm", help="policy to tune (lstm)")
    p.add_argument("--out", help="search directory (default runs/tune-<policy>)")
    from kalmanbc.training.tune import DEFAULT_GRID, TUNE_TRAIN_DEFAULTS

    for key, what in (
        ("lr", "learning rates"),
        ("hidden", "hidden sizes"),
        ("seq_len", "sequence lengths"),
    ):
        flag = "--" + key.replace("_", "-")
        p.add_argument(
            flag, help=f"{what}, comma-separated ({','.join(map(shown_value, DEFAULT_GRID[key]))})"
        )
    p.add_argument(
        "--grid",
        metavar="FILE",
        help='JSON grid {"lr": [...], "hidden": [...], '
        '"seq_len": [...]} instead of --lr/--hidden/--seq-len',
    )
    add_backend_args(p, 1, "configurations")
    p.add_argument("--top", type=int, default=10, help="rows of the ranking to print (10)")
    _add_training_args(p, defaults=dict(TUNE_TRAIN_DEFAULTS))
    p.set_defaults(func=_run_tune)


def _run_tune(args: argparse.Namespace) -> int:
    from kalmanbc.training import TrainConfig
    from kalmanbc.training.tune import (
        DEFAULT_GRID,
        TUNE_TRAIN_DEFAULTS,
        MissingExtraError,
        load_grid,
        parse_values,
        tune,
    )

    lists = {"lr": args.lr, "hidden": args.hidden, "seq_len": args.seq_len}
    if args.grid is not None:
        if any(v is not None for v in lists.values()):
            raise ValueError("give either --grid FILE or --lr/--hidden/--seq-len, not both")
        grid = load_grid(args.grid)
    else:
        grid = {k: DEFAULT_GRID[k] if v is None else parse_values(v, k) for k, v in lists.items()}
    # A search is a few epochs per configuration without early stopping, as in the thesis.
    given = dataclass_values(args, TrainConfig, TRAIN_OPTIONS)
    train = TrainConfig(**{**TUNE_TRAIN_DEFAULTS, **given})
    from kalmanbc._io import check_writable

    out = check_writable(args.out or f"runs/tune-{args.policy}", "--out", directory=True)
    _check_not_written(args.dataset, out, ("tune.json",), args.grid)
    args.on_interrupt = "run the same command again: the scored configurations are kept"
    try:
        state = tune(
            args.dataset,
            args.policy,
            out,
            grid=grid,
            train=train,
            policy_args=dict(args.policy_arg),
            workers=args.workers,
            backend=args.backend,
            address=args.address,
            progress=not args.quiet,
            **_split_options(args),
        )
    except MissingExtraError as exc:
        print(f"kalmanbc tune: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print_json(state)
        return 0
    print(
        f"{'rank':>4}  {'lr/hidden/seq_len':<20} {'val accuracy':>12} {'val loss':>9} "
        f"{'best epoch':>10}"
    )
    for i, key in enumerate(state["ranking"][: args.top], 1):
        t = state["trials"][key]
        name = f"{t['lr']:g}/{t['hidden']}/{t['seq_len']}"
        print(
            f"{i:>4}  {name:<20} {t['val_accuracy']:>12.4f} {t['val_loss']:>9.4f} "
            f"{t['best_epoch']:>10}"
        )
    print(f"{len(state['trials'])} configurations; best {state['best']['key']}")
    return 0
