"""The passes that run step by step: the covariance loop (with its bitwise reuse), the mean
recursion, and the Rauch-Tung-Striebel smoother."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from kalmanbc.filters._checks import check_matrix_shape, check_tensors
from kalmanbc.filters._reuse import StepReuse
from kalmanbc.filters.torchkf._dispatch import THRESHOLDS, scans
from kalmanbc.filters.torchkf._linalg import (
    _logdet,
    _mv,
    _solve_psd,
    _solve_triangular,
    _steps,
    _sym,
)
from kalmanbc.filters.torchkf._step import (
    FilterResult,
    _covariance_step,
    _loglik,
    _select,
    _skip_unobserved,
)
from kalmanbc.filters.torchkf.parallel import _affine_scan


def _covariance_steps(
    P: Tensor,
    F: Tensor,
    H: Tensor,
    Q: Tensor,
    R: Tensor,
    observed: Tensor | None,
    seen: Tensor | None,
    eye: Tensor,
    k0: int,
    k1: int,
    reuse: bool = False,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Steps k0..k1-1 of the covariance pass from P = P_{k0-1}: (P⁻, P, L, K) (..., k, ., .)
    and the Cholesky infos (k, ...); arguments as for :func:`_covariance_loop`."""
    return _stack_steps(*_covariance_loop(P, F, H, Q, R, observed, seen, eye, k0, k1, reuse))


def _covariance_loop(
    P: Tensor,
    F: Tensor,
    H: Tensor,
    Q: Tensor,
    R: Tensor,
    observed: Tensor | None,
    seen: Tensor | None,
    eye: Tensor,
    k0: int,
    k1: int,
    reuse: bool = False,
) -> tuple[list[Tensor], list[Tensor], list[Tensor], list[Tensor], list[Tensor], int]:
    """The steps of :func:`_covariance_steps` as lists (P⁻, P, L, K, info) up to the bitwise
    steady state, and how many steps after them repeat the last one.

    ``reuse``: steps that repeat an earlier one bit for bit reuse it (identical results); not
    under autograd, where reusing one step's tensors would change the graph, and only on the
    CPU, where looking at P's bytes is cheap (on a GPU, only the bitwise steady state with
    nothing missing, checked every 16 steps: each check synchronises).
    """
    constant = all(a.dim() == 2 for a in (F, H, Q, R))
    cpu = P.device.type == "cpu"
    nothing_missing = observed is None and seen is None
    memo = StepReuse(reuse and cpu and constant, nothing_missing)
    steady_gpu = reuse and not cpu and constant and nothing_missing
    frozen = False
    np_observed = None if observed is None or not memo.enabled else observed.numpy(force=True)
    np_seen = None if seen is None or not memo.enabled else seen.numpy(force=True)
    Fs, Hs, Qs, Rs = (_steps(a, k0, k1) for a in (F, H, Q, R))
    Pps, Ps, Ls, Ks, infos = [], [], [], [], []
    for k in range(k0, k1):
        j = memo.lookup(
            k - k0,
            P.detach().numpy() if memo.enabled else None,
            None if np_observed is None else np_observed[..., k],
            None if np_seen is None else np_seen[..., k, :],
        )
        if memo.frozen is not None or frozen:
            break  # the bitwise steady state: every later step repeats the last one
        if j is not None:
            for seq in (Pps, Ps, Ls, Ks, infos):
                seq.append(seq[j])
            P = Ps[-1]
            continue
        P_last = P
        Hk, Rk = _select(Hs[k - k0], Rs[k - k0], None if seen is None else seen[..., k, :])
        Pp, g = _covariance_step(P, Fs[k - k0], Hk, Qs[k - k0], Rk, eye)
        K, P, info = _skip_unobserved(Pp, g, None if observed is None else observed[..., k])
        Pps.append(Pp)
        Ps.append(P)
        Ls.append(g.L)
        Ks.append(K)
        infos.append(info)
        frozen = steady_gpu and k % 16 == 0 and torch.equal(P, P_last)
    # Past the steady state the last step's results stand for the remaining ones: expanded,
    # not appended one by one (one copy in the concatenation instead of a stack of T tensors).
    # The last computed step's input and output P are then equal: every later step is the same
    # function at the same point (what _SteadyCovariance's backward relies on).
    return Pps, Ps, Ls, Ks, infos, k1 - k0 - len(Ps)


