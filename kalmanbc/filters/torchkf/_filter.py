"""The whole-sequence filter: the covariance pass, then the mean pass, each by the strategy
that :func:`kalmanbc.filters.torchkf._dispatch.choose` names."""

from __future__ import annotations

import warnings
from typing import NamedTuple

import torch
from torch import Tensor

from kalmanbc.filters._checks import check_filter_inputs, check_tensors
from kalmanbc.filters.torchkf._autograd import _AdjointCovariance, _Recompute, _SteadyCovariance
from kalmanbc.filters.torchkf._dispatch import Strategy, choose
from kalmanbc.filters.torchkf._linalg import _as, _common, _eps, _mv
from kalmanbc.filters.torchkf._step import (
    FilterResult,
    _innovation_stats,
    _missing_pattern,
    _raise_if_not_pd,
)
from kalmanbc.filters.torchkf.parallel import _covariance_scan, _steady_scan
from kalmanbc.filters.torchkf.sequential import _covariance_steps, _mean_steps, _shared_means

BACKWARD = ("auto", "graph")


class _Prepared(NamedTuple):
    """A filter call's inputs at a common dtype and device, checked, with the missing pattern
    and the covariance pass's prior P0 at its batch shape."""

    zs: Tensor
    F: Tensor
    H: Tensor
    Q: Tensor
    R: Tensor
    x0: Tensor
    P: Tensor
    B: Tensor | None
    us: Tensor | None
    observed: Tensor | None
    seen: Tensor | None
    batch: tuple[int, ...]
    n: int
    T: int
    strategy: Strategy


def _prepare(
    zs: Tensor,
    F: Tensor,
    H: Tensor,
    Q: Tensor,
    R: Tensor,
    x0: Tensor,
    P0: Tensor,
    B: Tensor | None,
    us: Tensor | None,
    mask: Tensor | None,
    validate: bool,
    checkpoint: int | None,
    backward: str,
) -> _Prepared:
    if checkpoint == 0:
        warnings.warn(
            "kalman_filter: checkpoint=0 is deprecated; pass backward='graph' for the plain "
            "graph of every step",
            DeprecationWarning,
            stacklevel=3,
        )
        checkpoint, backward = None, "graph"
    if backward not in BACKWARD:
        raise ValueError(f"backward: expected one of {BACKWARD}, got {backward!r}")
    if checkpoint is not None and (
        isinstance(checkpoint, bool) or not isinstance(checkpoint, int) or checkpoint < 0
    ):
        raise ValueError(f"checkpoint: expected None or a chunk length ≥ 1, got {checkpoint!r}")
    check_tensors({"zs": zs, "F": F, "H": H, "Q": Q, "R": R, "x0": x0, "P0": P0, "B": B, "us": us})
    dtype, device = _common(zs, F, H, Q, R, x0, P0, B, us)
    zs, F, H, Q, R, x0, P0, B, us = (_as(a, dtype, device) for a in (zs, F, H, Q, R, x0, P0, B, us))
    d = check_filter_inputs(
        zs, F, H, Q, R, x0, P0, B, us, mask, dtype_eps=_eps(dtype), values=validate
    )
    zs, observed, seen = _missing_pattern(zs, mask)
    # As in the reference: the covariance recursion runs at the batch shape of the arguments it
    # depends on, which is () for shared matrices with nothing missing (or a shared pattern).
    cov_batch = torch.broadcast_shapes(
        *(a.shape[:-3] for a in (F, H, Q, R) if a.dim() > 2),
        P0.shape[:-2],
        () if observed is None else observed.shape[:-1],
        () if seen is None else seen.shape[:-2],
    )
    P = P0.expand(*cov_batch, d.n, d.n)
    grad_cov = torch.is_grad_enabled() and any(a.requires_grad for a in (F, H, Q, R, P0))
    grad = grad_cov or (torch.is_grad_enabled() and any(
        a is not None and a.requires_grad for a in (zs, x0, B, us)
    ))  # fmt: skip
    plan = choose(P, F, H, Q, R, B, observed, seen, d.n, d.T, grad_cov, grad, checkpoint, backward)
    return _Prepared(zs, F, H, Q, R, x0, P, B, us, observed, seen, d.batch, d.n, d.T, plan)


