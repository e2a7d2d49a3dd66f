"""Numerical validation: the reference and torch filters against filterpy, and the DKF against both.

``run_validation`` draws random linear-Gaussian systems (n from 1 to 8, m from 1 to n, with and
without control input, constant and time-varying matrices, R with condition numbers up to 1e8,
missing observations, lengths up to ``max_length``) plus filterpy's own constant-velocity test
scenarios, and reports, for each comparison, the largest error

    max over elements of |ours - theirs| / (1 + |theirs|)

next to its tolerance. The tolerances are those of the design: reference vs filterpy 1e-9 where
the innovation covariance is well conditioned (cond(S) < 1e4) and 1e-6 where it is not (filterpy
inverts S, we solve, so round-off differs in proportion to cond(S)); torch float64 vs reference
1e-10 where cond(S) < 1e4 and 1e-6 where not (two LAPACK builds' Cholesky factors differ in
round-off in proportion to cond(S), as filterpy's inverse does); torch float32 vs reference 1e-4
(on well-conditioned cases: float32 cannot hold an R of condition 1e8), times max(1, D/100)
for a system of dynamic range D = max|z|/sqrt(λmin(S)) (see :func:`dynamic_range`). Smoother
rows are split by cond(P⁻) instead, since the smoother solves with P⁻; above cond(P⁻) = 1e8
its gain is not determined in float64 and the case is counted as skipped.
``torch.autograd.gradcheck`` is run in float64 with respect to F, H, Q, R, x0, P0.

Partially missing observations: each system with m ≥ 2 is filtered a second time with 20% of its
observation entries set to NaN independently (drawn from ``seed + 1``), so that most steps are
updated with some of their entries only. statsmodels' state-space Kalman filter, which selects the
observed rows of z, H and R, is the reference there (same tolerances as filterpy's, split by
cond(S) of the full S, which bounds that of every selected block); the torch float64 filter is
held to the reference as above. Without statsmodels installed that row reports no cases.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from kalmanbc.core.progress import progress_bar
from kalmanbc.filters import nonlinear, reference, torchkf

TOL_FILTERPY_WELL = 1e-9
TOL_FILTERPY_ILL = 1e-6
TOL_TORCH64 = 1e-10
TOL_TORCH32 = 1e-4
WELL_CONDITIONED = 1e4
# Beyond this cond(P⁻) the smoother gain G = P Fᵀ (P⁻)⁻¹ is not determined in float64.
ILL_SMOOTHER_LIMIT = 1e8


@dataclass
class System:
    """One random test system with its observations; matrices constant or time-varying."""

    name: str
    F: np.ndarray
    H: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    x0: np.ndarray
    P0: np.ndarray
    zs: np.ndarray  # (T, m), NaN where missing
    B: np.ndarray | None = None
    us: np.ndarray | None = None
    tags: list[str] = field(default_factory=list)

    @property
    def T(self) -> int:
        return self.zs.shape[0]


def _spd(
    rng: np.random.Generator, n: int, cond: float = 10.0, rank: int | None = None
) -> np.ndarray:
    """A random symmetric PSD matrix with the given condition number (or rank)."""
    U, _ = np.linalg.qr(rng.standard_normal((n, n)))
    eig = np.logspace(0.0, -np.log10(cond), n) if n > 1 else np.ones(1)
    if rank is not None:
        eig[rank:] = 0.0
    A = (U * eig) @ U.T
    return 0.5 * (A + A.T)


def _transition(rng: np.random.Generator, n: int) -> np.ndarray:
    A = rng.standard_normal((n, n))
    rho = max(np.abs(np.linalg.eigvals(A)).max(), 1e-12)
    return A * (rng.uniform(0.5, 1.0) / rho)


def random_system(rng: np.random.Generator, max_length: int, index: int) -> System:
    """A random system: sizes, control, time variation, conditioning and gaps drawn from ``rng``."""
    n = int(rng.integers(1, 9))
    m = int(rng.integers(1, n + 1))
    T = int(np.exp(rng.uniform(np.log(5), np.log(max_length))))
    if index % 50 == 0:
        T = max_length  # some sequences are as long as allowed
    tags = []
    time_varying = rng.random() < 0.3
    ill = rng.random() < 0.3
    cond_R = 10 ** rng.uniform(4, 8) if ill else 10 ** rng.uniform(0, 2)
    singular = rng.random() < 0.2 and n > 1
    Qrank = int(rng.integers(1, n)) if singular else None
    # An ill-conditioned R only makes S = H P Hᵀ + R ill-conditioned when H P Hᵀ is small beside
    # it: in half of those systems the process noise and prior are tiny.
    tiny = ill and rng.random() < 0.5
    scale_q = 10 ** rng.uniform(-9, -6) if tiny else 10 ** rng.uniform(-3, 0)
    scale_r = 10 ** rng.uniform(-2, 1)

    def draw_FHQR() -> tuple[np.ndarray, ...]:
        return (
            _transition(rng, n),
            rng.standard_normal((m, n)),
            scale_q * _spd(rng, n, 10.0, Qrank),
            scale_r * _spd(rng, m, cond_R),
        )

    if time_varying:
        tags.append("time-varying")
        F, H, Q, R = (np.stack(a) for a in zip(*(draw_FHQR() for _ in range(T)), strict=True))
    else:
        F, H, Q, R = draw_FHQR()
    if ill:
        tags.append("ill-conditioned R")
    if singular:
        tags.append("singular Q")
    B = us = None
    if rng.random() < 0.5:
        tags.append("control")
        k = int(rng.integers(1, 4))
        B = rng.standard_normal((T, n, k)) if time_varying else rng.standard_normal((n, k))
        us = rng.standard_normal((T, k))
    x0 = rng.standard_normal(n)
    P0 = _spd(rng, n, 10.0, Qrank if rng.random() < 0.5 else None) * (scale_q if tiny else 1.0)
    # Simulate observations from the model itself, so the filter is in its operating regime.
    xs = np.empty((T, n))
    x = x0 + np.linalg.cholesky(P0 + 1e-12 * np.eye(n)) @ rng.standard_normal(n)
    for t in range(T):
        Ft, Qt = (F[t], Q[t]) if time_varying else (F, Q)
        x = Ft @ x + rng.multivariate_normal(np.zeros(n), Qt, method="eigh")
        if B is not None:
            x = x + (B[t] if time_varying else B) @ us[t]
        xs[t] = x
    Hs = H if time_varying else np.broadcast_to(H, (T, m, n))
    Rs = R if time_varying else np.broadcast_to(R, (T, m, m))
    v = np.stack([rng.multivariate_normal(np.zeros(m), Rs[t], method="eigh") for t in range(T)])
    zs = np.einsum("tmn,tn->tm", Hs, xs) + v
    if rng.random() < 0.3:
        tags.append("missing")
        zs[rng.random(T) < 0.1] = np.nan
    return System(f"random-{index}", F, H, Q, R, x0, P0, zs, B, us, tags)


def filterpy_scenarios(rng: np.random.Generator, max_length: int) -> list[System]:
    """filterpy's own test systems: the constant-velocity trackers of test_kf.py and test_rts.py."""
    from filterpy.common import Q_discrete_white_noise

    out = []
    # test_kf.py: const_vel_filter(dt=1, x0=2, R_std=1, Q_var=0.0001), P_diag=(1, 1)
    dt = 1.0
    T = min(100, max_length)
    F = np.array([[1.0, dt], [0.0, 1.0]])
    zs = (np.arange(T) + rng.standard_normal(T))[:, None]
    out.append(
        System(
            "filterpy test_kf const_vel", F, np.array([[1.0, 0.0]]),
            Q_discrete_white_noise(2, dt, 0.0001), np.eye(1), np.array([2.0, 0.0]), np.eye(2), zs,
            tags=["filterpy", "singular Q"],
        )
    )  # fmt: skip
    # test_rts.py: x=[-10, 0], P=0.01 I, R=5, Q=0.001 I, zs = t + 4·randn over 40 steps
    T = min(40, max_length)
    zs = (np.arange(T) + 4.0 * rng.standard_normal(T))[:, None]
    out.append(
        System(
            "filterpy test_rts", np.array([[1.0, 1.0], [0.0, 1.0]]), np.array([[1.0, 0.0]]),
            0.001 * np.eye(2), 5.0 * np.eye(1), np.array([-10.0, 0.0]), 0.01 * np.eye(2), zs,
            tags=["filterpy"],
        )
    )  # fmt: skip
    # A 2-D constant-velocity tracker over max_length steps (the model on which an
    # unsymmetrised P - K S Kᵀ update blew up): state (x, vx, y, vy), position measured.
    T = max_length
    dt = 0.1
    F1 = np.array([[1.0, dt], [0.0, 1.0]])
    F = np.kron(np.eye(2), F1)
    Q = np.kron(np.eye(2), Q_discrete_white_noise(2, dt, 0.1))
    H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    t = np.arange(T) * dt
    zs = np.stack([np.cos(0.3 * t), np.sin(0.2 * t)], 1) * 10 + rng.standard_normal((T, 2))
    out.append(
        System(
            "2-D constant-velocity tracker", F, H, Q, np.eye(2), np.zeros(4), 100 * np.eye(4), zs,
            tags=["filterpy", "singular Q"],
        )
    )  # fmt: skip
    return out


