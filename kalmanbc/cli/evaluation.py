"""``kalmanbc validate``, ``kalmanbc evaluate`` and ``kalmanbc reproduce``: the evaluation
subcommands."""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from kalmanbc.cli._common import (
    ENV_HELP,
    add_backend_args,
    add_dataclass_options,
    add_import_arg,
    add_json_arg,
    add_n_envs_arg,
    add_online_seed_arg,
    add_quiet_arg,
    command_line,
    dataclass_values,
    name_list,
    print_json,
    shown_value,
)

__all__ = [
    "SCALE_OPTIONS",
    "add_evaluate",
    "add_reproduce",
    "add_shift",
    "add_validate",
]


def add_validate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "validate",
        help="compare the numpy and torch Kalman filters (linear, EKF, UKF, CKF; and the DKF) "
        "with filterpy",
        description="Compare the reference and torch Kalman filters with filterpy on random "
        "linear-Gaussian systems; exit non-zero on any failure.",
    )
    p.add_argument("--cases", type=int, default=500, help="number of random systems (default 500)")
    p.add_argument("--max-length", type=int, default=1000, help="longest sequence (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random systems")
    p.add_argument(
        "--nonlinear-cases",
        type=int,
        default=200,
        help="random non-linear systems for the EKF/UKF/CKF rows, beside filterpy's examples "
        "(default 200; 0 skips the non-linear rows)",
    )
    add_json_arg(p, "the maxima")
    add_quiet_arg(p)
    p.set_defaults(func=_run_validate)


def _run_validate(args: argparse.Namespace) -> int:
    from kalmanbc.evaluation.validate import format_table, run_validation

    report = run_validation(
        n_cases=args.cases,
        max_length=args.max_length,
        seed=args.seed,
        progress=not args.quiet,
        nonlinear_cases=args.nonlinear_cases,
    )
    if args.json:
        print_json(report)
    else:
        print(format_table(report))
    return 0 if report["passed"] else 1


def add_evaluate(sub: argparse._SubParsersAction) -> None:
    from kalmanbc.policies.deployment import MODES

    p = sub.add_parser(
        "evaluate",
        help="offline (test set) and online (environment) evaluation of a trained policy",
        description="Evaluate a run directory (kalmanbc train's output; its best.pt) or a policy "
        "file. Offline, on --test: accuracy, ECE (15 equal-width bins (lo, hi] of the top-1 "
        "confidence), NLL, Brier score and AUROC of the top-1 confidence, raw and after "
        "temperature scaling fitted on the run's validation episodes (or on --val), and a "
        "reliability diagram (--plot). Online: greedy episodes in vectorised environments with "
        "the training data's wrappers, or under a shift (--env, --wrappers, --mask, --noise, "
        "--physics); cumulative reward, the per-episode mean and its standard error, and each "
        "episode's reset seed (--json) so any episode can be replayed.",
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
    add_online_seed_arg(p)
    p.add_argument(
        "--mode",
        choices=MODES,
        default=None,
        help="window: the last L observations through forward(), left-padded as in training; "
        "stream: the recurrent state carried with step() (default: as the policy was trained)",
    )
    p.add_argument(
        "--sample-actions",
        type=int,
        metavar="SEED",
        help="a continuous policy acts with draws from its Gaussian head, seeded by each "
        "episode's seed and SEED (default: its mean action)",
    )
    add_n_envs_arg(p, 100)
    p.add_argument(
        "--plot",
        metavar="PNG",
        help="write the reliability diagram (one panel per calibrator); for a continuous "
        "policy the PIT diagram, and the coverage plot beside it as NAME_coverage.png",
    )
    p.add_argument(
        "--risk-plot", metavar="PNG", help="write the risk-coverage curves (one per calibrator)"
    )
    p.add_argument(
        "--filter-plot",
        metavar="PNG",
        help="DKF: write its learned Q(t), R(t) and predictive variance against the squared "
        "innovations on the first test episodes",
    )
    p.add_argument(
        "--ope",
        action="store_true",
        help="also fitted Q evaluation (FQE) of the policy's discounted return on held-out "
        "episodes (--test, else the run's validation episodes), with a bootstrap interval over "
        "episodes, beside the online discounted return at the same discount",
    )
    p.add_argument("--ope-steps", type=int, help="FQE gradient steps of each fit (4000)")
    p.add_argument(
        "--record",
        metavar="FILE",
        help="also write the online episodes as a dataset (.npz, the format of collect, the "
        "policy as its expert), e.g. for `kalmanbc monitor fit|run`",
    )
    add_json_arg(p, "the full report")
    _add_shift_args(p)
    add_import_arg(p)
    add_quiet_arg(p)
    p.set_defaults(func=_run_evaluate)


def _add_shift_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "online evaluation under shift (default: the training data's environment and wrappers)"
    )
    g.add_argument("--env", help="another environment: " + ENV_HELP)
    g.add_argument(
        "--wrappers",
        metavar="JSON",
        help="a whole wrapper spec instead of the training data's, e.g. "
        '\'[{"kind": "physics", "params": {"length": 1.0}}, {"kind": "mask", "indices": [1, 3]}]\'',
    )
    g.add_argument(
        "--physics",
        metavar="NAME=VALUE",
        action="append",
        help="change a simulator constant, the other wrappers kept, e.g. length=1.0 (CartPole's "
        "half pole length, 0.5 in training); repeatable",
    )
    g.add_argument(
        "--noise",
        metavar="STD",
        help="observation noise std instead of the training data's (0: none), the mask kept",
    )
    g.add_argument(
        "--mask",
        metavar="I,J",
        help="masked observation entries instead of the training data's ('none': no mask)",
    )