def _stack_steps(
    Pps: list[Tensor],
    Ps: list[Tensor],
    Ls: list[Tensor],
    Ks: list[Tensor],
    infos: list[Tensor],
    rest: int,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """(P⁻, P, L, K, info) stacked over time from :func:`_covariance_loop`'s lists and its
    count of steps that repeat the last one."""
    seqs = (Pps, Ps, Ls, Ks, infos)
    return tuple(  # type: ignore[return-value]
        _stack_repeating(seq, rest, dim) for seq, dim in zip(seqs, (-3, -3, -3, -3, 0), strict=True)
    )


def _stack_repeating(seq: list[Tensor], rest: int, dim: int) -> Tensor:
    """``torch.stack(seq + [seq[-1]] * rest, dim)`` without building the repeated list."""
    out = torch.stack(seq, dim)
    if not rest:
        return out
    last = seq[-1].unsqueeze(dim)
    shape = list(last.shape)
    shape[dim] = rest
    return torch.cat([out, last.expand(shape)], dim)


def _mean_steps(x: Tensor, A: Tensor, c: Tensor) -> tuple[Tensor]:
    """x_k = A_k x_{k-1} + c_k over the steps of A (..., k, n, n) and c (..., k, n), from x.

    A step is one small matrix-vector product, so a Python loop over steps costs its per-call
    overhead, not its arithmetic, when the batch is small. Then (one step at most
    ``THRESHOLDS.scan_max_work`` multiply-adds, or ``recursion="scan"`` forced) the steps are
    composed as a scan (:func:`_affine_scan`): about 2·log2(32) + T/32 calls instead of T.
    Larger batches loop over steps. The choice depends on shapes (and on the choices forced
    in the forward pass, which a recomputation restores), so a forward pass and its
    recomputation agree bit for bit.
    """
    n = x.shape[-1]
    shared = A.dim() == 3
    n_A = 1 if shared else A[..., 0, :, :].numel() // (n * n)
    if scans(A.shape[-3], n, n_A, x.numel() // n) and (shared or A.shape[:-3] == c.shape[:-2]):
        return (_affine_scan(x, A, c, THRESHOLDS.scan_block),)
    if shared:
        # Time-major, batch flattened: each step is one fused x_k = c_k + x_{k-1} A_kᵀ on
        # contiguous rows, and the steps stack without a strided copy.
        batch, T = c.shape[:-2], c.shape[-2]
        cT = c.reshape(-1, T, n).transpose(0, 1).contiguous()  # (T, N, n)
        xf = x.expand(*batch, n).reshape(-1, n)
        xs = []
        for Ak, ck in zip(A.unbind(0), cT.unbind(0), strict=True):  # (unbind: see _shared_means)
            xf = torch.addmm(ck, xf, Ak.mT)
            xs.append(xf)
        return (torch.stack(xs).transpose(0, 1).reshape(*batch, T, n),)
    xs = []
    for Ak, ck in zip(A.unbind(-3), c.unbind(-2), strict=True):
        x = _mv(Ak, x) + ck
        xs.append(x)
    return (torch.stack(xs, -2),)


def _shared_means(
    zs: Tensor,
    F: Tensor,
    H: Tensor,
    B: Tensor | None,
    us: Tensor | None,
    x0: Tensor,
    A: Tensor,
    K: Tensor,
    I_KH: Tensor,
    L: Tensor,
    observed: Tensor | None,
    seen: Tensor | None,
    batch: tuple[int, ...],
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Pass 2 when the batch shares its covariances: (x⁻, x, log-likelihoods, NIS).

    Every sequence is a column: the means are held as (T, n, N) for the N = prod(batch)
    sequences, so that each step is one fused x_k = c_k + A_k x_{k-1} on contiguous columns
    (or the scan of :func:`_affine_scan` for small batches) and the priors, innovations and
    triangular solves are one product each over all steps, with no copies between layouts.
    The results are returned as (..., T, ·) views of that layout (not contiguous).
    """
    T, m = zs.shape[-2:]
    n = A.shape[-1]
    N = math.prod(batch)

    def cols(a: Tensor, width: int) -> Tensor:  # (..., T, w) -> (T, w, N)
        return a.expand(*batch, T, width).reshape(N, T, width).permute(1, 2, 0)

    def rows(a: Tensor) -> Tensor:  # (T, w, N) -> (..., T, w)
        return a.permute(2, 0, 1).reshape(*batch, T, a.shape[1])

    def bmm(M: Tensor, X: Tensor) -> Tensor:  # M (r, c) or (T, r, c), X (T, c, N)
        # Always a batched product: matmul would fold a 2-D M into one product when it needs
        # no gradient and not when it does, which changes the rounding.
        return torch.bmm(M.expand(T, *M.shape[-2:]), X)

    Z = cols(zs, m)
    C = bmm(K, Z)  # (T, n, N)
    BU = None
    if B is not None:
        assert us is not None
        BU = bmm(B, cols(us, us.shape[-1]))
        C = C + bmm(I_KH, BU)
    X0 = x0.expand(*batch, n).reshape(N, n).T  # (n, N)
    if scans(T, n, 1, N):
        X = _affine_scan(X0.T, A, C.permute(2, 0, 1), THRESHOLDS.scan_block).permute(1, 2, 0)
    else:
        xs, x = [], X0
        # unbind, not C[k]: under autograd each indexing op's backward would fill a zero
        # tensor of the whole (T, n, N) (quadratic in T); unbind's backward is one stack.
        for Ak, Ck in zip(A.unbind(0), C.unbind(0), strict=True):
            x = torch.addmm(Ck, Ak, x)
            xs.append(x)
        X = torch.stack(xs)
    X_prior = bmm(F, torch.cat([X0.unsqueeze(0), X[:-1]]))
    if BU is not None:
        X_prior = X_prior + BU
    Y = Z - bmm(H, X_prior)  # (T, m, N)
    dim: float | Tensor = float(m)
    if seen is not None:
        Y = torch.where(seen[..., None], Y, torch.zeros((), dtype=Y.dtype, device=Y.device))
        dim = seen.sum(-1, keepdim=True).to(Y.dtype)
    W = _solve_triangular(L, Y, upper=False)
    ll, nis = _loglik(
        (W * W).sum(-2),  # (T, N)
        _logdet(L)[:, None],
        dim,
        None if observed is None else observed[:, None],
    )
    return rows(X_prior), rows(X), ll.T.reshape(*batch, T), nis.T.reshape(*batch, T)


class SmootherResult(NamedTuple):
    x: Tensor  # (..., T, n)
    P: Tensor  # (..., T, n, n)
    G: Tensor  # (..., T, n, n)


def rts_smoother(result: FilterResult, F: Tensor) -> SmootherResult:
    """Rauch-Tung-Striebel smoother; equations in ``reference.rts_smoother``."""
    check_tensors({"F": F})
    T, n = result.x.shape[-2:]
    check_matrix_shape("F", F, n, n, T)
    F = F.to(dtype=result.x.dtype, device=result.x.device)
    # Every per-step tensor unbound once (see _steps): indexing per step under autograd
    # would be quadratic in T.
    x, x_prior = result.x.unbind(-2), result.x_prior.unbind(-2)
    P, P_prior = result.P.unbind(-3), result.P_prior.unbind(-3)
    Fs = _steps(F, 0, T)
    xs: list[Tensor] = [x[-1]] * T
    Ps: list[Tensor] = [P[-1]] * T
    Gs: list[Tensor] = [torch.zeros_like(P[0])] * T
    for k in range(T - 2, -1, -1):
        Pp = P_prior[k + 1]
        G = _solve_psd(Pp, Fs[k + 1] @ P[k]).mT  # P⁻ symmetric: Gᵀ = (P⁻)⁻¹ F P
        xs[k] = x[k] + _mv(G, xs[k + 1] - x_prior[k + 1])
        Ps[k] = _sym(P[k] + G @ (Ps[k + 1] - Pp) @ G.mT)
        Gs[k] = G
    return SmootherResult(torch.stack(xs, -2), torch.stack(Ps, -3), torch.stack(Gs, -3))
