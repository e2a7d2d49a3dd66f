"""``kalmanbc train`` and ``kalmanbc tune``: the training subcommands."""

from __future__ import annotations

import argparse
import sys

from kalmanbc.cli._common import (
    add_backend_args,
    add_quiet_arg,
    policy_arg,
    print_json,
)


def _add_training_args(p: argparse.ArgumentParser, tune: bool) -> None:
    """The options `train` and `tune` share; their defaults are None = TrainConfig's."""
    g = p.add_argument_group("training (defaults: kalmanbc.training.TrainConfig)")
    g.add_argument("--epochs", type=int, help=f"epochs ({'5' if tune else '20'})")
    g.add_argument("--batch-size", type=int, help="mini-batch size (32)")
    g.add_argument(
        "--patience",
        type=int,
        help=f"early-stopping patience in epochs, 0 = off ({'0' if tune else '5'})",
    )
    g.add_argument(
        "--select",
        choices=("accuracy", "loss"),
        help="validation metric for the best checkpoint (accuracy)",
    )
    g.add_argument("--grad-clip", type=float, help="max gradient L2 norm, 0 = off (1.0)")
    g.add_argument("--seed", type=int, help="seed of the weights, the batches and the split (0)")
    g.add_argument("--checkpoint-every", type=int, help="also checkpoint every K batches (200)")
    g.add_argument(
        "--unit",
        choices=("window", "episode"),
        help="training item: windows of the policy's context length, or whole episodes "
        "(a loss at every step; the policy is then deployed streaming) (window)",
    )
    g.add_argument("--tbptt", type=int, help="with --unit episode: backpropagation chunk (None)")
    g.add_argument("--val-fraction", type=float, help="share of episodes for validation (0.2)")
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
    p.add_argument("--json", action="store_true", help="print the result as JSON")


def _train_config(args: argparse.Namespace, **overrides: object) -> object:
    from kalmanbc.training import TrainConfig

    given = {
        "epochs": args.epochs,
        "batch_size": args.batch_size,
        "select": args.select,
        "seed": args.seed,
        "checkpoint_every": args.checkpoint_every,
        "patience": args.patience,
        "grad_clip": args.grad_clip,
        "unit": getattr(args, "unit", None),
        "tbptt": getattr(args, "tbptt", None),
        **overrides,
    }
    cfg = {k: v for k, v in given.items() if v is not None}  # absent: TrainConfig's default
    for k in ("patience", "grad_clip"):
        if cfg.get(k) == 0:  # 0 turns early stopping / gradient clipping off
            cfg[k] = None
    return TrainConfig(**cfg)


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
    p.add_argument("--policy", choices=("ff", "lstm", "dkf"), help="policy to train")
    p.add_argument("--out", help="run directory to create (default runs/<policy>-seed<seed>)")
    p.add_argument("--resume", metavar="RUN", help="continue the run in RUN (no other options)")
    p.add_argument("--lr", type=float, help="Adam learning rate (1e-3)")
    p.add_argument("--hidden", type=int, help="hidden size: FF/LSTM width, DKF latent dimension")
    p.add_argument("--seq-len", type=int, help="window length L (FF frame stack, LSTM/DKF window)")
    _add_training_args(p, tune=False)
    p.set_defaults(func=_run_train)


def _print_fit(result: object, as_json: bool) -> None:
    summary = result.to_dict()
    if as_json:
        print_json(summary)
        return
    best = summary["best"]
    print(
        f"{summary['run_dir']}: best epoch {summary['best_epoch']} of {summary['epochs_run']}"
        f"{' (stopped early)' if summary['stopped_early'] else ''}: validation accuracy "
        f"{best['val_accuracy']:.4f}, loss {best['val_loss']:.4f}, ECE {best['val_ece']:.4f}; "
        f"{summary['wall_s']:.1f} s"
    )


def _run_train(args: argparse.Namespace) -> int:
    from kalmanbc.training.run import resume_bc, train_bc

    if args.resume:
        names = (
            "dataset",
            "policy",
            "out",
            "lr",
            "hidden",
            "seq_len",
            "epochs",
            "batch_size",
            "patience",
            "select",
            "grad_clip",
            "seed",
            "checkpoint_every",
            "val_fraction",
            "split_seed",
        )
        given = [n for n in names if getattr(args, n) is not None] + (
            ["policy_arg"] if args.policy_arg else []
        )
        if given:
            raise ValueError(f"--resume takes its settings from RUN/config.json; drop {given}")
        result = resume_bc(args.resume, progress=not args.quiet)
    else:
        if args.dataset is None or args.policy is None:
            raise ValueError("give a DATASET and --policy ff|lstm|dkf (or --resume RUN)")
        train = _train_config(args, lr=args.lr)
        out = args.out or f"runs/{args.policy}-seed{train.seed}"
        result = train_bc(
            args.dataset,
            args.policy,
            out,
            train,
            hidden=args.hidden,
            seq_len=args.seq_len,
            policy_args=dict(args.policy_arg),
            val_fraction=0.2 if args.val_fraction is None else args.val_fraction,
            split_seed=args.split_seed,
            progress=not args.quiet,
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
    p.add_argument(
        "--policy", choices=("ff", "lstm", "dkf"), default="lstm", help="policy to tune (lstm)"
    )
    p.add_argument("--out", help="search directory (default runs/tune-<policy>)")
    p.add_argument("--lr", help="learning rates, comma-separated (1e-3,1e-2)")
    p.add_argument("--hidden", help="hidden sizes, comma-separated (16,64,256)")
    p.add_argument("--seq-len", help="sequence lengths, comma-separated (4,16,32)")
    p.add_argument(
        "--grid",
        metavar="FILE",
        help='JSON grid {"lr": [...], "hidden": [...], '
        '"seq_len": [...]} instead of --lr/--hidden/--seq-len',
    )
    add_backend_args(p, 1, "configurations")
    p.add_argument("--top", type=int, default=10, help="rows of the ranking to print (10)")
    _add_training_args(p, tune=True)
    p.set_defaults(func=_run_tune)


def _run_tune(args: argparse.Namespace) -> int:
    from kalmanbc.training.tune import (
        DEFAULT_GRID,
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
    train = _train_config(
        args,
        epochs=5 if args.epochs is None else args.epochs,
        patience=0 if args.patience is None else args.patience,
    )
    try:
        state = tune(
            args.dataset,
            args.policy,
            args.out or f"runs/tune-{args.policy}",
            grid=grid,
            train=train,
            policy_args=dict(args.policy_arg),
            val_fraction=0.2 if args.val_fraction is None else args.val_fraction,
            split_seed=args.split_seed,
            workers=args.workers,
            backend=args.backend,
            address=args.address,
            progress=not args.quiet,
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
