"""The one Kalman step: predict, gain (S, its Cholesky factor, K), the Joseph-form update and
the skip of an unobserved step, with the innovation statistics; the public one-step
:func:`predict`, :func:`update`, :func:`gain` and :func:`mean_update`, and the Riccati
recursion's fixed point :func:`steady_state`."""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import torch
from torch import Tensor

from kalmanbc.filters._checks import (
    check_control,
    check_covariance,
    check_finite,
    check_last2,
    check_state_shape,
    check_tensors,
    not_positive_definite,
)
from kalmanbc.filters.torchkf._linalg import (
    _addmm,
    _as,
    _common,
    _eps,
    _logdet,
    _mv,
    _solve_lower,
    _solve_triangular,
    _sym,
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
    """Result of :func:`kalman_filter`; the first seven fields as in ``reference.FilterResult``.

    ``L``: the Cholesky factor of the innovation covariance S_k = H P⁻_k Hᵀ + R of each step
    (of S̃_k, the observed entries' block and the identity elsewhere, in a partial update; at a
    step that is not observed, of the S an update would have used). ``K``: the gain
    K_k = P⁻_k Hᵀ S_k⁻¹ that the update used (0 at a step that is not observed). Like the
    covariances they are expanded views when the batch shares them.
    """

    x_prior: Tensor  # (..., T, n)
    P_prior: Tensor  # (..., T, n, n)
    x: Tensor  # (..., T, n)
    P: Tensor  # (..., T, n, n)
    log_likelihoods: Tensor  # (..., T)
    nis: Tensor  # (..., T)
    log_likelihood: Tensor  # (...)
    L: Tensor  # (..., T, m, m)
    K: Tensor  # (..., T, n, m)


class Gain(NamedTuple):
    """Result of :func:`gain`: the covariance half of an update."""

    S: Tensor  # (..., m, m) innovation covariance H P⁻ Hᵀ + R (symmetrised)
    L: Tensor  # (..., m, m) its Cholesky factor
    K: Tensor  # (..., n, m) gain P⁻ Hᵀ S⁻¹
    P: Tensor  # (..., n, n) posterior covariance (Joseph form, symmetrised)


class SteadyState(NamedTuple):
    """Result of :func:`steady_state`: the fixed point of the covariance recursion."""

    P_prior: Tensor  # (n, n) P⁻∞
    P: Tensor  # (n, n) P∞, the update of P⁻∞
    S: Tensor  # (m, m) S∞ = H P⁻∞ Hᵀ + R (symmetrised)
    L: Tensor  # (m, m) its Cholesky factor
    K: Tensor  # (n, m) K∞ = P⁻∞ Hᵀ S∞⁻¹
    steps: int  # the recursion's steps to convergence
    converged: bool


def _predict(
    x: Tensor, P: Tensor, F: Tensor, Q: Tensor, Bu: Tensor | None
) -> tuple[Tensor, Tensor]:
    x = _mv(F, x) if Bu is None else _mv(F, x) + Bu
    return x, _sym(F @ P @ F.mT + Q)


class _Gain(NamedTuple):
    S: Tensor  # (..., m, m) innovation covariance
    L: Tensor  # (..., m, m) its Cholesky factor
    K: Tensor  # (..., n, m) gain
    P: Tensor  # (..., n, n) posterior covariance (Joseph form)
    info: Tensor  # (...) non-zero where S is not positive definite


def _gain(P: Tensor, H: Tensor, R: Tensor, eye: Tensor) -> _Gain:
    """The covariance half of an update: S, its Cholesky factor, K and the Joseph-form P.

    S is left as computed (not symmetrised): the Cholesky factorisation reads only its lower
    triangle, the same in numpy and torch.
    """
    HP = H @ P
    S = _addmm(R, HP, H.mT) if R.dim() >= HP.dim() else HP @ H.mT + R
    L, info = torch.linalg.cholesky_ex(S)
    # K = P Hᵀ S⁻¹, i.e. Kᵀ = L⁻ᵀ L⁻¹ H P: two triangular solves (cholesky_solve would also
    # synchronise to check for errors, which cholesky_ex has already reported).
    W = _solve_triangular(L, HP, upper=False)
    K = _solve_triangular(L.mT, W, upper=True).mT
    I_KH = _addmm(eye.expand(K.shape[:-2] + eye.shape), K, H, alpha=-1.0)
    KR = K @ R
    P_post = (
        _addmm(I_KH @ P @ I_KH.mT, KR, K.mT)
        if KR.dim() == P.dim()
        else (I_KH @ P @ I_KH.mT + KR @ K.mT)
    )
    return _Gain(S, L, K, _sym(P_post), info)


def _select(H: Tensor, R: Tensor, seen: Tensor | None) -> tuple[Tensor, Tensor]:
    """H̃ = D H and R̃ = D R D + (I - D) for D = diag(seen), seen (..., m) bool (or None: all)."""
    if seen is None:
        return H, R
    H = torch.where(seen[..., :, None], H, torch.zeros((), dtype=H.dtype, device=H.device))
    eye = torch.eye(R.shape[-1], dtype=R.dtype, device=R.device)
    return H, torch.where(seen[..., :, None] & seen[..., None, :], R, eye)


def _shared(a: Tensor, core: int) -> Tensor:
    """``a`` reduced to its last ``core`` axes when it is the same in every batch element."""
    if a.dim() == core:
        return a
    flat = a.reshape(-1, *a.shape[-core:])
    return flat[0] if bool((flat == flat[:1]).all()) else a


def _missing_pattern(
    zs: Tensor, mask: Tensor | None
) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """(zs with NaN at 0, observed steps (..., T) or None, observed entries (..., T, m) or None).

    As ``reference._missing_pattern``: a step is observed unless all of z_k is NaN or mask_k is
    False; entries are returned when an observed step has a NaN entry; each pattern is reduced
    to one sequence when the whole batch shares it (one host synchronisation each).
    """
    nan = torch.isnan(zs)
    if mask is None and not bool(nan.any()):
        return zs, None, None
    observed = ~nan.all(-1)
    if mask is not None:
        observed = observed & mask.to(device=zs.device, dtype=torch.bool)
    seen = None
    if bool((nan.any(-1) & observed).any()):
        seen = _shared(~nan & observed.unsqueeze(-1), 2)
    return torch.where(nan, torch.zeros_like(zs), zs), _shared(observed, 1), seen


def _innovation_stats(
    y: Tensor, L: Tensor, observed: Tensor | None, seen: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Log-likelihood log N(y; 0, L Lᵀ) and NIS yᵀ (L Lᵀ)⁻¹ y over any batch (time included).

    y is (..., m) and L (..., m, m) with batch dimensions that broadcast. When L has fewer batch
    dimensions than y (shared covariances), y's extra ones become right-hand-side columns, so
    that there is one triangular solve per L rather than one per observation. With ``seen``
    (..., m), y's unobserved entries are zeroed and the dimension is |seen| (partial updates).
    """
    dim: float | Tensor = y.shape[-1]
    if seen is not None:
        y = torch.where(seen, y, torch.zeros_like(y))
        dim = seen.sum(-1).to(y.dtype)
    w = _mv(L, y, _solve_lower)
    nis = (w * w) @ w.new_ones(w.shape[-1])  # a product, faster than a sum over a short axis
    return _loglik(nis, _logdet(L), dim, observed)


def _loglik(
    nis: Tensor, logdet: Tensor, dim: float | Tensor, observed: Tensor | None
) -> tuple[Tensor, Tensor]:
    """(log N(y; 0, S), NIS) from the NIS yᵀ S⁻¹ y, log det S and the dimension of y; where
    ``observed`` (broadcasting against nis) is False, 0 and NaN."""
    ll = -0.5 * (dim * _LOG_2PI + logdet + nis)
    if observed is not None:
        ll = torch.where(observed, ll, torch.zeros_like(ll))
        nis = torch.where(observed, nis, torch.full_like(nis, float("nan")))
    return ll, nis


def _raise_if_not_pd(info: Tensor) -> None:
    """Raise, naming the first step where S was not PD; ``info`` is (T, ...) (one host sync)."""
    bad = (info != 0).reshape(info.shape[0], -1).any(-1)
    if bool(bad.any()):
        step = int(torch.nonzero(bad)[0, 0])
        where = torch.nonzero(info[step] != 0)
        idx = tuple(int(i) for i in where[0]) if where.numel() and info[step].dim() else None
        raise not_positive_definite(step, idx)


def _covariance_step(
    P: Tensor, F: Tensor, H: Tensor, Q: Tensor, R: Tensor, eye: Tensor
) -> tuple[Tensor, _Gain]:
    """One step of the covariance pass from P = P_{k-1} with the step's F, H, Q, R (H and R
    already reduced to the observed entries): P⁻ = F P Fᵀ + Q (symmetrised) and the update's
    S, L, K, P (:func:`_gain`). The one home of the step: the loop, the closed-form
    steady-state backward and the parallel pass (batched over time) all call it."""
    FP = F @ P
    Pp = _sym(_addmm(Q, FP, F.mT) if Q.dim() >= FP.dim() else FP @ F.mT + Q)
    return Pp, _gain(Pp, H, R, eye)


def _skip_unobserved(
    Pp: Tensor, g: _Gain, observed: Tensor | None
) -> tuple[Tensor, Tensor, Tensor]:
    """(K, P, info) of an update where a step is not observed (``observed`` (...) False) keeps
    its prediction: K = 0, P = P⁻, info 0 (an unused S may be anything)."""
    if observed is None:
        return g.K, g.P, g.info
    o = observed[..., None, None]
    return (
        torch.where(o, g.K, torch.zeros_like(g.K)),
        torch.where(o, g.P, Pp),
        torch.where(observed, g.info, torch.zeros_like(g.info)),
    )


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
    check_tensors({"x": x, "P": P, "F": F, "Q": Q, "B": B, "u": u})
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


def gain(P_prior: Tensor, H: Tensor, R: Tensor, validate: bool = True) -> Gain:
    """The covariance half of an update from the prior covariance: S = H P⁻ Hᵀ + R, its
    Cholesky factor L, the gain K = P⁻ Hᵀ S⁻¹ (two triangular solves, no inverse) and the
    Joseph-form posterior covariance, the same step as :func:`update` and :func:`kalman_filter`.

    Shapes: P_prior (..., n, n), H (..., m, n), R (..., m, m). Raises, naming the element,
    where S is not positive definite.
    """
    check_tensors({"P_prior": P_prior, "H": H, "R": R})
    if P_prior.dim() < 2 or P_prior.shape[-1] != P_prior.shape[-2]:
        raise ValueError(f"P_prior: expected shape (..., n, n), got {tuple(P_prior.shape)}")
    n = P_prior.shape[-1]
    if H.dim() < 2:
        raise ValueError(f"H: expected shape (..., m, {n}), got {tuple(H.shape)}")
    m = H.shape[-2]
    check_last2("H", H, m, n)
    check_last2("R", R, m, m)
    dtype, device = _common(P_prior, H, R)
    P_prior, H, R = (_as(a, dtype, device) for a in (P_prior, H, R))
    if validate:
        check_finite("H", H)
        check_covariance("P_prior", P_prior, _eps(dtype))
        check_covariance("R", R, _eps(dtype))
    g = _gain(P_prior, H, R, torch.eye(n, dtype=dtype, device=device))
    _raise_if_not_pd(g.info.unsqueeze(0))
    return Gain(_sym(g.S), g.L, g.K, g.P)


def mean_update(x_prior: Tensor, z: Tensor, H: Tensor, K: Tensor) -> Tensor:
    """The update's mean with a given gain: x = x⁻ + K (z − H x⁻).

    Shapes: x_prior (..., n), z (..., m), H (m, n), K (..., n, m) (say, a gain of
    :attr:`FilterResult.K` read for each stream's step). For streams that share a covariance
    recursion but not their step, this is the filter's update without a (..., n, n) I − K H.
    """
    y = z.to(K.dtype) - x_prior @ H.mT
    return x_prior + (K @ y.unsqueeze(-1)).squeeze(-1)


def steady_state(
    F: Tensor,
    H: Tensor,
    Q: Tensor,
    R: Tensor,
    P0: Tensor,
    tol: float = 1e-12,
    max_steps: int = 100_000,
) -> SteadyState:
    """The fixed point of the filter's covariance recursion from P0, by iterating its step
    (the same predict, gain and Joseph update as :func:`kalman_filter`) until
    max|P_k − P_{k−1}| ≤ tol · max(1, max|P_{k−1}|).

    Shapes: F, Q, P0 (n, n), H (m, n), R (m, m) (constant matrices). Warns (RuntimeWarning) and
    returns the last iterate with ``converged=False`` when ``max_steps`` steps do not converge
    (an unstable unobservable mode, for one).
    """
    check_tensors({"F": F, "H": H, "Q": Q, "R": R, "P0": P0})
    if F.dim() != 2 or F.shape[0] != F.shape[1]:
        raise ValueError(f"F: expected shape (n, n), got {tuple(F.shape)}")
    n = F.shape[0]
    if H.dim() != 2 or H.shape[1] != n:
        raise ValueError(f"H: expected shape (m, {n}), got {tuple(H.shape)}")
    m = H.shape[0]
    for name, a, shape in (("Q", Q, (n, n)), ("R", R, (m, m)), ("P0", P0, (n, n))):
        if tuple(a.shape) != shape:
            raise ValueError(f"{name}: expected shape {shape}, got {tuple(a.shape)}")
    if not isinstance(max_steps, int) or isinstance(max_steps, bool) or max_steps < 1:
        raise ValueError(f"max_steps: expected a positive int, got {max_steps!r}")
    dtype, device = _common(F, H, Q, R, P0)
    F, H, Q, R, P = (_as(a, dtype, device) for a in (F, H, Q, R, P0))
    eye = torch.eye(n, dtype=dtype, device=device)
    converged, steps = False, 0
    while steps < max_steps and not converged:
        _, g = _covariance_step(P, F, H, Q, R, eye)
        _raise_if_not_pd(g.info.reshape(1))
        scale = max(1.0, float(P.abs().max()))
        converged = float((g.P - P).abs().max()) <= tol * scale
        P, steps = g.P, steps + 1
    if not converged:
        warnings.warn(
            f"steady_state: the covariance recursion did not converge in {max_steps} steps "
            f"(tol={tol}); returning its last iterate",
            RuntimeWarning,
            stacklevel=2,
        )
    Pp, g = _covariance_step(P, F, H, Q, R, eye)
    return SteadyState(Pp, g.P, _sym(g.S), g.L, g.K, steps, converged)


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
    True where z is used. A z that is all NaN is missing: x and P unchanged, log-likelihood 0,
    NIS NaN; one with some NaN entries updates with the others (y is 0 there, S and K are the
    full-size S̃ and K̃).
    """
    check_tensors({"x": x, "P": P, "z": z, "H": H, "R": R})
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
    # One step is a sequence of length 1: the pattern rules of the whole-sequence filter.
    z, observed, seen = _missing_pattern(z.unsqueeze(-2), None if mask is None else mask[..., None])
    z = z[..., 0, :]
    observed = (
        torch.ones((), dtype=torch.bool, device=device) if observed is None else observed[..., 0]
    )
    seen = None if seen is None else seen[..., 0, :]
    H, R = _select(H, R, seen)
    batch = torch.broadcast_shapes(observed.shape, P.shape[:-2], x.shape[:-1])
    P = P.expand(*batch, n, n)
    g = _gain(P, H, R, torch.eye(n, dtype=dtype, device=device))
    _raise_if_not_pd(torch.where(observed, g.info, torch.zeros_like(g.info)).unsqueeze(0))
    y = z - _mv(H, x)
    x_post = torch.where(observed.unsqueeze(-1), x + _mv(g.K, y), x)
    P_post = torch.where(observed[..., None, None], g.P, P)
    ll, nis = _innovation_stats(y, g.L, observed, seen)
    return Update(x_post, P_post, y, _sym(g.S), g.K, ll, nis)
