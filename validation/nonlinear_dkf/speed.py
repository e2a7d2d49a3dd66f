"""Seconds per training step (forward + backward) and per deployed window (no autograd) of the
linear and the non-linear DKF (the drift as one Euler step or as a Neural ODE by RK4 over the
step; EKF, UKF) at the masked-Acrobot defaults (d = 6, n = 24, window
16, control, residual head on [x_L, F x_L, z_L]), one thread, float32; median of repeats.

    OMP_NUM_THREADS=1 python validation/nonlinear_dkf/speed.py > validation/nonlinear_dkf/speed.json
"""

from __future__ import annotations

import json
import statistics
import time

import torch

from kalmanbc.policies import DKFPolicy

torch.set_num_threads(1)


def _time(fn, repeats: int = 7) -> float:
    fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def main() -> None:
    d, A, L = 6, 3, 16
    args = {"dt": 0.2, "latent_dim": 24, "window": L, "control": True, "method": "euler"}
    args |= {"head_inputs": ["mean", "prediction", "obs"], "head_hidden": 64}
    args["head_residual"] = True
    g = torch.Generator().manual_seed(0)
    rows = []
    for B in (32, 256):
        obs = torch.randn(B, L, d, generator=g)
        mask = torch.ones(B, L, dtype=torch.bool)
        prev = torch.randint(0, A, (B, L), generator=g)
        for name, extra in (
            ("linear", {}),
            ("mlp-ekf", {"dynamics": "mlp", "filter": "ekf"}),
            ("mlp-ukf", {"dynamics": "mlp", "filter": "ukf"}),
            ("ode-ekf", {"dynamics": "ode", "filter": "ekf"}),
            ("ode-ukf", {"dynamics": "ode", "filter": "ukf"}),
        ):
            policy = DKFPolicy(d, A, **args, **extra)

            def train_step(policy=policy, obs=obs, mask=mask, prev=prev) -> None:
                policy.zero_grad()
                policy(obs, mask, prev).logsumexp(-1).sum().backward()

            def deploy(policy=policy, obs=obs, mask=mask, prev=prev) -> None:
                with torch.no_grad():
                    policy(obs, mask, prev)

            rows.append(
                {
                    "dkf": name,
                    "batch": B,
                    "train_step_s": round(_time(train_step), 4),
                    "deploy_window_s": round(_time(deploy), 4),
                }
            )
    print(json.dumps({"torch": torch.__version__, "threads": 1, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
