"""The differentiable torch Kalman filter: the reference equations on tensors.

The equations, shapes and conventions are those of :mod:`kalmanbc.filters.reference` (read its
module docstring): each step predicts, then updates; (x0, P0) is the state before the first
observation; the update uses the Joseph form, symmetrised, and a Cholesky factor of S that is
solved against, never inverted; a NaN observation (or ``mask`` False) is predicted but not updated.

Every output is differentiable with respect to every input (F, H, Q, R, B, us, x0, P0 and the
observations). The batch is never looped over in Python; time is. Tensors keep their dtype
(float32 or float64, promoted to a common one) and device (CPU or CUDA).

Speed. The covariance recursion does not depend on the observed values, so it runs at the batch
shape of (F, H, Q, R, P0, mask) only: with shared matrices and no missing observations, P, S and K
are computed once per step for the whole batch and only the means are batched. The returned
covariances are then expanded views (no copy).

``torch.compile``: the functions trace with ``validate=False`` (the value checks copy to numpy and
break the graph). The time loop is unrolled, so compile time grows with T; the Cholesky
failure check is a single host synchronisation after the loop.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from kalmanbc.filters._checks import (
    check_control,
    check_covariance,
    check_filter_inputs,
    check_finite,
    check_last2,
    check_matrix_shape,
    check_state_shape,
    not_positive_definite,
)

_LOG_2PI = math.log(2.0 * math.pi)


class Update(NamedTuple):
    """Result of :func:`update`; fields as in :class:`kalmanbc.filters.reference.Update`."""

    x: Tensor  # (..., n)
    P: Tensor  # (..., n, n)
    y: Tensor  # (..., m)
    S: Tensor  # (..., m, m)
    K: Tensor  # (..., n, m)
    log_likelihood: Tensor  # (...)
    nis: Tensor  # (...)


class FilterResult(NamedTuple):
    """Result of :func:`kalman_filter`; fields as in ``reference.FilterResult``."""

    x_prior: Tensor  # (..., T, n)
    P_prior: Tensor  # (..., T, n, n)
    x: Tensor  # (..., T, n)
    P: Tensor  # (..., T, n, n)
    log_likelihoods: Tensor  # (..., T)
    nis: Tensor  # (..., T)
    log_likelihood: Tensor  # (...)


class SmootherResult(NamedTuple):
    x: Tensor  # (..., T, n)
    P: Tensor  # (..., T, n, n)
    G: Tensor  # (..., T, n, n)


def _sym(a: Tensor) -> Tensor:
    return 0.5 * (a + a.mT)


def _mv(A: Tensor, v: Tensor) -> Tensor:
    """A v for A (..., r, c) and v (..., c); one matmul in row form when A is unbatched."""
    return v @ A.mT if A.dim() == 2 else (A @ v.unsqueeze(-1)).squeeze(-1)


def _at(a: Tensor, k: int) -> Tensor:
    return a if a.dim() == 2 else a[..., k, :, :]


def _eps(dtype: torch.dtype) -> float:
    return float(torch.finfo(dtype).eps)


def _common(*tensors: Tensor | None) -> tuple[torch.dtype, torch.device]:
    ts = [t for t in tensors if t is not None]
    dtype = ts[0].dtype
    for t in ts[1:]:
        dtype = torch.promote_types(dtype, t.dtype)
    if not dtype.is_floating_point:
        dtype = torch.get_default_dtype()
    return dtype, ts[0].device


def _as(a: Tensor | None, dtype: torch.dtype, device: torch.device) -> Tensor | None:
    if a is None:
        return None
    return torch.as_tensor(a).to(dtype=dtype, device=device)


def _predict(
    x: Tensor, P: Tensor, F: Tensor, Q: Tensor, Bu: Tensor | None
) -> tuple[Tensor, Tensor]:
    x = _mv(F, x) if Bu is None else _mv(F, x) + Bu
    return x, _sym(F @ P @ F.mT + Q)


class _Step(NamedTuple):
    x: Tensor
    P: Tensor
    y: Tensor
    S: Tensor
    L: Tensor  # Cholesky factor of S
    K: Tensor
    info: Tensor  # non-zero where S is not positive definite


def _update(
    x: Tensor, P: Tensor, z: Tensor, H: Tensor, R: Tensor, observed: Tensor | None, eye: Tensor
) -> _Step:
    """One update without the innovation statistics (see :func:`_innovation_stats`)."""
    HP = H @ P
    S = _sym(HP @ H.mT + R)
    L, info = torch.linalg.cholesky_ex(S)
    K = torch.cholesky_solve(HP, L).mT  # K = P Hᵀ S⁻¹ = (S⁻¹ H P)ᵀ
    y = z - _mv(H, x)
    x_post = x + _mv(K, y)
    I_KH = eye - K @ H
    P_post = _sym(I_KH @ P @ I_KH.mT + K @ R @ K.mT)
    if observed is not None:
        x_post = torch.where(observed.unsqueeze(-1), x_post, x)
        P_post = torch.where(observed[..., None, None], P_post, P)
        info = torch.where(observed, info, torch.zeros_like(info))  # an unused S may be anything
    return _Step(x_post, P_post, y, S, L, K, info)


def _innovation_stats(y: Tensor, L: Tensor, observed: Tensor | None) -> tuple[Tensor, Tensor]:
    """Log-likelihood log N(y; 0, L Lᵀ) and NIS yᵀ (L Lᵀ)⁻¹ y over any batch (time included)."""
    w = torch.linalg.solve_triangular(L, y.unsqueeze(-1), upper=False).squeeze(-1)
    nis = (w * w).sum(-1)
    logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    ll = -0.5 * (y.shape[-1] * _LOG_2PI + logdet + nis)
    if observed is not None:
        ll = torch.where(observed, ll, torch.zeros_like(ll))
        nis = torch.where(observed, nis, torch.full_like(nis, float("nan")))
    return ll, nis


def _raise_if_not_pd(infos: list[Tensor]) -> None:
    """Raise, naming the first step where S was not positive definite (one host sync)."""
    bad = torch.stack([(i != 0).reshape(-1).any() for i in infos])
    if bool(bad.any()):
        step = int(torch.nonzero(bad)[0, 0])
        where = torch.nonzero(infos[step] != 0)
        idx = tuple(int(i) for i in where[0]) if where.numel() and infos[step].dim() else None
        raise not_positive_definite(step, idx)


def predict(
    x: Tensor,
    P: Tensor,
    F: Tensor,
    Q: Tensor,
    B: Tensor | None = None,
    u: Tensor | None = None,
    validate: bool = True,
) -> tuple[Tensor, Tensor]:
    """Predict one step: ``x⁻ = F x + B u``, ``P⁻ = F P Fᵀ + Q`` (symmetrised).

    Shapes: x (..., n), P (..., n, n), F and Q (..., n, n), B (..., n, k), u (..., k).
    """
    n = check_state_shape(x, P)
    check_last2("F", F, n, n)
    check_last2("Q", Q, n, n)
    if (B is None) != (u is None):
        raise ValueError("B and u: expected both or neither")
    if B is not None:
        check_control(B, u, n)
    dtype, device = _common(x, P, F, Q, B, u)
    x, P, F, Q, B, u = (_as(a, dtype, device) for a in (x, P, F, Q, B, u))
    if validate:
        check_finite("x", x)
        check_finite("F", F)
        check_covariance("P", P, _eps(dtype))
        check_covariance("Q", Q, _eps(dtype))
    return _predict(x, P, F, Q, None if B is None else _mv(B, u))


def update(
    x: Tensor,
    P: Tensor,
    z: Tensor,
    H: Tensor,
    R: Tensor,
    mask: Tensor | None = None,
    validate: bool = True,
) -> Update:
    """Update with one observation (equations in :mod:`kalmanbc.filters.reference`).

    Shapes: x (..., n), P (..., n, n), z (..., m), H (..., m, n), R (..., m, m), mask (...) bool,
    True where z is used. A z with a NaN entry is missing: x and P unchanged, log-likelihood 0,
    NIS NaN.
    """
    n = check_state_shape(x, P)
    if z.dim() < 1:
        raise ValueError(f"z: expected shape (..., m), got {tuple(z.shape)}")
    m = z.shape[-1]
    check_last2("H", H, m, n)
    check_last2("R", R, m, m)
    dtype, device = _common(x, P, z, H, R)
    x, P, z, H, R = (_as(a, dtype, device) for a in (x, P, z, H, R))
    if validate:
        check_finite("x", x)
        check_finite("z", z, allow_nan=True)
        check_finite("H", H)
        check_covariance("P", P, _eps(dtype))
        check_covariance("R", R, _eps(dtype))
    nan = torch.isnan(z)
    observed = ~nan.any(-1)
    if mask is not None:
        observed = observed & mask.to(device=device, dtype=torch.bool)
    batch = torch.broadcast_shapes(observed.shape, P.shape[:-2], x.shape[:-1])
    P = P.expand(*batch, n, n)
    eye = torch.eye(n, dtype=dtype, device=device)
    st = _update(x, P, torch.where(nan, torch.zeros_like(z), z), H, R, observed, eye)
    _raise_if_not_pd([st.info])
    ll, nis = _innovation_stats(st.y, st.L, observed)
    return Update(st.x, st.P, st.y, st.S, st.K, ll, nis)


def kalman_filter(
    zs: Tensor,
    F: Tensor,
    H: Tensor,
    Q: Tensor,
    R: Tensor,
    x0: Tensor,
    P0: Tensor,
    B: Tensor | None = None,
    us: Tensor | None = None,
    mask: Tensor | None = None,
    validate: bool = True,
) -> FilterResult:
    """Filter a whole sequence, as :func:`kalmanbc.filters.reference.kalman_filter` does.

    Shapes: zs (..., T, m); x0 (..., n); P0 (..., n, n); F (n, n) or (..., T, n, n);
    H (m, n) or (..., T, m, n); Q (n, n) or (..., T, n, n); R (m, m) or (..., T, m, m);
    B (n, k) or (..., T, n, k) with us (..., T, k); mask (..., T) bool.
    ``validate=False`` checks shapes only (for covariances that are SPD by construction).
    """
    dtype, device = _common(zs, F, H, Q, R, x0, P0, B, us)
    zs, F, H, Q, R, x0, P0, B, us = (_as(a, dtype, device) for a in (zs, F, H, Q, R, x0, P0, B, us))
    d = check_filter_inputs(
        zs, F, H, Q, R, x0, P0, B, us, mask, dtype_eps=_eps(dtype), values=validate
    )
    nan = torch.isnan(zs)
    observed = None
    if mask is not None or bool(nan.any()):
        observed = ~nan.any(-1)
        if mask is not None:
            observed = observed & mask.to(device=device, dtype=torch.bool)
        zs = torch.where(nan, torch.zeros_like(zs), zs)
    # As in the reference: the covariance recursion runs at the batch shape of the arguments it
    # depends on, which is () for shared matrices with nothing missing.
    cov_batch = torch.broadcast_shapes(
        *(a.shape[:-3] for a in (F, H, Q, R) if a.dim() > 2),
        P0.shape[:-2],
        () if observed is None else observed.shape[:-1],
    )
    x = x0.expand(*d.batch, d.n)
    P = P0.expand(*cov_batch, d.n, d.n)
    eye = torch.eye(d.n, dtype=dtype, device=device)
    xs_p, Ps_p, xs, Ps, ys, Ls, infos = [], [], [], [], [], [], []
    for k in range(d.T):
        Bu = None if B is None else _mv(_at(B, k), us[..., k, :])
        x, P = _predict(x, P, _at(F, k), _at(Q, k), Bu)
        xs_p.append(x)
        Ps_p.append(P)
        obs_k = None if observed is None else observed[..., k]
        st = _update(x, P, zs[..., k, :], _at(H, k), _at(R, k), obs_k, eye)
        x, P = st.x, st.P
        xs.append(x)
        Ps.append(P)
        ys.append(st.y)
        Ls.append(st.L)
        infos.append(st.info)
    _raise_if_not_pd(infos)
    # The innovation statistics need no recursion: one batched solve over all steps.
    ll, nis = _innovation_stats(torch.stack(ys, -2), torch.stack(Ls, -3), observed)
    ll = ll.expand(*d.batch, d.T)
    return FilterResult(
        x_prior=torch.stack(xs_p, dim=-2).expand(*d.batch, d.T, d.n),
        P_prior=torch.stack(Ps_p, dim=-3).expand(*d.batch, d.T, d.n, d.n),
        x=torch.stack(xs, dim=-2).expand(*d.batch, d.T, d.n),
        P=torch.stack(Ps, dim=-3).expand(*d.batch, d.T, d.n, d.n),
        log_likelihoods=ll,
        nis=nis.expand(*d.batch, d.T),
        log_likelihood=ll.sum(-1),
    )


def rts_smoother(result: FilterResult, F: Tensor) -> SmootherResult:
    """Rauch-Tung-Striebel smoother; equations in ``reference.rts_smoother``."""
    T, n = result.x.shape[-2:]
    check_matrix_shape("F", F, n, n, T)
    F = F.to(dtype=result.x.dtype, device=result.x.device)
    xs: list[Tensor] = [result.x[..., -1, :]] * T
    Ps: list[Tensor] = [result.P[..., -1, :, :]] * T
    Gs: list[Tensor] = [torch.zeros_like(result.P[..., 0, :, :])] * T
    for k in range(T - 2, -1, -1):
        Fk = _at(F, k + 1)
        P = result.P[..., k, :, :]
        Pp = result.P_prior[..., k + 1, :, :]
        G = torch.linalg.solve(Pp, Fk @ P).mT  # P⁻ symmetric: Gᵀ = (P⁻)⁻¹ F P
        xs[k] = result.x[..., k, :] + _mv(G, xs[k + 1] - result.x_prior[..., k + 1, :])
        Ps[k] = _sym(P + G @ (Ps[k + 1] - Pp) @ G.mT)
        Gs[k] = G
    return SmootherResult(torch.stack(xs, -2), torch.stack(Ps, -3), torch.stack(Gs, -3))