def strategy(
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
    checkpoint: int | None = None,
    backward: str = "auto",
) -> Strategy:
    """The strategies :func:`kalman_filter` takes for these arguments (here, under the current
    grad mode): ``Strategy(covariance, means, covariance_chunk, mean_chunk)`` (the names are
    those of :mod:`kalmanbc.filters.torchkf._dispatch`). Checks shapes only."""
    return _prepare(zs, F, H, Q, R, x0, P0, B, us, mask, False, checkpoint, backward).strategy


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
    checkpoint: int | None = None,
    backward: str = "auto",
    covariances: Covariances | None = None,
) -> FilterResult:
    """Filter a whole sequence, as :func:`kalmanbc.filters.reference.kalman_filter` does.

    Shapes: zs (..., T, m); x0 (..., n); P0 (..., n, n); F (n, n) or (..., T, n, n);
    H (m, n) or (..., T, m, n); Q (n, n) or (..., T, n, n); R (m, m) or (..., T, m, m);
    B (n, k) or (..., T, n, k) with us (..., T, k); mask (..., T) bool.
    ``validate=False`` checks shapes only (for covariances that are SPD by construction).

    ``checkpoint``: under autograd, the recursions run in chunks of this many steps whose
    graphs are not kept but recomputed in the backward pass (:class:`_Recompute`: the same
    operations, so the same values and gradients; the means differ from an unchunked pass by
    rounding, as the scan restarts at each chunk), so memory holds the outputs and one chunk's
    graph instead of every step's (about 40 KB a step at n=2; first-order gradients only). The
    default checkpoints sequences longer than ``THRESHOLDS.checkpoint_length`` in chunks of
    ``THRESHOLDS.checkpoint_chunk`` (with ``backward="auto"``). The price is one more forward
    pass, run during the backward.

    ``backward``: ``"auto"`` differentiates the covariance pass in closed form where it can
    (below); ``"graph"`` keeps the plain graph of every step (no chunks unless ``checkpoint``
    asks for them), for higher-order derivatives and as the reference of the tests.
    (``checkpoint=0`` is the deprecated spelling of ``backward="graph"``.)

    With constant matrices, a shared P0 and nothing missing, the covariance pass under autograd
    stops at the bitwise steady state as it does without (:class:`_SteadyCovariance`): the
    steps after it are differentiated in closed form, and the steps before it (about 50-200)
    by the adjoint recursion of :class:`_AdjointCovariance`, so a backward pass costs those
    steps, not T, and its memory does not grow with T. The values are identical and the
    gradients equal the plain graph's to rounding. Like the checkpointed chunks it gives
    first-order gradients only (a second derivative raises).

    With shared F, H and P0 and a Q or R per step (the DKF's covariances from its Neural ODE),
    nothing missing, the covariance pass under autograd keeps no graph either: its backward is
    the adjoint recursion in closed form (:class:`_AdjointCovariance`), equal to the plain
    graph's gradients to rounding, first-order only.

    Without autograd, constant matrices with a shared P0 and nothing missing (T ≥
    ``THRESHOLDS.steady_scan_min_length``, a small state) scan the head before the steady state
    instead of looping over it (:func:`_steady_scan`), equal to the loop to rounding; a long
    sequence (T ≥ ``THRESHOLDS.parallel_min_length``) of a small state whose covariance loop
    would reuse nothing (time-varying matrices, or steps missing in no repeating pattern) runs
    its covariance pass as a parallel prefix scan in log2(T) batched steps
    (:func:`_covariance_scan`), equal to the loop to rounding. :func:`strategy` names the
    strategies a call takes; :func:`forced` overrides them.

    ``covariances``: the covariance pass of these same F, H, Q, R, P0 and mask, computed before
    (:func:`covariances`, or a slice of a longer one continued by the same loop): it depends on
    no observed value, so a caller filtering many batches with the same matrices (a deployed
    DKF, every step) passes it instead of having it recomputed; only the mean pass runs.
    """
    p = _prepare(zs, F, H, Q, R, x0, P0, B, us, mask, validate, checkpoint, backward)
    eye = torch.eye(p.n, dtype=p.P.dtype, device=p.P.device)
    if covariances is None:
        P_prior, P_post, L, K, info = _covariance_pass(p, eye)
        _raise_if_not_pd(info)
    else:
        P_prior, P_post, L, K = covariances
        if K.shape[-3] != p.T:
            raise ValueError(f"covariances: expected {p.T} steps, got {K.shape[-3]}")
    x_prior, x_post, ll, nis = _mean_pass(p, eye, L, K)
    batch, T, n, m = p.batch, p.T, p.n, p.zs.shape[-1]
    ll = ll.expand(*batch, T)
    return FilterResult(
        x_prior=x_prior.expand(*batch, T, n),
        P_prior=P_prior.expand(*batch, T, n, n),
        x=x_post,
        P=P_post.expand(*batch, T, n, n),
        log_likelihoods=ll,
        nis=nis.expand(*batch, T),
        log_likelihood=ll.sum(-1),
        L=L.expand(*batch, T, m, m),
        K=K.expand(*batch, T, n, m),
    )