def _rel(ours: np.ndarray, theirs: np.ndarray) -> float:
    """max |ours - theirs| / (1 + |theirs|), ignoring entries that are NaN in both."""
    ours, theirs = np.asarray(ours, dtype=np.float64), np.asarray(theirs, dtype=np.float64)
    both_nan = np.isnan(ours) & np.isnan(theirs)
    err = np.abs(ours - theirs) / (1.0 + np.abs(theirs))
    err = np.where(both_nan, 0.0, err)
    return float(np.nanmax(err, initial=0.0)) if not np.isnan(err).any() else float("inf")


def _at(a: np.ndarray, t: int, time_varying: bool) -> np.ndarray:
    return a[t] if time_varying else a


def run_filterpy(s: System, smoother: bool = True) -> dict[str, np.ndarray]:
    """filterpy's KalmanFilter: the predict/update loop, batch_filter and rts_smoother."""
    from filterpy.kalman import KalmanFilter

    n, m, T = s.x0.shape[0], s.zs.shape[1], s.T
    tv = s.F.ndim == 3
    k = 0 if s.B is None else s.B.shape[-1]
    kf = KalmanFilter(dim_x=n, dim_z=m, dim_u=k)
    kf.x, kf.P = s.x0[:, None].copy(), s.P0.copy()
    out = {key: [] for key in ("x_prior", "P_prior", "x", "P", "log_likelihoods")}
    for t in range(T):
        kf.F, kf.Q = _at(s.F, t, tv), _at(s.Q, t, tv)
        kf.H, kf.R = _at(s.H, t, tv), _at(s.R, t, tv)
        if s.B is not None:
            kf.B = _at(s.B, t, tv)
            kf.predict(u=s.us[t][:, None])
        else:
            kf.predict()
        out["x_prior"].append(kf.x[:, 0].copy())
        out["P_prior"].append(kf.P.copy())
        z = s.zs[t]
        if np.isnan(z).any():
            kf.update(None)
            out["log_likelihoods"].append(0.0)
        else:
            kf.update(z[:, None])
            out["log_likelihoods"].append(float(kf.log_likelihood))
        out["x"].append(kf.x[:, 0].copy())
        out["P"].append(kf.P.copy())
    res = {key: np.array(v) for key, v in out.items()}
    # batch_filter, from the same prior (filterpy 2.0 wants measurements shaped (m, 1)).
    kf2 = KalmanFilter(dim_x=n, dim_z=m, dim_u=k)
    kf2.x, kf2.P = s.x0[:, None].copy(), s.P0.copy()
    zl = [None if np.isnan(z).any() else z[:, None] for z in s.zs]
    seq = (lambda a: list(a)) if tv else (lambda a: [a] * T)
    kw: dict[str, Any] = {"Fs": seq(s.F), "Qs": seq(s.Q), "Hs": seq(s.H), "Rs": seq(s.R)}
    if s.B is not None:
        kw |= {"Bs": seq(s.B), "us": [u[:, None] for u in s.us]}
    means, covs, _, _ = kf2.batch_filter(zl, **kw)
    res["batch_x"], res["batch_P"] = means[..., 0], covs
    if not smoother:  # filterpy inverts P⁻, which fails where it is singular
        return res
    if s.B is None:
        xs, Ps, _, _ = kf2.rts_smoother(means, covs, Fs=seq(s.F), Qs=seq(s.Q))
        res["smoothed_x"], res["smoothed_P"] = xs[..., 0], Ps
    else:
        res["smoothed_x"], res["smoothed_P"] = _filterpy_smoother_with_control(s)
    return res


def _filterpy_smoother_with_control(s: System) -> tuple[np.ndarray, np.ndarray]:
    """filterpy's RTS smoother for a system with control input, which it does not support.

    filterpy's ``rts_smoother`` predicts with F x alone, ignoring B u. Subtracting the
    deterministic control response c_k = F_k c_{k-1} + B_k u_k (c_0 = 0) gives the control-free
    system x'_k = x_k - c_k with observations z_k - H_k c_k, on which filterpy is exact; the
    smoothed means are then x'_k + c_k (the covariances are unchanged).
    """
    from filterpy.kalman import KalmanFilter

    n, m, T = s.x0.shape[0], s.zs.shape[1], s.T
    tv = s.F.ndim == 3
    c = np.zeros(n)
    cs = np.empty((T, n))
    for t in range(T):
        c = _at(s.F, t, tv) @ c + _at(s.B, t, tv) @ s.us[t]
        cs[t] = c
    zs = s.zs - np.einsum("tmn,tn->tm", np.broadcast_to(s.H, (T, m, n)) if not tv else s.H, cs)
    kf = KalmanFilter(dim_x=n, dim_z=m)
    kf.x, kf.P = s.x0[:, None].copy(), s.P0.copy()
    seq = (lambda a: list(a)) if tv else (lambda a: [a] * T)
    zl = [None if np.isnan(z).any() else z[:, None] for z in zs]
    means, covs, _, _ = kf.batch_filter(zl, Fs=seq(s.F), Qs=seq(s.Q), Hs=seq(s.H), Rs=seq(s.R))
    xs, Ps, _, _ = kf.rts_smoother(means, covs, Fs=seq(s.F), Qs=seq(s.Q))
    return xs[..., 0] + cs, Ps


def partial_system(s: System, rng: np.random.Generator, fraction: float = 0.2) -> System | None:
    """A copy of ``s`` with each observation entry NaN with probability ``fraction`` (m ≥ 2)."""
    m = s.zs.shape[1]
    if m < 2:
        return None
    zs = s.zs.copy()
    zs[rng.random(zs.shape) < fraction] = np.nan
    return System(f"{s.name} partial", s.F, s.H, s.Q, s.R, s.x0, s.P0, zs, s.B, s.us, s.tags)


def run_statsmodels(s: System) -> dict[str, np.ndarray] | None:
    """statsmodels' Kalman filter on ``s`` (None when statsmodels is not installed).

    Its timing differs from ours: a_{t+1} = T_t a_{t|t} + c_t, with a_0 the first predicted
    state. So T_t = F_{t+1}, c_t = B_{t+1} u_{t+1}, its state noise at t is Q_{t+1}, and it starts
    from x⁻_1 = F_1 x0 + B_1 u_1, P⁻_1 = F_1 P0 F_1ᵀ + Q_1. Its steady-state shortcut is off.
    """
    try:
        from statsmodels.tsa.statespace.kalman_filter import KalmanFilter as SMKalmanFilter
    except ImportError:
        return None
    n, m, T = s.x0.shape[0], s.zs.shape[1], s.T
    tv = s.F.ndim == 3

    def seq(a: np.ndarray, shift: int) -> np.ndarray:
        """(..., T) statsmodels layout of a constant or time-varying matrix, shifted by one."""
        if not tv:
            return a
        idx = np.minimum(np.arange(T) + shift, T - 1)
        return np.ascontiguousarray(np.moveaxis(a[idx], 0, -1))

    kf = SMKalmanFilter(k_endog=m, k_states=n, k_posdef=n)
    kf.bind(np.asfortranarray(s.zs.T))
    kf.design, kf.obs_cov = seq(s.H, 0), seq(s.R, 0)
    kf.transition, kf.state_cov, kf.selection = seq(s.F, 1), seq(s.Q, 1), np.eye(n)
    F1, Q1 = _at(s.F, 0, tv), _at(s.Q, 0, tv)
    a0 = F1 @ s.x0
    if s.B is not None:
        Bu = np.einsum("tnk,tk->tn", np.broadcast_to(s.B, (T, n, s.B.shape[-1])), s.us)
        a0 = a0 + Bu[0]
        kf.state_intercept = np.ascontiguousarray(np.concatenate([Bu[1:], Bu[-1:]]).T)
    kf.initialize_known(a0, F1 @ s.P0 @ F1.T + Q1)
    kf.tolerance = 0.0
    r = kf.filter()
    return {
        "x": r.filtered_state.T,
        "P": np.moveaxis(r.filtered_state_cov, -1, 0),
        "x_prior": r.predicted_state[:, :T].T,
        "P_prior": np.moveaxis(r.predicted_state_cov[..., :T], -1, 0),
        "log_likelihoods": r.llf_obs,
    }


