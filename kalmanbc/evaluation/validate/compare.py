"""The comparison: the tolerances, the error measure, the conditioning and dynamic range that
split and scale the rows, one row of the report (``_Comparison``), linear f and h through the
non-linear filters, and the two gradcheck rows."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from kalmanbc.evaluation.validate.systems import (
    NonlinearSystem,
    System,
    random_nonlinear_system,
    random_system,
)
from kalmanbc.filters import nonlinear, reference, torchkf

__all__ = [
    "ILL_SMOOTHER_LIMIT",
    "SMOOTHER_KEYS",
    "TOL_FILTERPY_ILL",
    "TOL_FILTERPY_WELL",
    "TOL_FINITE_DIFFERENCE",
    "TOL_LINEAR_EQUAL",
    "TOL_NONLINEAR",
    "TOL_TORCH32",
    "TOL_TORCH64",
    "WELL_CONDITIONED",
    "dynamic_range",
    "gradcheck_filter",
    "gradcheck_nonlinear",
    "max_cond_S",
    "relative_error",
]


TOL_FILTERPY_WELL = 1e-9
TOL_FILTERPY_ILL = 1e-6
TOL_TORCH64 = 1e-10
TOL_TORCH32 = 1e-4
WELL_CONDITIONED = 1e4
# Beyond this cond(P⁻) the smoother gain G = P Fᵀ (P⁻)⁻¹ is not determined in float64.
ILL_SMOOTHER_LIMIT = 1e8


TOL_NONLINEAR = 1e-10  # reference vs filterpy, float64
TOL_LINEAR_EQUAL = 1e-12  # a linear f and h through the EKF, UKF and CKF vs the linear filter
TOL_FINITE_DIFFERENCE = 1e-6  # the EKF with finite-difference Jacobians vs analytic ones


def relative_error(ours: np.ndarray, theirs: np.ndarray) -> float:
    """max |ours - theirs| / (1 + |theirs|), ignoring entries that are NaN in both."""
    ours, theirs = np.asarray(ours, dtype=np.float64), np.asarray(theirs, dtype=np.float64)
    both_nan = np.isnan(ours) & np.isnan(theirs)
    err = np.abs(ours - theirs) / (1.0 + np.abs(theirs))
    err = np.where(both_nan, 0.0, err)
    return float(np.nanmax(err, initial=0.0)) if not np.isnan(err).any() else float("inf")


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
SMOOTHER_KEYS = ("smoothed_x", "smoothed_P")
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
    return {
        name: max(relative_error(getattr(r, k), ref[k]) for k in _NL_KEYS)
        for name, r in runs.items()
    }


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
