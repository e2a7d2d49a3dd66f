"""How far training moved the non-linear DKF from the linear one: on the test episodes' filtered
means x (whole episodes, as streamed), the RMS of the drift dt·g_θ(x, u) against the RMS of
F x + B u and of the linear part's step F x + B u - x, per trained run.

    python validation/nonlinear_dkf/drift_size.py WORKDIR/mlp-ekf-{0,1,2}
"""

from __future__ import annotations

import sys

import torch

from kalmanbc.data import load_dataset
from kalmanbc.policies import load_policy
from kalmanbc.policies.dkf_nonlinear import transition


def main() -> None:
    torch.set_num_threads(1)
    for run in sys.argv[1:]:
        policy = load_policy(f"{run}/best.pt").eval()
        ds = load_dataset(f"{run}/../test.npz")
        ratios, steps = [], []
        with torch.no_grad():
            for e in range(10):
                rows = ds.episode == e
                obs = torch.as_tensor(ds.obs[rows]).unsqueeze(0)
                act = torch.as_tensor(ds.action[rows])
                prev = torch.cat([torch.tensor([-1]), act[:-1]]).unsqueeze(0)
                x = policy.filter_sequence(obs, prev).x[0, :-1]
                u = policy.controls(prev[0, 1:])
                drift = policy.dt * policy.drift(x, u)
                linear = transition(policy, x, u) - drift
                rms = drift.square().mean().sqrt()
                ratios.append(float(rms / linear.square().mean().sqrt()))
                steps.append(float(rms / (linear - x).square().mean().sqrt()))
        w = float(policy.drift.last.weight.detach().norm())
        print(
            f"{run}: |W2|_F {w:.3f}, RMS dt g / RMS (F x + B u) {sum(ratios) / len(ratios):.4f}, "
            f"/ RMS (F x + B u - x) {sum(steps) / len(steps):.4f}"
        )


if __name__ == "__main__":
    main()
