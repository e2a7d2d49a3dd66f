"""Evaluate the trained trials of one setting and model of a ``kalmanbc reproduce`` directory.

For each trial: the online return in window and stream mode (the same episode seeds for both),
every calibrator fitted on the run's validation episodes and scored on the test set, and the
linear probe from the policy's latent to the true state. One JSON line per trial.

    python validation/dkf-study/evaluate_trials.py OUT SETTING MODEL EPISODES TRIALS
    e.g. python validation/dkf-study/evaluate_trials.py results/full cartpole-v1-masked dkf \
        200 0,1,2,3,4,5,6,7,8,9 > masked_cartpole_dkf_10_seeds.jsonl
"""

from __future__ import annotations

import json
import sys

import torch

from kalmanbc.data import load_dataset
from kalmanbc.evaluation.confidence import confidence_report
from kalmanbc.evaluation.decisions import policy_decisions
from kalmanbc.evaluation.online import environment_of, evaluate_online
from kalmanbc.policies import load_policy


def main(root: str, setting: str, model: str, n_episodes: int, trials: list[int]) -> None:
    torch.set_num_threads(1)
    train = load_dataset(f"{root}/data/{setting}_train.npz")
    test = load_dataset(f"{root}/data/{setting}_test.npz")
    env_id, wrappers = environment_of(train.metadata)
    for k in trials:
        run = f"{root}/runs/{setting}/{model}/trial{k}"
        policy = load_policy(f"{run}/best.pt")
        with open(f"{run}/config.json") as f:
            val_episodes = json.load(f)["data"]["val_episode_ids"]
        out: dict = {"trial": k}
        for mode in ("window", "stream"):
            on = evaluate_online(
                policy, env_id, wrappers, n_episodes=n_episodes, seed=2, mode=mode, n_envs=100
            )
            out[mode] = [
                round(on["mean_return"], 2),
                round(on["stderr_return"], 2),
                on["min_return"],
            ]
        val = policy_decisions(policy, train, val_episodes, mode="window")
        dec = policy_decisions(policy, test, mode="window")
        rep, _ = confidence_report(val, dec, n_positions=int(policy.context_length))
        out["chosen"] = rep["calibrator"]
        out["acc"] = round(rep["calibrators"]["raw"]["test"]["accuracy"], 4)
        out["ece"] = {n: round(c["test"]["ece"], 4) for n, c in rep["calibrators"].items()}
        out["nll"] = {n: round(c["test"]["nll"], 4) for n, c in rep["calibrators"].items()}
        if rep["probe"]:
            out["r2"] = {a: round(b, 4) for a, b in rep["probe"]["r2"].items()}
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    root, setting, model, n, trials = sys.argv[1:6]
    main(root, setting, model, int(n), [int(t) for t in trials.split(",")])