def _shift_from_args(args: argparse.Namespace) -> dict:
    """``evaluate``'s keyword arguments env_id, wrappers, physics, noise and mask."""
    from kalmanbc.data.envs import parse_wrapper_args, validate_wrappers

    wrappers = None
    if args.wrappers is not None:
        try:
            wrappers = validate_wrappers(json.loads(args.wrappers))
        except json.JSONDecodeError as exc:
            raise ValueError(f"--wrappers is not valid JSON: {exc}") from None
    physics = noise = mask = None
    if args.physics:
        physics = parse_wrapper_args(physics=args.physics)[0]["params"]
    if args.noise is not None:
        noise = parse_wrapper_args(noise=args.noise)[0]["std"]
    if args.mask is not None:
        none = args.mask.strip().lower() == "none"
        mask = [] if none else parse_wrapper_args(mask=args.mask)[0]["indices"]
    return {"env_id": args.env, "wrappers": wrappers, "physics": physics, "noise": noise,
            "mask": mask}  # fmt: skip


def _check_evaluate_destinations(args: argparse.Namespace) -> None:
    """Before any work: each plot can be written and is none of the files evaluate reads (the
    policy, the run's files, the datasets) nor another destination."""
    from kalmanbc._io import check_distinct, check_writable
    from kalmanbc.calibration.selection import CALIBRATOR_FILE
    from kalmanbc.evaluation.evaluate import resolve_target

    plots = {"--plot": args.plot, "--risk-plot": args.risk_plot, "--filter-plot": args.filter_plot,
             "--record": args.record}  # fmt: skip
    for flag, path in plots.items():
        if path is not None:
            check_writable(path, flag)
    if args.plot is not None:  # a continuous policy's coverage plot goes beside the PIT diagram
        from kalmanbc.evaluation.continuous import coverage_png_of

        plots["--plot's coverage plot"] = coverage_png_of(args.plot)
    tgt = resolve_target(args.target)
    inputs = {"the policy file": tgt.policy_path, "--test": args.test, "--val": args.val,
              "the training dataset": tgt.train_dataset}  # fmt: skip
    if tgt.run_dir is not None:
        inputs.update({f"the run's {p.name}": p for p in sorted(tgt.run_dir.iterdir())})
        inputs.pop(f"the run's {CALIBRATOR_FILE}", None)  # written by evaluate: a destination
        plots["the run's calibrator"] = tgt.run_dir / CALIBRATOR_FILE
    check_distinct(plots, inputs)


