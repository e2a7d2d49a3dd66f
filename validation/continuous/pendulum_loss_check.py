"""Which training loss clones Pendulum's swing-up: the plain NLL, the β-NLL or the squared error.

Trains the library's FF (two layers of ``--hidden``, squashed-Gaussian head) directly on a
Pendulum-v1 dataset from ``kalmanbc collect`` (uniform mini-batches, Adam, gradient clip 10,
seed 0) for ``--steps`` steps on one loss, then plays 10 online episodes (seeds 20000-20009)
with the mean action c + h tanh(mu) and prints the mean return ± SE:

    kalmanbc collect --env Pendulum-v1 --episodes 100 --seed 0 --out full.npz
    python validation/continuous/pendulum_loss_check.py full.npz --loss nll --steps 3000
    python validation/continuous/pendulum_loss_check.py full.npz --loss beta0.5 --steps 3000
    python validation/continuous/pendulum_loss_check.py full.npz --loss mse --steps 3000

``--loss``: ``nll`` (β = 0), ``betaB`` (the β-NLL with β = B), ``mse`` (the squared error of
the mean action).
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import torch

from kalmanbc.policies.ff import FFPolicy


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--loss", default="nll")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--lr", type=float, default=1e-3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    d = np.load(args.dataset)
    obs = torch.tensor(d["obs"], dtype=torch.float32)
    act = torch.tensor(d["action"], dtype=torch.float32)
    space = {"kind": "box", "shape": [1], "low": [-2.0], "high": [2.0]}
    policy = FFPolicy(obs.shape[1], 1, hidden=args.hidden, action_space=space, seed=0)
    head = policy.gaussian
    assert head is not None
    opt = torch.optim.Adam(policy.parameters(), lr=args.lr)
    g = torch.Generator().manual_seed(0)
    ones = torch.ones(args.batch_size, 1, dtype=torch.bool)
    for _ in range(args.steps):
        idx = torch.randint(0, len(obs), (args.batch_size,), generator=g)
        out = policy(obs[idx, None], ones)
        if args.loss == "mse":
            loss = ((head.mean_action(out) - act[idx]) ** 2).mean()
        else:
            beta = 0.0 if args.loss == "nll" else float(args.loss.removeprefix("beta"))
            loss = head.nll(out, act[idx], beta)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
        opt.step()
    env = gym.make("Pendulum-v1")
    returns = []
    with torch.no_grad():
        for ep in range(10):
            o, _ = env.reset(seed=20000 + ep)
            total = 0.0
            for _ in range(200):
                out = policy(torch.tensor(o, dtype=torch.float32)[None, None], ones[:1])
                o, r, _, _, _ = env.step(head.mean_action(out)[0].numpy())
                total += float(r)
            returns.append(total)
    se = np.std(returns, ddof=0) / np.sqrt(len(returns))
    print(f"{args.loss} {args.steps} steps: return {np.mean(returns):.1f} ± {se:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