def _run_ours(s: System) -> dict[str, np.ndarray]:
    r = reference.kalman_filter(s.zs, s.F, s.H, s.Q, s.R, s.x0, s.P0, s.B, s.us)
    sm = reference.rts_smoother(r, s.F)
    return {**r._asdict(), "smoothed_x": sm.x, "smoothed_P": sm.P}


def _run_torch(s: System, dtype: torch.dtype) -> dict[str, np.ndarray]:
    def t(a: np.ndarray | None) -> torch.Tensor | None:
        return None if a is None else torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)

    r = torchkf.kalman_filter(*(t(a) for a in (s.zs, s.F, s.H, s.Q, s.R, s.x0, s.P0, s.B, s.us)))
    sm = torchkf.rts_smoother(r, t(s.F))
    out = {k: v.numpy() for k, v in r._asdict().items()}
    return {**out, "smoothed_x": sm.x.numpy(), "smoothed_P": sm.P.numpy()}


def dynamic_range(s: System, ours: dict[str, np.ndarray]) -> float:
    """D = max|z| / sqrt(min eigenvalue of S): how far float32 must resolve an innovation.

    The innovation y = z - H x⁻ is a difference of numbers of size |z|; in float32 it carries an
    error of about eps32·|z|, so the normalised innovation S^(-1/2) y, and with it the NIS and the
    log-likelihood, carry one of about eps32·D. Up to D = 100 the float32 tolerance is 1e-4;
    beyond, it grows in proportion to D.
    """
    S = reference.innovation_covariance(ours["P_prior"], s.H, s.R)
    lam = float(np.linalg.eigvalsh(0.5 * (S + np.swapaxes(S, -1, -2)))[..., 0].min())
    return float(np.nanmax(np.abs(s.zs), initial=0.0)) / np.sqrt(max(lam, 1e-300))


def max_cond_S(s: System, ours: dict[str, np.ndarray]) -> float:
    """The largest condition number of the innovation covariance S_k over the sequence."""
    S = reference.innovation_covariance(ours["P_prior"], s.H, s.R)
    return float(np.linalg.cond(S).max())


_FILTER_KEYS = ("x", "P", "x_prior", "P_prior", "log_likelihoods")
_SMOOTHER_KEYS = ("smoothed_x", "smoothed_P")
_TORCH_FILTER_KEYS = (*_FILTER_KEYS, "nis", "log_likelihood")


class _Comparison:
    """One row of the report: the largest errors over its cases, against a tolerance.

    ``add(..., scale=s)`` gives a case the tolerance ``tol·s`` (used for float32, whose round-off
    grows with a system's dynamic range); the verdict is on the largest error/scale.
    """

    def __init__(self, tol: float, what: str) -> None:
        self.tol, self.what = tol, what
        self.cases = 0
        self.max_error: dict[str, float] = {}
        self.worst_case: str | None = None
        self._worst = -1.0
        self._worst_scaled = 0.0

    def add(self, case: str, errors: dict[str, float], scale: float = 1.0) -> None:
        self.cases += 1
        for k, v in errors.items():
            self.max_error[k] = max(self.max_error.get(k, 0.0), v)
        worst = max(errors.values())
        self._worst_scaled = max(self._worst_scaled, worst / scale)
        if worst > self._worst:
            self._worst, self.worst_case = worst, case

    def report(self) -> dict[str, Any]:
        worst = max(self.max_error.values(), default=0.0)
        return {
            "what": self.what, "cases": self.cases, "tolerance": self.tol,
            "max_error": self.max_error, "worst": worst, "worst_case": self.worst_case,
            "worst_over_case_tolerance": self._worst_scaled / self.tol if self.tol > 0 else None,
            # A row with no cases (say, no ill-conditioned system drawn) has nothing to fail.
            "passed": bool(self._worst_scaled <= self.tol),
        }  # fmt: skip


def _symmetric_part(a: torch.Tensor) -> torch.Tensor:
    """(a + aᵀ) / 2: gradcheck's perturbations of a covariance argument then stay symmetric."""
    return 0.5 * (a + a.mT)


def gradcheck_filter(n_cases: int = 3, seed: int = 0) -> dict[str, Any]:
    """``torch.autograd.gradcheck`` in float64 of the filter's log-likelihood and final state.

    Gradients are taken with respect to F, H, Q, R, x0 and P0 (Q, R and P0 enter through their
    symmetric part, so that the finite-difference perturbations stay symmetric).
    """
    rng = np.random.default_rng(seed)
    ok = True
    for i in range(n_cases):
        n, m, T = 2 + i % 3, 1 + i % 2, 6
        s = random_system(rng, T, 1 + i)
        n, m = s.x0.shape[0], s.zs.shape[1]
        zs = torch.as_tensor(np.nan_to_num(s.zs[:T]))
        args = [
            torch.as_tensor(a, dtype=torch.float64).clone().requires_grad_(True)
            for a in (
                s.F,
                s.H,
                s.Q + 0.1 * np.eye(n),
                s.R + 0.1 * np.eye(m),
                s.x0,
                s.P0 + np.eye(n),
            )
        ]

        def f(F, H, Q, R, x0, P0, zs=zs):
            sym = _symmetric_part
            r = torchkf.kalman_filter(zs, F, H, sym(Q), sym(R), x0, sym(P0), validate=False)
            return r.log_likelihood, r.x[..., -1, :], r.P[..., -1, :, :]

        ok &= bool(torch.autograd.gradcheck(f, tuple(args), eps=1e-6, atol=1e-5, rtol=1e-4))
    return {
        "what": "torch.autograd.gradcheck (float64) of log-likelihood, x_T, P_T",
        "cases": n_cases, "wrt": ["F", "H", "Q", "R", "x0", "P0"], "passed": ok,
    }  # fmt: skip