def _run_evaluate(args: argparse.Namespace) -> int:
    from kalmanbc.evaluation.evaluate import evaluate

    offline = not args.online_only
    if offline and args.test is None:
        raise ValueError("--test FILE is needed for the offline metrics (or pass --online-only)")
    _check_evaluate_destinations(args)
    ope = None
    if args.ope:
        from kalmanbc.training.offline_rl.fqe import FQEConfig

        ope = FQEConfig(**({} if args.ope_steps is None else {"steps": args.ope_steps}))
    elif args.ope_steps is not None:
        raise ValueError("--ope-steps is an option of --ope")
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
        risk_coverage_png=args.risk_plot,
        filter_png=args.filter_plot,
        progress=not args.quiet,
        ope=ope,
        record=args.record,
        sample_seed=args.sample_actions,
        command=None
        if args.record is None
        else command_line(args, set_options={"--record": Path(args.record).name}),
        **_shift_from_args(args),
    )
    if args.json:
        print_json(report)
        return 0
    pol = report["policy"]
    print(f"{report['target']}: {pol['kind']} policy, context L = {pol['context_length']}")
    for w in report["warnings"]:
        print(f"warning: {w}")
    off = report["offline"]
    if off is not None:
        _print_offline(off)
    on = report["online"]
    if on is not None:
        run = on["runner"]
        mode = run["mode"] + (f", L = {run['window']}" if run["window"] else "")
        if on["shifted"] and on["trained_on"] is not None:
            t = on["trained_on"]
            print(f"shifted from the training setting {t['env_id']} {json.dumps(t['wrappers'])}")
        print(
            f"online {on['env_id']} {json.dumps(on['wrappers'])} ({mode}), {on['n_episodes']} "
            f"episodes, seed {on['seed']}: cumulative reward {on['cumulative_reward']:.1f}; per "
            f"episode {on['mean_return']:.2f} ± {on['stderr_return']:.2f} (s.e.), min "
            f"{on['min_return']:.0f}, max {on['max_return']:.0f}; {on['seconds']:.1f} s"
        )
        if "discounted" in on:
            d = on["discounted"]
            print(
                f"online discounted return (gamma {d['gamma']:g}): {d['mean']:.2f} ± "
                f"{d['stderr']:.2f} (s.e.)"
            )
    if report["ope"] is not None:
        o = report["ope"]
        lo, hi = o["interval"]
        print(
            f"off-policy estimate (FQE on {o['episodes']} {o['data']} episodes, gamma "
            f"{o['gamma']:g}): {o['estimate']:.2f}, {o['level']:.0%} interval [{lo:.2f}, {hi:.2f}]"
        )
    if report["critic"] is not None:
        c = report["critic"]
        print(
            f"the learner's own critic: initial value {c['initial_value']:.2f}, Q of the data's "
            f"actions {c['data_action_q']:.2f}"
        )
    return 0


def add_shift(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "shift",
        help="return against distribution shift for several trained policies",
        description="Play each trained policy (run directories or policy files, LABEL=PATH to "
        "name them) online over a grid of shifts of its training environment, one axis at a "
        "time: a simulator constant (--vary length=0.25,0.5,1.0; masspole=...; any numeric "
        "attribute of the unwrapped environment) or the observation noise std (--vary "
        "noise=0,0.01,0.05); the training data's other wrappers (a mask) are kept. Every policy "
        "and value plays the same episode seeds. Writes OUT/shift.json, OUT/shift.md (a table "
        "per axis: mean return per episode ± standard error) and OUT/shift.png (return against "
        "shift).",
    )
    p.add_argument("targets", nargs="+", metavar="[LABEL=]RUN", help="run directories or .pt")
    p.add_argument(
        "--vary",
        action="append",
        required=True,
        metavar="NAME=V1,V2,...",
        help="one axis of the grid (repeatable); NAME 'noise' is the observation noise std",
    )
    p.add_argument("--out", default="results/shift", help="output directory (results/shift)")
    p.add_argument("--episodes", type=int, default=200, help="episodes per point (200)")
    add_online_seed_arg(p)
    from kalmanbc.policies.deployment import MODES

    p.add_argument(
        "--mode",
        choices=MODES,
        default=None,
        help="as in evaluate: one mode for every policy (default: each policy as it was "
        "trained, a DKF trained on whole episodes streamed, the others windowed)",
    )
    add_n_envs_arg(p, 100)
    add_json_arg(p, "shift.json's content")
    add_import_arg(p)
    add_quiet_arg(p)
    p.set_defaults(func=_run_shift)


def _run_shift(args: argparse.Namespace) -> int:
    from pathlib import Path

    from kalmanbc._io import check_writable
    from kalmanbc.evaluation.shift import parse_axis, shift_sweep, write_shift_report

    check_writable(args.out, "--out", directory=True)  # before the sweep, not after it
    _check_shift_destinations(args)
    axes = [parse_axis(text) for text in args.vary]
    targets: dict[str, str] = {}
    for text in args.targets:
        label, sep, path = text.partition("=")
        if not sep:
            label, path = Path(text).name if Path(text).is_dir() else Path(text).stem, text
        if label in targets:
            raise ValueError(f"targets: label {label!r} given twice; name them LABEL=PATH")
        targets[label] = path
    results = shift_sweep(
        targets,
        axes,
        n_episodes=args.episodes,
        seed=args.seed,
        mode=args.mode,
        n_envs=args.n_envs,
        progress=not args.quiet,
    )
    paths = write_shift_report(args.out, results)
    if args.json:
        print_json(results)
        return 0
    from kalmanbc.evaluation.shift import render_shift_markdown

    print(render_shift_markdown(results))
    print(f"wrote {paths['json']}, {paths['markdown']} and {paths['png']}")
    return 0


