"""The whole-sequence filter: the covariance pass, then the mean pass, each by the strategy
:mod:`kalmanbc.filters.torchkf._dispatch` picks."""

from __future__ import annotations

import torch
from torch import Tensor

from kalmanbc.filters._checks import check_filter_inputs, check_tensors
from kalmanbc.filters.torchkf._autograd import _AdjointCovariance, _Recompute, _SteadyCovariance
from kalmanbc.filters.torchkf._dispatch import (
    _adjoint_applies,
    _checkpoint_chunk,
    _parallel_applies,
    _steady_applies,
    _steady_scan_applies,
)
from kalmanbc.filters.torchkf._linalg import _as, _common, _eps, _mv
from kalmanbc.filters.torchkf._step import (
    FilterResult,
    _innovation_stats,
    _missing_pattern,
    _raise_if_not_pd,
)
from kalmanbc.filters.torchkf.parallel import _covariance_scan, _steady_scan
from kalmanbc.filters.torchkf.sequential import _covariance_steps, _mean_steps, _shared_means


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
    default checkpoints sequences longer than ``CHECKPOINT_LENGTH`` in chunks of
    ``CHECKPOINT_CHUNK``; 0 never does. The price is one more forward pass, run during the
    backward.

    With constant matrices, a shared P0 and nothing missing, the covariance pass under autograd
    stops at the bitwise steady state as it does without (:class:`_SteadyCovariance`): the
    steps after it are differentiated in closed form, and the steps before it (about 50-200)
    by the adjoint recursion of :class:`_AdjointCovariance`, so a backward pass costs those
    steps, not T, and its memory does not grow with T. The
    values are identical and the gradients equal the plain graph's to rounding. Like the
    checkpointed chunks it gives first-order gradients only (a second derivative raises);
    ``checkpoint=0`` keeps the plain graph of every step, for higher orders and as the
    reference of the tests.

    With shared F, H and P0 and a Q or R per step (the DKF's covariances from its Neural ODE),
    nothing missing, the covariance pass under autograd keeps no graph either: its backward is
    the adjoint recursion in closed form (:class:`_AdjointCovariance`), equal to the plain
    graph's gradients to rounding, first-order only.

    Without autograd, constant matrices with a shared P0 and nothing missing (T ≥
    ``STEADY_SCAN_MIN_LENGTH``, a small state) scan the head before the steady state instead of
    looping over it (:func:`_steady_scan`), equal to the loop to rounding; a long sequence
    (T ≥ ``PARALLEL_MIN_LENGTH``) of a small state whose covariance loop would reuse nothing
    (time-varying matrices, or steps missing in no repeating pattern) runs its covariance pass
    as a parallel prefix scan in log2(T) batched steps (:func:`_covariance_scan`), equal to the
    loop to rounding.
    """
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
    eye = torch.eye(d.n, dtype=dtype, device=device)
    # Pass 1, the covariances: P⁻_k, S_k = L_k L_kᵀ, K_k and P_k, with K_k = 0 where z_k is
    # missing (then P_k = P⁻_k).
    P = P0.expand(*cov_batch, d.n, d.n)
    grad = torch.is_grad_enabled() and any(a.requires_grad for a in (F, H, Q, R, P0))
    chunk = _checkpoint_chunk(checkpoint, d.T, grad)
    if grad and checkpoint != 0 and _steady_applies(P, F, H, Q, R, observed, seen):
        # The steady-state reuse kept under autograd (the tail's backward in closed form).
        P_prior, P_post, L, K, info = _SteadyCovariance.apply(P, F, H, Q, R, eye, d.T)
    elif grad and checkpoint != 0 and _adjoint_applies(P, F, H, Q, R, observed, seen, d.T):
        # Shared matrices with Q, R per step (the DKF's): the backward in closed form, the
        # adjoint recursion, instead of the graph of every step; no graph is kept.
        P_prior, P_post, L, K, info = _AdjointCovariance.apply(P, F, H, Q, R, eye, d.T)
    elif chunk:
        # Under autograd over a long sequence: chunks of steps whose graphs are recomputed in
        # the backward pass (the same operations, so the same numbers), so that only one
        # chunk's graph is held at a time.
        parts = []
        for k0 in range(0, d.T, chunk):
            k1 = min(k0 + chunk, d.T)
            out = _Recompute.apply(
                _covariance_steps, 5, P, F, H, Q, R, observed, seen, eye, k0, k1, True
            )
            parts.append(out)
            P = out[1][..., -1, :, :]
        P_prior, P_post, L, K, info = (torch.cat(a, dim) for a, dim in zip(
            zip(*parts, strict=True), (-3, -3, -3, -3, 0), strict=True
        ))  # fmt: skip
    elif not grad and _steady_scan_applies(P, d.n, d.T, F, H, Q, R, observed, seen):
        # Constant matrices, nothing missing: the head before the steady state as a prefix
        # scan (log2 of its length in batched steps), then the steady state.
        P_prior, P_post, L, K, info = _steady_scan(P, F, H, Q, R, eye, d.T)
    elif not grad and _parallel_applies(d.T, d.n, F, H, Q, R, observed, seen):
        # Nothing to reuse (time-varying matrices, or steps missing in no repeating pattern)
        # over a long sequence: the covariance pass as a prefix scan, log2(T) batched steps.
        P_prior, P_post, L, K, info = _covariance_scan(P, F, H, Q, R, observed, seen, eye, d.T)
    else:
        P_prior, P_post, L, K, info = _covariance_steps(
            P, F, H, Q, R, observed, seen, eye, 0, d.T, reuse=not grad
        )
    _raise_if_not_pd(info)
    # Pass 2, the means: x_k = x⁻_k + K_k (z_k - H_k x⁻_k) with x⁻_k = F_k x_{k-1} + B_k u_k is
    # the linear recursion x_k = A_k x_{k-1} + c_k, A_k = (I - K_k H_k) F_k,
    # c_k = K_k z_k + (I - K_k H_k) B_k u_k: one matrix-vector product a step. (In a partial
    # update K̃'s unobserved columns are exactly 0, so K̃ H = K̃ H̃ and K̃ z = K̃ D z.)
    I_KH = eye - K @ H
    A = I_KH @ F
    grad = grad or (torch.is_grad_enabled() and any(
        a is not None and a.requires_grad for a in (zs, x0, B, us)
    ))  # fmt: skip
    chunk = _checkpoint_chunk(checkpoint, d.T, grad)
    if not cov_batch and not chunk and (B is None or B.dim() <= 3):
        x_prior, x_post, ll, nis = _shared_means(
            zs, F, H, B, us, x0, A, K, I_KH, L, observed, seen, d.batch
        )
    else:
        c = _mv(K, zs)
        Bu = None
        if B is not None:
            Bu = _mv(B, us)
            c = c + _mv(I_KH, Bu)
        c = c.expand(*d.batch, d.T, d.n)
        x = x0.expand(*d.batch, d.n)
        if chunk:
            parts = []
            for k0 in range(0, d.T, chunk):
                k1 = min(k0 + chunk, d.T)
                (part,) = _Recompute.apply(_mean_steps, 3, x, A[..., k0:k1, :, :], c[..., k0:k1, :])
                parts.append(part)
                x = part[..., -1, :]
            x_post = torch.cat(parts, -2)
        else:
            (x_post,) = _mean_steps(x, A, c)
        # The priors and innovations follow without recursion.
        x_prev = torch.cat([x0.expand(*d.batch, d.n).unsqueeze(-2), x_post[..., :-1, :]], -2)
        x_prior = _mv(F, x_prev) if Bu is None else _mv(F, x_prev) + Bu
        y = zs - _mv(H, x_prior)
        ll, nis = _innovation_stats(y, L, observed, seen)
    ll = ll.expand(*d.batch, d.T)
    return FilterResult(
        x_prior=x_prior.expand(*d.batch, d.T, d.n),
        P_prior=P_prior.expand(*d.batch, d.T, d.n, d.n),
        x=x_post,
        P=P_post.expand(*d.batch, d.T, d.n, d.n),
        log_likelihoods=ll,
        nis=nis.expand(*d.batch, d.T),
        log_likelihood=ll.sum(-1),
    )