def run_validation(
    n_cases: int = 500,
    max_length: int = 1000,
    seed: int = 0,
    progress: bool = True,
    gradcheck_cases: int = 3,
    dkf_cases: int = 20,
    nonlinear_cases: int = 200,
) -> dict[str, Any]:
    """Run every comparison; return one JSON-ready dict (``passed`` is the overall verdict).

    ``nonlinear_cases`` random non-linear systems (lengths up to ``min(max_length, 100)``)
    follow filterpy's radar, a range-bearing tracker and a pendulum in the non-linear rows
    (:func:`run_nonlinear_validation`); 0 skips those rows."""
    if n_cases < 4:
        raise ValueError(f"n_cases: expected at least 4 (3 filterpy scenarios + 1), got {n_cases}")
    if max_length < 2:
        raise ValueError(f"max_length: expected at least 2, got {max_length}")
    if (
        isinstance(nonlinear_cases, bool)
        or not isinstance(nonlinear_cases, int)
        or nonlinear_cases < 0
    ):
        raise ValueError(f"nonlinear_cases: expected an int >= 0, got {nonlinear_cases!r}")
    rng = np.random.default_rng(seed)
    systems = filterpy_scenarios(rng, max_length)
    systems += [random_system(rng, max_length, i) for i in range(n_cases - len(systems))]
    C = _Comparison
    rows = {
        "filter_vs_filterpy": C(TOL_FILTERPY_WELL, "filter: reference vs filterpy, cond(S)<1e4"),
        "filter_vs_filterpy_ill": C(
            TOL_FILTERPY_ILL, "filter: reference vs filterpy, cond(S)>=1e4"
        ),
        "smoother_vs_filterpy": C(
            TOL_FILTERPY_WELL, "smoother: reference vs filterpy, cond(P⁻)<1e4"
        ),
        "smoother_vs_filterpy_ill": C(
            TOL_FILTERPY_ILL, "smoother: reference vs filterpy, 1e4<=cond(P⁻)<1e8"
        ),
        "torch64_vs_reference": C(TOL_TORCH64, "filter: torch float64 vs reference, cond(S)<1e4"),
        "torch64_vs_reference_ill": C(
            TOL_FILTERPY_ILL, "filter: torch float64 vs reference, cond(S)>=1e4"
        ),
        "torch64_smoother_vs_reference": C(
            TOL_TORCH64, "smoother: torch float64 vs reference, cond(P⁻)<1e4"
        ),
        "torch32_vs_reference": C(
            TOL_TORCH32, "filter: torch float32 vs reference, cond(S)<1e4, tol·max(1, D/100)"
        ),
        "torch32_smoother_vs_reference": C(
            TOL_TORCH32, "smoother: torch float32 vs reference, cond(P⁻)<1e4"
        ),
        "partial_vs_statsmodels": C(
            TOL_FILTERPY_WELL, "partially missing z: reference vs statsmodels, cond(S)<1e4"
        ),
        "partial_vs_statsmodels_ill": C(
            TOL_FILTERPY_ILL, "partially missing z: reference vs statsmodels, cond(S)>=1e4"
        ),
        "torch64_partial_vs_reference": C(
            TOL_TORCH64, "partially missing z: torch float64 vs reference, cond(S)<1e4"
        ),
    }
    partial_rng = np.random.default_rng(seed + 1)
    tags: dict[str, int] = {}
    worst_cond = 0.0
    skipped_smoother = 0
    # a bar on a terminal, plain periodic lines elsewhere (kalmanbc.core.progress)
    bar = progress_bar(len(systems), "validate", unit="system", enabled=progress)
    for s in systems:
        for tag in s.tags:
            tags[tag] = tags.get(tag, 0) + 1
        ours = _run_ours(s)
        cond_S, cond_Pp = max_cond_S(s, ours), float(np.linalg.cond(ours["P_prior"]).max())
        fp = run_filterpy(s, smoother=cond_Pp < ILL_SMOOTHER_LIMIT)
        worst_cond = max(worst_cond, cond_S)
        well_S, well_Pp = cond_S < WELL_CONDITIONED, cond_Pp < WELL_CONDITIONED
        errs = {k: _rel(ours[k], fp[k]) for k in _FILTER_KEYS}
        errs |= {f"batch_filter_{k}": _rel(ours[k], fp[f"batch_{k}"]) for k in ("x", "P")}
        rows["filter_vs_filterpy" if well_S else "filter_vs_filterpy_ill"].add(s.name, errs)
        if cond_Pp < ILL_SMOOTHER_LIMIT:
            errs = {k: _rel(ours[k], fp[k]) for k in _SMOOTHER_KEYS}
            rows["smoother_vs_filterpy" if well_Pp else "smoother_vs_filterpy_ill"].add(
                s.name, errs
            )
        else:
            skipped_smoother += 1
        tor = _run_torch(s, torch.float64)
        rows["torch64_vs_reference" if well_S else "torch64_vs_reference_ill"].add(
            s.name, {k: _rel(tor[k], ours[k]) for k in _TORCH_FILTER_KEYS}
        )
        if well_Pp:
            errs = {k: _rel(tor[k], ours[k]) for k in _SMOOTHER_KEYS}
            rows["torch64_smoother_vs_reference"].add(s.name, errs)
        if well_S:
            tor = _run_torch(s, torch.float32)
            errs = {k: _rel(tor[k], ours[k]) for k in _TORCH_FILTER_KEYS}
            rows["torch32_vs_reference"].add(s.name, errs, max(1.0, dynamic_range(s, ours) / 100))
            if well_Pp:
                errs = {k: _rel(tor[k], ours[k]) for k in _SMOOTHER_KEYS}
                rows["torch32_smoother_vs_reference"].add(s.name, errs)
        sp = partial_system(s, partial_rng)
        if sp is not None:
            ours = _run_ours(sp)
            well_S = max_cond_S(sp, ours) < WELL_CONDITIONED
            sm = run_statsmodels(sp)
            if sm is not None:
                rows["partial_vs_statsmodels" if well_S else "partial_vs_statsmodels_ill"].add(
                    sp.name, {k: _rel(ours[k], sm[k]) for k in _FILTER_KEYS}
                )
            if well_S:
                tor = _run_torch(sp, torch.float64)
                rows["torch64_partial_vs_reference"].add(
                    sp.name, {k: _rel(tor[k], ours[k]) for k in _TORCH_FILTER_KEYS}
                )
        bar.update(1)
    bar.close()
    comparisons = {name: c.report() for name, c in rows.items()}
    comparisons["gradcheck"] = gradcheck_filter(gradcheck_cases, seed)
    if dkf_cases > 0:
        comparisons["dkf_vs_reference"] = _dkf_row(dkf_cases, seed)
    nl = None
    if nonlinear_cases > 0:
        nl = run_nonlinear_validation(nonlinear_cases, max_length, seed, systems, progress)
        comparisons |= nl.pop("comparisons")
    return {
        "cases": len(systems),
        "seed": seed,
        "max_length": max_length,
        "tags": tags,
        "max_cond_S": worst_cond,
        "smoother_skipped_cond_over_1e8": skipped_smoother,
        "nonlinear": nl,
        "comparisons": comparisons,
        "passed": all(c["passed"] for c in comparisons.values()),
    }


def _dkf_row(n_cases: int, seed: int) -> dict[str, Any]:
    """The DKF with its vector field zeroed against the reference filter and filterpy."""
    from kalmanbc.policies._regression import dkf_regression_check

    r = dkf_regression_check(n_cases=n_cases, seed=seed)
    errs = {k.removeprefix("max_err_"): float(v) for k, v in r.items() if k.startswith("max_err_")}
    return {
        "what": "DKF (zeroed ODE field) vs reference and filterpy",
        "cases": int(r["cases"]),
        "tolerance": float(r["tolerance"]),
        "max_error": errs,
        "worst": max(errs.values()),
        "worst_case": None,
        "passed": bool(r["passed"]),
    }


def format_table(report: dict[str, Any]) -> str:
    """A plain-text table of :func:`run_validation`'s report."""
    lines = [
        f"kalmanbc validate: {report['cases']} systems (seed {report['seed']}, lengths up to "
        f"{report['max_length']}; largest cond(S) {report['max_cond_S']:.3g})",
        "tags: " + ", ".join(f"{k} {v}" for k, v in sorted(report["tags"].items())),
    ]
    nl = report.get("nonlinear")
    if nl:
        lines.append(
            f"non-linear: {nl['cases']} systems; tags: "
            + ", ".join(f"{k} {v}" for k, v in sorted(nl["tags"].items()))
        )
    lines += [
        "",
        f"{'comparison':<70} {'cases':>5} {'max error':>10} {'tolerance':>10}  result",
    ]
    for c in report["comparisons"].values():
        worst = c.get("worst")
        err = "-" if worst is None else f"{worst:.2e}" if c["cases"] else "no cases"
        tol = "-" if c.get("tolerance") is None else f"{c['tolerance']:.0e}"
        lines.append(
            f"{c['what'][:70]:<70} {c['cases']:>5} {err:>10} {tol:>10}  "
            + ("pass" if c["passed"] else "FAIL")
        )
        for k, v in c.get("max_error", {}).items():
            lines.append(f"    {k:<66} {'':>5} {v:>10.2e}")
    lines.append("")
    lines.append("PASSED" if report["passed"] else "FAILED")
    return "\n".join(lines)


# ------------------------------------------------------------------------ non-linear filters
#
# The non-linear filters (kalmanbc.filters.nonlinear and its torch twin) against filterpy's
# ExtendedKalmanFilter, UnscentedKalmanFilter (Merwe and Julier points), CubatureKalmanFilter
# and the unscented RTS smoother, on filterpy's radar example, a pendulum and random non-linear
# systems; the torch twin against the reference; linear f and h against the linear filter.

TOL_NONLINEAR = 1e-10  # reference vs filterpy, float64
TOL_LINEAR_EQUAL = 1e-12  # a linear f and h through the EKF, UKF and CKF vs the linear filter
TOL_FINITE_DIFFERENCE = 1e-6  # the EKF with finite-difference Jacobians vs analytic ones
NONLINEAR_MAX_LENGTH = 100


def _ops(x: Any) -> tuple[Any, Callable[[np.ndarray], Any]]:
    """(numpy or torch, a converter of constants to x's kind): the models below run on both."""
    if isinstance(x, torch.Tensor):
        return torch, lambda a: torch.as_tensor(a, dtype=x.dtype, device=x.device)
    return np, np.asarray


