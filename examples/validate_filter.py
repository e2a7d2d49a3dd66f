"""Validate kalmanbc's Kalman filters against filterpy on a system you choose.

A constant-velocity target in the plane, observed in position only, with a known control input
(an acceleration command)::

    x_k = F x_{k-1} + B u_k + w_k,   w_k ~ N(0, Q)      x = (px, py, vx, vy)
    z_k = H x_k + v_k,               v_k ~ N(0, R)      z = (px, py)

The same observations go through filterpy's ``KalmanFilter`` (predict, then update, step by step),
kalmanbc's numpy reference filter and its torch filter (float64); the script prints the largest
differences of the filtered means, covariances and log-likelihoods, and exits non-zero if any
exceeds 1e-9. Then the RTS smoother against filterpy's ``rts_smoother`` (without the control,
which filterpy's smoother does not take). Runs in about a second:

    python examples/validate_filter.py [--steps 500] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch
from filterpy.kalman import KalmanFilter

from kalmanbc.filters import reference, torchkf


def system(dt: float = 0.1) -> dict[str, np.ndarray]:
    """(F, B, H, Q, R, x0, P0) of the constant-velocity model with time step ``dt``."""
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    B = np.array([[0.5 * dt**2, 0], [0, 0.5 * dt**2], [dt, 0], [0, dt]])
    H = np.eye(2, 4)
    # Q: white-noise acceleration of spectral density q; R: position noise of std 0.5
    q = 0.2
    Q1 = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    Q = np.zeros((4, 4))
    Q[np.ix_([0, 2], [0, 2])] = Q1
    Q[np.ix_([1, 3], [1, 3])] = Q1
    R = 0.25 * np.eye(2)
    return {"F": F, "B": B, "H": H, "Q": Q, "R": R, "x0": np.zeros(4), "P0": 10.0 * np.eye(4)}


def simulate(s: dict[str, np.ndarray], T: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Controls ``us (T, 2)`` and observations ``zs (T, 2)`` of one trajectory."""
    us = np.sin(np.arange(T)[:, None] * np.array([0.05, 0.03]))
    x = rng.multivariate_normal(s["x0"], s["P0"])
    zs = np.empty((T, 2))
    for k in range(T):
        x = s["F"] @ x + s["B"] @ us[k] + rng.multivariate_normal(np.zeros(4), s["Q"])
        zs[k] = s["H"] @ x + rng.multivariate_normal(np.zeros(2), s["R"])
    return us, zs


def filterpy_filter(s: dict[str, np.ndarray], us: np.ndarray, zs: np.ndarray) -> dict:
    kf = KalmanFilter(dim_x=4, dim_z=2, dim_u=2)
    kf.F, kf.B, kf.H, kf.Q, kf.R = s["F"], s["B"], s["H"], s["Q"], s["R"]
    kf.x, kf.P = s["x0"].copy(), s["P0"].copy()
    xs, Ps, lls, x_prior, P_prior = [], [], [], [], []
    for u, z in zip(us, zs, strict=True):
        kf.predict(u=u)
        x_prior.append(kf.x.copy())
        P_prior.append(kf.P.copy())
        kf.update(z)
        xs.append(kf.x.copy())
        Ps.append(kf.P.copy())
        lls.append(kf.log_likelihood)
    return {
        "x": np.array(xs),
        "P": np.array(Ps),
        "ll": np.array(lls),
        "x_prior": np.array(x_prior),
        "P_prior": np.array(P_prior),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    s = system()
    us, zs = simulate(s, args.steps, np.random.default_rng(args.seed))

    fp = filterpy_filter(s, us, zs)
    ref = reference.kalman_filter(
        zs, s["F"], s["H"], s["Q"], s["R"], s["x0"], s["P0"], B=s["B"], us=us
    )
    t = {k: torch.from_numpy(v) for k, v in {**s, "zs": zs, "us": us}.items()}
    tor = torchkf.kalman_filter(
        t["zs"], t["F"], t["H"], t["Q"], t["R"], t["x0"], t["P0"], B=t["B"], us=t["us"]
    )

    rows = []
    for name, res in (("reference (numpy)", ref), ("torchkf (float64)", tor)):
        x, P, ll = (np.asarray(a) for a in (res.x, res.P, res.log_likelihoods))
        rows.append(
            (
                name,
                np.abs(x - fp["x"]).max(),
                np.abs(P - fp["P"]).max(),
                np.abs(ll - fp["ll"]).max(),
            )
        )

    # RTS smoother. filterpy's rts_smoother predicts with F x only (it has no control input), so
    # compare on the same observations filtered without control.
    fp0 = filterpy_filter(s, np.zeros_like(us), zs)
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.F, kf.Q = s["F"], s["Q"]
    xs_fp, Ps_fp, _, _ = kf.rts_smoother(fp0["x"], fp0["P"])
    ref0 = reference.kalman_filter(zs, s["F"], s["H"], s["Q"], s["R"], s["x0"], s["P0"])
    sm = reference.rts_smoother(ref0, s["F"])
    rows.append(
        ("RTS smoother (numpy)", np.abs(sm.x - xs_fp).max(), np.abs(sm.P - Ps_fp).max(), 0.0)
    )

    print(
        f"{args.steps} steps of a 4-state, 2-observation system with control; largest "
        f"absolute differences from filterpy {__import__('filterpy').__version__}:"
    )
    print(f"  {'':<22} {'mean x':>10} {'cov P':>10} {'log-lik':>10}")
    worst = 0.0
    for name, dx, dP, dll in rows:
        print(f"  {name:<22} {dx:>10.2e} {dP:>10.2e} {dll:>10.2e}")
        worst = max(worst, dx, dP, dll)
    print(
        f"total log-likelihood: kalmanbc {float(ref.log_likelihood):.6f}, "
        f"filterpy {fp['ll'].sum():.6f}"
    )
    ok = worst < 1e-9
    print("PASS" if ok else "FAIL", f"(largest difference {worst:.1e}, tolerance 1e-9)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