def _check_shift_destinations(args: argparse.Namespace) -> None:
    """shift's three files are none of the files its targets are or hold."""
    from pathlib import Path

    from kalmanbc._io import check_distinct

    inputs: dict[str, Path] = {}
    for text in args.targets:
        path = Path(text.partition("=")[2] or text)
        files = sorted(path.iterdir()) if path.is_dir() else [path]
        inputs.update({f"the target {f}": f for f in files})
    out = Path(args.out)
    check_distinct(
        {f"--out's {n}": out / n for n in ("shift.json", "shift.md", "shift.png")}, inputs
    )


def _print_offline_continuous(off: dict) -> None:
    """The continuous report, raw and calibrated: one row each, dimensions averaged, then per
    dimension where there are several."""
    print(
        f"offline on {off['test_dataset']} ({off['n']} steps, {off['n_dims']} action "
        f"dimension(s), {off['mode']} mode); calibrator: {off['calibrator']} "
        f"({off['calibrator_source']})"
    )
    levels = list(off["raw"]["coverage"])
    cov_head = " ".join(f"{'cov ' + lv:>8}" for lv in levels)
    print(f"  {'':<12} {'NLL':>9} {cov_head} {'PIT err':>8} {'CRPS':>8} {'MSE':>8}")
    for name in ("raw", "calibrated"):
        r = off[name]
        cov = " ".join(f"{statistics.fmean(r['coverage'][lv]):>8.3f}" for lv in levels)
        print(
            f"  {name:<12} {r['nll']:>9.4f} {cov} {r['pit_error']:>8.4f} "
            f"{statistics.fmean(r['crps_per_dim']):>8.4f} {statistics.fmean(r['mse']):>8.4f}"
        )
    if off["n_dims"] > 1:
        print("  per dimension (calibrated): NLL, 90 % coverage")
        r = off["calibrated"]
        for d in range(off["n_dims"]):
            print(f"    a{d}: {r['nll_per_dim'][d]:.4f}, {r['coverage']['0.9'][d]:.3f}")
    for key in ("pit_png", "coverage_png"):
        if off.get(key):
            print(f"  wrote {off[key]}")


def _print_offline(off: dict) -> None:
    if off.get("kind") == "continuous":
        _print_offline_continuous(off)
        return
    conf = off["confidence"]
    if off["validation"] is not None:
        fitted = f"calibrators fitted on {off['validation']['n']} validation steps"
    else:
        fitted = "the run's stored calibrator"
    print(f"offline on {off['test_dataset']} ({off['n']} steps, {off['mode']} mode); {fitted}")
    head = f"  {'calibrator':<22} {'accuracy':>9} {'ECE':>8} {'NLL':>8} {'Brier':>8} {'AUROC':>8}"
    print(head + f" {'AURC':>8} {'val NLL':>8}")
    for name, c in conf["calibrators"].items():
        r, v = c["test"], c["validation"]
        auroc = "n/a" if r["auroc"] is None else f"{r['auroc']:.4f}"
        val = "" if v is None else f"{v['nll' if v['cv_nll'] is None else 'cv_nll']:.4f}"
        mark = "*" if name == conf["calibrator"] else " "
        print(
            f" {mark}{name:<22} {r['accuracy']:>9.4f} {r['ece']:>8.4f} {r['nll']:>8.4f} "
            f"{r['brier']:>8.4f} {auroc:>8} {conf['selective'][name]['aurc']:>8.4f} {val:>8}"
        )
    crit = {"cv_nll": "validation NLL cross-validated over episodes", "nll": "validation NLL"}
    if conf["criterion"] is not None:
        print(f"  * chosen by {crit[conf['criterion']]} (simplest within one standard error)")
    if conf["probe"] is not None:
        r2 = ", ".join(f"{k} {v:.3f}" for k, v in conf["probe"]["r2"].items() if v is not None)
        print(f"  linear probe latent -> true state, R² on held-out episodes: {r2}")
    if off.get("filter") is not None:
        f = off["filter"]
        ratios = ", ".join(f"{v:.3g}" for v in f["innovation_ratio"])
        print(
            f"  filter on {f['episodes']} test episodes: mean NIS / m {f['mean_nis_per_dim']:.3g} "
            f"(1 if its variance is right); mean y² / mean S per observation: {ratios}"
        )
    for key, label in (
        ("calibrator_json", "calibrator"),
        ("reliability_png", "reliability diagram"),
        ("risk_coverage_png", "risk-coverage curves"),
        ("filter_png", "filter diagnostics"),
    ):
        if key in off:
            print(f"  {label}: {off[key]}")