class Covariances(NamedTuple):
    """Result of :func:`covariances`: the covariance half of :class:`FilterResult`."""

    P_prior: Tensor  # (..., T, n, n)
    P: Tensor  # (..., T, n, n)
    L: Tensor  # (..., T, m, m) Cholesky factors of S
    K: Tensor  # (..., T, n, m) gains


def covariances(
    F: Tensor,
    H: Tensor,
    Q: Tensor,
    R: Tensor,
    P0: Tensor,
    T: int,
    mask: Tensor | None = None,
    validate: bool = True,
    checkpoint: int | None = None,
    backward: str = "auto",
) -> Covariances:
    """The covariance pass of :func:`kalman_filter` alone (it depends on no observed value):
    P⁻_k, P_k, the Cholesky factor of S_k and K_k for k < T, by the same strategies.

    Shapes as for :func:`kalman_filter`, with T the number of steps; ``mask`` (..., T) bool,
    False where a step is not observed. The results are at the batch shape of the arguments
    (and mask) they depend on: (T, ., .) for shared matrices.
    """
    if isinstance(T, bool) or not isinstance(T, int) or T < 1:
        raise ValueError(f"T: expected a positive int, got {T!r}")
    check_tensors({"F": F, "H": H, "Q": Q, "R": R, "P0": P0})
    if H.dim() < 2 or P0.dim() < 2:
        raise ValueError(
            f"H, P0: expected shapes (..., m, n) and (..., n, n), got {tuple(H.shape)} and "
            f"{tuple(P0.shape)}"
        )
    n, m = P0.shape[-1], H.shape[-2]
    zs = torch.zeros(T, m, dtype=P0.dtype, device=P0.device)
    x0 = torch.zeros(n, dtype=P0.dtype, device=P0.device)
    p = _prepare(zs, F, H, Q, R, x0, P0, None, None, mask, validate, checkpoint, backward)
    eye = torch.eye(n, dtype=p.P.dtype, device=p.P.device)
    P_prior, P_post, L, K, info = _covariance_pass(p, eye)
    _raise_if_not_pd(info)
    return Covariances(P_prior, P_post, L, K)


