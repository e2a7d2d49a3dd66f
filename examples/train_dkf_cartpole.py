"""Train a Deep Kalman Filter policy on CartPole by behavioural cloning, then deploy it online.

The hard version of CartPole: only the cart position and the pole angle are observed (the
velocities are masked, entries 1 and 3), so a policy must infer them from the history; the DKF's
Kalman filter does exactly that. The steps, each one library call:

1. ``collect``: the shipped DQN expert plays 120 episodes (100 to train, 20 to test, different
   seeds); it sees the true state, the dataset stores the masked observation.
2. ``train_bc``: Adam on the cross-entropy over windows of 16 steps (left-padded at an episode's
   start), early stopping on a validation split by episode; a run directory is written.
3. ``evaluate_offline``: accuracy, ECE, NLL on the test episodes, raw and temperature-scaled.
4. ``evaluate_online``: 100 greedy episodes in vectorised CartPole-v1 environments with the same
   mask, the policy fed the same windows as in training (``mode="stream"`` for the O(1)
   recurrent filter instead).

About a minute on 2 cores::

    python examples/train_dkf_cartpole.py [--out runs/example-dkf]
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import torch

from kalmanbc.data import collect, load_dataset
from kalmanbc.evaluation.evaluate import evaluate_offline
from kalmanbc.evaluation.online import evaluate_online
from kalmanbc.policies import load_policy
from kalmanbc.training import TrainConfig, train_bc

MASK_VELOCITIES = [{"kind": "mask", "indices": [1, 3]}]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/example-dkf", help="working directory (replaced)")
    p.add_argument("--episodes", type=int, default=100, help="online episodes (100)")
    p.add_argument("--quick", action="store_true", help="a smoke run (CI): tiny data, 1 epoch")
    args = p.parse_args()
    # episodes: training, test, online; epochs
    n_train, n_test, n_online, epochs = (6, 2, 2, 1) if args.quick else (100, 20, args.episodes, 4)
    torch.set_num_threads(1)  # small batched filters: extra threads cost more than they give
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)

    # 1. data: different seeds, so the test episodes are not training episodes
    collect("CartPole-v1", n_train, seed=0, wrappers=MASK_VELOCITIES).save(out / "train.npz")
    collect("CartPole-v1", n_test, seed=1, wrappers=MASK_VELOCITIES).save(out / "test.npz")

    # 2. train: the DKF with the previous action as control input (B u) and a linear head on
    #    the filtered mean and the one-step prediction; the DKF reads dt from the dataset.
    #    (`kalmanbc reproduce` adds head_inputs "obs" and head_hidden=64: better calibrated, but
    #    a lower online return on this task; see validation/reproduce/README.md.)
    result = train_bc(
        out / "train.npz",
        "dkf",
        out / "run",
        TrainConfig(lr=1e-2, batch_size=512, epochs=epochs, patience=2, seed=0),
        policy_args={
            "latent_dim": 16,
            "window": 16,
            "method": "euler",
            "control": True,
            "head_inputs": ["mean", "prediction"],
        },
    )
    print(
        f"trained {result.epochs_run} epochs in {result.wall_s:.0f} s; best epoch "
        f"{result.best_epoch}: validation accuracy {result.best['val_accuracy']:.3f}"
    )

    # 3. offline: the test set, temperature fitted on the run's validation episodes
    policy = load_policy(out / "run" / "best.pt")
    train = load_dataset(out / "train.npz")
    val_ids = json.loads((out / "run" / "config.json").read_text())["data"]["val_episode_ids"]
    off = evaluate_offline(
        policy, load_dataset(out / "test.npz"), train, val_ids, out / "reliability.png"
    )
    for part in ("raw", "scaled"):
        r = off[part]
        print(
            f"test {part:>6}: accuracy {r['accuracy']:.3f}, ECE {r['ece']:.4f}, "
            f"NLL {r['nll']:.4f}, AUROC {r['auroc']:.3f}"
        )
    print(f"temperature {off['temperature']:.3f}; reliability diagram: {out / 'reliability.png'}")

    # 4. online: the same wrappers as the data; every episode's seed is in the report
    for mode in ("window", "stream"):
        on = evaluate_online(policy, "CartPole-v1", MASK_VELOCITIES, n_episodes=n_online, mode=mode)
        print(
            f"online ({mode}): {on['mean_return']:.1f} ± {on['stderr_return']:.1f} per episode "
            f"over {on['n_episodes']} episodes (max 500; the memoryless FF: about 19)"
        )


if __name__ == "__main__":
    main()
