"""``kalmanbc expert`` and ``kalmanbc collect``: the subcommands that make the data (the dataset
files' own subcommands, ``kalmanbc dataset``, are :mod:`kalmanbc.cli.dataset`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from kalmanbc.cli._common import (
    ENV_HELP,
    add_import_arg,
    add_json_arg,
    add_n_envs_arg,
    add_online_seed_arg,
    add_quiet_arg,
    add_wrapper_args,
    command_line,
    print_json,
    seed_list,
    wrappers_from_args,
)

__all__ = [
    "EXPERT_HELP",
    "add_collect",
    "add_expert",
]

EXPERT_HELP = (
    "the expert: a Q-network .pt file or a folder of them (default: the shipped expert), or "
    "MODULE:ATTR naming a function obs (n, d) -> actions (n,) of the true states, an object with "
    "act(x, env_indices) (the VecPolicy protocol), or a class of one (made without arguments)"
)


def add_expert(sub: argparse._SubParsersAction) -> None:
    from kalmanbc.data.experts import USER_EXPERTS_DIR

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
        "episodes; stop at the first that meets the reward threshold (--threshold, default the "
        "environment's). A new seed starts only while the time spent is below --budget. Writes "
        "dqn_<env>.pt (Q-network weights) and dqn_<env>.json (manifest) to --out (default "
        f"./{USER_EXPERTS_DIR}/; use them with --expert {USER_EXPERTS_DIR}), <env> with the ':' "
        "of MODULE:ID as '_'. Exits 1 if no seed met the threshold.",
    )
    t.add_argument(
        "--env",
        required=True,
        help=ENV_HELP + " (CartPole-v0 trains the CartPole-v1 expert that serves both)",
    )
    t.add_argument(
        "--threshold",
        type=float,
        help="mean return that counts as solved (default: the environment's reward_threshold; "
        "needed for an environment without one)",
    )
    t.add_argument(
        "--seeds",
        type=seed_list,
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
        metavar="JSON|FILE",
        help="DQN hyperparameters for an env the zoo table lacks: a JSON object or a .json/.yml "
        "file holding an rl-baselines3-zoo dqn.yml entry as the zoo writes it (n_timesteps, "
        "policy: MlpPolicy, policy_kwargs: 'dict(net_arch=[256, 256])', learning_rate, ...); "
        "a file may hold the whole {env: entry} mapping",
    )
    t.add_argument("--eval-episodes", type=int, default=100, help="default 100")
    t.add_argument(
        "--eval-seed",
        type=int,
        default=10_000,
        help="seed of the episodes the checkpoints are judged on (default 10000: apart from "
        "the online episodes of evaluate and expert eval, so the expert is not chosen on them)",
    )
    g = t.add_argument_group(
        "a sub-optimal expert: the first checkpoint whose greedy mean return over "
        "--eval-episodes lies within --tolerance of --target-return (written as "
        "dqn_<name>.pt/.json; exits 1 if no seed had one)"
    )
    g.add_argument("--target-return", type=float, help="e.g. -170 (Acrobot-v1), 195 (CartPole)")
    g.add_argument("--tolerance", type=float, default=10.0, help="half-width of the band (10)")
    g.add_argument("--eval-every", type=int, default=1000, help="steps between checks (1000)")
    g.add_argument("--name", help="file name stem (default <env>-target<target>)")
    t.add_argument(
        "--out",
        default=str(USER_EXPERTS_DIR),
        help=f"output folder (default {USER_EXPERTS_DIR}/ in the current directory; the "
        "experts shipped in the package are never overwritten unless this names their folder)",
    )
    add_json_arg(t)
    add_import_arg(t)
    t.set_defaults(func=_run_expert_train)
    e = esub.add_parser(
        "eval",
        help="evaluate an expert over episodes",
        description="Roll the expert (greedy, or epsilon-greedy) out and print "
        "the mean, std, min and max return.",
    )
    e.add_argument("--env", required=True, help=ENV_HELP)
    e.add_argument("--episodes", type=int, default=100, help="default 100")
    add_online_seed_arg(e)
    e.add_argument("--epsilon", type=float, default=0.0, help="random-action probability")
    e.add_argument("--expert", help=EXPERT_HELP)
    add_n_envs_arg(e, 16)
    add_wrapper_args(e)
    add_json_arg(e)
    add_import_arg(e)
    add_quiet_arg(e)
    e.set_defaults(func=_run_expert_eval)


def _run_expert_train(args: argparse.Namespace) -> int:

    from kalmanbc.data.experts import train_until_solved

    hp = _load_hyperparams(args.hyperparams, args.env) if args.hyperparams else None
    if args.out is not None:
        from kalmanbc._io import check_writable

        check_writable(args.out, "--out", directory=True)
        if args.hyperparams and Path(args.hyperparams).is_file():
            from kalmanbc._io import check_distinct
            from kalmanbc.data.experts import expert_paths

            pt, manifest = expert_paths(args.env, args.out)
            check_distinct({"--out's weights": pt, "--out's manifest": manifest},
                           {"--hyperparams": args.hyperparams})  # fmt: skip
    if args.target_return is not None:
        return _run_expert_target(args)
    if _is_continuous(args.env):
        return _run_expert_sac(args, hp)
    # stored in the manifest beside the network: --out, the machine's folder, is left out
    cmd = command_line(args, drop=("--out",))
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
        threshold=args.threshold,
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
        print_json(out)
    else:
        print(
            f"{'SOLVED' if res.solved else 'NOT SOLVED'}: best seed {res.best_seed}, weights "
            f"{res.weights_path}, manifest {res.manifest_path}"
        )
    return 0 if res.solved else 1


def _is_continuous(env_id: str) -> bool:
    from kalmanbc.data.envs import env_info

    return env_info(env_id)["n_actions"] is None


def _run_expert_sac(args: argparse.Namespace, hp: dict | None) -> int:
    """``expert train`` for a Box action space: one SAC (the first of --seeds), no threshold
    search (the zoo's return is the reference; the manifest records the measured one)."""
    from kalmanbc.data.experts.gaussian import train_sac_expert

    if args.threshold is not None:
        raise ValueError("--threshold: a continuous expert trains once (SAC); drop --threshold")
    weights, manifest, ev = train_sac_expert(
        args.env,
        seed=args.seeds[0],
        out_dir=args.out,
        eval_episodes=args.eval_episodes,
        eval_seed=args.eval_seed,
        total_timesteps=args.timesteps,
        hyperparams=hp,
        command=command_line(args, drop=("--out",)),
        log=(lambda s: None) if args.json else print,
    )
    if args.json:
        print_json({"seed": args.seeds[0], "eval": ev, "weights": weights, "manifest": manifest})
    else:
        print(f"TRAINED: seed {args.seeds[0]}, weights {weights}, manifest {manifest}")
    return 0


def _load_hyperparams(text: str, env_id: str) -> dict:
    """``--hyperparams``: JSON text, or a .json/.yml/.yaml file; an ``{env: entry}`` mapping (the
    zoo's whole file) gives ``env_id``'s entry."""
    from pathlib import Path

    path = Path(text)
    if path.suffix in (".json", ".yml", ".yaml") and not text.lstrip().startswith("{"):
        if not path.is_file():
            raise FileNotFoundError(f"--hyperparams: no file at {path}")
        if path.suffix == ".json":
            from kalmanbc._io import read_json

            hp = read_json(path, dict, "--hyperparams file (a JSON object)")
        else:
            raw = path.read_text()
            try:
                import yaml
            except ImportError:
                raise ValueError(
                    f"--hyperparams {path}: reading YAML needs PyYAML (pip install pyyaml), or "
                    "give the entry as JSON"
                ) from None
            try:
                hp = yaml.safe_load(raw)
            except yaml.YAMLError as exc:
                raise ValueError(f"--hyperparams {path} is not valid YAML: {exc}") from None
    else:
        hp = _json_object(text, "--hyperparams")
    if not isinstance(hp, dict):
        raise ValueError(f"--hyperparams {text}: expected a mapping, got {type(hp).__name__}")
    if env_id in hp and isinstance(hp[env_id], dict):
        hp = hp[env_id]
    return hp


def _json_object(text: str, what: str) -> object:
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{what} is not valid JSON: {exc}") from None


def _run_expert_target(args: argparse.Namespace) -> int:
    from kalmanbc.data.experts import train_to_target

    if args.hyperparams or args.threshold is not None:
        raise ValueError(
            "--target-return: uses the zoo's hyperparameters and its own band; drop "
            "--hyperparams and --threshold"
        )
    cmd = command_line(args, drop=("--out", "--budget"))  # --budget: not used by this search
    res = train_to_target(
        args.env,
        args.target_return,
        args.tolerance,
        seeds=args.seeds,
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        eval_seed=args.eval_seed,
        total_timesteps=args.timesteps,
        out_dir=args.out,
        name=args.name,
        command=cmd,
        log=(lambda s: None) if args.json else print,
    )
    out = {
        "found": res.found,
        "seed": res.seed,
        "timesteps": res.timesteps,
        "eval": res.eval,
        "weights": res.weights_path,
        "manifest": res.manifest_path,
    }
    if args.json:
        print_json(out)
    else:
        print(
            f"{'FOUND' if res.found else 'NOT FOUND'}: seed {res.seed}, {res.timesteps} steps, "
            f"weights {res.weights_path}, manifest {res.manifest_path}"
        )
    return 0 if res.found else 1


def _run_expert_eval(args: argparse.Namespace) -> int:

    from kalmanbc.data.envs import env_info
    from kalmanbc.data.experts import resolve_expert
    from kalmanbc.data.rollout import evaluate_policy

    wrappers = wrappers_from_args(args)
    info = env_info(args.env, wrappers)
    expert = resolve_expert(
        args.expert, args.env, info["obs_dim"], info["n_actions"], epsilon=args.epsilon
    )
    ev = evaluate_policy(
        expert,
        args.env,
        n_episodes=args.episodes,
        seed=args.seed,
        wrappers=wrappers,
        n_envs=args.n_envs,
        progress=not (args.quiet or args.json),
    )
    if args.json:
        print_json(
            {
                "env_id": args.env,
                "epsilon": args.epsilon,
                "wrappers": wrappers,
                "seed": args.seed,
                **ev,
            }
        )
    else:
        print(
            f"{args.env} (epsilon {args.epsilon}): return {ev['mean_return']:.2f} ± "
            f"{ev['std_return']:.2f} (standard deviation; min {ev['min_return']:.0f}, "
            f"max {ev['max_return']:.0f}) "
            f"over {args.episodes} episodes (seed {args.seed}) in {ev['seconds']:.1f} s"
        )
    return 0


def add_collect(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "collect",
        help="collect an offline dataset with an expert",
        description="Roll the expert (acting on the true state) out in --n-envs vectorised "
        "environments and store what the agent observes (after --mask/--noise) with actions, "
        "rewards, next observations, flags and episode ids, as a .npz dataset. Defaults follow "
        "the thesis: 800 training episodes; --test-out adds 400 test episodes with another seed.",
    )
    p.add_argument("--env", required=True, help=ENV_HELP)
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
    p.add_argument("--expert", help=EXPERT_HELP)
    p.add_argument(
        "--recipe",
        choices=("expert", "medium", "random", "medium-replay"),
        help="the offline RL datasets (D4RL's recipe; instead of --expert/--epsilon): expert, "
        "medium (the early checkpoint, epsilon 0.1), random, medium-replay (the early "
        "checkpoint at epsilon 0.1, 0.3, 0.5 and random actions, a quarter each); see "
        "kalmanbc.data.recipes",
    )
    add_n_envs_arg(p, 16)
    add_wrapper_args(p)
    add_json_arg(p, "the summary")
    add_import_arg(p)
    add_quiet_arg(p)
    p.set_defaults(func=_run_collect)


def _run_collect(args: argparse.Namespace) -> int:
    import time

    from kalmanbc.data.collect import collect

    wrappers = wrappers_from_args(args)
    if args.recipe is not None and (args.expert is not None or args.epsilon):
        raise ValueError("--recipe names the behaviour policy: drop --expert and --epsilon")
    if args.test_out is not None and args.test_out == args.out:
        raise ValueError("--test-out must differ from --out")
    test_seed = args.seed + 1 if args.test_seed is None else args.test_seed
    if args.test_out is not None and test_seed == args.seed:
        raise ValueError(f"--test-seed must differ from --seed ({args.seed})")
    from kalmanbc._io import check_distinct, check_writable

    # Before any episode is run: a destination that cannot be written fails now, not after.
    check_writable(args.out, "--out")
    if args.test_out is not None:
        check_writable(args.test_out, "--test-out")
    check_distinct({"--out": args.out, "--test-out": args.test_out}, _expert_files(args))
    jobs = [(args.out, args.episodes, args.seed)]
    if args.test_out is not None:
        jobs.append((args.test_out, args.test_episodes, test_seed))
    report = []
    for path, n, seed in jobs:
        # stored in the dataset: the command of this file alone, which names its own file, not
        # the machine's path to it
        cmd = command_line(
            args,
            {"--out": Path(path).name, "--episodes": n, "--seed": seed},
            drop=("--test-out", "--test-episodes", "--test-seed"),
        )
        t0 = time.perf_counter()
        if args.recipe is not None:
            from kalmanbc.data.recipes import collect_recipe

            ds = collect_recipe(
                args.env,
                args.recipe,
                n,
                seed=seed,
                wrappers=wrappers,
                n_envs=args.n_envs,
                command=cmd,
                progress=not (args.quiet or args.json),
            )
        else:
            ds = collect(
                args.env,
                n,
                seed=seed,
                wrappers=wrappers,
                epsilon=args.epsilon,
                expert=args.expert,
                n_envs=args.n_envs,
                command=cmd,
                progress=not (args.quiet or args.json),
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
        print_json(report if len(report) > 1 else report[0])
    return 0


def _expert_files(args: argparse.Namespace) -> dict[str, Path]:
    """The files ``--expert`` reads: a weights file and its manifest, or a folder's."""
    from kalmanbc.data.experts import expert_paths

    if args.expert is None or (":" in args.expert and not Path(args.expert).exists()):
        return {}  # the shipped expert, or MODULE:ATTR
    path = Path(args.expert)
    pt, manifest = (
        (path, path.with_suffix(".json")) if path.is_file() else expert_paths(args.env, path)
    )
    return {"the expert": pt, "the expert's manifest": manifest}
