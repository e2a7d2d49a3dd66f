"""How long does a trained DKF remember? The closed-loop matrix of its mean recursion.

In the autonomous mode the DKF's mean follows an affine recursion with gains shared by every
episode at the same step k:

    x_k = A_k x_{k-1} + (I - K_k H) B u_k + K_k z_k,      A_k = (I - K_k H) F

A window policy filters its last L steps from the prior; a streamed one from the episode's
start. The two agree once what the filter knew L steps ago has died out, i.e. when
‖A_k A_{k-1} ⋯ A_{k-L+1}‖₂ is small. This prints, per trial of a ``kalmanbc reproduce`` run
directory (one JSON line each): the spectral radius of F, the radius of A_k at three steps, the
norm of that L-step product at step 2L (its "memory" after a window), and the trial's online
return in both deployments where its eval.json has them.

    python validation/dkf-study/closed_loop.py OUT SETTING [STEPS]
    e.g. python validation/dkf-study/closed_loop.py results/full acrobot-v1
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

from kalmanbc.policies import load_policy


def closed_loop(policy, steps: int) -> dict[str, object]:
    """Radius of F and of A_k = (I - K_k H) F at k = L - 1, 2L and steps - 1; the L-step memory
    ‖A_{2L} ⋯ A_{L+1}‖₂ (L = the policy's window)."""
    L = policy.window
    with torch.no_grad():
        _, K = policy.gain_grid(max(steps, 2 * L + 1))
        eye = torch.eye(policy.n, dtype=K.dtype)
        A = (eye - K @ policy.H) @ policy.F  # (steps, n, n)
        product = eye
        for k in range(L + 1, 2 * L + 1):
            product = A[k] @ product

        def radius(M: torch.Tensor) -> float:
            return round(float(torch.linalg.eigvals(M).abs().max()), 4)

        return {
            "window": L,
            "radius_F": radius(policy.F),
            "radius_A": {str(k): radius(A[k]) for k in (L - 1, 2 * L, steps - 1)},
            "memory_after_a_window": round(float(torch.linalg.matrix_norm(product, ord=2)), 4),
        }


def main(root: str, setting: str, steps: int) -> None:
    torch.set_num_threads(1)
    for run in sorted((Path(root) / "runs" / setting / "dkf").glob("trial*")):
        line = {"trial": run.name, **closed_loop(load_policy(run / "best.pt"), steps)}
        ev = run / "eval.json"
        if ev.is_file():
            online = json.loads(ev.read_text())["online"]
            line["per_episode"] = {
                mode: round(o["cumulative_reward"] / len(o["episode_seeds"]), 2)
                for mode, o in online.items()
            }
        print(json.dumps(line), flush=True)


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]) if len(sys.argv) == 4 else 100)