#: the Scale fields the command line sets
SCALE_OPTIONS = ("trials", "train_episodes", "test_episodes", "online_episodes", "max_epochs")


def add_reproduce(sub: argparse._SubParsersAction) -> None:
    from kalmanbc.evaluation.reproduce import (
        ALL_SETTINGS,
        FULL,
        MODELS,
        OPTIONAL_SETTINGS,
        QUICK,
        SETTINGS,
        Scale,
    )

    p = sub.add_parser(
        "reproduce",
        help="the thesis's pipeline end to end: Table 4.4 beside ours, masked CartPole",
        description="Collect expert data, train FF/LSTM/DKF over independent trials, evaluate "
        "offline and online, and write OUT/results.json, OUT/results.md (the thesis's Table 4.4 "
        "beside ours) and OUT/plots/. Settings: " + ", ".join(SETTINGS) + " (and, only when "
        "named in --settings, " + ", ".join(OPTIONAL_SETTINGS) + "); hyperparameters "
        "from kalmanbc/configs/<setting>.json. Resumable: run it again to continue; finished "
        f"work is skipped. Full scale: {FULL.train_episodes}/{FULL.test_episodes} episodes, "
        f"{FULL.trials} trials, {FULL.online_episodes} online episodes. --quick: "
        f"{QUICK.train_episodes}/{QUICK.test_episodes} episodes, {QUICK.trials} trials, "
        f"{QUICK.online_episodes} online episodes, every configured epoch. "
        "--backend ray distributes the tasks over a Ray cluster (`ray start --head` on one "
        "machine, `ray start --address HEAD:6379` on the others, then --address auto).",
    )
    p.add_argument("--quick", action="store_true", help="the small version (minutes)")
    p.add_argument("--out", help="output directory (results/reproduce or results/quick)")
    add_backend_args(p, 2, "collections, trainings and evaluations")
    p.add_argument(
        "--settings",
        type=name_list(ALL_SETTINGS, "--settings"),
        help="settings to run, a,b (default: " + ",".join(SETTINGS) + ")",
    )
    p.add_argument("--models", type=name_list(MODELS, "--models"), help="subset, e.g. ff,dkf")
    g = p.add_argument_group(
        "scale (kalmanbc.evaluation.reproduce.Scale; defaults: full or --quick)"
    )
    add_dataclass_options(
        g,
        Scale,
        SCALE_OPTIONS,
        flags={"max_epochs": "--epochs"},
        shown={
            n: f"full {shown_value(getattr(FULL, n))}, quick {shown_value(getattr(QUICK, n))}"
            for n in SCALE_OPTIONS
        },
    )
    add_json_arg(p, "results.json's content")
    add_quiet_arg(p)
    p.set_defaults(func=_run_reproduce)


def _run_reproduce(args: argparse.Namespace) -> int:
    from kalmanbc.evaluation.reproduce import MODELS, SETTINGS, Scale, scale_from
    from kalmanbc.evaluation.reproduce.pipeline import reproduce
    from kalmanbc.evaluation.reproduce.report import results_summary

    scale = scale_from(args.quick, **dataclass_values(args, Scale, SCALE_OPTIONS))
    out = args.out or ("results/quick" if args.quick else "results/reproduce")
    # the command is stored in OUT's results: OUT names itself "." (no machine path)
    command = command_line(args, {"--out": "."})
    args.on_interrupt = "run the same command again: finished work is kept"
    results = reproduce(
        out,
        scale=scale,
        settings=args.settings or SETTINGS,
        models=args.models or MODELS,
        workers=args.workers,
        progress=not args.quiet,
        command=command,
        backend=args.backend,
        address=args.address,
    )
    if args.json:
        print_json(results)
    else:
        print(results_summary(results))
        print(f"wrote {out}/results.json, {out}/results.md and {out}/plots/")
    return 0