class RadarModel:
    """filterpy's test_ukf.py ``test_radar``: x = (position, velocity, altitude), a constant
    velocity f = A x with dt = 0.05, and the slant range h = sqrt(x_0² + x_2²)."""

    n, m, dt = 3, 1, 0.05

    def __init__(self) -> None:
        self.A = np.eye(3) + self.dt * np.array([[0.0, 1, 0], [0, 0, 0], [0, 0, 0]])

    def f(self, x, u=None):
        _, c = _ops(x)
        return x @ c(self.A).mT if isinstance(x, torch.Tensor) else x @ self.A.T

    def F_jac(self, x, u=None):
        lib, c = _ops(x)
        return lib.broadcast_to(c(self.A), (*x.shape[:-1], 3, 3))

    def h(self, x):
        lib, _ = _ops(x)
        return lib.sqrt(x[..., 0:1] ** 2 + x[..., 2:3] ** 2)

    def H_jac(self, x):
        lib, _ = _ops(x)
        r = lib.sqrt(x[..., 0] ** 2 + x[..., 2] ** 2)
        row = lib.stack([x[..., 0] / r, 0.0 * r, x[..., 2] / r], -1)
        return row[..., None, :]


class RangeBearingModel:
    """A radar at the origin tracking x = (px, vx, py, vy) at constant velocity (dt = 0.1)
    by range and bearing: h = (sqrt(px² + py²), atan2(py, px))."""

    n, m, dt = 4, 2, 0.1

    def __init__(self) -> None:
        F1 = np.array([[1.0, self.dt], [0.0, 1.0]])
        self.A = np.kron(np.eye(2), F1)

    f = RadarModel.f

    def F_jac(self, x, u=None):
        lib, c = _ops(x)
        return lib.broadcast_to(c(self.A), (*x.shape[:-1], 4, 4))

    def h(self, x):
        lib, _ = _ops(x)
        px, py = x[..., 0], x[..., 2]
        atan2 = torch.atan2 if lib is torch else np.arctan2
        return lib.stack([lib.sqrt(px**2 + py**2), atan2(py, px)], -1)

    def H_jac(self, x):
        lib, _ = _ops(x)
        px, py = x[..., 0], x[..., 2]
        r2 = px**2 + py**2
        r = lib.sqrt(r2)
        z = 0.0 * r
        return lib.stack(
            [lib.stack([px / r, z, py / r, z], -1), lib.stack([-py / r2, z, px / r2, z], -1)], -2
        )


class PendulumModel:
    """The pendulum of Särkkä's *Bayesian Filtering and Smoothing* (example 3.7):
    x = (θ, ω), f = (θ + ω dt, ω - g sin(θ) dt) with dt = 0.01, z = sin θ."""

    n, m, dt, g = 2, 1, 0.01, 9.81

    def f(self, x, u=None):
        lib, _ = _ops(x)
        th, om = x[..., 0], x[..., 1]
        return lib.stack([th + om * self.dt, om - self.g * lib.sin(th) * self.dt], -1)

    def F_jac(self, x, u=None):
        lib, _ = _ops(x)
        th = x[..., 0]
        one, zero = 1.0 + 0.0 * th, 0.0 * th
        return lib.stack(
            [
                lib.stack([one, zero + self.dt], -1),
                lib.stack([-self.g * lib.cos(th) * self.dt, one], -1),
            ],
            -2,
        )

    def h(self, x):
        lib, _ = _ops(x)
        return lib.sin(x[..., 0:1])

    def H_jac(self, x):
        lib, _ = _ops(x)
        return lib.stack([lib.cos(x[..., 0]), 0.0 * x[..., 0]], -1)[..., None, :]


class RandomModel:
    """f(x, u) = A x + a ⊙ sin(B x) (+ G u),  h(x) = C x + c ⊙ tanh(D x), with Jacobians
    A + diag(a ⊙ cos(B x)) B and C + diag(c ⊙ (1 - tanh²(D x))) D."""

    def __init__(self, A, a, B, C, c, D, G=None) -> None:
        self.A, self.a, self.B, self.C, self.c, self.D, self.G = A, a, B, C, c, D, G
        self.n, self.m = A.shape[0], C.shape[0]

    def f(self, x, u=None):
        lib, c = _ops(x)
        out = x @ c(self.A).T + c(self.a) * lib.sin(x @ c(self.B).T)
        return out if u is None else out + u @ c(self.G).T

    def F_jac(self, x, u=None):
        lib, c = _ops(x)
        return c(self.A) + (c(self.a) * lib.cos(x @ c(self.B).T))[..., :, None] * c(self.B)

    def h(self, x):
        lib, c = _ops(x)
        return x @ c(self.C).T + c(self.c) * lib.tanh(x @ c(self.D).T)

    def H_jac(self, x):
        lib, c = _ops(x)
        t = lib.tanh(x @ c(self.D).T)
        return c(self.C) + (c(self.c) * (1.0 - t * t))[..., :, None] * c(self.D)


@dataclass
class NonlinearSystem:
    """One non-linear test system with its observations; Q and R constant or per step."""

    name: str
    model: Any  # f, h, F_jac, H_jac on numpy arrays and torch tensors
    Q: np.ndarray
    R: np.ndarray
    x0: np.ndarray
    P0: np.ndarray
    zs: np.ndarray  # (T, m), NaN where missing
    us: np.ndarray | None = None
    merwe: tuple[float, float, float] = (0.5, 2.0, 0.0)  # alpha, beta, kappa
    julier_kappa: float = 0.0
    tags: list[str] = field(default_factory=list)

    @property
    def T(self) -> int:
        return self.zs.shape[0]


def _simulate(model, Q, R, x0, P0, us, T, rng) -> np.ndarray:
    """Observations of the model itself, from a state drawn from the prior."""
    n = x0.shape[0]
    x = x0 + np.linalg.cholesky(P0) @ rng.standard_normal(n)
    zs = []
    for t in range(T):
        u = None if us is None else us[t]
        Qt, Rt = (Q[t] if Q.ndim == 3 else Q), (R[t] if R.ndim == 3 else R)
        x = model.f(x, u) + rng.multivariate_normal(np.zeros(n), Qt, method="eigh")
        zs.append(model.h(x) + rng.multivariate_normal(np.zeros(Rt.shape[0]), Rt, method="eigh"))
    return np.array(zs)


def nonlinear_scenarios(rng: np.random.Generator, max_length: int) -> list[NonlinearSystem]:
    """filterpy's radar (test_ukf.py's ``test_radar``, its simulation with its seed), a
    range-bearing tracker and the pendulum."""
    out = []
    # test_radar: RadarSim(dt) after random.seed(200): velocity 100 + 5 randn, altitude
    # 1000 + 10 randn, range noise x·0.05 randn; Q = 0.01 I, R = 10, x = (0, 90, 1100), P = 100 I.
    T = min(401, max_length)
    legacy = np.random.RandomState(200)
    pos, zs = 0.0, []
    for _ in range(T):
        vel = 100 + 5 * legacy.randn()
        alt = 1000 + 10 * legacy.randn()
        pos += vel * RadarModel.dt
        zs.append((pos**2 + alt**2) ** 0.5 + pos * 0.05 * legacy.randn())
    out.append(
        NonlinearSystem(
            "filterpy test_ukf radar", RadarModel(), 0.01 * np.eye(3), 10.0 * np.eye(1),
            np.array([0.0, 90.0, 1100.0]), 100.0 * np.eye(3), np.array(zs)[:, None],
            merwe=(0.1, 2.0, 0.0), julier_kappa=0.0, tags=["filterpy"],
        )
    )  # fmt: skip
    from filterpy.common import Q_discrete_white_noise

    m = RangeBearingModel()
    Q = np.kron(np.eye(2), Q_discrete_white_noise(2, m.dt, 0.1)) + 1e-6 * np.eye(4)
    R = np.diag([0.5**2, 0.01**2])
    x0, P0 = np.array([50.0, 5.0, 30.0, -2.0]), np.diag([4.0, 1.0, 4.0, 1.0])
    T = min(200, max_length)
    zs = _simulate(m, Q, R, x0, P0, None, T, rng)
    out.append(
        NonlinearSystem(
            "range-bearing tracker", m, Q, R, x0, P0, zs, merwe=(0.3, 2.0, 0.0),
            julier_kappa=1.0, tags=["filterpy-style"],
        )
    )  # fmt: skip
    p = PendulumModel()
    q = 0.1
    Q = q * np.array([[p.dt**3 / 3, p.dt**2 / 2], [p.dt**2 / 2, p.dt]])
    T = min(500, max_length)
    x0, P0 = np.array([1.5, 0.0]), 0.1 * np.eye(2)
    zs = _simulate(p, Q, 0.1 * np.eye(1), x0, P0, None, T, rng)
    out.append(
        NonlinearSystem(
            "pendulum", p, Q, 0.1 * np.eye(1), x0, P0, zs, merwe=(1.0, 2.0, 1.0),
            julier_kappa=1.0, tags=["pendulum"],
        )
    )  # fmt: skip
    return out


