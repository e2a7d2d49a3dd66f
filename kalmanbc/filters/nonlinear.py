"""The numpy reference non-linear filters, in float64: extended (EKF), unscented (UKF) and
cubature (CKF) Kalman filters, and their Rauch-Tung-Striebel smoothers.

Model (one step k = 1..T; the prior x0, P0 is the state *before* the first observation)::

    x_k = f(x_{k-1}, u_k) + w_k,   w_k ~ N(0, Q_k)     (f(x) when there is no us)
    z_k = h(x_k) + v_k,            v_k ~ N(0, R_k)

The conventions are those of :mod:`kalmanbc.filters.reference`: predict, then update; S is
Cholesky-factorised and solved against, never inverted; a z_k whose entries are all NaN (or
``mask`` False) is predicted but not updated (log-likelihood 0, NIS NaN); a z_k with some NaN
entries is updated with the observed ones through the selection D = diag(o) (the linear
reference's docstring); P is symmetrised after each step.

EKF (f, h linearised at the current estimate; F and H are their Jacobians, given by the user
or, with ``jacobian="finite-difference"``, by central differences)::

    F = ∂f/∂x (x_{k-1}),  x⁻ = f(x_{k-1}),  P⁻ = F P Fᵀ + Q
    H = ∂h/∂x (x⁻),       y = z - h(x⁻)
    then the linear filter's update with this H: S = H P⁻ Hᵀ + R, K = P⁻ Hᵀ S⁻¹, x = x⁻ + K y,
    P = (I - K H) P⁻ (I - K H)ᵀ + K R Kᵀ   (``reference._gain``, the same code)

so a linear f and h give the linear filter's numbers. UKF and CKF (sigma points χ_i with
weights Wm_i, Wc_i, i = 0..N-1, from :class:`MerweScaledSigmaPoints`, :class:`JulierSigmaPoints`
or :class:`CubatureSigmaPoints`, as filterpy defines them)::

    χ = σ(x_{k-1}, P_{k-1}),  X_i = f(χ_i)
    x⁻ = Σ Wm_i X_i,  P⁻ = Σ Wc_i (X_i - x⁻)(X_i - x⁻)ᵀ + Q
    χ⁻ = σ(x⁻, P⁻)  (``redraw=True``, filterpy's UKF)   or  χ⁻ = X  (``redraw=False``, filterpy's
                                                         CubatureKalmanFilter)
    Z_i = h(χ⁻_i),  ẑ = Σ Wm_i Z_i,  y = z - ẑ
    S = Σ Wc_i (Z_i - ẑ)(Z_i - ẑ)ᵀ + R,   Pxz = Σ Wc_i (χ⁻_i - x⁻)(Z_i - ẑ)ᵀ
    K = Pxz S⁻¹,  x = x⁻ + K y
    P = P⁻ - Pxz Kᵀ - K Pxzᵀ + K S Kᵀ

The last line is the Joseph form written with Pxz and S: for a linear h, Pxz = P⁻ Hᵀ and it is
(I - K H) P⁻ (I - K H)ᵀ + K R Kᵀ term for term. It equals filterpy's P⁻ - K S Kᵀ when K is the
exact gain and, as the Joseph form does, differs from it only to second order in an error of K.

Shapes: zs (..., T, m); x0 (..., n); P0 (..., n, n); Q (n, n) or (..., T, n, n); R (m, m) or
(..., T, m, m); us (..., T, k); mask (..., T). The model functions take a batch of states:
f(x (..., n)[, u (..., k)]) -> (..., n), h(x (..., n)) -> (..., m), F_jac(x[, u]) -> (..., n, n),
H_jac(x) -> (..., m, n), acting on the last axis (``vectorized=True``, the default; a constant
Jacobian may return (n, n) or (m, n) for the whole batch); with ``vectorized=False`` they take
one vector (n,) and are called once per state (filterpy's ``fx``, ``hx``). Each is called once
on x0 before any filtering, and a wrong shape or a non-finite value is a ``ValueError`` naming
the function.

:mod:`kalmanbc.filters.torchkf.nonlinear` implements the same equations on tensors.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from kalmanbc.filters._checks import (
    check_mask,
    check_matrix_shape,
    check_model_output,
    check_nonlinear_inputs,
    check_real,
    failing_cholesky_index,
)
from kalmanbc.filters.reference import (
    SmootherResult,
    _at,
    _cholesky_S,
    _gain,
    _innovation_stats,
    _missing_pattern,
    _mT,
    _mv,
    _select,
    _solve_psd,
    _sym,
    rts_smoother,
)

JACOBIANS = ("given", "finite-difference")
#: The relative step of the central differences: eps^(1/3) balances truncation (h²) against
#: round-off (eps / h) for a smooth function.
FD_STEP = float(np.finfo(np.float64).eps) ** (1.0 / 3.0)
_UKF_S = "Σ Wc (Z - ẑ)(Z - ẑ)ᵀ + R"


class NonlinearFilterResult(NamedTuple):
    """Result of the non-linear filters; the first seven fields as in ``reference.FilterResult``
    (so :func:`kalmanbc.filters.reference.rts_smoother` reads it)."""

    x_prior: np.ndarray  # (..., T, n) predicted means x⁻_k
    P_prior: np.ndarray  # (..., T, n, n) predicted covariances P⁻_k
    x: np.ndarray  # (..., T, n) filtered means
    P: np.ndarray  # (..., T, n, n) filtered covariances
    log_likelihoods: np.ndarray  # (..., T) per-step log-likelihood, 0 where missing
    nis: np.ndarray  # (..., T) normalised innovation squared, NaN where missing
    log_likelihood: np.ndarray  # (...) sum of the per-step log-likelihoods
    F: np.ndarray | None  # (..., T, n, n) EKF: ∂f/∂x at x_{k-1}, the transition into step k
    H: np.ndarray | None  # (..., T, m, n) EKF: ∂h/∂x at x⁻_k


# ---------------------------------------------------------------------------- sigma points


def _check_dim(n: Any) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n: expected the state dimension, an int >= 1, got {n!r}")
    return int(n)


def _check_real_param(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: expected a real number, got {v!r}")
    if not math.isfinite(float(v)):
        raise ValueError(f"{name}: expected a finite number, got {v!r}")
    return float(v)


class _SigmaPoints:
    """Sigma points χ (..., N, n) of (x, P) and their weights Wm, Wc (N,).

    ``scale`` c and ``central``: the points are x (when central) and x ± the columns of the
    Cholesky factor of c P (filterpy's rows of the upper factor, the same numbers).
    """

    n: int
    Wm: np.ndarray
    Wc: np.ndarray
    scale: float
    central: bool = True
    #: the factor is chol(P)·sqrt(c) rather than chol(c P) (filterpy's cubature points)
    scale_after: bool = False

    def num_sigmas(self) -> int:
        return 2 * self.n + int(self.central)

    def sigma_points(self, x: np.ndarray, P: np.ndarray, what: str = "P") -> np.ndarray:
        """χ (..., N, n) of x (..., n), P (..., n, n): [x,] x + L_j, x - L_j (j = 1..n)."""
        try:
            if self.scale_after:
                L = np.linalg.cholesky(P) * math.sqrt(self.scale)
            else:
                L = np.linalg.cholesky(self.scale * P)
        except np.linalg.LinAlgError:
            idx = failing_cholesky_index(np.asarray(P))
            where = f" (batch index {idx})" if idx else ""
            raise ValueError(
                f"{what} is not positive definite{where}: the sigma points need its Cholesky "
                "factor (a singular P0 or Q can make it so; add a small multiple of I)"
            ) from None
        cols = _mT(L)  # row j = column j of L
        batch = np.broadcast_shapes(x.shape[:-1], cols.shape[:-2])
        xc = np.broadcast_to(x[..., None, :], (*batch, 1, self.n))
        parts = [xc + cols, xc - cols]
        if self.central:
            parts.insert(0, xc)
        return np.concatenate(parts, axis=-2)


class MerweScaledSigmaPoints(_SigmaPoints):
    """Van der Merwe's scaled sigma points, as filterpy's ``MerweScaledSigmaPoints``::

        λ = α² (n + κ) - n,   χ_0 = x,   χ_{j} = x + [√((n + λ) P)]_j,
        χ_{n+j} = x - [√((n + λ) P)]_j   (j = 1..n)
        Wm_0 = λ / (n + λ),   Wc_0 = Wm_0 + 1 - α² + β,   Wm_j = Wc_j = 1 / (2 (n + λ))

    with √ the Cholesky factor. Requires 0 < α ≤ 1, β ≥ 0 and n + κ > 0.
    """

    def __init__(self, n: int, alpha: float, beta: float, kappa: float = 0.0) -> None:
        n = _check_dim(n)
        alpha = _check_real_param("alpha", alpha)
        beta = _check_real_param("beta", beta)
        kappa = _check_real_param("kappa", kappa)
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"alpha: expected 0 < alpha <= 1, got {alpha!r}")
        if beta < 0.0:
            raise ValueError(
                f"beta: expected beta >= 0 (2 is optimal for a Gaussian), got {beta!r}"
            )
        if n + kappa <= 0.0:
            raise ValueError(f"kappa: expected n + kappa > 0, i.e. kappa > {-n}, got {kappa!r}")
        self.n, self.alpha, self.beta, self.kappa = n, alpha, beta, kappa
        lam = alpha**2 * (n + kappa) - n
        self.scale = n + lam
        c = 0.5 / (n + lam)
        self.Wm = np.full(2 * n + 1, c)
        self.Wc = np.full(2 * n + 1, c)
        self.Wm[0] = lam / (n + lam)
        self.Wc[0] = lam / (n + lam) + (1.0 - alpha**2 + beta)

    def __repr__(self) -> str:
        return (
            f"MerweScaledSigmaPoints(n={self.n}, alpha={self.alpha}, beta={self.beta}, "
            f"kappa={self.kappa})"
        )


class JulierSigmaPoints(_SigmaPoints):
    """Julier and Uhlmann's sigma points, as filterpy's ``JulierSigmaPoints``::

        χ_0 = x,   χ_j = x + [√((n + κ) P)]_j,   χ_{n+j} = x - [√((n + κ) P)]_j
        W_0 = κ / (n + κ),   W_j = 1 / (2 (n + κ)),   Wm = Wc = W

    Requires n + κ > 0 (κ = 3 - n matches the fourth moments of a Gaussian).
    """

    def __init__(self, n: int, kappa: float = 0.0) -> None:
        n = _check_dim(n)
        kappa = _check_real_param("kappa", kappa)
        if n + kappa <= 0.0:
            raise ValueError(f"kappa: expected n + kappa > 0, i.e. kappa > {-n}, got {kappa!r}")
        self.n, self.kappa = n, kappa
        self.scale = n + kappa
        self.Wm = np.full(2 * n + 1, 0.5 / (n + kappa))
        self.Wm[0] = kappa / (n + kappa)
        self.Wc = self.Wm

    def __repr__(self) -> str:
        return f"JulierSigmaPoints(n={self.n}, kappa={self.kappa})"


class CubatureSigmaPoints(_SigmaPoints):
    """The third-degree spherical-radial cubature points, as filterpy's
    ``spherical_radial_sigmas``: 2n points χ_j = x ± √n [√P]_j, Wm = Wc = 1 / (2n)."""

    central = False
    scale_after = True

    def __init__(self, n: int) -> None:
        self.n = _check_dim(n)
        self.scale = float(self.n)
        self.Wm = np.full(2 * self.n, 0.5 / self.n)
        self.Wc = self.Wm

    def __repr__(self) -> str:
        return f"CubatureSigmaPoints(n={self.n})"


def _check_points(points: Any, n: int) -> _SigmaPoints:
    if not isinstance(points, _SigmaPoints):
        raise ValueError(
            "points: expected MerweScaledSigmaPoints, JulierSigmaPoints or CubatureSigmaPoints, "
            f"got {type(points).__name__}"
        )
    if points.n != n:
        raise ValueError(f"points: expected sigma points for n={n} (from x0), got n={points.n}")
    return points


# ------------------------------------------------------------------------- model functions


class _Model:
    """A user function (f or h) and its Jacobian, on batches of states.

    ``vectorized=False`` wraps a function of one vector; every output's shape is checked on each
    call (cheap), and its finiteness, with the step in the message.
    """

    def __init__(
        self,
        name: str,
        fn: Callable[..., Any],
        dim: int,
        vectorized: bool,
        jac: Callable[..., Any] | None = None,
        jac_name: str = "",
        fd_step: float | None = None,
    ) -> None:
        if not callable(fn):
            raise ValueError(f"{name}: expected a callable, got {type(fn).__name__}")
        if jac is not None and not callable(jac):
            raise ValueError(f"{jac_name}: expected a callable or None, got {type(jac).__name__}")
        self.name, self.fn, self.dim, self.vectorized = name, fn, dim, vectorized
        self.jac, self.jac_name, self.fd_step = jac, jac_name, fd_step

    def _apply(self, fn, x: np.ndarray, u: np.ndarray | None, tail, name: str, what: str) -> Any:
        args = () if u is None else (u,)
        if self.vectorized:
            return fn(x, *args)
        batch = x.shape[:-1]
        out = np.empty((*batch, *tail))
        ub = None if u is None else np.broadcast_to(u, (*batch, u.shape[-1]))
        for idx in np.ndindex(*batch):
            o = np.asarray(fn(x[idx], *(() if ub is None else (ub[idx],))), dtype=np.float64)
            if o.size != int(np.prod(tail)):  # (a (1,) h of a scalar z is accepted as (1,))
                check_model_output(name, o, tail, f"{what}, per vector,")
            out[idx] = o.reshape(tail)
        return out

    def __call__(self, x: np.ndarray, u: np.ndarray | None = None, what: str = "") -> np.ndarray:
        out = self._apply(self.fn, x, u, (self.dim,), self.name, what or self.name)
        check_model_output(self.name, out, (*x.shape[:-1], self.dim), what or self.name)
        return np.asarray(out, dtype=np.float64)

    def jacobian(self, x: np.ndarray, u: np.ndarray | None = None, what: str = "") -> np.ndarray:
        n = x.shape[-1]
        if self.jac is not None:
            J = self._apply(self.jac, x, u, (self.dim, n), self.jac_name, what)
            want = (*x.shape[:-1], self.dim, n)
            # a constant Jacobian may be given once, (d, n), for the whole batch
            if hasattr(J, "shape") and tuple(J.shape[-2:]) == (self.dim, n):
                with contextlib.suppress(ValueError):  # not broadcastable: reported below
                    J = np.broadcast_to(np.asarray(J, dtype=np.float64), want)
            check_model_output(self.jac_name, J, want, what)
            return np.asarray(J, dtype=np.float64)
        # Central differences, a step per coordinate relative to its size: point j of the
        # 2n is x ± h_j e_j.
        h = self.fd_step * np.maximum(1.0, np.abs(x))  # (..., n)
        E = np.eye(n) * h[..., None, :]
        pts = np.concatenate([x[..., None, :] + E, x[..., None, :] - E], axis=-2)
        ub = None if u is None else u[..., None, :]
        fx = self(pts, ub, what=f"{self.name} (finite differences of {what})")
        J = _mT(fx[..., :n, :] - fx[..., n:, :]) / (2.0 * h[..., None, :])
        check_model_output(self.jac_name, J, (*x.shape[:-1], self.dim, n), what)
        return J


def _prepare(zs, Q, R, x0, P0, us, mask, validate):
    """The array arguments as float64, checked; the missing pattern; the batch shape."""
    check_real({"zs": zs, "Q": Q, "R": R, "x0": x0, "P0": P0, "us": us})
    zs, Q, R, x0, P0 = (np.asarray(a, dtype=np.float64) for a in (zs, Q, R, x0, P0))
    if us is not None:
        us = np.asarray(us, dtype=np.float64)
    if mask is not None:
        check_mask("mask", mask)
        mask = np.asarray(mask, dtype=bool)
    d = check_nonlinear_inputs(zs, Q, R, x0, P0, us, mask, values=validate)
    zs, observed, seen = _missing_pattern(zs, mask)
    x = np.broadcast_to(x0, (*d.batch, d.n))
    P = np.broadcast_to(P0, (*d.batch, d.n, d.n))
    if us is not None:
        us = np.broadcast_to(us, (*d.batch, d.T, d.k))
    return d, zs, Q, R, x, P, us, observed, seen


def _u(us: np.ndarray | None, k: int) -> np.ndarray | None:
    return None if us is None else us[..., k, :]


def _u_call(k: int, us: np.ndarray | None) -> str:
    return "" if us is None else f", us[..., {k}, :]"


def _step_pattern(observed, seen, k):
    return (
        None if observed is None else observed[..., k],
        None if seen is None else seen[..., k, :],
    )


def _finish(d, zs, observed, seen, xps, Pps, xs, Ps, ys, Ls, Fs=None, Hs=None):
    y = np.stack(ys, axis=-2)
    ll, nis = _innovation_stats(y, np.stack(Ls, axis=-3), observed, seen)
    ll = np.broadcast_to(ll, (*d.batch, d.T))
    return NonlinearFilterResult(
        x_prior=np.stack(xps, axis=-2),
        P_prior=np.stack(Pps, axis=-3),
        x=np.stack(xs, axis=-2),
        P=np.stack(Ps, axis=-3),
        log_likelihoods=ll,
        nis=np.broadcast_to(nis, (*d.batch, d.T)),
        log_likelihood=ll.sum(axis=-1),
        F=None if Fs is None else np.stack(Fs, axis=-3),
        H=None if Hs is None else np.stack(Hs, axis=-3),
    )


def _keep_unobserved(obs, x_new, P_new, x_old, P_old):
    """Where a step is not observed, its prediction stands."""
    if obs is None:
        return x_new, P_new
    return np.where(obs[..., None], x_new, x_old), np.where(obs[..., None, None], P_new, P_old)


# ------------------------------------------------------------------------------------ EKF


def extended_kalman_filter(
    zs: np.ndarray,
    f: Callable[..., Any],
    h: Callable[..., Any],
    Q: np.ndarray,
    R: np.ndarray,
    x0: np.ndarray,
    P0: np.ndarray,
    F_jac: Callable[..., Any] | None = None,
    H_jac: Callable[..., Any] | None = None,
    us: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    jacobian: str = "given",
    fd_step: float = FD_STEP,
    vectorized: bool = True,
    validate: bool = True,
) -> NonlinearFilterResult:
    """The extended Kalman filter (equations in the module docstring).

    f(x[, u]) -> (..., n) and h(x) -> (..., m) are the model; F_jac(x[, u]) -> (..., n, n) and
    H_jac(x) -> (..., m, n) their Jacobians. ``jacobian="finite-difference"`` computes a missing
    Jacobian (None) by central differences with the step ``fd_step·max(1, |x_j|)`` per
    coordinate; with ``"given"`` both are required. The result's ``F`` and ``H`` are the
    Jacobians each step used (:func:`extended_rts_smoother` reads ``F``).
    """
    if jacobian not in JACOBIANS:
        raise ValueError(f"jacobian: expected one of {JACOBIANS}, got {jacobian!r}")
    if jacobian == "given":
        for name, jac in (("F_jac", F_jac), ("H_jac", H_jac)):
            if jac is None:
                raise ValueError(
                    f"{name}: expected the Jacobian as a callable (or jacobian="
                    "'finite-difference' to compute it), got None"
                )
    if not (isinstance(fd_step, (int, float)) and 0.0 < fd_step < 1.0):
        raise ValueError(f"fd_step: expected 0 < fd_step < 1, got {fd_step!r}")
    d, zs, Q, R, x, P, us, observed, seen = _prepare(zs, Q, R, x0, P0, us, mask, validate)
    fm = _Model("f", f, d.n, vectorized, F_jac, "F_jac", fd_step)
    hm = _Model("h", h, d.m, vectorized, H_jac, "H_jac", fd_step)
    # One call of each function on x0 before any filtering: a wrong shape or a non-finite value
    # is reported naming the function rather than as a broadcasting error several steps in.
    call = f"(x0{_u_call(0, us)})"
    fm.jacobian(x, _u(us, 0), what=f"F_jac{call}")
    fm(x, _u(us, 0), what=f"f{call}")
    hm.jacobian(x, what="H_jac(x0)")
    hm(x, what="h(x0)")
    xps, Pps, xs, Ps, ys, Ls, Fs, Hs = ([] for _ in range(8))
    for k in range(d.T):
        u = _u(us, k)
        call = f"(x[{k - 1}]{_u_call(k, us)}) at step {k}"
        F = fm.jacobian(x, u, what=f"F_jac{call}")
        xp = fm(x, u, what=f"f{call}")
        Pp = _sym(F @ P @ _mT(F) + _at(Q, k))
        H = hm.jacobian(xp, what=f"H_jac(x⁻[{k}]) at step {k}")
        y = zs[..., k, :] - hm(xp, what=f"h(x⁻[{k}]) at step {k}")
        obs, seen_k = _step_pattern(observed, seen, k)
        # The linear filter's update, with the Jacobian as H (the same code: a linear f and h
        # give its numbers).
        H_sel, R_sel = _select(H, _at(R, k), seen_k)
        _, L, K, P_post = _gain(Pp, H_sel, R_sel, obs, step=k)
        if seen_k is not None:
            y = np.where(seen_k, y, 0.0)
        x, P = _keep_unobserved(obs, xp + _mv(K, y), P_post, xp, Pp)
        for seq, v in zip(
            (xps, Pps, xs, Ps, ys, Ls, Fs, Hs), (xp, Pp, x, P, y, L, F, H), strict=True
        ):
            seq.append(v)
    return _finish(d, zs, observed, seen, xps, Pps, xs, Ps, ys, Ls, Fs, Hs)


def extended_rts_smoother(result: NonlinearFilterResult) -> SmootherResult:
    """The RTS smoother of an EKF result: the linear smoother
    (:func:`kalmanbc.filters.reference.rts_smoother`) with the Jacobians F_k the filter used,
    G_k = P_k F_{k+1}ᵀ (P⁻_{k+1})⁻¹ and the filter's x⁻_{k+1} = f(x_k)."""
    if result.F is None:
        raise ValueError(
            "result: expected an extended_kalman_filter result (with its Jacobians F), got one "
            "of a sigma-point filter; use unscented_rts_smoother"
        )
    return rts_smoother(result, result.F)


# ----------------------------------------------------------------------------- UKF and CKF


def _transform(points: _SigmaPoints, X: np.ndarray, noise: np.ndarray):
    """The unscented transform of sigma points X (..., N, d): mean Σ Wm X_i (..., d), the
    deviations X_i - mean, and Σ Wc dX_i dX_iᵀ + noise (..., d, d)."""
    mean = points.Wm @ X
    dX = X - mean[..., None, :]
    return mean, dX, _mT(dX) @ (points.Wc[:, None] * dX) + noise


def _sigma_update(points, Xh, xp, Pp, Z, R, z, obs, seen, k):
    """The sigma-point update (module docstring): (x, P, y, L) from the points χ⁻ = Xh, their
    images Z = h(χ⁻) and the prior x⁻, P⁻; a partial z through D = diag(seen)."""
    zp, dZ, S = _transform(points, Z, R)
    Pxz = _mT(Xh - xp[..., None, :]) @ (points.Wc[:, None] * dZ)
    # D Pxzᵀ and D S D + (I - D): the selection the linear update applies to H and R.
    PxzT, S = _select(_mT(Pxz), S, seen)
    S, L = _cholesky_S(S, obs, k, _UKF_S)
    # K = Pxz S⁻¹, i.e. Kᵀ = L⁻ᵀ L⁻¹ Pxzᵀ: two solves against the factor, no inverse.
    K = _mT(np.linalg.solve(_mT(L), np.linalg.solve(L, PxzT)))
    Pxz = _mT(PxzT)
    P = _sym(Pp - Pxz @ _mT(K) - K @ _mT(Pxz) + K @ S @ _mT(K))
    y = z - zp
    if seen is not None:
        y = np.where(seen, y, 0.0)
    x, P = _keep_unobserved(obs, xp + _mv(K, y), P, xp, Pp)
    return x, P, y, L


def unscented_kalman_filter(
    zs: np.ndarray,
    f: Callable[..., Any],
    h: Callable[..., Any],
    Q: np.ndarray,
    R: np.ndarray,
    x0: np.ndarray,
    P0: np.ndarray,
    points: _SigmaPoints,
    us: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    redraw: bool = True,
    vectorized: bool = True,
    validate: bool = True,
) -> NonlinearFilterResult:
    """The unscented Kalman filter with the given sigma points (equations in the module
    docstring). ``redraw=True`` draws the update's points from (x⁻, P⁻), as filterpy's
    ``UnscentedKalmanFilter``; ``False`` reuses the propagated points f(χ), as filterpy's
    ``CubatureKalmanFilter``. The result's ``F`` and ``H`` are None."""
    d, zs, Q, R, x, P, us, observed, seen = _prepare(zs, Q, R, x0, P0, us, mask, validate)
    points = _check_points(points, d.n)
    fm = _Model("f", f, d.n, vectorized)
    hm = _Model("h", h, d.m, vectorized)
    fm(x, _u(us, 0), what=f"f(x0{_u_call(0, us)})")
    hm(x, what="h(x0)")
    xps, Pps, xs, Ps, ys, Ls = ([] for _ in range(6))
    for k in range(d.T):
        u = _u(us, k)
        chi = points.sigma_points(x, P, what=f"P at step {k - 1}" if k else "P0")
        X = fm(chi, None if u is None else u[..., None, :], what=f"f(sigma points) at step {k}")
        xp, _, Pp = _transform(points, X, _at(Q, k))
        Pp = _sym(Pp)
        Xh = points.sigma_points(xp, Pp, what=f"P⁻ at step {k}") if redraw else X
        Z = hm(Xh, what=f"h(sigma points) at step {k}")
        obs, seen_k = _step_pattern(observed, seen, k)
        x, P, y, L = _sigma_update(points, Xh, xp, Pp, Z, _at(R, k), zs[..., k, :], obs, seen_k, k)
        for seq, v in zip((xps, Pps, xs, Ps, ys, Ls), (xp, Pp, x, P, y, L), strict=True):
            seq.append(v)
    return _finish(d, zs, observed, seen, xps, Pps, xs, Ps, ys, Ls)


def cubature_kalman_filter(
    zs: np.ndarray,
    f: Callable[..., Any],
    h: Callable[..., Any],
    Q: np.ndarray,
    R: np.ndarray,
    x0: np.ndarray,
    P0: np.ndarray,
    us: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    redraw: bool = True,
    vectorized: bool = True,
    validate: bool = True,
) -> NonlinearFilterResult:
    """The cubature Kalman filter: :func:`unscented_kalman_filter` with
    :class:`CubatureSigmaPoints`. ``redraw=True`` is Arasaratnam and Haykin's filter (the
    update's points drawn from (x⁻, P⁻)); ``redraw=False`` is filterpy's
    ``CubatureKalmanFilter``, whose update reuses the propagated points."""
    n = int(np.shape(x0)[-1]) if np.ndim(x0) else 0
    points = CubatureSigmaPoints(n) if n >= 1 else None
    return unscented_kalman_filter(
        zs, f, h, Q, R, x0, P0, points, us, mask, redraw, vectorized, validate
    )


def unscented_rts_smoother(
    result: NonlinearFilterResult,
    f: Callable[..., Any],
    Q: np.ndarray,
    points: _SigmaPoints,
    us: np.ndarray | None = None,
    vectorized: bool = True,
) -> SmootherResult:
    """The unscented RTS smoother over a UKF or CKF result, as filterpy's
    ``UnscentedKalmanFilter.rts_smoother``. For k = T-1 down to 1, with χ = σ(x_k, P_k)::

        X_i = f(χ_i, u_{k+1}),  x̄ = Σ Wm X_i,  P̄ = Σ Wc (X_i - x̄)(X_i - x̄)ᵀ + Q_{k+1}
        C = Σ Wc (χ_i - x_k)(X_i - x̄)ᵀ,   G_k = C P̄⁻¹   (solved; pseudo-inverse where singular)
        xs_k = x_k + G_k (xs_{k+1} - x̄),   Ps_k = P_k + G_k (Ps_{k+1} - P̄) G_kᵀ  (symmetrised)

    (x̄, P̄ are the filter's x⁻_{k+1}, P⁻_{k+1}, recomputed.) Q, us and f as given to the filter.
    """
    check_real({"Q": Q, "us": us})
    Q = np.asarray(Q, dtype=np.float64)
    T, n = result.x.shape[-2:]
    check_matrix_shape("Q", Q, n, n, T)
    points = _check_points(points, n)
    fm = _Model("f", f, n, vectorized)
    batch = result.x.shape[:-2]
    if us is not None:
        us = np.asarray(us, dtype=np.float64)
        if us.ndim < 2 or us.shape[-2] != T:
            raise ValueError(f"us: expected shape (..., T={T}, k), got {us.shape}")
        us = np.broadcast_to(us, (*batch, T, us.shape[-1]))
    xs: list[np.ndarray] = [result.x[..., -1, :]] * T
    Ps: list[np.ndarray] = [result.P[..., -1, :, :]] * T
    Gs: list[np.ndarray] = [np.zeros((*batch, n, n))] * T
    for k in range(T - 2, -1, -1):
        x, P = result.x[..., k, :], result.P[..., k, :, :]
        chi = points.sigma_points(x, P, what=f"P at step {k}")
        u = _u(us, k + 1)
        X = fm(chi, None if u is None else u[..., None, :], what=f"f(sigma points) at step {k}")
        xb, dX, Pb = _transform(points, X, _at(Q, k + 1))
        C = _mT(chi - x[..., None, :]) @ (points.Wc[:, None] * dX)
        G = _mT(_solve_psd(_sym(Pb), _mT(C)))  # P̄ symmetric: Gᵀ = P̄⁻¹ Cᵀ
        xs[k] = x + _mv(G, xs[k + 1] - xb)
        Ps[k] = _sym(P + G @ (Ps[k + 1] - Pb) @ _mT(G))
        Gs[k] = G
    return SmootherResult(np.stack(xs, axis=-2), np.stack(Ps, axis=-3), np.stack(Gs, axis=-3))
