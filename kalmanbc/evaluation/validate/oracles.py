"""The filters run on one system: filterpy, statsmodels and ours (the reference and the torch
twin), linear and non-linear; each run returns its results as a dict of numpy arrays."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch

from kalmanbc.evaluation.validate.systems import NonlinearSystem, System
from kalmanbc.filters import nonlinear, reference, torchkf

__all__ = [
    "FilterpyCubaturePoints",
    "filterpy_ckf_moments_by_unscented_transform",
    "filterpy_ekf",
    "filterpy_sigma",
    "run_filterpy",
    "run_nonlinear",
    "run_statsmodels",
]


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


def _step_args(s: NonlinearSystem, t: int) -> tuple[np.ndarray, np.ndarray, Any]:
    Q = s.Q[t] if s.Q.ndim == 3 else s.Q
    R = s.R[t] if s.R.ndim == 3 else s.R
    return Q, R, None if s.us is None else s.us[t]


def filterpy_ekf(s: NonlinearSystem) -> dict[str, np.ndarray]:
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


class FilterpyCubaturePoints:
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
def filterpy_ckf_moments_by_unscented_transform() -> Iterator[None]:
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


def filterpy_sigma(s: NonlinearSystem, kind: str) -> dict[str, np.ndarray]:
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
            "cubature": lambda: FilterpyCubaturePoints(n),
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


def run_nonlinear(s: NonlinearSystem, kind: str, lib: Any = None, dtype=None) -> dict:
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