def random_nonlinear_system(
    rng: np.random.Generator, max_length: int, index: int
) -> NonlinearSystem:
    """A random non-linear system (:class:`RandomModel`): n from 1 to 5, m from 1 to n + 1
    (at most 4), control, per-step Q and R, and missing steps drawn from ``rng``."""
    n = int(rng.integers(1, 6))
    m = int(rng.integers(1, min(n + 1, 4) + 1))
    T = int(np.exp(rng.uniform(np.log(5), np.log(max(max_length, 6)))))
    tags = []
    A = _transition(rng, n)
    a = rng.uniform(-0.5, 0.5, n)
    B = rng.standard_normal((n, n)) / np.sqrt(n)
    C = rng.standard_normal((m, n))
    c = rng.uniform(-1.0, 1.0, m)
    D = rng.standard_normal((m, n)) / np.sqrt(n)
    G = us = None
    if rng.random() < 0.3:
        tags.append("control")
        k = int(rng.integers(1, 3))
        G = rng.standard_normal((n, k))
        us = rng.standard_normal((T, k))
    scale_q, scale_r = 10 ** rng.uniform(-3, -1), 10 ** rng.uniform(-2, 0)
    if rng.random() < 0.2:
        tags.append("time-varying Q, R")
        Q = np.stack([scale_q * _spd(rng, n, 10.0) for _ in range(T)])
        R = np.stack([scale_r * _spd(rng, m, 100.0) for _ in range(T)])
    else:
        Q, R = scale_q * _spd(rng, n, 10.0), scale_r * _spd(rng, m, 100.0)
    x0, P0 = rng.standard_normal(n), _spd(rng, n, 10.0)
    model = RandomModel(A, a, B, C, c, D, G)
    zs = _simulate(model, Q, R, x0, P0, us, T, rng)
    if rng.random() < 0.3:
        tags.append("missing")
        zs[rng.random(T) < 0.1] = np.nan
    merwe = (float(rng.uniform(0.2, 1.0)), 2.0, float(rng.choice([0.0, 3.0 - n])))
    return NonlinearSystem(
        f"nonlinear-{index}", model, Q, R, x0, P0, zs, us, merwe,
        float(rng.choice([0.0, 1.0, 2.0])), tags,
    )  # fmt: skip


def _step_args(s: NonlinearSystem, t: int) -> tuple[np.ndarray, np.ndarray, Any]:
    Q = s.Q[t] if s.Q.ndim == 3 else s.Q
    R = s.R[t] if s.R.ndim == 3 else s.R
    return Q, R, None if s.us is None else s.us[t]


def _filterpy_ekf(s: NonlinearSystem) -> dict[str, np.ndarray]:
    """filterpy's ExtendedKalmanFilter, predicting with f (its ``predict_x``, overridden as its
    documentation suggests) and the Jacobian F at the current estimate."""
    from filterpy.kalman import ExtendedKalmanFilter

    md, n, m = s.model, s.x0.shape[0], s.zs.shape[1]
    kf = ExtendedKalmanFilter(dim_x=n, dim_z=m)
    kf.x, kf.P = s.x0[:, None].copy(), s.P0.copy()

    def predict_x(u=None):
        kf.x = md.f(kf.x[:, 0], u)[:, None]

    kf.predict_x = predict_x
    out = {k: [] for k in ("x_prior", "P_prior", "x", "P", "log_likelihoods", "nis")}
    for t in range(s.T):
        Q, R, u = _step_args(s, t)
        kf.F, kf.Q = md.F_jac(kf.x[:, 0], u), Q
        kf.predict(u=u)
        out["x_prior"].append(kf.x[:, 0].copy())
        out["P_prior"].append(kf.P.copy())
        z = s.zs[t]
        HJ = lambda x: md.H_jac(x[:, 0])  # noqa: E731
        Hx = lambda x: md.h(x[:, 0])[:, None]  # noqa: E731
        if np.isnan(z).any():
            kf.update(None, HJ, Hx)
            out["log_likelihoods"].append(0.0)
            out["nis"].append(np.nan)
        else:
            kf.update(z[:, None], HJ, Hx, R=R)
            out["log_likelihoods"].append(float(kf.log_likelihood))
            out["nis"].append(float(kf.mahalanobis) ** 2)
        out["x"].append(kf.x[:, 0].copy())
        out["P"].append(kf.P.copy())
    return {k: np.array(v) for k, v in out.items()}


