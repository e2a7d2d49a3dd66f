"""Screen one offline-RL or BC configuration on the study's data: train, roll out on the study's
200 online episodes (seed 2), no FQE. A variant is JSON: algo, encoder, policy_args, and the
TrainConfig (bc) or OfflineRLConfig fields that differ from run_offline_rl.py's constants.

    python validation/offline_rl/screen.py --work validation/offline_rl/work --name iql-e09 \
        --data acrobot-medium --seeds 0 \
        --variant '{"algo": "iql", "encoder": "ff", "expectile": 0.9, "beta": 10.0}'

``init`` (a screened clone's name) starts the learner from that clone's run of the same seed with
its encoder frozen; run it from the repository root with validation/offline_rl on PYTHONPATH.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import run_offline_rl as study
import torch

from kalmanbc.evaluation.evaluate import evaluate
from kalmanbc.files import atomic_write_json
from kalmanbc.training import TrainConfig, train_bc
from kalmanbc.training.offline_rl import OfflineRLConfig, train_offline


def screen(work: Path, name: str, data: str, variant: dict, seed: int) -> float:
    run = work / "screen" / name / data / f"seed{seed}"
    done = run / "online.json"
    if done.is_file():
        return json.loads(done.read_text())["mean_return"]
    v = dict(variant)
    algo, enc = v.pop("algo"), v.pop("encoder")
    args = {**study.ENCODERS.get(enc, {}), **v.pop("policy_args", {})}
    init = v.pop("init", None)  # a screen name whose run of the same seed is the initial policy
    train_path = work / "data" / f"{data}.npz"
    t0 = time.perf_counter()
    if algo == "bc":
        cfg = TrainConfig(**{**study.BC_TRAIN[enc], **v, "seed": seed})
        train_bc(train_path, enc, run, cfg, policy_args=args, progress=False)
    else:
        steps = v.pop("steps", study.RL_STEPS[enc])
        cfg = OfflineRLConfig.from_dict(
            {"algo": algo, **study.RL_TRAIN, **study.RL_ALGO[algo], "steps": steps, **v,
             "seed": seed}
        )  # fmt: skip
        if init is not None:
            src = work / "screen" / init / data / f"seed{seed}"
            cfg = dataclasses.replace(cfg, freeze_encoder=True)
            train_offline(train_path, algo, None, run, cfg, progress=False, init=src,
                          policy_args=variant.get("policy_args") or None)  # fmt: skip
        else:
            train_offline(train_path, algo, enc, run, cfg, policy_args=args, progress=False)
    t_train = time.perf_counter() - t0
    rep = evaluate(run, offline=False, online=True, n_episodes=study.N_ONLINE,
                   seed=study.ONLINE_SEED)  # fmt: skip
    on = rep["online"]
    out = {"name": name, "data": data, "seed": seed, "variant": variant,
           "mean_return": on["mean_return"], "stderr_return": on["stderr_return"],
           "returns": on["returns"], "train_s": round(t_train, 1),
           "total_s": round(time.perf_counter() - t0, 1)}  # fmt: skip
    atomic_write_json(done, out)
    return out["mean_return"]


def summary(work: Path, out: Path) -> None:
    """Every screened run's mean return (no per-episode returns) into ``out``."""
    rows = []
    for f in sorted((work / "screen").glob("*/*/seed*/online.json")):
        r = json.loads(f.read_text())
        rows.append({k: r[k] for k in ("name", "data", "seed", "variant", "mean_return",
                                       "stderr_return", "train_s", "total_s")})  # fmt: skip
    atomic_write_json(out, {"online_episodes": study.N_ONLINE, "online_seed": study.ONLINE_SEED,
                            "screens": rows})  # fmt: skip


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--work", type=Path, required=True)
    p.add_argument("--name")
    p.add_argument("--data", default="acrobot-medium")
    p.add_argument("--seeds", default="0")
    p.add_argument("--variant")
    p.add_argument("--summary", type=Path, help="only write every screen's result to this file")
    a = p.parse_args()
    if a.summary is not None:
        summary(a.work, a.summary)
        return 0
    if a.name is None or a.variant is None:
        p.error("--name and --variant are needed to screen")
    torch.set_num_threads(1)
    for s in [int(x) for x in a.seeds.split(",")]:
        t0 = time.perf_counter()
        r = screen(a.work, a.name, a.data, json.loads(a.variant), s)
        print(f"{a.name} {a.data} seed {s}: {r:.1f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
