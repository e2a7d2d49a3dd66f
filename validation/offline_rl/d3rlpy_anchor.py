"""The peer anchor: d3rlpy's DiscreteCQL and DiscreteBCQ on kalmanbc's datasets and episodes.

    python validation/offline_rl/d3rlpy_anchor.py --data medium.npz --algos cql,bcq \\
        --steps 20000 --seeds 0,1,2 --episodes 200 --episode-seed 2 --out results/anchor
    python validation/offline_rl/d3rlpy_anchor.py --data medium.npz --quick --out anchor-quick

d3rlpy 2.8 pins gymnasium 1.0.0 and kalmanbc needs a newer one, so d3rlpy lives in a virtual
environment of its own (``--venv``, built once with ``pip install d3rlpy==2.8.*`` under the
repository's ``constraints.txt``, which pins the CPU torch) and kalmanbc never imports it. Per
algorithm and seed, ``d3rlpy_worker.py`` runs in that environment: it reads the ``.npz`` with
numpy, trains for ``--steps`` updates on the CPU with one torch thread (learning rate 3e-4,
discount 0.99, an MLP encoder of two ``--hidden`` layers, the target network copied every
``--target-update-interval`` updates) and exports the greedy policy as TorchScript.

Back here the policy is loaded with ``torch.jit.load`` and rolled out greedily by kalmanbc's own
rollout loop (:func:`kalmanbc.data.run_episodes`) in the environment and wrappers of the
dataset's metadata, on the observation those wrappers produce: episode ``k`` is reset with
``episode_seeds(--episode-seed, --episodes)[k]``, the very episodes of
``kalmanbc evaluate RUN --online-only --episodes E --seed S``.

Writes ``OUT/results.json``: per algorithm and seed the mean return, its standard error over the
episodes, the per-episode returns, the updates per second (the update calls alone) and the wall
time; per algorithm the mean ± standard error over the seeds; the versions on both sides. A
trained seed whose ``OUT/ALGO-seedS/train.json`` matches the settings is reused, not retrained,
and so is its rollout (``eval.json``) while the policy and the episodes are the same.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kalmanbc.core.checks import check_names, check_nonnegative_int, check_positive_int
from kalmanbc.core.rollout import episode_statistics, mean_se
from kalmanbc.data import load_dataset, run_episodes
from kalmanbc.data.experts import library_versions
from kalmanbc.evaluation.online import environment_of
from kalmanbc.files import atomic_write_json, check_writable, file_sha256

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
WORKER = HERE / "d3rlpy_worker.py"
D3RLPY_REQUIREMENT = "d3rlpy==2.8.*"
ALGOS = ("cql", "bcq")
LEARNING_RATE = 3e-4
GAMMA = 0.99


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True, help="a kalmanbc dataset (.npz)")
    p.add_argument("--algos", default="cql,bcq", help="comma list from cql,bcq (cql,bcq)")
    p.add_argument("--steps", type=int, default=20_000, help="gradient updates (20000)")
    p.add_argument("--seeds", default="0,1,2", help="training seeds, comma list (0,1,2)")
    p.add_argument("--episodes", type=int, default=200, help="online episodes (200)")
    p.add_argument("--episode-seed", type=int, default=2, help="seed of the online episodes (2)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--venv", type=Path, default=ROOT / ".venv-d3rlpy", help="d3rlpy's venv")
    p.add_argument("--batch-size", type=int, default=256, help="mini-batch size (256)")
    p.add_argument("--hidden", type=int, default=256, help="width of the 2 MLP layers (256)")
    p.add_argument(
        "--target-update-interval",
        type=int,
        default=200,
        help="updates between target-network copies (200, about 1/tau of kalmanbc's "
        "Polyak rate 0.005; d3rlpy's default 8000 is tuned for Atari's millions of steps)",
    )
    p.add_argument("--n-envs", type=int, default=100, help="environments stepped at once (100)")
    p.add_argument("--quick", action="store_true", help="smoke test: 200 steps, 5 episodes")
    args = p.parse_args(argv)
    if args.quick:
        args.steps, args.episodes = 200, 5
    # Every argument is checked before any work (a venv build or a training run).
    args.algos = check_names("--algos", args.algos.split(","), ALGOS)
    try:
        args.seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        why = f"--seeds: expected a comma list of integers, got {args.seeds!r}"
        raise ValueError(why) from None
    for s in args.seeds:
        check_nonnegative_int("--seeds", s)
    for name in ("steps", "episodes", "batch_size", "hidden", "target_update_interval", "n_envs"):
        check_positive_int(f"--{name.replace('_', '-')}", getattr(args, name))
    check_nonnegative_int("--episode-seed", args.episode_seed)
    check_writable(args.out, "--out", directory=True)
    return args


def ensure_venv(venv: Path) -> Path:
    """The python of the d3rlpy venv, built on first use (one line of progress, one on error)."""
    python = venv / "bin" / "python"
    probe = [str(python), "-c", "import d3rlpy, torch"]
    if python.exists() and subprocess.run(probe, capture_output=True).returncode == 0:
        return python
    print(f"building the d3rlpy environment in {venv} ({D3RLPY_REQUIREMENT}, CPU torch)...")
    t0 = time.perf_counter()
    steps = [
        [sys.executable, "-m", "venv", str(venv)],
        # constraints.txt pins the CPU torch: an unpinned one pulls a CUDA build of several GB.
        [str(python), "-m", "pip", "install", "-q", "-c", str(ROOT / "constraints.txt"),
         D3RLPY_REQUIREMENT],
    ]  # fmt: skip
    for cmd in steps:
        run = subprocess.run(cmd, capture_output=True, text=True)
        if run.returncode != 0:
            errors = [ln for ln in run.stderr.splitlines() if ln.startswith("ERROR")]
            why = (errors or run.stderr.strip().splitlines() or ["no output"])[-1]
            raise RuntimeError(f"--venv {venv}: `{' '.join(cmd[-3:])}` failed: {why}")
    cuda = subprocess.run(
        [str(python), "-c", "import torch; print(torch.version.cuda)"],
        capture_output=True,
        text=True,
    ).stdout.strip()
    if cuda != "None":
        print(f"warning: the d3rlpy environment's torch is a CUDA {cuda} build, not the CPU one")
    print(f"built the d3rlpy environment in {time.perf_counter() - t0:.0f} s")
    return python


def train_seed(python: Path, args: argparse.Namespace, algo: str, seed: int, n_actions: int,
               run_dir: Path) -> dict[str, Any]:  # fmt: skip
    """``train.json`` of one (algorithm, seed): reused if it matches the settings, else trained."""
    settings = {
        "seed": seed,
        "steps": args.steps,
        "batch_size": args.batch_size,
        "hidden_units": [args.hidden, args.hidden],
        "learning_rate": LEARNING_RATE,
        "gamma": GAMMA,
        "target_update_interval": args.target_update_interval,
    }
    done = run_dir / "train.json"
    if done.exists() and (run_dir / "policy.pt").exists():
        old = json.loads(done.read_text())
        if {k: old.get(k, old["config"].get(k)) for k in settings} == settings:
            return old
    cmd = [str(python), str(WORKER), "--data", str(args.data), "--n-actions", str(n_actions),
           "--algo", algo, "--seed", str(seed), "--steps", str(args.steps),
           "--batch-size", str(args.batch_size), "--hidden", str(args.hidden),
           "--lr", str(LEARNING_RATE), "--gamma", str(GAMMA),
           "--target-update-interval", str(args.target_update_interval),
           "--out", str(run_dir)]  # fmt: skip
    run_dir.mkdir(parents=True, exist_ok=True)
    log = run_dir / "worker.log"
    with log.open("w") as f:
        # d3rlpy's own venv, and none of this one's PYTHONPATH (that is kalmanbc's).
        env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env).returncode
    if rc != 0:
        lines = log.read_text().strip().splitlines() or ["no output"]
        raise RuntimeError(f"d3rlpy {algo} seed {seed} failed (rc {rc}, {log}): {lines[-1]}")
    return json.loads(done.read_text())


def evaluate_seed(run_dir: Path, env_id: str, wrappers: list[dict[str, Any]],
                  args: argparse.Namespace) -> dict[str, Any]:  # fmt: skip
    """The greedy rollout of ``run_dir/policy.pt`` on the online episodes, kept in
    ``run_dir/eval.json`` and reused while the policy and the episodes are the same."""
    key = {
        "policy_sha256": file_sha256(run_dir / "policy.pt"),
        "env_id": env_id,
        "wrappers": wrappers,
        "episodes": args.episodes,
        "episode_seed": args.episode_seed,
    }
    done = run_dir / "eval.json"
    if done.exists():
        old = json.loads(done.read_text())
        if {k: old.get(k) for k in key} == key:
            return old
    rollout = run_episodes(
        env_id,
        ScriptedPolicy(run_dir / "policy.pt"),
        args.episodes,
        args.episode_seed,
        wrappers=wrappers,
        n_envs=args.n_envs,
        record=False,
    )
    ev = {
        **key,
        "returns": rollout.returns.astype(float).tolist(),
        "lengths": rollout.lengths.astype(int).tolist(),
        "seconds": round(rollout.seconds, 3),
    }
    atomic_write_json(done, ev)
    return ev


class ScriptedPolicy:
    """A TorchScript greedy policy (d3rlpy's ``save_policy``) behind kalmanbc's VecPolicy: it
    maps the wrapped observations ``(n, d)`` to actions ``(n,)`` and keeps no state."""

    uses_state = False

    def __init__(self, path: Path) -> None:
        with warnings.catch_warnings():
            # torch 2.13 deprecates TorchScript, but TorchScript is what d3rlpy 2.8 exports.
            warnings.simplefilter("ignore", DeprecationWarning)
            self.module = torch.jit.load(str(path), map_location="cpu")

    def reset_env(self, env_index: int, episode_seed: int) -> None:
        """Nothing to reset: the policy is memoryless."""

    def act(self, x: np.ndarray, env_indices: Any) -> np.ndarray:
        with torch.no_grad():
            a = self.module(torch.as_tensor(np.asarray(x, dtype=np.float32)))
        return a.numpy().astype(np.int64).reshape(-1)


def main(argv: list[str] | None = None) -> int:
    try:
        args = parse_args(argv)
        ds = load_dataset(args.data)
        env_id, wrappers = environment_of(ds.metadata)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        python = ensure_venv(args.venv)
    except RuntimeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    n_actions = ds.n_actions
    results: dict[str, Any] = {
        "command": "python validation/offline_rl/d3rlpy_anchor.py "
        + ("--quick " if args.quick else "")
        + f"--data {args.data.name} --algos {','.join(args.algos)} --steps {args.steps} "
        f"--seeds {','.join(map(str, args.seeds))} --episodes {args.episodes} "
        f"--episode-seed {args.episode_seed} --batch-size {args.batch_size} "
        f"--hidden {args.hidden} --target-update-interval {args.target_update_interval}",
        "data": {
            "file": args.data.name,
            "sha256": file_sha256(args.data),
            "env_id": env_id,
            "wrappers": wrappers,
            "episodes": int(ds.n_episodes),
            "steps": len(ds.obs),
            "behaviour_return": ds.metadata.get("behaviour_return"),
            "recipe": ds.metadata.get("recipe"),
        },
        "online": {"episodes": args.episodes, "seed": args.episode_seed},
        "versions": {"evaluation": library_versions()},
        "algos": {},
    }
    for algo in args.algos:
        per_seed: list[dict[str, Any]] = []
        for seed in args.seeds:
            run_dir = args.out / f"{algo}-seed{seed}"
            try:
                train = train_seed(python, args, algo, seed, n_actions, run_dir)
            except RuntimeError as exc:
                print(f"error: {exc}", file=sys.stderr)
                return 1
            ev = evaluate_seed(run_dir, env_id, wrappers, args)
            stats = episode_statistics(ev["returns"], ev["lengths"])
            per_seed.append(
                {
                    "seed": seed,
                    "mean_return": stats["mean_return"],
                    "stderr_return": stats["stderr_return"],
                    "mean_length": stats["mean_length"],
                    "returns": ev["returns"],
                    "updates_per_second": train["updates_per_second"],
                    "updates_per_cpu_second": train["updates_per_cpu_second"],
                    "steps_per_second_with_sampling": train["steps_per_second_with_sampling"],
                    "train_wall_seconds": train["wall_seconds"],
                    "eval_seconds": ev["seconds"],
                    "final_losses": train["final_losses"],
                    "policy": str(run_dir.relative_to(args.out) / "policy.pt"),
                }
            )
            print(
                f"{algo} seed {seed}: {stats['mean_return']:.1f} ± {stats['stderr_return']:.1f} "
                f"over {args.episodes} episodes, {train['updates_per_second']:.0f} updates/s "
                f"({train['updates_per_cpu_second']:.0f} per CPU second), "
                f"trained in {train['wall_seconds']:.0f} s"
            )
        summary = mean_se([r["mean_return"] for r in per_seed])
        results["algos"][algo] = {
            "d3rlpy_algo": train["algo"],
            "config": train["config"],
            "summary": {
                "mean_return": summary["mean"],
                "se_over_seeds": summary["se"],
                "seeds": summary["n"],
                "updates_per_second": mean_se([r["updates_per_second"] for r in per_seed]),
                "updates_per_cpu_second": mean_se([r["updates_per_cpu_second"] for r in per_seed]),
            },
            "seeds": per_seed,
        }
        results["versions"]["training"] = train["versions"]
        results["torch_threads"] = train["torch_threads"]
    results["wall_seconds"] = round(time.perf_counter() - t0, 1)
    atomic_write_json(args.out / "results.json", results)
    for algo, r in results["algos"].items():
        s = r["summary"]
        print(f"{algo}: {s['mean_return']:.1f} ± {s['se_over_seeds']:.1f} over {s['seeds']} seeds")
    print(f"wrote {args.out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