class _FilterpyCubaturePoints:
    """filterpy's cubature points (``spherical_radial_sigmas``, weights 1/(2n)) in the form of
    its sigma-point classes, for its UnscentedKalmanFilter: the CKF with the update's points
    drawn from (x⁻, P⁻)."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.Wm = self.Wc = np.full(2 * n, 0.5 / n)

    def num_sigmas(self) -> int:
        return 2 * self.n

    def sigma_points(self, x: np.ndarray, P: np.ndarray) -> np.ndarray:
        from filterpy.kalman.CubatureKalmanFilter import spherical_radial_sigmas

        return spherical_radial_sigmas(np.asarray(x, dtype=float), np.atleast_2d(P))


@contextlib.contextmanager
def _filterpy_ckf_moments_by_unscented_transform() -> Iterator[None]:
    """filterpy's CubatureKalmanFilter forms its moments as Σ X Xᵀ / 2n - x̄ x̄ᵀ
    (``ckf_transform``), whose round-off is about eps·|x̄|² (absolute): 7.8e-9 on the radar,
    where |x̄| is 2,000. Within this context it uses filterpy's own ``unscented_transform``
    (deviations from the mean, the formula of our filters) with the same weights 1/(2n), so
    that the comparison tests the rest of its filter (its points, its update from the
    propagated points, its gain) at full precision."""
    import sys

    from filterpy.kalman import unscented_transform

    mod = sys.modules["filterpy.kalman.CubatureKalmanFilter"]

    def moments(Xs: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = np.full(Xs.shape[0], 1.0 / Xs.shape[0])
        x, P = unscented_transform(Xs, w, w, Q)
        return x[:, None], P

    original = mod.ckf_transform
    mod.ckf_transform = moments
    try:
        yield
    finally:
        mod.ckf_transform = original


def _filterpy_sigma(s: NonlinearSystem, kind: str) -> dict[str, np.ndarray]:
    """filterpy's UnscentedKalmanFilter (``kind`` "merwe" or "julier", with its RTS smoother
    where Q is constant and there is no control; "cubature": with cubature points) or its
    CubatureKalmanFilter ("ckf")."""
    from filterpy import kalman as fk

    md, n, m = s.model, s.x0.shape[0], s.zs.shape[1]
    hx = lambda x: md.h(x)  # noqa: E731
    if kind == "ckf":
        kf = fk.CubatureKalmanFilter(n, m, 1.0, hx=hx, fx=lambda x, dt, u=None: md.f(x, u))
    else:
        pts = {
            "merwe": lambda: fk.MerweScaledSigmaPoints(n, *s.merwe),
            "julier": lambda: fk.JulierSigmaPoints(n, s.julier_kappa),
            "cubature": lambda: _FilterpyCubaturePoints(n),
        }[kind]()
        kf = fk.UnscentedKalmanFilter(n, m, 1.0, hx, lambda x, dt, u=None: md.f(x, u), pts)
    kf.x, kf.P = s.x0.copy(), s.P0.copy()
    out = {k: [] for k in ("x_prior", "P_prior", "x", "P", "log_likelihoods", "nis")}
    for t in range(s.T):
        Q, R, u = _step_args(s, t)
        kf.Q = Q
        if kind == "ckf":
            kf.predict(fx_args=() if u is None else (u,))
        else:
            kf.predict(**({} if u is None else {"u": u}))
        out["x_prior"].append(np.ravel(kf.x).copy())
        out["P_prior"].append(kf.P.copy())
        z = s.zs[t]
        if np.isnan(z).any():
            kf.update(None)
            out["log_likelihoods"].append(0.0)
            out["nis"].append(np.nan)
        else:
            # the cubature filter's column mean needs a column z (a flat one would broadcast)
            kf.update(z[:, None] if kind == "ckf" else z, R=R)
            out["log_likelihoods"].append(float(kf.log_likelihood))
            out["nis"].append(float(kf.mahalanobis) ** 2)
        out["x"].append(np.ravel(kf.x).copy())
        out["P"].append(kf.P.copy())
    res = {k: np.array(v) for k, v in out.items()}
    if kind in ("merwe", "julier") and s.us is None and s.Q.ndim == 2:
        xs, Ps, _ = kf.rts_smoother(res["x"], res["P"])
        res["smoothed_x"], res["smoothed_P"] = xs, Ps
    return res


def _points(s: NonlinearSystem, kind: str):
    n = s.x0.shape[0]
    if kind == "merwe":
        return nonlinear.MerweScaledSigmaPoints(n, *s.merwe)
    if kind == "julier":
        return nonlinear.JulierSigmaPoints(n, s.julier_kappa)
    return nonlinear.CubatureSigmaPoints(n)  # "ckf" (as filterpy's) and "ckf_redraw"


def _run_nonlinear(s: NonlinearSystem, kind: str, lib: Any = None, dtype=None) -> dict:
    """One of our filters ("ekf", "ekf_fd", "ekf_autodiff" (torch), "merwe", "julier", "ckf",
    "ckf_redraw") on ``s``, with its
    smoother; ``lib`` None for the numpy reference, else ``torchkf.nonlinear`` in ``dtype``."""
    md = s.model
    if lib is None:
        args = (s.zs, md.f, md.h, s.Q, s.R, s.x0, s.P0)
        us, Q = s.us, s.Q
        mod = nonlinear
    else:

        def t(a):
            return None if a is None else torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)

        args = (t(s.zs), md.f, md.h, t(s.Q), t(s.R), t(s.x0), t(s.P0))
        us, Q = t(s.us), t(s.Q)
        mod = lib
    if kind in ("ekf", "ekf_fd", "ekf_autodiff"):
        if kind == "ekf":
            r = mod.extended_kalman_filter(*args, md.F_jac, md.H_jac, us=us)
        elif kind == "ekf_fd":
            r = mod.extended_kalman_filter(*args, us=us, jacobian="finite-difference")
        else:
            r = mod.extended_kalman_filter(*args, us=us)
        sm = mod.extended_rts_smoother(r)
    else:
        pts = _points(s, kind)
        redraw = kind != "ckf"  # filterpy's cubature filter reuses the propagated points
        r = mod.unscented_kalman_filter(*args, pts, us=us, redraw=redraw)
        sm = mod.unscented_rts_smoother(r, md.f, Q, pts, us=us)
    out = {k: v for k, v in r._asdict().items() if k != "F"}  # (H: the EKF's, for cond(S))
    out |= {"smoothed_x": sm.x, "smoothed_P": sm.P}
    return {k: (v.detach().numpy() if isinstance(v, torch.Tensor) else v) for k, v in out.items()}


_FILTERPY_ROWS = (
    ("ekf", "ekf_vs_filterpy"),
    ("merwe", "ukf_merwe_vs_filterpy"),
    ("julier", "ukf_julier_vs_filterpy"),
    ("ckf", "ckf_vs_filterpy"),
    ("ckf_redraw", "ckf_redraw_vs_filterpy"),
)
_NL_KEYS = ("x_prior", "P_prior", "x", "P", "log_likelihoods", "nis")


def _linear_as_nonlinear(s: System) -> dict[str, float] | None:
    """A linear system's f = F x + B u and h = H x through the EKF, the UKF (Merwe α = 1,
    Julier κ = 1) and the CKF, against the linear filter: the largest error of each. Constant
    matrices, positive definite P0 and Q (the sigma points need a Cholesky factor of P)."""
    if s.F.ndim != 2 or min(np.linalg.eigvalsh(s.P0)[0], np.linalg.eigvalsh(s.Q)[0]) <= 1e-10:
        return None
    F, H, B = s.F, s.H, s.B
    n = F.shape[0]

    def f(x, u=None):
        return x @ F.T if u is None else x @ F.T + u @ B.T

    def h(x):
        return x @ H.T

    lin = reference.kalman_filter(s.zs, F, H, s.Q, s.R, s.x0, s.P0, B, s.us)
    ref = {k: getattr(lin, k) for k in _NL_KEYS}
    args = (s.zs, f, h, s.Q, s.R, s.x0, s.P0)
    Fj = lambda x, u=None: np.broadcast_to(F, (*x.shape[:-1], *F.shape))  # noqa: E731
    Hj = lambda x: np.broadcast_to(H, (*x.shape[:-1], *H.shape))  # noqa: E731
    runs = {
        "ekf": nonlinear.extended_kalman_filter(*args, Fj, Hj, us=s.us),
        "ukf_merwe": nonlinear.unscented_kalman_filter(
            *args, nonlinear.MerweScaledSigmaPoints(n, 1.0, 2.0, 0.0), us=s.us
        ),
        "ukf_julier": nonlinear.unscented_kalman_filter(
            *args, nonlinear.JulierSigmaPoints(n, 1.0), us=s.us
        ),
        "ckf": nonlinear.cubature_kalman_filter(*args, us=s.us),
    }
    return {name: max(_rel(getattr(r, k), ref[k]) for k in _NL_KEYS) for name, r in runs.items()}


def gradcheck_nonlinear(seed: int = 0) -> dict[str, Any]:
    """``torch.autograd.gradcheck`` (float64) of the torch EKF (Jacobians by torch.func) and
    UKF: log-likelihood, x_T and P_T with respect to zs, Q, R, x0, P0 and the parameters of
    an ``nn.Module`` f."""
    from kalmanbc.filters.torchkf import nonlinear as tnl

    rng = np.random.default_rng(seed)
    n, m, T = 2, 2, 5
    md = random_nonlinear_system(rng, 8, 0)
    while md.x0.shape[0] != n or md.zs.shape[1] != m:
        md = random_nonlinear_system(rng, 8, 0)
    zs = torch.as_tensor(np.nan_to_num(md.zs[:T]))
    Q = torch.as_tensor((md.Q if md.Q.ndim == 2 else md.Q[0]) + 0.1 * np.eye(n))
    R = torch.as_tensor((md.R if md.R.ndim == 2 else md.R[0]) + 0.1 * np.eye(m))
    x0, P0 = torch.as_tensor(md.x0), torch.as_tensor(md.P0 + np.eye(n))
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(n, 4), torch.nn.Tanh(), torch.nn.Linear(4, n))
    net = net.double()
    params = list(net.parameters())
    inputs = tuple(a.clone().requires_grad_(True) for a in (zs, Q, R, x0, P0, *params))
    ok = True
    points = nonlinear.MerweScaledSigmaPoints(n, 0.5, 2.0, 0.0)
    for kind in ("ekf", "ukf"):

        def fn(zs, Q, R, x0, P0, *ps, kind=kind):
            f = lambda x: torch.func.functional_call(  # noqa: E731
                net, dict(zip([k for k, _ in net.named_parameters()], ps, strict=True)), (x,)
            )
            sym = _symmetric_part
            args = (zs, f, md.model.h, sym(Q), sym(R), x0, sym(P0))
            if kind == "ekf":
                r = tnl.extended_kalman_filter(*args, validate=False)
            else:
                r = tnl.unscented_kalman_filter(*args, points, validate=False)
            return r.log_likelihood, r.x[..., -1, :], r.P[..., -1, :, :]

        ok &= bool(torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4))
    return {
        "what": "gradcheck (float64) of the torch EKF and UKF: log-lik., x_T, P_T",
        "cases": 2, "wrt": ["zs", "Q", "R", "x0", "P0", "parameters of an nn.Module f"],
        "passed": ok,
    }  # fmt: skip


def run_nonlinear_validation(
    n_cases: int, max_length: int, seed: int, linear_systems: list[System], progress: bool
) -> dict[str, Any]:
    """The non-linear rows (module docstring): a dict with the number of systems, their tags
    and the rows' reports. torch runs with one intra-op thread here (restored after): its
    matrices are 5×5 at most, and a second thread only adds synchronisation (a 3×3 Cholesky
    factorisation took 12 ms with two threads on a loaded two-core machine, 9 µs with one)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _nonlinear_rows(n_cases, max_length, seed, linear_systems, progress)
    finally:
        torch.set_num_threads(threads)


