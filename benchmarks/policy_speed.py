"""Speed of the FF, LSTM and DKF policies: training pass and streaming step.

For CartPole's dimensions (obs 4, 2 actions), windows of L=16 and a batch of 256, at hidden /
latent size n = 16 and 64, measured in one run:

- ``fwd_bwd_ms``: one forward + backward pass (cross-entropy on random actions) of a full window
  batch, median over repeats;
- ``stream_step_ms``: one ``policy.step`` for 1,000 environments under ``torch.inference_mode``,
  median over steps 5-49 of a 100-step stream, every environment at the same step (as when
  1,000 episodes start together); ``stream_step_desync_ms``: the median over steps 51-99,
  after every other environment was restarted at step 50 (``reset_where``), so episodes are
  at different steps; ``window_step_ms``: one step of the deployment default,
  ``DeployedPolicy(mode="window")`` (the forward pass on the sliding window of the last L=16
  observations), for 1,000 environments, median over steps 3-23 (half restarted at step 12);
- ``*_over_lstm``: the DKF's figures over the LSTM's at the same n.

Each figure is given as wall-clock time (``*_ms``) and as CPU time of the measuring thread
(``*_cpu_ms``, ``time.thread_time``); on a shared machine the CPU time is the steadier of the two
(waiting for a core is not counted). The targets are judged on wall-clock time.

The DKF runs with its defaults (autonomous ODE, rk4, one step per dt = 0.02 s, full covariances),
with the euler solver every shipped configuration uses (``dkf_euler``; for both, ``*_parts``
splits the training pass into the ODE and the filter), and in the innovation-driven mode.
``targets``: DKF fwd+bwd ≤ 2.5× the LSTM's at n = 16 and ≤ 2× at n = 64; the innovation-driven
fwd+bwd ≤ 5× the autonomous DKF's; a desynchronised streaming step ≤ 1.5× the synchronised one.

    python benchmarks/policy_speed.py --json [--threads 1] [--repeats 30]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from collections.abc import Callable
from typing import Any

import torch

import kalmanbc
from kalmanbc.filters import torchkf
from kalmanbc.policies import DeployedPolicy, make_policy

OBS_DIM, N_ACTIONS, WINDOW, BATCH, ENVS = 4, 2, 16, 256, 1000


def _median_ms(fn: Callable[[], Any], repeats: int, warmup: int = 3) -> tuple[float, float]:
    """Median wall-clock and median CPU (this thread's) time of ``fn()``, in ms."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    return 1e3 * statistics.median(wall), 1e3 * statistics.median(cpu)


def _policies(n: int) -> dict[str, Any]:
    dkf = {"dt": 0.02, "latent_dim": n, "window": WINDOW, "seed": 0}
    return {
        "ff": make_policy("ff", OBS_DIM, N_ACTIONS, seed=0),
        "lstm": make_policy("lstm", OBS_DIM, N_ACTIONS, hidden=n, window=WINDOW, seed=0),
        "dkf": make_policy("dkf", OBS_DIM, N_ACTIONS, **dkf),
        # The solver every shipped configuration uses (one ODE evaluation a step, not four).
        "dkf_euler": make_policy("dkf", OBS_DIM, N_ACTIONS, **dkf, method="euler"),
        "dkf_innovation": make_policy("dkf", OBS_DIM, N_ACTIONS, **dkf, mode="innovation"),
    }


def _dkf_parts(policy: Any, obs: torch.Tensor, repeats: int) -> dict[str, float]:
    """The autonomous DKF's training pass in pieces (median wall-clock ms): the Neural ODE's
    Q(t), R(t) over the window, forward and backward; the torch filter over the window with
    those covariances held fixed, forward and backward (the rest is the head and the loss)."""
    L = obs.shape[1]

    def ode() -> None:
        policy.zero_grad(set_to_none=True)
        Q, R = policy.covariance_grid(L)
        (Q.sum() + R.sum()).backward()

    with torch.no_grad():
        Q0, R0 = (a[:L].clone() for a in policy.covariance_grid(L))

    def filt() -> None:
        policy.zero_grad(set_to_none=True)
        r = torchkf.kalman_filter(
            obs, policy.F, policy.H, Q0, R0, policy.x0, policy.P0(), validate=False
        )
        r.x[:, -1].sum().backward()

    return {
        "ode_fwd_bwd_ms": _median_ms(ode, repeats)[0],
        "filter_fwd_bwd_ms": _median_ms(filt, repeats)[0],
    }


def measure(n: int, repeats: int) -> dict[str, dict[str, float]]:
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(BATCH, WINDOW, OBS_DIM, generator=g)
    mask = torch.ones(BATCH, WINDOW, dtype=torch.bool)
    action = torch.randint(0, N_ACTIONS, (BATCH,), generator=g)
    stream_obs = torch.randn(100, ENVS, OBS_DIM, generator=g)
    out: dict[str, dict[str, float]] = {}
    for name, policy in _policies(n).items():

        def train_pass(policy=policy) -> None:
            policy.zero_grad(set_to_none=True)
            loss = torch.nn.functional.cross_entropy(policy(obs, mask), action)
            loss.backward()

        # The innovation mode is 10-300 times slower: fewer repeats keep the run short.
        reps = max(3, repeats // 5) if name == "dkf_innovation" else repeats
        fwd_bwd, fwd_bwd_cpu = _median_ms(train_pass, reps, warmup=1 if reps < repeats else 3)
        wall, cpu = [], []
        half = torch.arange(ENVS) % 2 == 0
        with torch.inference_mode():
            policy.reset(ENVS)
            for k in range(stream_obs.shape[0]):
                if k == stream_obs.shape[0] // 2:
                    # Restart every other environment: from here on the episodes are at
                    # different steps (the DKF's covariances are then per environment).
                    policy.reset_where(half)
                t0, c0 = time.perf_counter(), time.thread_time()
                policy.step(stream_obs[k])
                wall.append(time.perf_counter() - t0)
                cpu.append(time.thread_time() - c0)
        mid = stream_obs.shape[0] // 2
        # The deployment default: a sliding window of the last L observations (DeployedPolicy).
        runner = DeployedPolicy(policy, mode="window", window=WINDOW)
        runner.reset(ENVS)
        win = []
        for k in range(24):
            if k == 12:
                runner.reset_where(half)
            t0 = time.perf_counter()
            runner.logits(stream_obs[k])
            win.append(time.perf_counter() - t0)
        out[name] = {
            "fwd_bwd_ms": fwd_bwd,
            "fwd_bwd_cpu_ms": fwd_bwd_cpu,
            # The first steps fill caches; the median is the steady state.
            "stream_step_ms": 1e3 * statistics.median(wall[5:mid]),
            "stream_step_cpu_ms": 1e3 * statistics.median(cpu[5:mid]),
            "stream_step_desync_ms": 1e3 * statistics.median(wall[mid + 1 :]),
            "window_step_ms": 1e3 * statistics.median(win[3:]),
        }
        if name in ("dkf", "dkf_euler"):
            out[name]["parts"] = _dkf_parts(policy, obs, repeats)
    for key in ("dkf", "dkf_euler", "dkf_innovation"):
        for fig in (
            "fwd_bwd_ms",
            "fwd_bwd_cpu_ms",
            "stream_step_ms",
            "stream_step_cpu_ms",
            "stream_step_desync_ms",
            "window_step_ms",
        ):
            ratio = fig.replace("_ms", "_over_lstm")
            out[key][ratio] = out[key][fig] / out["lstm"][fig]
    return out


def _targets(results: dict[str, dict[str, dict[str, float]]]) -> dict[str, dict[str, Any]]:
    """The speed targets, judged on this run's wall-clock figures."""
    out: dict[str, dict[str, Any]] = {}

    def target(name: str, value: float, bound: float) -> None:
        out[name] = {"value": value, "target": bound, "met": value <= bound}

    for n, bound in (("16", 2.5), ("64", 2.0)):
        if n in results:
            r = results[n]
            target(f"dkf_fwd_bwd_over_lstm_at_{n}", r["dkf"]["fwd_bwd_over_lstm"], bound)
            target(
                f"dkf_innovation_over_dkf_at_{n}",
                r["dkf_innovation"]["fwd_bwd_ms"] / r["dkf"]["fwd_bwd_ms"],
                5.0,
            )
            target(
                f"dkf_desync_over_in_step_at_{n}",
                r["dkf"]["stream_step_desync_ms"] / r["dkf"]["stream_step_ms"],
                1.5,
            )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1)")
    parser.add_argument("--repeats", type=int, default=30, help="timed fwd+bwd passes (30)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[16, 64], help="n (16 64)")
    parser.add_argument("--tiny", action="store_true", help="a smoke run (CI): n=4, small batches")
    args = parser.parse_args()
    if args.tiny:
        global BATCH, ENVS
        BATCH, ENVS = 8, 16
        args.sizes, args.repeats = [4], 1
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    results = {str(n): measure(n, args.repeats) for n in args.sizes}
    report = {
        "benchmark": "policy_speed",
        "kalmanbc_version": kalmanbc.__version__,
        "torch_version": str(torch.__version__),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "threads": args.threads,
        "obs_dim": OBS_DIM,
        "n_actions": N_ACTIONS,
        "window": WINDOW,
        "batch": BATCH,
        "stream_envs": ENVS,
        "results": results,
        "targets": _targets(results),
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return
    for n, res in results.items():
        for name, r in res.items():
            extra = "".join(f"  {k}={v:.2f}" for k, v in r.items() if k.endswith("over_lstm"))
            print(
                f"n={n:>3} {name:<15} fwd+bwd {r['fwd_bwd_ms']:8.2f} ms "
                f"(cpu {r['fwd_bwd_cpu_ms']:8.2f})  stream step {r['stream_step_ms']:7.3f} ms "
                f"(cpu {r['stream_step_cpu_ms']:7.3f}, desynced "
                f"{r['stream_step_desync_ms']:7.3f})  window step {r['window_step_ms']:7.3f} ms"
                f"{extra}"
            )
    if report["targets"]:
        print(json.dumps(report["targets"]))


if __name__ == "__main__":
    main()
