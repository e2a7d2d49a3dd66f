"""Regression check: with its vector field zeroed, the DKF is the classical Kalman filter.

For random (F, H, B, x_0, P_0, θ₀) — so random Q(0), R(0) — random windows with random front
padding and random previous actions, in float64, the DKF's filtered means, covariances and
per-step log-likelihoods (:meth:`DKFPolicy.filter_window`) must equal those of
:func:`kalmanbc.filters.reference.kalman_filter` and of filterpy's ``KalmanFilter`` (its
predict-then-update loop, which is what its ``batch_filter`` runs; the loop also gives the
per-step ``log_likelihood``) run on the real steps only, with constant Q = Q(0), R = R(0).
Padded steps must hold the prior untouched (x_0, P_0, log-likelihood 0).

Both ODE modes, with and without the control input, full and diagonal covariances are drawn.
An error is ``max |a - b| / max(1, max |b|)`` per case and quantity (absolute for values of order
one, relative for large ones); the check passes when every error is ≤ ``tolerance`` (1e-10).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from filterpy.kalman import KalmanFilter as FilterpyKF

from kalmanbc.core.checks import check_positive_int
from kalmanbc.filters import reference
from kalmanbc.policies.dkf import DKFPolicy

__all__ = [
    "QUANTITIES",
    "dkf_gaussian_head_check",
    "dkf_regression_check",
]

QUANTITIES = ("x", "P", "loglik")


def _err(a: np.ndarray, b: np.ndarray) -> float:
    if a.size == 0:
        return 0.0
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


def _random_dkf(rng: np.random.Generator, seed: int) -> DKFPolicy:
    n, m, A = int(rng.integers(1, 7)), int(rng.integers(1, 6)), int(rng.integers(2, 5))
    policy = DKFPolicy(
        m,
        A,
        dt=float(rng.choice([0.02, 0.2])),
        latent_dim=n,
        mode=str(rng.choice(["autonomous", "innovation"])),
        diagonal=bool(rng.random() < 0.3),
        control=bool(rng.random() < 0.5),
        time_input=bool(rng.random() < 0.3),
        zero_init=False,
        seed=seed,
    ).double()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        F = torch.randn(n, n, generator=g, dtype=torch.float64)
        F *= float(rng.uniform(0.5, 1.0)) / float(torch.linalg.eigvals(F).abs().max())
        policy.F.copy_(F)
        policy.H.copy_(torch.randn(m, n, generator=g, dtype=torch.float64))
        policy.x0.copy_(torch.randn(n, generator=g, dtype=torch.float64))
        policy.p0_theta.copy_(
            0.5 * torch.randn(policy.p0_theta.shape, generator=g, dtype=torch.float64)
        )
        policy.ode.theta0.copy_(0.5 * torch.randn(policy.ode.p, generator=g, dtype=torch.float64))
        if policy.B is not None:
            policy.B.copy_(0.5 * torch.randn(n, A, generator=g, dtype=torch.float64))
    # The hidden layers keep their random weights; only the last layer is zeroed.
    policy.ode.zero_vector_field_()
    return policy


def dkf_regression_check(
    n_cases: int = 50, seed: int = 0, max_length: int = 64, tolerance: float = 1e-10
) -> dict[str, Any]:
    """Run the check on ``n_cases`` random systems; returns the errors and ``passed``.

    Keys: ``check``, ``cases``, ``seed``, ``tolerance``, ``max_err_<q>_<vs>`` for q in x, P,
    loglik and vs in reference, filterpy, plus ``max_err_padding`` and ``passed``.
    """
    n_cases = check_positive_int("n_cases", n_cases)
    max_length = check_positive_int("max_length", max_length)
    rng = np.random.default_rng(seed)
    errs = {f"max_err_{q}_{vs}": 0.0 for vs in ("reference", "filterpy") for q in QUANTITIES}
    errs["max_err_padding"] = 0.0
    for case in range(n_cases):
        policy = _random_dkf(rng, seed * 100_003 + case)
        m, A, n = policy.obs_dim, policy.n_actions, policy.n
        Bsz, L = int(rng.integers(1, 4)), int(rng.integers(1, max_length + 1))
        pads = rng.integers(0, L, size=Bsz)
        mask = np.arange(L)[None, :] >= pads[:, None]
        obs = np.where(mask[..., None], 2.0 * rng.standard_normal((Bsz, L, m)), 0.0)
        prev = np.where(mask, rng.integers(0, A, size=(Bsz, L)), -1)
        prev[np.arange(Bsz), pads] = -1  # the first real step has no previous action
        with torch.no_grad():
            out = policy.filter_window(
                torch.from_numpy(obs),
                torch.from_numpy(mask),
                torch.from_numpy(prev) if policy.control else None,
            )
            Q0, R0 = (a.numpy() for a in policy.ode.initial_covariances())
            F, H, x0, P0 = (
                a.detach().numpy() for a in (policy.F, policy.H, policy.x0, policy.P0())
            )
            Bmat = None if policy.B is None else policy.B.detach().numpy()
        xs, Ps, lls = out.x.numpy(), out.P.numpy(), out.log_likelihoods.numpy()
        for b in range(Bsz):
            real = mask[b]
            zs = obs[b, real]
            us = np.eye(A)[prev[b, real].clip(min=0)] * (prev[b, real] >= 0)[:, None]
            ref = reference.kalman_filter(
                zs, F, H, Q0, R0, x0, P0, B=Bmat, us=None if Bmat is None else us
            )
            for q, got, want in (
                ("x", xs[b, real], ref.x),
                ("P", Ps[b, real], ref.P),
                ("loglik", lls[b, real], ref.log_likelihoods),
            ):
                key = f"max_err_{q}_reference"
                errs[key] = max(errs[key], _err(got, want))
            kf = FilterpyKF(dim_x=n, dim_z=m, dim_u=A if Bmat is not None else 0)
            kf.x, kf.P, kf.F, kf.H, kf.Q, kf.R = x0.reshape(n, 1), P0, F, H, Q0, R0
            if Bmat is not None:
                kf.B = Bmat
            fx, fP, fll = [], [], []
            for k in range(zs.shape[0]):
                kf.predict(u=None if Bmat is None else us[k].reshape(A, 1))
                kf.update(zs[k].reshape(m, 1))
                fx.append(kf.x.ravel().copy())
                fP.append(kf.P.copy())
                fll.append(float(kf.log_likelihood))
            for q, got, want in (
                ("x", xs[b, real], np.array(fx).reshape(-1, n)),
                ("P", Ps[b, real], np.array(fP).reshape(-1, n, n)),
                ("loglik", lls[b, real], np.array(fll)),
            ):
                key = f"max_err_{q}_filterpy"
                errs[key] = max(errs[key], _err(got, want))
            pad = ~real
            errs["max_err_padding"] = max(
                errs["max_err_padding"],
                _err(xs[b, pad], np.broadcast_to(x0, xs[b, pad].shape)),
                _err(Ps[b, pad], np.broadcast_to(P0, Ps[b, pad].shape)),
                _err(lls[b, pad], np.zeros(int(pad.sum()))),
            )
    return {
        "check": "dkf_zeroed_vector_field",
        "cases": n_cases,
        "seed": seed,
        "tolerance": tolerance,
        **errs,
        "passed": all(v <= tolerance for v in errs.values()),
    }


def dkf_gaussian_head_check(
    n_cases: int = 50, seed: int = 0, max_length: int = 64, tolerance: float = 1e-10
) -> dict[str, Any]:
    """The continuous twin of :func:`dkf_regression_check`: with the head's hidden layer
    removed (``head_hidden=0``) and the vector field zeroed, a DKF with a Box action space of
    ``k`` dimensions is a linear-Gaussian regression on the classical filter's state,

        [mu | s] = W x_L + b,   a = c + h ⊙ tanh(mu)     (log σ = clamp(s))

    with x_L the last filtered mean of :func:`kalmanbc.filters.reference.kalman_filter` on the
    window's real steps (Q = Q(0), R = R(0)). Random systems (both ODE modes, full and diagonal
    covariances), random heads and bounds, random front padding, float64.

    Keys: ``check``, ``cases``, ``seed``, ``tolerance``, ``max_err_head`` (the outputs ``[mu |
    s]``, relative as in :func:`dkf_regression_check`), ``max_err_action`` (the mean action,
    absolute) and ``passed``.
    """
    n_cases = check_positive_int("n_cases", n_cases)
    max_length = check_positive_int("max_length", max_length)
    rng = np.random.default_rng(seed)
    errs = {"max_err_head": 0.0, "max_err_action": 0.0}
    for case in range(n_cases):
        n, m, k = int(rng.integers(1, 7)), int(rng.integers(1, 6)), int(rng.integers(1, 4))
        low, high = -rng.uniform(0.5, 3.0, k), rng.uniform(0.5, 3.0, k)
        box = {"kind": "box", "shape": [k], "low": low.tolist(), "high": high.tolist()}
        policy = DKFPolicy(
            m,
            k,
            action_space=box,
            dt=float(rng.choice([0.02, 0.05, 0.2])),
            latent_dim=n,
            head_hidden=0,
            mode=str(rng.choice(["autonomous", "innovation"])),
            diagonal=bool(rng.random() < 0.3),
            zero_init=False,
            seed=seed * 100_003 + case,
        ).double()
        g = torch.Generator().manual_seed(seed * 100_003 + case)
        with torch.no_grad():
            F = torch.randn(n, n, generator=g, dtype=torch.float64)
            F *= float(rng.uniform(0.5, 1.0)) / float(torch.linalg.eigvals(F).abs().max())
            policy.F.copy_(F)
            policy.H.copy_(torch.randn(m, n, generator=g, dtype=torch.float64))
            policy.x0.copy_(torch.randn(n, generator=g, dtype=torch.float64))
            shape = policy.p0_theta.shape
            policy.p0_theta.copy_(0.5 * torch.randn(shape, generator=g, dtype=torch.float64))
            theta0 = 0.5 * torch.randn(policy.ode.p, generator=g, dtype=torch.float64)
            policy.ode.theta0.copy_(theta0)
            policy.head.weight.copy_(torch.randn(2 * k, n, generator=g, dtype=torch.float64))
            policy.head.bias.copy_(torch.randn(2 * k, generator=g, dtype=torch.float64))
        policy.ode.zero_vector_field_()
        Bsz, L = int(rng.integers(1, 4)), int(rng.integers(1, max_length + 1))
        pads = rng.integers(0, L, size=Bsz)
        mask = np.arange(L)[None, :] >= pads[:, None]
        obs = np.where(mask[..., None], 2.0 * rng.standard_normal((Bsz, L, m)), 0.0)
        with torch.no_grad():
            out = policy(torch.from_numpy(obs), torch.from_numpy(mask))
            action = policy.actions(out).numpy()
            out_np = out.numpy()
            Q0, R0 = (a.numpy() for a in policy.ode.initial_covariances())
            Fm, H, x0, P0 = (
                a.detach().numpy() for a in (policy.F, policy.H, policy.x0, policy.P0())
            )
            W, b = (a.detach().numpy() for a in (policy.head.weight, policy.head.bias))
        for i in range(Bsz):
            x_L = reference.kalman_filter(obs[i, mask[i]], Fm, H, Q0, R0, x0, P0).x[-1]
            head = W @ x_L + b
            want = (high + low) / 2 + (high - low) / 2 * np.tanh(head[:k])
            errs["max_err_head"] = max(errs["max_err_head"], _err(out_np[i], head))
            errs["max_err_action"] = max(
                errs["max_err_action"], float(np.max(np.abs(action[i] - want)))
            )
    return {
        "check": "dkf_gaussian_head_zeroed_vector_field",
        "cases": n_cases,
        "seed": seed,
        "tolerance": tolerance,
        **errs,
        "passed": all(v <= tolerance for v in errs.values()),
    }
