"""Track a target by range and bearing with the four filters, check them against filterpy,
smooth, and learn the dynamics through the differentiable UKF.

A target moves in the plane at nearly constant velocity, slowed by a drag the model must learn;
a radar at the origin measures its range and bearing::

    x_k = f(x_{k-1}) + w_k,   f(x) = (px + vx dt, (1 - c) vx, py + vy dt, (1 - c) vy)
    z_k = h(x_k) + v_k,       h(x) = (sqrt(px² + py²), atan2(py, px))

1. The numpy reference EKF (hand-written Jacobians), UKF (Merwe points) and CKF on the same
   observations, and the linear Kalman filter on the positions converted from (range, bearing);
   the root-mean-square position error of each, and the UKF's largest difference from filterpy's
   ``UnscentedKalmanFilter`` (the script exits non-zero above 1e-10).
2. The unscented RTS smoother over the UKF's result.
3. The drag c learned by gradient ascent on the log-likelihood of the torch UKF, batched over
   eight sequences (and the torch EKF's, whose Jacobians come from torch.func).

Runs in about 25 seconds on two shared CPU cores (load average 6.8), most of it part 3:

    python examples/nonlinear_tracking.py [--steps 150] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from kalmanbc.filters import nonlinear, reference
from kalmanbc.filters.torchkf import nonlinear as tnl

DT = 0.1
DRAG = 0.02  # the truth; the filters of parts 1 and 2 know it, part 3 learns it


def f(x, drag=DRAG):
    """Constant velocity with drag, on numpy arrays or tensors of shape (..., 4)."""
    px, vx, py, vy = (x[..., i] for i in range(4))
    stack = torch.stack if isinstance(x, torch.Tensor) else np.stack
    return stack([px + vx * DT, (1 - drag) * vx, py + vy * DT, (1 - drag) * vy], -1)


def F_jac(x):
    F = np.array([[1, DT, 0, 0], [0, 1 - DRAG, 0, 0], [0, 0, 1, DT], [0, 0, 0, 1 - DRAG]])
    return np.broadcast_to(F, (*x.shape[:-1], 4, 4))


def h(x):
    px, py = x[..., 0], x[..., 2]
    if isinstance(x, torch.Tensor):
        return torch.stack([torch.sqrt(px**2 + py**2), torch.atan2(py, px)], -1)
    return np.stack([np.sqrt(px**2 + py**2), np.arctan2(py, px)], -1)


def H_jac(x):
    px, py = x[..., 0], x[..., 2]
    r2 = px**2 + py**2
    r, z = np.sqrt(r2), np.zeros_like(px)
    return np.stack(
        [np.stack([px / r, z, py / r, z], -1), np.stack([-py / r2, z, px / r2, z], -1)], -2
    )


Q = np.kron(np.eye(2), 0.05 * np.array([[DT**3 / 3, DT**2 / 2], [DT**2 / 2, DT]]))
Q += 1e-6 * np.eye(4)  # positive definite: the sigma points need a Cholesky factor of P
R = np.diag([0.5**2, 0.01**2])
x0, P0 = np.array([50.0, 5.0, 30.0, -2.0]), np.diag([4.0, 1.0, 4.0, 1.0])


def simulate(rng: np.random.Generator, T: int, B: int) -> tuple[np.ndarray, np.ndarray]:
    """(states (B, T, 4), observations (B, T, 2)) of the model from states drawn from the prior."""
    x = x0 + rng.standard_normal((B, 4)) @ np.sqrt(P0)
    xs, zs = [], []
    for _ in range(T):
        x = f(x) + rng.multivariate_normal(np.zeros(4), Q, size=B)
        xs.append(x)
        zs.append(h(x) + rng.multivariate_normal(np.zeros(2), R, size=B))
    return np.stack(xs, 1), np.stack(zs, 1)


def rmse(x: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean((x[..., [0, 2]] - truth[..., [0, 2]]) ** 2)))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    # Small matrices: one intra-op thread (more only synchronise; on a loaded machine a 4×4
    # Cholesky factorisation can take milliseconds with two).
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    truth, zs = simulate(rng, args.steps, 1)
    truth, z = truth[0], zs[0]

    # 1. Four filters on the same observations
    points = nonlinear.MerweScaledSigmaPoints(4, alpha=0.5, beta=2.0, kappa=0.0)
    ekf = nonlinear.extended_kalman_filter(z, f, h, Q, R, x0, P0, F_jac, H_jac)
    ukf = nonlinear.unscented_kalman_filter(z, f, h, Q, R, x0, P0, points)
    ckf = nonlinear.cubature_kalman_filter(z, f, h, Q, R, x0, P0)
    # the linear filter on converted positions, with the conversion's covariance at the track
    F = F_jac(x0)
    H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    pos = np.stack([z[:, 0] * np.cos(z[:, 1]), z[:, 0] * np.sin(z[:, 1])], -1)
    r = float(np.median(z[:, 0]))
    R_pos = np.eye(2) * (R[0, 0] + (r**2) * R[1, 1]) / 2  # isotropic approximation
    lin = reference.kalman_filter(pos, F, H, Q, R_pos, x0, P0)
    for name, res in (("linear (converted)", lin), ("EKF", ekf), ("UKF", ukf), ("CKF", ckf)):
        print(f"{name:<20} position RMSE {rmse(res.x, truth):.3f}")

    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    kf = UnscentedKalmanFilter(
        4, 2, DT, h, lambda x, dt: f(x), MerweScaledSigmaPoints(4, 0.5, 2.0, 0.0)
    )
    kf.x, kf.P, kf.Q, kf.R = x0.copy(), P0.copy(), Q, R
    theirs = []
    for zk in z:
        kf.predict()
        kf.update(zk)
        theirs.append(kf.x.copy())
    diff = float(np.max(np.abs(ukf.x - np.array(theirs)) / (1 + np.abs(np.array(theirs)))))
    print(f"UKF vs filterpy's UnscentedKalmanFilter: largest relative difference {diff:.1e}")

    # 2. Smoothing
    sm = nonlinear.unscented_rts_smoother(ukf, f, Q, points)
    print(f"unscented RTS smoother position RMSE {rmse(sm.x, truth):.3f}")

    # 3. Learning the drag through the differentiable filters (eight sequences at once)
    torch.manual_seed(args.seed)
    _, zs8 = simulate(rng, 40, 8)
    t = {
        k: torch.as_tensor(a) for k, a in (("zs", zs8), ("Q", Q), ("R", R), ("x0", x0), ("P0", P0))
    }
    for name in ("UKF", "EKF"):
        drag = torch.zeros((), dtype=torch.float64, requires_grad=True)
        opt = torch.optim.Adam([drag], lr=0.01)
        for _ in range(25):
            model = lambda x, drag=drag: f(x, drag)  # noqa: E731
            if name == "UKF":
                res = tnl.unscented_kalman_filter(
                    t["zs"], model, h, t["Q"], t["R"], t["x0"], t["P0"], points
                )
            else:
                res = tnl.extended_kalman_filter(
                    t["zs"], model, h, t["Q"], t["R"], t["x0"], t["P0"]
                )
            loss = -res.log_likelihood.sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
        print(f"drag learned through the torch {name}: {drag.item():.4f} (truth {DRAG})")
    return 0 if diff < 1e-10 else 1


if __name__ == "__main__":
    sys.exit(main())
