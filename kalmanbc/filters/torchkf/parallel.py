"""The passes composed by prefix scans: the covariance pass as a parallel scan (Särkkä and
García-Fernández, 2021), its steady-state variant, and the blocked scan of the affine mean
recursion."""

from __future__ import annotations

import torch
from torch import Tensor

from kalmanbc.filters.torchkf._dispatch import THRESHOLDS
from kalmanbc.filters.torchkf._linalg import _eps, _mv, _small_inverse, _solve_triangular, _sym
from kalmanbc.filters.torchkf._step import _covariance_step, _gain, _select, _skip_unobserved


def _steady_scan(
    P0: Tensor, F: Tensor, H: Tensor, Q: Tensor, R: Tensor, eye: Tensor, T: int
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The covariance pass with constant matrices as a prefix scan of its head, and the
    steady state after it: :func:`_covariance_scan` over h = ``THRESHOLDS.steady_scan_head``
    steps (log2 h batched steps instead of the loop's 50-200 sequential ones); when its P over
    the last quarter of the head stays within ``THRESHOLDS.steady_scan_tol`` ulps of its last
    value, the last step's results stand for the remaining T − h steps (expanded, as the loop
    does past its bitwise steady state); otherwise h doubles, up to T. Equal to the loop to
    rounding."""
    h = min(T, THRESHOLDS.steady_scan_head)
    while True:
        out = _covariance_scan(P0, F, H, Q, R, None, None, eye, h)
        P = out[1]
        tail = P[-max(2, h // 4) :]
        spread = float((tail - P[-1]).abs().max())
        if h == T or spread <= THRESHOLDS.steady_scan_tol * _eps(P.dtype) * float(
            P[-1].abs().max()
        ):
            break
        h = min(2 * h, T)
    if h == T:
        return out
    return tuple(  # type: ignore[return-value]
        torch.cat([o, o[-1:].expand(T - h, *o.shape[1:])], 0) for o in out
    )


def _covariance_scan(
    P0: Tensor,
    F: Tensor,
    H: Tensor,
    Q: Tensor,
    R: Tensor,
    observed: Tensor | None,
    seen: Tensor | None,
    eye: Tensor,
    T: int,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The covariance pass of :func:`_covariance_steps` (P⁻, P, L, K, info) as a parallel
    prefix scan (Särkkä and García-Fernández, 2021, the covariance half of their elements).

    Step k's covariance map P_{k-1} ↦ P_k is the element e_k = (A_k, C_k, J_k): with the gain
    K̄_k = Q_k H̃_kᵀ (H̃_k Q_k H̃_kᵀ + R̃_k)⁻¹ of a step that starts from P_{k-1} = 0,
    A_k = (I − K̄_k H̃_k) F_k, C_k the Joseph-form posterior of that step and
    J_k = F_kᵀ H̃_kᵀ S̄_k⁻¹ H̃_k F_k (a missing step: A = F, C = Q, J = 0); the first element
    is P0's update itself (A = 0, C = P_0, J = 0). Two elements combine, i before j, as

        M = (I + C_i J_j)⁻¹,  A = A_j M A_i,  C = A_j M C_i A_jᵀ + C_j,
        J = A_iᵀ Mᵀ J_j A_i + J_i,

    an associative operation, so an inclusive Hillis-Steele scan (offsets 1, 2, 4, …) gives
    every P_k = C of e_1 ∘ … ∘ e_k in log2(T) batched steps instead of T sequential ones. Each
    P⁻_k = F_k P_{k-1} F_kᵀ + Q_k and its update (S, L, K, the Joseph-form P) are then
    computed for all k at once, exactly as the loop computes them from P_{k-1}: the results
    agree with the loop's to rounding (the tests hold them to 1e-12 in float64). On the CPU a
    float32 pass scans in float64: composed through the inverses, float32 round-off would
    accumulate over the levels (ten times the loop's error in P); the last step, from each
    P_{k-1} rounded to float32, is then the loop's own.
    """
    Ft, Ht, Qt, Rt = (a if a.dim() > 2 else a.expand(T, *a.shape) for a in (F, H, Q, R))
    if seen is not None:
        Ht, Rt = _select(Ht, Rt, seen)
    wide = P0.dtype != torch.float64 and P0.device.type == "cpu"
    args = [P0, Ft, Ht, Qt, Rt, eye]
    C = _scan_posteriors(*[a.double() for a in args] if wide else args, observed, T)
    C = C.to(P0.dtype)
    P_prev = torch.cat(
        [P0.expand(C.shape[:-3] + P0.shape[-2:]).unsqueeze(-3), C[..., :-1, :, :]], -3
    )
    Pp, g = _covariance_step(P_prev, Ft, Ht, Qt, Rt, eye)
    K, P, info = _skip_unobserved(Pp, g, observed)
    return Pp, P, g.L, K, info.movedim(-1, 0)


def _scan_posteriors(
    P0: Tensor,
    Ft: Tensor,
    Ht: Tensor,
    Qt: Tensor,
    Rt: Tensor,
    eye: Tensor,
    observed: Tensor | None,
    T: int,
) -> Tensor:
    """Every P_k (..., T, n, n) of :func:`_covariance_scan`'s prefix scan, from the step
    matrices stacked over time (H̃ and R̃ already reduced to the observed entries)."""
    n = P0.shape[-1]
    zero = torch.zeros((), dtype=P0.dtype, device=P0.device)
    bar = _gain(Qt, Ht, Rt, eye)
    W = _solve_triangular(bar.L, Ht @ Ft, upper=False)  # L̄⁻¹ H̃ F
    A, C, J = (eye - bar.K @ Ht) @ Ft, bar.P, W.mT @ W
    if observed is not None:
        o = observed[..., None, None]
        A, C, J = torch.where(o, A, Ft), torch.where(o, C, Qt), torch.where(o, J, zero)
    batch = torch.broadcast_shapes(A.shape[:-3], C.shape[:-3], J.shape[:-3], P0.shape[:-2])
    first_step = (a[..., 0, :, :] for a in (Ft, Ht, Qt, Rt))
    Pp0, g0 = _covariance_step(P0, *first_step, eye)
    C0 = _skip_unobserved(Pp0, g0, None if observed is None else observed[..., 0])[1]

    def first(head: Tensor, rest: Tensor) -> Tensor:
        """The element sequence at the batch shape, with e_1 replaced by ``head``."""
        tail = rest.expand(*batch, T, n, n)[..., 1:, :, :]
        return torch.cat([head.expand(*batch, 1, n, n), tail], -3)

    A = first(torch.zeros_like(eye), A)
    C = first(C0.unsqueeze(-3), C)
    J = first(torch.zeros_like(eye), J)
    d = 1
    while d < T:
        Ai, Ci, Ji = A[..., :-d, :, :], C[..., :-d, :, :], J[..., :-d, :, :]
        Aj, Cj, Jj = A[..., d:, :, :], C[..., d:, :, :], J[..., d:, :, :]
        X = eye + Ci @ Jj  # eigenvalues ≥ 1: C and J are positive semi-definite
        JA = Jj @ Ai
        if n <= THRESHOLDS.small_inverse:
            Xi = _small_inverse(X)
            MA, MC, MJA = Xi @ Ai, Xi @ Ci, Xi.mT @ JA
        else:
            LU, piv = torch.linalg.lu_factor(X)
            MAC = torch.linalg.lu_solve(LU, piv, torch.cat([Ai, Ci], -1))
            MA, MC = MAC[..., :n], MAC[..., n:]
            MJA = torch.linalg.lu_solve(LU, piv, JA, adjoint=True)
        A = torch.cat([A[..., :d, :, :], Aj @ MA], -3)
        C = torch.cat([C[..., :d, :, :], _sym(Aj @ MC @ Aj.mT + Cj)], -3)
        J = torch.cat([J[..., :d, :, :], _sym(Ai.mT @ MJA + Ji)], -3)
        d *= 2
    return C


def _affine_scan(x0: Tensor, A: Tensor, c: Tensor, block: int) -> Tensor:
    """x_k = A_k x_{k-1} + c_k for k < T from x_{-1} = x0, by blocks of ``block`` steps.

    Within a block the affine maps e_k = (A_k, c_k) are composed by an inclusive prefix scan
    (Hillis-Steele: at offset d = 1, 2, 4, …, e_k ← e_k ∘ e_{k-d}, all k at once), which gives
    (Ã_k, c̃_k) with x_k = Ã_k s + c̃_k for the block's entry state s. The entry states follow
    block by block (s' = Ã_last s + c̃_last), then every x_k in one product. Shapes: x0
    (..., n), A (T, n, n) (shared) or (..., T, n, n), c (..., T, n); returns (..., T, n).
    Exact in exact arithmetic; in floating point the sums run in another order than the plain
    loop's (differences of a few ulps, amplified by at most ‖Ã‖ within a block).
    """
    T, n = c.shape[-2:]
    if c.dtype != torch.float64 and c.device.type == "cpu":
        # The scan runs where a step is overhead-bound, so float64 costs nothing here, and its
        # sums, in another order than the loop's, then carry no float32 round-off: the result
        # rounded to float32 is at least as accurate as the float32 loop's.
        dtype = c.dtype
        x = _affine_scan(x0.double(), A.double(), c.double(), block)
        return x.to(dtype)
    C = min(block, T)
    nb = -(-T // C)
    pad = nb * C - T
    if pad:  # identity maps to fill the last block
        eye = torch.eye(n, dtype=A.dtype, device=A.device)
        A = torch.cat([A, eye.expand(*A.shape[:-3], pad, n, n)], -3)
        c = torch.cat([c, c.new_zeros(*c.shape[:-2], pad, n)], -2)
    A = A.reshape(*A.shape[:-3], nb, C, n, n)
    c = c.reshape(*c.shape[:-2], nb, C, n)
    d = 1
    while d < C:
        c = torch.cat([c[..., :d, :], _mv(A[..., d:, :, :], c[..., :-d, :]) + c[..., d:, :]], -2)
        A = torch.cat([A[..., :d, :, :], A[..., d:, :, :] @ A[..., :-d, :, :]], -3)
        d *= 2
    s, starts = x0, []
    for A_last, c_last in zip(A[..., -1, :, :].unbind(-3), c[..., -1, :].unbind(-2), strict=True):
        starts.append(s)
        s = _mv(A_last, s) + c_last
    S = torch.stack(starts, -2).unsqueeze(-2).expand(c.shape)
    x = _mv(A, S) + c
    return x.reshape(*x.shape[:-3], nb * C, n)[..., :T, :]


def _constant_affine_scan(A: Tensor, c: Tensor) -> Tensor:
    """x_j = A x_{j-1} + c_j for j < L from x_{-1} = 0, with A (d, d) constant and c (L, d):
    an inclusive prefix scan over offsets 1, 2, 4, … with the powers of A by squaring."""
    d, Ad = 1, A
    while d < c.shape[0]:
        c = torch.cat([c[:d], c[d:] + c[:-d] @ Ad.mT])
        Ad = Ad @ Ad
        d *= 2
    return c