def _nonlinear_rows(
    n_cases: int, max_length: int, seed: int, linear_systems: list[System], progress: bool
) -> dict[str, Any]:
    from kalmanbc.filters.torchkf import nonlinear as tnl

    rng = np.random.default_rng(seed + 2)
    length = min(max_length, NONLINEAR_MAX_LENGTH)
    systems = nonlinear_scenarios(rng, max_length)
    systems += [random_nonlinear_system(rng, length, i) for i in range(n_cases)]
    C = _Comparison
    rows = {
        "ekf_vs_filterpy": C(TOL_NONLINEAR, "EKF: reference vs filterpy ExtendedKalmanFilter"),
        "ukf_merwe_vs_filterpy": C(
            TOL_NONLINEAR, "UKF Merwe points: reference vs filterpy UnscentedKalmanFilter"
        ),
        "ukf_julier_vs_filterpy": C(
            TOL_NONLINEAR, "UKF Julier points: reference vs filterpy UnscentedKalmanFilter"
        ),
        "ckf_vs_filterpy": C(
            TOL_NONLINEAR, "CKF: reference vs filterpy CubatureKalmanFilter (its moments by UT)"
        ),
        "ckf_vs_filterpy_as_is": C(
            TOL_NONLINEAR,
            "CKF: reference vs filterpy CubatureKalmanFilter as is, tol·max(1, x̄²/1e4)",
        ),
        "ckf_redraw_vs_filterpy": C(
            TOL_NONLINEAR, "CKF, points redrawn: reference vs filterpy UKF with its cubature points"
        ),
        "urts_vs_filterpy": C(
            TOL_NONLINEAR, "unscented RTS smoother: reference vs filterpy (Merwe, Julier)"
        ),
        "ekf_finite_difference": C(
            TOL_FINITE_DIFFERENCE, "EKF finite-difference vs analytic Jacobians (reference)"
        ),
        "torch64_ekf_vs_reference": C(
            TOL_TORCH64, "EKF + smoother: torch float64 (torch.func Jacobians) vs reference"
        ),
        "torch64_sigma_vs_reference": C(
            TOL_TORCH64, "UKF (Merwe, Julier), CKF + smoothers: torch float64 vs reference"
        ),
        "torch32_nonlinear_vs_reference": C(
            TOL_TORCH32,
            "EKF, UKF Julier, CKF: torch float32 vs reference, tol·max(1,D/100)·(1+2ε·cond S/tol)",
        ),
        "linear_through_nonlinear": C(
            TOL_LINEAR_EQUAL, "linear f, h through EKF/UKF/CKF vs the linear filter, cond(S)<1e4"
        ),
        "linear_through_nonlinear_ill": C(
            TOL_FILTERPY_ILL, "linear f, h through EKF/UKF/CKF vs the linear filter, cond(S)>=1e4"
        ),
    }
    tags: dict[str, int] = {}
    keys = (*_NL_KEYS, *_SMOOTHER_KEYS)
    bar = progress_bar(len(systems), "validate non-linear", unit="system", enabled=progress)
    for s in systems:
        for tag in s.tags:
            tags[tag] = tags.get(tag, 0) + 1
        kinds = ("ekf", "ekf_fd", "merwe", "julier", "ckf", "ckf_redraw")
        ours = {k: _run_nonlinear(s, k) for k in kinds}
        fp = {"ekf": _filterpy_ekf(s), "ckf_as_is": _filterpy_sigma(s, "ckf")}
        fp |= {k: _filterpy_sigma(s, k) for k in ("merwe", "julier")}
        fp["ckf_redraw"] = _filterpy_sigma(s, "cubature")
        with _filterpy_ckf_moments_by_unscented_transform():
            fp["ckf"] = _filterpy_sigma(s, "ckf")
        for kind, row in _FILTERPY_ROWS:
            rows[row].add(s.name, {k: _rel(ours[kind][k], fp[kind][k]) for k in _NL_KEYS})
        errs = {k: _rel(ours["ckf"][k], fp["ckf_as_is"][k]) for k in _NL_KEYS}
        x2 = float(np.max(fp["ckf_as_is"]["x_prior"] ** 2))
        rows["ckf_vs_filterpy_as_is"].add(s.name, errs, max(1.0, x2 / 1e4))
        if "smoothed_x" in fp["merwe"]:
            errs = {
                f"{kind}_{k}": _rel(ours[kind][k], fp[kind][k])
                for kind in ("merwe", "julier")
                for k in _SMOOTHER_KEYS
            }
            rows["urts_vs_filterpy"].add(s.name, errs)
        rows["ekf_finite_difference"].add(
            s.name, {k: _rel(ours["ekf_fd"][k], ours["ekf"][k]) for k in _NL_KEYS}
        )
        tor = _run_nonlinear(s, "ekf_autodiff", tnl, torch.float64)
        errs = {k: _rel(tor[k], ours["ekf"][k]) for k in keys}
        rows["torch64_ekf_vs_reference"].add(s.name, errs)
        errs = {}
        for kind in ("merwe", "julier", "ckf", "ckf_redraw"):
            tor = _run_nonlinear(s, kind, tnl, torch.float64)
            errs |= {f"{kind}_{k}": _rel(tor[k], ours[kind][k]) for k in keys}
        rows["torch64_sigma_vs_reference"].add(s.name, errs)
        # float32: the points with positive weights (Merwe's weights grow as 1/α², and
        # float32 cannot hold their cancellation at the radar's |x| = 2,000).
        errs = {}
        for kind in ("ekf_autodiff", "julier", "ckf"):
            tor = _run_nonlinear(s, kind, tnl, torch.float32)
            ref = ours["ekf" if kind == "ekf_autodiff" else kind]
            errs |= {f"{kind}_{k}": _rel(tor[k], ref[k]) for k in _NL_KEYS}
        scale = max(1.0, _nonlinear_dynamic_range(s, ours["julier"]) / 100)
        # float32 also loses about eps·cond(S) in each solve against S (2 eps cond(S) to first
        # order): 1.3e-4 on a system of cond(S) = 1.3e3 (random 101 of seed 0)
        cond_S = _nonlinear_cond_S(s, ours["ekf"])
        scale *= 1.0 + 2 * float(np.finfo(np.float32).eps) * cond_S / TOL_TORCH32
        rows["torch32_nonlinear_vs_reference"].add(s.name, errs, scale)
        bar.update(1)
    bar.close()
    n_linear = 0
    for s in linear_systems:
        if n_linear >= n_cases:
            break
        errs = _linear_as_nonlinear(s)
        if errs is not None:
            well = max_cond_S(s, _run_ours(s)) < WELL_CONDITIONED
            rows["linear_through_nonlinear" if well else "linear_through_nonlinear_ill"].add(
                s.name, errs
            )
            n_linear += 1
    reports = {name: c.report() for name, c in rows.items()}
    reports["gradcheck_nonlinear"] = gradcheck_nonlinear(seed)
    return {"cases": len(systems), "tags": tags, "comparisons": reports}


def _nonlinear_dynamic_range(s: NonlinearSystem, ours: dict[str, np.ndarray]) -> float:
    """D, as :func:`dynamic_range`, for the observations (max|z| / sqrt(λmin(R)), R bounding S
    from below) and for the state (max|x⁻| / sqrt(λmin(P⁻))): float32 must resolve a
    deviation of size sqrt(P⁻) on numbers of size |x⁻| to form the sigma points' moments."""
    lam_r = float(np.linalg.eigvalsh(s.R)[..., 0].min())
    lam_p = float(np.linalg.eigvalsh(ours["P_prior"])[..., 0].min())
    d_z = float(np.nanmax(np.abs(s.zs), initial=0.0)) / np.sqrt(max(lam_r, 1e-300))
    d_x = float(np.abs(ours["x_prior"]).max()) / np.sqrt(max(lam_p, 1e-300))
    return max(d_z, d_x)


def _nonlinear_cond_S(s: NonlinearSystem, ekf: dict[str, np.ndarray]) -> float:
    """The largest cond(S_k) of the EKF's S_k = H_k P⁻_k H_kᵀ + R_k (with its Jacobians H_k)."""
    S = reference.innovation_covariance(ekf["P_prior"], ekf["H"], s.R)
    return float(np.linalg.cond(S).max())
