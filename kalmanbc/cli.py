"""The ``kalmanbc`` command.

Each subcommand has an ``_add_<name>(sub)`` function that declares its arguments and sets
``func``; the library does the work, this module only parses and prints. Imports of the heavy layers
happen inside the handlers so that ``kalmanbc --help`` is instant.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from kalmanbc import __version__


def _print_json(obj: object) -> None:
    from kalmanbc._io import _json_default

    print(json.dumps(obj, indent=2, sort_keys=True, default=_json_default))


# --------------------------------------------------------------------------- validate
def _add_validate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "validate",
        help="compare the numpy and torch Kalman filters (and the DKF) with filterpy",
        description="Compare the reference and torch Kalman filters with filterpy on random "
        "linear-Gaussian systems; exit non-zero on any failure.",
    )
    p.add_argument("--cases", type=int, default=500, help="number of random systems (default 500)")
    p.add_argument("--max-length", type=int, default=1000, help="longest sequence (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random systems")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_validate)


def _run_validate(args: argparse.Namespace) -> int:
    from kalmanbc.evaluation.validate import format_table, run_validation

    report = run_validation(
        n_cases=args.cases, max_length=args.max_length, seed=args.seed, progress=not args.quiet
    )
    if args.json:
        _print_json(report)
    else:
        print(format_table(report))
    return 0 if report["passed"] else 1


# --------------------------------------------------------------------------- data (layer 4)
def _add_wrapper_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("observation and physics wrappers (recorded in the metadata)")
    g.add_argument(
        "--mask",
        metavar="I,J",
        help="observation entries set to 0, e.g. 1,3 "
        "(CartPole's velocities: the standard partially observed CartPole)",
    )
    g.add_argument(
        "--noise",
        metavar="STD",
        help="Gaussian observation noise std (one value or one per entry, comma-separated)",
    )
    g.add_argument(
        "--physics",
        metavar="NAME=VALUE",
        action="append",
        help="change a simulator "
        "constant, e.g. length=1.0 masspole=0.2 (CartPole), LINK_MASS_1=1.5 (Acrobot);"
        " repeatable",
    )
    g.add_argument(
        "--wrappers",
        metavar="JSON",
        help='a full wrapper spec list instead, e.g. \'[{"kind": "mask", "indices": [1, 3]}]\'',
    )


def _wrappers_from_args(args: argparse.Namespace) -> list[dict]:
    from kalmanbc.data.envs import parse_wrapper_args, validate_wrappers

    if args.wrappers is not None:
        if args.mask is not None or args.noise is not None or args.physics:
            raise ValueError("--wrappers cannot be combined with --mask/--noise/--physics")
        try:
            spec = json.loads(args.wrappers)
        except json.JSONDecodeError as exc:
            raise ValueError(f"--wrappers is not valid JSON: {exc}") from None
        return validate_wrappers(spec)
    return parse_wrapper_args(args.mask, args.noise, args.physics)


def _seed_list(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated ints, got {text!r}") from None
    if not seeds or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"expected non-negative seeds, got {text!r}")
    return seeds


def _add_expert(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "expert",
        help="train or evaluate the DQN experts",
        description="Train (stable-baselines3 DQN, rl-baselines3-zoo "
        "hyperparameters) or evaluate the experts that collect the datasets.",
    )
    esub = p.add_subparsers(dest="expert_command", required=True, metavar="ACTION")
    t = esub.add_parser(
        "train",
        help="train until the reward threshold is met",
        description="Train one DQN per seed; evaluate each greedily over --eval-episodes "
        "episodes; stop at the first that meets the environment's reward threshold. A new seed "
        "starts only while the time spent is below --budget. Writes dqn_<env>.pt (Q-network "
        "weights) and dqn_<env>.json (manifest) to --out (default: the package's experts/). "
        "Exits 1 if no seed met the threshold.",
    )
    t.add_argument(
        "--env",
        required=True,
        help="gymnasium id, e.g. CartPole-v1, Acrobot-v1 "
        "(CartPole-v0 trains the CartPole-v1 expert that serves both)",
    )
    t.add_argument(
        "--seeds",
        type=_seed_list,
        default=[0, 1, 2, 3, 4],
        help="seeds to try in order (default 0,1,2,3,4)",
    )
    t.add_argument(
        "--budget",
        type=float,
        default=3600.0,
        help="seconds after which no new seed starts (default 3600)",
    )
    t.add_argument("--timesteps", type=int, help="override the zoo's n_timesteps")
    t.add_argument(
        "--hyperparams",
        metavar="JSON",
        help="DQN hyperparameters for an env the "
        "zoo table lacks (keys as in the zoo: n_timesteps, learning_rate, ...)",
    )
    t.add_argument("--eval-episodes", type=int, default=100, help="default 100")
    t.add_argument("--eval-seed", type=int, default=10_000, help="default 10000")
    t.add_argument("--out", help="output folder (default: kalmanbc/experts/)")
    t.add_argument("--json", action="store_true", help="print the result as JSON")
    t.set_defaults(func=_run_expert_train)
    e = esub.add_parser(
        "eval",
        help="evaluate an expert over episodes",
        description="Roll the expert (greedy, or epsilon-greedy) out and print "
        "the mean, std, min and max return.",
    )
    e.add_argument("--env", required=True, help="gymnasium id")
    e.add_argument("--episodes", type=int, default=100, help="default 100")
    e.add_argument("--seed", type=int, default=10_000, help="default 10000")
    e.add_argument("--epsilon", type=float, default=0.0, help="random-action probability")
    e.add_argument("--expert", help="a .pt file or folder (default: the shipped expert)")
    e.add_argument("--n-envs", type=int, default=16, help="environments run at once (16)")
    _add_wrapper_args(e)
    e.add_argument("--json", action="store_true", help="print one JSON object")
    e.set_defaults(func=_run_expert_eval)


def _run_expert_train(args: argparse.Namespace) -> int:
    import torch

    from kalmanbc.data.experts import train_until_solved

    torch.set_num_threads(1)  # small MLPs: threads cost more than they give
    hp = json.loads(args.hyperparams) if args.hyperparams else None
    cmd = (
        f"kalmanbc expert train --env {args.env} --seeds {','.join(map(str, args.seeds))} "
        f"--budget {args.budget:g}"
    )
    if args.timesteps is not None:
        cmd += f" --timesteps {args.timesteps}"
    if args.hyperparams:
        cmd += f" --hyperparams '{args.hyperparams}'"
    if args.eval_episodes != 100 or args.eval_seed != 10_000:
        cmd += f" --eval-episodes {args.eval_episodes} --eval-seed {args.eval_seed}"
    res = train_until_solved(
        args.env,
        seeds=args.seeds,
        budget_s=args.budget,
        eval_episodes=args.eval_episodes,
        eval_seed=args.eval_seed,
        out_dir=args.out,
        total_timesteps=args.timesteps,
        hyperparams=hp,
        command=cmd,
        log=(lambda s: None) if args.json else print,
    )
    out = {
        "solved": res.solved,
        "best_seed": res.best_seed,
        "best_eval": res.best_eval,
        "attempts": res.attempts,
        "weights": res.weights_path,
        "manifest": res.manifest_path,
    }
    if args.json:
        _print_json(out)
    else:
        print(
            f"{'SOLVED' if res.solved else 'NOT SOLVED'}: best seed {res.best_seed}, weights "
            f"{res.weights_path}, manifest {res.manifest_path}"
        )
    return 0 if res.solved else 1


def _run_expert_eval(args: argparse.Namespace) -> int:
    import torch

    from kalmanbc.data.experts import load_expert
    from kalmanbc.data.rollout import evaluate_policy

    torch.set_num_threads(1)
    wrappers = _wrappers_from_args(args)
    expert = load_expert(args.env, epsilon=args.epsilon, path=args.expert)
    ev = evaluate_policy(
        expert,
        args.env,
        n_episodes=args.episodes,
        seed=args.seed,
        wrappers=wrappers,
        n_envs=args.n_envs,
    )
    if args.json:
        _print_json({"env_id": args.env, "epsilon": args.epsilon, "wrappers": wrappers, **ev})
    else:
        print(
            f"{args.env} (epsilon {args.epsilon}): return {ev['mean_return']:.2f} ± "
            f"{ev['std_return']:.2f} (min {ev['min_return']:.0f}, max {ev['max_return']:.0f}) "
            f"over {args.episodes} episodes in {ev['seconds']:.1f} s"
        )
    return 0


def _add_collect(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "collect",
        help="collect an offline dataset with an expert",
        description="Roll the expert (acting on the true state) out in --n-envs vectorised "
        "environments and store what the agent observes (after --mask/--noise) with actions, "
        "rewards, next observations, flags and episode ids, as a .npz dataset. Defaults follow "
        "the thesis: 800 training episodes; --test-out adds 400 test episodes with another seed.",
    )
    p.add_argument("--env", required=True, help="gymnasium id, e.g. CartPole-v1")
    p.add_argument("--episodes", type=int, default=800, help="episodes (default 800)")
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes (default 0)")
    p.add_argument("--out", required=True, help="dataset file (.npz)")
    p.add_argument("--test-out", help="also collect a test dataset to this file")
    p.add_argument("--test-episodes", type=int, default=400, help="default 400")
    p.add_argument("--test-seed", type=int, help="default --seed + 1 (no episode in common)")
    p.add_argument(
        "--epsilon",
        type=float,
        default=0.0,
        help="epsilon-greedy expert: random action with this probability (default 0)",
    )
    p.add_argument("--expert", help="a .pt file or folder (default: the shipped expert)")
    p.add_argument("--n-envs", type=int, default=16, help="environments run at once (16)")
    _add_wrapper_args(p)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_collect)


def _run_collect(args: argparse.Namespace) -> int:
    import time

    import torch

    from kalmanbc.data.collect import collect

    torch.set_num_threads(1)
    wrappers = _wrappers_from_args(args)
    if args.test_out is not None and args.test_out == args.out:
        raise ValueError("--test-out must differ from --out")
    test_seed = args.seed + 1 if args.test_seed is None else args.test_seed
    if args.test_out is not None and test_seed == args.seed:
        raise ValueError(f"--test-seed must differ from --seed ({args.seed})")
    jobs = [(args.out, args.episodes, args.seed)]
    if args.test_out is not None:
        jobs.append((args.test_out, args.test_episodes, test_seed))
    report = []
    for path, n, seed in jobs:
        cmd = (
            f"kalmanbc collect --env {args.env} --episodes {n} --seed {seed} --out {path}"
            f" --wrappers '{json.dumps(wrappers)}' --epsilon {args.epsilon:g}"
        )
        t0 = time.perf_counter()
        ds = collect(
            args.env,
            n,
            seed=seed,
            wrappers=wrappers,
            epsilon=args.epsilon,
            expert=args.expert,
            n_envs=args.n_envs,
            command=cmd,
            progress=not (args.quiet or args.json) and sys.stderr.isatty(),
        )
        seconds = time.perf_counter() - t0
        ds.save(path)
        s = ds.summary()
        report.append(
            {
                "out": path,
                "episodes": s["episodes"],
                "transitions": s["transitions"],
                "returns": s["returns"],
                "seconds": round(seconds, 2),
            }
        )
        if not args.json:
            r = s["returns"]
            print(
                f"{path}: {s['episodes']} episodes, {s['transitions']} transitions, return "
                f"{r['mean_return']:.2f} ± {r['std_return']:.2f} (min {r['min_return']:.0f}, "
                f"max {r['max_return']:.0f}); {seconds:.1f} s"
            )
    if args.json:
        _print_json(report if len(report) > 1 else report[0])
    return 0


def _add_dataset(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "dataset",
        help="inspect datasets; Minari export/import",
        description="Inspect kalmanbc datasets; export them to / import them "
        "from Minari (needs the 'minari' extra).",
    )
    dsub = p.add_subparsers(dest="dataset_command", required=True, metavar="ACTION")
    i = dsub.add_parser(
        "info",
        help="episodes, transitions, returns and metadata",
        description="Print episodes, transitions, returns (mean, min, max) and "
        "the metadata of a dataset file.",
    )
    i.add_argument("file", help="dataset .npz")
    i.add_argument("--json", action="store_true", help="print one JSON object")
    i.set_defaults(func=_run_dataset_info)
    x = dsub.add_parser(
        "export-minari",
        help="write a dataset as a local Minari dataset",
        description="Write FILE as the local Minari dataset --dataset-id (under "
        "$MINARI_DATASETS_PATH, default ~/.minari/datasets).",
    )
    x.add_argument("file", help="dataset .npz")
    x.add_argument("--dataset-id", required=True, help="e.g. kalmanbc/cartpole-expert-v0")
    x.add_argument("--author", help="recorded in the Minari metadata")
    x.set_defaults(func=_run_dataset_export_minari)
    m = dsub.add_parser(
        "import-minari",
        help="read a local Minari dataset into a .npz",
        description="Read the local Minari dataset DATASET_ID (discrete actions,"
        " vector observations) and write it as a kalmanbc dataset.",
    )
    m.add_argument("dataset_id", help="a local Minari dataset id")
    m.add_argument("--out", required=True, help="dataset .npz to write")
    m.set_defaults(func=_run_dataset_import_minari)


def _run_dataset_info(args: argparse.Namespace) -> int:
    from kalmanbc.data.dataset import load_dataset

    s = load_dataset(args.file).summary()
    if args.json:
        _print_json(s)
        return 0
    r, meta = s["returns"], s["metadata"]
    print(f"{args.file}")
    print(f"  episodes     {s['episodes']}")
    print(
        f"  transitions  {s['transitions']}  (length mean {s['length']['mean']:.1f}, "
        f"min {s['length']['min']}, max {s['length']['max']})"
    )
    print(
        f"  returns      mean {r['mean_return']:.2f}  std {r['std_return']:.2f}  "
        f"min {r['min_return']:.2f}  max {r['max_return']:.2f}"
    )
    print(f"  actions      {s['action_counts']}   true state stored: {s['has_state']}")
    print("  metadata")
    for key in sorted(meta):
        print(f"    {key}: {json.dumps(meta[key], sort_keys=True)}")
    return 0


def _minari_missing(exc: ImportError, command: str) -> int:
    print(f"kalmanbc dataset {command}: error: {exc}", file=sys.stderr)
    return 2


def _run_dataset_export_minari(args: argparse.Namespace) -> int:
    from kalmanbc.data.dataset import load_dataset

    try:
        from kalmanbc.data.minari_io import export_minari

        mds = export_minari(load_dataset(args.file), args.dataset_id, author=args.author)
    except ImportError as exc:
        return _minari_missing(exc, "export-minari")
    print(
        f"wrote Minari dataset {args.dataset_id}: {mds.total_episodes} episodes, "
        f"{mds.total_steps} steps"
    )
    return 0


def _run_dataset_import_minari(args: argparse.Namespace) -> int:
    try:
        from kalmanbc.data.minari_io import import_minari

        ds = import_minari(args.dataset_id)
    except ImportError as exc:
        return _minari_missing(exc, "import-minari")
    ds.save(args.out)
    print(f"wrote {args.out}: {ds.n_episodes} episodes, {ds.n_transitions} transitions")
    return 0


# --------------------------------------------------------------------------- train, tune (layer 5)
def _policy_arg(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` with VALUE parsed as JSON when it is JSON (3, 0.5, true, "x"), else a str."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key.strip(), json.loads(value)
    except json.JSONDecodeError:
        return key.strip(), value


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
    g.add_argument("--val-fraction", type=float, help="share of episodes for validation (0.2)")
    g.add_argument("--split-seed", type=int, help="seed of the validation split (--seed)")
    g.add_argument(
        "--policy-arg",
        type=_policy_arg,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra policy constructor argument, repeatable, "
        "e.g. ode_depth=3 (see kalmanbc.policies)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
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
        **overrides,
    }
    cfg = {k: v for k, v in given.items() if v is not None}  # absent: TrainConfig's default
    for k in ("patience", "grad_clip"):
        if cfg.get(k) == 0:  # 0 turns early stopping / gradient clipping off
            cfg[k] = None
    return TrainConfig(**cfg)


def _add_train(sub: argparse._SubParsersAction) -> None:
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
        _print_json(summary)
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


def _add_tune(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tune",
        help="grid search of learning rate x hidden size x sequence length",
        description="The thesis's hyperparameter search (Algorithm 14): every combination of "
        "learning rate, hidden size and sequence length trains for a few epochs; configurations "
        "are ranked by validation accuracy, then lowest validation loss. Runs configurations in "
        "parallel processes (--workers) or on Ray Tune (--backend ray, extra kalmanbc[ray]). "
        "Writes OUT/tune.json and OUT/trials/<config>/; running it again skips the "
        "configurations already scored and resumes interrupted ones.",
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
    p.add_argument("--workers", type=int, default=1, help="parallel processes (1)")
    p.add_argument(
        "--backend",
        choices=("process", "ray"),
        default="process",
        help="process: a process pool on this machine; ray: Ray Tune (optional extra)",
    )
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
            progress=not args.quiet,
        )
    except MissingExtraError as exc:
        print(f"kalmanbc tune: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        _print_json(state)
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


# --------------------------------------------------------------------------- evaluation
def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="offline (test set) and online (environment) evaluation of a trained policy",
        description="Evaluate a run directory (kalmanbc train's output; its best.pt) or a policy "
        "file. Offline, on --test: accuracy, ECE (15 equal-width bins (lo, hi] of the top-1 "
        "confidence), NLL, Brier score and AUROC of the top-1 confidence, raw and after "
        "temperature scaling fitted on the run's validation episodes (or on --val), and a "
        "reliability diagram (--plot). Online: greedy episodes in vectorised environments with "
        "the training data's wrappers; cumulative reward, the per-episode mean and its standard "
        "error, and each episode's reset seed (--json) so any episode can be replayed.",
    )
    p.add_argument("target", help="run directory or policy file (.pt)")
    p.add_argument("--test", metavar="FILE", help="test dataset (.npz) for the offline metrics")
    p.add_argument(
        "--val",
        metavar="FILE",
        help="dataset to fit the temperature on (default: the run's validation episodes)",
    )
    which = p.add_mutually_exclusive_group()
    which.add_argument("--offline-only", action="store_true", help="skip the online episodes")
    which.add_argument("--online-only", action="store_true", help="skip the offline metrics")
    p.add_argument("--episodes", type=int, default=1000, help="online episodes (1000)")
    p.add_argument("--seed", type=int, default=20_000, help="seed of the online episodes (20000)")
    p.add_argument(
        "--mode",
        choices=("window", "stream"),
        default="window",
        help="window: the last L observations through forward(), left-padded as in training "
        "(default); stream: the recurrent state carried with step()",
    )
    p.add_argument("--n-envs", type=int, default=100, help="parallel environments (100)")
    p.add_argument("--plot", metavar="PNG", help="write the reliability diagram here")
    p.add_argument("--json", action="store_true", help="print the full report as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_evaluate)


def _run_evaluate(args: argparse.Namespace) -> int:
    from kalmanbc.evaluation.evaluate import evaluate

    offline = not args.online_only
    if offline and args.test is None:
        raise ValueError("--test FILE is needed for the offline metrics (or pass --online-only)")
    report = evaluate(
        args.target,
        test_dataset=args.test,
        val_dataset=args.val,
        offline=offline,
        online=not args.offline_only,
        n_episodes=args.episodes,
        seed=args.seed,
        mode=args.mode,
        n_envs=args.n_envs,
        reliability_png=args.plot,
        progress=not args.quiet and sys.stderr.isatty(),
    )
    if args.json:
        _print_json(report)
        return 0
    pol = report["policy"]
    print(f"{report['target']}: {pol['kind']} policy, context L = {pol['context_length']}")
    for w in report["warnings"]:
        print(f"warning: {w}")
    off = report["offline"]
    if off is not None:
        print(
            f"offline on {off['test_dataset']} ({off['n']} steps); temperature "
            f"T = {off['temperature']:.4f} fitted on {off['validation']['n']} validation steps"
        )
        print(f"  {'':<8} {'accuracy':>9} {'ECE':>8} {'NLL':>8} {'Brier':>8} {'AUROC':>8}")
        for part in ("raw", "scaled"):
            r = off[part]
            auroc = "n/a" if r["auroc"] is None else f"{r['auroc']:.4f}"
            print(
                f"  {part:<8} {r['accuracy']:>9.4f} {r['ece']:>8.4f} {r['nll']:>8.4f} "
                f"{r['brier']:>8.4f} {auroc:>8}"
            )
        if "reliability_png" in off:
            print(f"  reliability diagram: {off['reliability_png']}")
    on = report["online"]
    if on is not None:
        run = on["runner"]
        mode = run["mode"] + (f", L = {run['window']}" if run["window"] else "")
        print(
            f"online {on['env_id']} {json.dumps(on['wrappers'])} ({mode}), {on['n_episodes']} "
            f"episodes, seed {on['seed']}: cumulative reward {on['cumulative_reward']:.1f}; per "
            f"episode {on['mean_return']:.2f} ± {on['stderr_return']:.2f} (s.e.), min "
            f"{on['min_return']:.0f}, max {on['max_return']:.0f}; {on['seconds']:.1f} s"
        )
    return 0


def _name_list(choices: tuple[str, ...], what: str) -> object:
    def parse(text: str) -> list[str]:
        names = [t.strip() for t in text.split(",") if t.strip()]
        bad = [n for n in names if n not in choices]
        if not names or bad:
            raise argparse.ArgumentTypeError(
                f"{what}: expected a comma-separated list from {', '.join(choices)}, got {text!r}"
            )
        return names

    return parse


def _add_reproduce(sub: argparse._SubParsersAction) -> None:
    from kalmanbc.evaluation.reproduce import FULL, MODELS, QUICK, SETTINGS

    p = sub.add_parser(
        "reproduce",
        help="the thesis's pipeline end to end: Table 4.4 beside ours, masked CartPole",
        description="Collect expert data, train FF/LSTM/DKF over independent trials, evaluate "
        "offline and online, and write OUT/results.json, OUT/results.md (the thesis's Table 4.4 "
        "beside ours) and OUT/plots/. Settings: " + ", ".join(SETTINGS) + "; hyperparameters "
        "from kalmanbc/configs/<setting>.json. Resumable: run it again to continue; finished "
        f"work is skipped. Full scale: {FULL.train_episodes}/{FULL.test_episodes} episodes, "
        f"{FULL.trials} trials, {FULL.online_episodes} online episodes. --quick: "
        f"{QUICK.train_episodes}/{QUICK.test_episodes} episodes, {QUICK.trials} trials, "
        f"{QUICK.online_episodes} online episodes, at most {QUICK.max_epochs} epochs.",
    )
    p.add_argument("--quick", action="store_true", help="the small version (minutes)")
    p.add_argument("--out", help="output directory (results/reproduce or results/quick)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (2)")
    p.add_argument("--settings", type=_name_list(SETTINGS, "--settings"), help="subset, a,b")
    p.add_argument("--models", type=_name_list(MODELS, "--models"), help="subset, e.g. ff,dkf")
    g = p.add_argument_group("scale (defaults: full or --quick)")
    g.add_argument("--trials", type=int, help="independent training seeds per model")
    g.add_argument("--train-episodes", type=int, help="expert episodes for training")
    g.add_argument("--test-episodes", type=int, help="expert episodes for the test set")
    g.add_argument("--online-episodes", type=int, help="online episodes per trial")
    g.add_argument("--epochs", type=int, help="cap on every model's epochs")
    p.add_argument("--json", action="store_true", help="print results.json's content")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_run_reproduce)


def _run_reproduce(args: argparse.Namespace) -> int:
    from kalmanbc.evaluation.reproduce import (
        MODELS,
        SETTINGS,
        reproduce,
        results_summary,
        scale_from,
    )

    scale = scale_from(
        args.quick,
        trials=args.trials,
        train_episodes=args.train_episodes,
        test_episodes=args.test_episodes,
        online_episodes=args.online_episodes,
        max_epochs=args.epochs,
    )
    out = args.out or ("results/quick" if args.quick else "results/reproduce")
    flags = {
        "--out": out,
        "--workers": args.workers,
        "--settings": ",".join(args.settings) if args.settings else None,
        "--models": ",".join(args.models) if args.models else None,
        "--trials": args.trials,
        "--train-episodes": args.train_episodes,
        "--test-episodes": args.test_episodes,
        "--online-episodes": args.online_episodes,
        "--epochs": args.epochs,
    }
    command = (
        "kalmanbc reproduce"
        + (" --quick" if args.quick else "")
        + "".join(f" {k} {v}" for k, v in flags.items() if v is not None)
    )
    results = reproduce(
        out,
        scale=scale,
        settings=args.settings or SETTINGS,
        models=args.models or MODELS,
        workers=args.workers,
        progress=not args.quiet and sys.stderr.isatty(),
        command=command,
    )
    if args.json:
        _print_json(results)
    else:
        print(results_summary(results))
        print(f"wrote {out}/results.json, {out}/results.md and {out}/plots/")
    return 0


# --------------------------------------------------------------------------- main
_COMMANDS = (
    _add_validate,
    _add_expert,
    _add_collect,
    _add_dataset,
    _add_train,
    _add_tune,
    _add_evaluate,
    _add_reproduce,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="kalmanbc",
        description="Offline reinforcement learning with Kalman filters.",
    )
    parser.add_argument("--version", action="version", version=f"kalmanbc {__version__}")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads (default 1: the filters' per-step ops are tiny, and extra "
        "threads on a busy machine cost more than they give)",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in _COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads < 1:
        print(f"kalmanbc: error: --threads: expected >= 1, got {args.threads}", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(args.threads)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as exc:
        # Bad input from the user: say what is wrong, without a traceback.
        print(f"kalmanbc {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
