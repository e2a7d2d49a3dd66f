"""``kalmanbc monitor``: fit a classical filter to nominal data, flag surprising episodes."""

from __future__ import annotations

import argparse
from typing import Any

from kalmanbc.cli._common import add_json_arg, add_quiet_arg, print_json

__all__ = [
    "add_monitor",
]


def add_monitor(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "monitor",
        help="shift alarms from the filters' NIS (fit a linear-Gaussian model, then test episodes)",
        description="A Kalman filter's normalised innovation squared (NIS) is chi-square(m) "
        "when its model is right. `monitor fit` fits a linear-Gaussian model to nominal "
        "episodes by maximum likelihood; `monitor run` computes, per episode of a dataset, the "
        "NIS of that model's filter (and of a DKF policy's filter), the score test of the "
        "model's control gain, the window test at a "
        "stated false-alarm rate calibrated on nominal episodes, and the step at which the "
        "alarm fires.",
    )
    msub = p.add_subparsers(dest="monitor_command", required=True, metavar="ACTION")
    f = msub.add_parser(
        "fit",
        help="fit a linear-Gaussian state-space model to a dataset",
        description="Maximum likelihood (L-BFGS on the torch filter's log-likelihood) of "
        "x_k = F x_{k-1} + B u_k + w_k, z_k = H x_k + v_k, with z the dataset's varying "
        "observation entries and u_k the previous action, one-hot. Writes the model as JSON.",
    )
    f.add_argument("dataset", help="dataset (.npz) of nominal episodes")
    f.add_argument("--out", required=True, help="model file to write (.json)")
    f.add_argument("--state-dim", type=int, default=4, help="n, the state dimension (4)")
    f.add_argument("--episodes", type=int, help="fit on the first N episodes (default all)")
    f.add_argument("--max-steps", type=int, help="fit on the first T steps of each episode")
    f.add_argument("--iterations", type=int, default=20, help="L-BFGS steps (20)")
    f.add_argument("--restarts", type=int, default=1, help="seeded starts, best kept (1)")
    f.add_argument("--seed", type=int, default=0, help="seed of the start (0)")
    f.add_argument("--no-control", action="store_true", help="no action input (B = 0)")
    add_quiet_arg(f)
    add_json_arg(f)
    f.set_defaults(func=_run_fit)
    r = msub.add_parser(
        "run",
        help="per-episode NIS, alarms and their steps",
        description="For each episode of DATASET: the window statistic (the mean NIS over the "
        "last --window steps, divided by its chi-square threshold) of the fitted model's filter "
        "(--model) and/or of a DKF policy's filter (--dkf, as deployed on its sliding window); "
        "for a model fitted with the actions as input, also the score test of its control gain "
        "over the same window (model-gain: |sum of the scores| / sqrt(their information), "
        "divided by its normal threshold), which sees what an action does change (a heavier "
        "cart, a weaker motor) where the NIS does not; the alarm fires at the first step where "
        "it exceeds the threshold calibrated on --nominal episodes so that a fraction --alpha "
        "of them alarm (without --nominal: the chi-square or normal threshold, exact only if "
        "the model is).",
    )
    r.add_argument("dataset", help="dataset (.npz) of the episodes to monitor")
    r.add_argument("--model", help="a model written by `kalmanbc monitor fit`")
    r.add_argument("--dkf", help="a DKF policy file (e.g. RUN/best.pt)")
    r.add_argument("--nominal", help="dataset of nominal episodes to calibrate the threshold on")
    r.add_argument("--alpha", type=float, default=0.01, help="false-alarm rate per episode (0.01)")
    r.add_argument("--window", type=int, default=10, help="steps in the window (10)")
    add_json_arg(r, "the result (per episode too)")
    r.set_defaults(func=_run_monitor)


def _run_fit(args: argparse.Namespace) -> int:
    import numpy as np

    from kalmanbc._io import check_distinct, check_writable
    from kalmanbc.data import load_dataset
    from kalmanbc.training.sysid import fit_dataset

    check_writable(args.out, "--out")  # before the fit, not after it
    check_distinct({"--out": args.out}, {"the dataset": args.dataset})
    ds = load_dataset(args.dataset)
    if args.episodes is not None:
        if args.episodes < 1:
            raise ValueError(f"--episodes: expected >= 1, got {args.episodes}")
        ds = ds.subset(np.arange(min(args.episodes, ds.n_episodes)))
    res = fit_dataset(
        ds,
        args.state_dim,
        control=not args.no_control,
        max_steps=args.max_steps,
        iterations=args.iterations,
        restarts=args.restarts,
        seed=args.seed,
        log=None if (args.quiet or args.json) else print,
    )
    res.model.metadata["fit_seconds"] = round(res.seconds, 1)
    res.model.save(args.out)
    out = {
        "model": args.out,
        "state_dim": res.model.n,
        "channels": res.model.channels,
        "log_likelihood_per_observation": res.per_observation,
        "iterations": res.iterations,
        "seconds": round(res.seconds, 1),
    }
    if args.json:
        print_json(out)
    else:
        print(
            f"{args.out}: n={res.model.n}, channels {res.model.channels}, log-likelihood per "
            f"observation {res.per_observation:.4f} after {res.iterations} steps "
            f"({res.seconds:.0f} s)"
        )
    return 0


def _run_monitor(args: argparse.Namespace) -> int:
    from kalmanbc.data import load_dataset
    from kalmanbc.evaluation.monitor import (
        control_gain_scores,
        dkf_nis,
        gain_statistic,
        model_nis,
        monitor_statistic,
        per_episode,
        window_statistic,
    )
    from kalmanbc.policies import load_policy
    from kalmanbc.training.sysid import LinearGaussianModel

    if args.model is None and args.dkf is None:
        raise ValueError("give --model MODEL.json and/or --dkf POLICY.pt")
    ds = load_dataset(args.dataset)
    nominal = load_dataset(args.nominal) if args.nominal else None
    w, alpha = args.window, args.alpha
    # name -> the alarm statistic of a dataset, scaled so that 1 is its exact test's threshold
    statistics: dict[str, Any] = {}
    if args.model is not None:
        model = LinearGaussianModel.load(args.model)
        statistics["model"] = lambda d: window_statistic(model_nis(model, d), w, model.m, alpha)
        if model.B is not None:
            statistics["model-gain"] = lambda d: gain_statistic(
                *control_gain_scores(model, d), w, alpha
            )
    if args.dkf is not None:
        dkf = load_policy(args.dkf)
        statistics["dkf"] = lambda d: window_statistic(
            per_episode(dkf_nis(dkf, d), d), w, dkf.obs_dim, alpha
        )
    out: dict[str, Any] = {"dataset": args.dataset, "nominal": args.nominal, "scores": {}}
    for name, statistic in statistics.items():
        rep = monitor_statistic(
            statistic(ds),
            None if nominal is None else statistic(nominal),
            window=w,
            alpha=alpha,
        )
        out["scores"][name] = rep.summary()
    if args.json:
        print_json(out)
        return 0
    for name, s in out["scores"].items():
        exact = "normal" if name == "model-gain" else "chi-square"
        how = "calibrated on --nominal" if s["calibrated"] else exact
        step = "-" if s["median_alarm_step"] is None else f"{s['median_alarm_step']:.0f}"
        print(
            f"{name}: threshold {s['threshold']:.3f} ({how}, alpha {s['alpha']}, window "
            f"{s['window']}): {s['alarm_rate']:.1%} of {s['episodes']} episodes alarmed, "
            f"median alarm step {step}"
        )
    return 0
