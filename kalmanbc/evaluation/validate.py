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

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from kalmanbc.core.progress import progress_bar
from kalmanbc.filters import reference, torchkf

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
) -> dict[str, Any]:
    """Run every comparison; return one JSON-ready dict (``passed`` is the overall verdict)."""
    if n_cases < 4:
        raise ValueError(f"n_cases: expected at least 4 (3 filterpy scenarios + 1), got {n_cases}")
    if max_length < 2:
        raise ValueError(f"max_length: expected at least 2, got {max_length}")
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
    return {
        "cases": len(systems),
        "seed": seed,
        "max_length": max_length,
        "tags": tags,
        "max_cond_S": worst_cond,
        "smoother_skipped_cond_over_1e8": skipped_smoother,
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