def _covariance_pass(p: _Prepared, eye: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Pass 1, the covariances: P⁻_k, S_k = L_k L_kᵀ, K_k and P_k, with K_k = 0 where z_k is
    missing (then P_k = P⁻_k), and the Cholesky infos; by the strategy of ``p``."""
    P, F, H, Q, R, observed, seen, T = p.P, p.F, p.H, p.Q, p.R, p.observed, p.seen, p.T
    name = p.strategy.covariance
    if name == "steady_adjoint":
        # The steady-state reuse kept under autograd (the tail's backward in closed form).
        return _SteadyCovariance.apply(P, F, H, Q, R, eye, T)
    if name == "adjoint":
        # Shared matrices with Q, R per step (the DKF's): the backward in closed form, the
        # adjoint recursion, instead of the graph of every step; no graph is kept.
        return _AdjointCovariance.apply(P, F, H, Q, R, eye, T)
    if name == "chunked":
        # Under autograd over a long sequence: chunks of steps whose graphs are recomputed in
        # the backward pass (the same operations, so the same numbers), so that only one
        # chunk's graph is held at a time.
        chunk, parts = p.strategy.covariance_chunk, []
        for k0 in range(0, T, chunk):
            k1 = min(k0 + chunk, T)
            out = _Recompute.apply(
                _covariance_steps, 5, P, F, H, Q, R, observed, seen, eye, k0, k1, True
            )
            parts.append(out)
            P = out[1][..., -1, :, :]
        return tuple(  # type: ignore[return-value]
            torch.cat(a, dim)
            for a, dim in zip(zip(*parts, strict=True), (-3, -3, -3, -3, 0), strict=True)
        )
    if name == "steady_scan":
        # Constant matrices, nothing missing: the head before the steady state as a prefix
        # scan (log2 of its length in batched steps), then the steady state.
        return _steady_scan(P, F, H, Q, R, eye, T)
    if name == "parallel":
        # Nothing to reuse (time-varying matrices, or steps missing in no repeating pattern)
        # over a long sequence: the covariance pass as a prefix scan, log2(T) batched steps.
        return _covariance_scan(P, F, H, Q, R, observed, seen, eye, T)
    grad = torch.is_grad_enabled() and any(a.requires_grad for a in (P, F, H, Q, R))
    return _covariance_steps(P, F, H, Q, R, observed, seen, eye, 0, T, reuse=not grad)


def _mean_pass(
    p: _Prepared, eye: Tensor, L: Tensor, K: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Pass 2, the means (x⁻, x, log-likelihoods, NIS): x_k = x⁻_k + K_k (z_k - H_k x⁻_k) with
    x⁻_k = F_k x_{k-1} + B_k u_k is the linear recursion x_k = A_k x_{k-1} + c_k,
    A_k = (I - K_k H_k) F_k, c_k = K_k z_k + (I - K_k H_k) B_k u_k: one matrix-vector product a
    step. (In a partial update K̃'s unobserved columns are exactly 0, so K̃ H = K̃ H̃ and
    K̃ z = K̃ D z.)"""
    zs, F, H, B, us, x0, batch, T, n = p.zs, p.F, p.H, p.B, p.us, p.x0, p.batch, p.T, p.n
    I_KH = eye - K @ H
    A = I_KH @ F
    if p.strategy.means == "shared":
        return _shared_means(zs, F, H, B, us, x0, A, K, I_KH, L, p.observed, p.seen, batch)
    c = _mv(K, zs)
    Bu = None
    if B is not None:
        Bu = _mv(B, us)
        c = c + _mv(I_KH, Bu)
    c = c.expand(*batch, T, n)
    x = x0.expand(*batch, n)
    if p.strategy.means == "chunked":
        chunk, parts = p.strategy.mean_chunk, []
        for k0 in range(0, T, chunk):
            k1 = min(k0 + chunk, T)
            (part,) = _Recompute.apply(_mean_steps, 3, x, A[..., k0:k1, :, :], c[..., k0:k1, :])
            parts.append(part)
            x = part[..., -1, :]
        x_post = torch.cat(parts, -2)
    else:
        (x_post,) = _mean_steps(x, A, c)
    # The priors and innovations follow without recursion.
    x_prev = torch.cat([x0.expand(*batch, n).unsqueeze(-2), x_post[..., :-1, :]], -2)
    x_prior = _mv(F, x_prev) if Bu is None else _mv(F, x_prev) + Bu
    y = zs - _mv(H, x_prior)
    ll, nis = _innovation_stats(y, L, p.observed, p.seen)
    return x_prior, x_post, ll, nis
