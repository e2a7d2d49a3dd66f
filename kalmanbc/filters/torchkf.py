"""The differentiable torch Kalman filter: the reference equations on tensors.

The equations, shapes and conventions are those of :mod:`kalmanbc.filters.reference` (read its
module docstring): each step predicts, then updates; (x0, P0) is the state before the first
observation; the update uses the Joseph form, symmetrised, and a Cholesky factor of S that is
solved against, never inverted; an observation whose entries are all NaN (or ``mask`` False) is
predicted but not updated, and one with some NaN entries updates with its observed entries (the
selection D = diag(o) of the reference's docstring).

Every output is differentiable with respect to every input (F, H, Q, R, B, us, x0, P0 and the
observations). The batch is never looped over in Python; time is. Tensors keep their dtype
(float32 or float64, promoted to a common one) and device (CPU or CUDA).

Speed. The covariance recursion does not depend on the observed values, so it runs at the batch
shape of (F, H, Q, R, P0) and of the missing pattern only: with shared matrices and a missing
pattern that every sequence shares (or nothing missing), P, S and K are computed once per step
for the whole batch and only the means are batched. The returned covariances are then expanded
views (no copy) and the means views of the column layout below (not contiguous). With constant
matrices, a step whose P_{k-1} and pattern repeat an earlier step's bit for bit reuses its
results (outside autograd, on the CPU; :class:`kalmanbc.filters._reuse.StepReuse`): past the
steady state the covariance pass stops and its last step stands for the rest, and the results
are identical. The mean recursion that follows is one small product a step: with shared
covariances the sequences are the columns of one (T, n, N) array (:func:`_shared_means`), and
where a step is too small to pay for a Python call (small batches) the steps are composed by a
blocked prefix scan instead of looped over (:func:`_affine_scan`; equal to the loop to
rounding). Under autograd the steady state is kept too, its tail differentiated in closed
form (:class:`_SteadyCovariance`), and a pass with Q or R per step is differentiated by its
adjoint recursion (:class:`_AdjointCovariance`) instead of a graph of every step.
``torch.compile`` was measured and is not used: at n = 4-16 on the CPU a compiled step or a
compiled 16-step covariance pass is no faster than eager (a compiled step's call costs more
than its 20 eager ops) and compiles for tens of seconds.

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
    check_tensors,
    not_positive_definite,
)
from kalmanbc.filters._reuse import StepReuse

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


def _mv(A: Tensor, v: Tensor, op=torch.matmul) -> Tensor:
    """``op(A, v)`` for A (..., r, c) and v (..., c) with broadcasting batch dimensions.

    ``op`` is ``torch.matmul`` (A v) or a solve. When A has fewer batch dimensions than v and they
    match v's trailing ones (a matrix shared by a batch), v's extra dimensions become columns of
    one right-hand side: one call per A instead of one per vector.
    """
    extra = v.dim() - (A.dim() - 1)
    if extra > 0 and A.shape[:-2] == v.shape[extra:-1]:
        if A.dim() == 2 and op is torch.matmul:
            return v @ A.mT
        cols = v.reshape(-1, *v.shape[extra:]).movedim(0, -1)  # (*A batch, c, B)
        out = op(A, cols).movedim(-1, 0)
        return out.reshape(*v.shape[:-1], out.shape[-1])
    return op(A, v.unsqueeze(-1)).squeeze(-1)


SMALL_M = 3  # triangular systems of at most this size are solved elementwise ...
SMALL_BATCH = 256  # ... when a batch holds at least this many of them


def _small(L: Tensor) -> bool:
    """Whether (..., m, m) is a batch of many small matrices: LAPACK is called once per matrix
    there (0.3-0.4 µs each), while substitution row by row is a few vectorised ops. (Measured
    at m = 2: 1,024 systems with 4 right-hand sides 77 µs against LAPACK's 447 µs; 204,800 with
    one 1.8 ms against 13.5 ms. The Cholesky factorisation itself was slower elementwise below
    about 10⁵ matrices, so it stays LAPACK's.)"""
    m = L.shape[-1]
    return L.dim() > 2 and m <= SMALL_M and L.numel() >= SMALL_BATCH * m * m


def _solve_triangular(L: Tensor, b: Tensor, upper: bool) -> Tensor:
    """``torch.linalg.solve_triangular(L, b, upper=upper)`` for L (..., m, m), b (..., m, c).

    For a batch of small L, forward (or back) substitution row by row on the batch at once.
    """
    if not _small(L):
        return torch.linalg.solve_triangular(L, b, upper=upper)
    m = L.shape[-1]
    # unbind, not an index per entry: cheaper, and so is its backward (see _steps).
    Lij = [row.unsqueeze(-1).unbind(-2) for row in L.unbind(-2)]  # Lij[i][j]: (..., 1)
    rows = b.unbind(-2)
    w: list[Tensor | None] = [None] * m
    for i in range(m - 1, -1, -1) if upper else range(m):
        v = rows[i]
        for k in range(i + 1, m) if upper else range(i):
            v = v - Lij[i][k] * w[k]  # type: ignore[operator]
        w[i] = v / Lij[i][i]
    return torch.stack(w, -2)  # type: ignore[arg-type]


def _solve_lower(L: Tensor, b: Tensor) -> Tensor:
    return _solve_triangular(L, b, upper=False)


def _steps(a: Tensor, k0: int, k1: int) -> list[Tensor] | tuple[Tensor, ...]:
    """Steps k0..k1-1 of a constant (r, c) or time-varying (..., T, r, c) matrix, as a sequence.

    One slice and an unbind rather than an index per step: under autograd each indexing op's
    backward fills a zero tensor of the whole (..., T, r, c), which is quadratic in T.
    """
    return [a] * (k1 - k0) if a.dim() == 2 else a[..., k0:k1, :, :].unbind(-3)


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


class _Gain(NamedTuple):
    S: Tensor  # (..., m, m) innovation covariance
    L: Tensor  # (..., m, m) its Cholesky factor
    K: Tensor  # (..., n, m) gain
    P: Tensor  # (..., n, n) posterior covariance (Joseph form)
    info: Tensor  # (...) non-zero where S is not positive definite


def _addmm(C: Tensor, A: Tensor, B: Tensor, alpha: float = 1.0) -> Tensor:
    """C + alpha A B as one fused op where the shapes allow (2-D or 3-D), else three."""
    if A.dim() == B.dim() == C.dim() == 2:
        return torch.addmm(C, A, B, alpha=alpha)
    if A.dim() == B.dim() == C.dim() == 3 and A.shape[0] == B.shape[0] == C.shape[0]:
        return torch.baddbmm(C, A, B, alpha=alpha)
    return C + alpha * (A @ B)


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


def _logdet(L: Tensor) -> Tensor:
    """log det(L Lᵀ) (...) of Cholesky factors L (..., m, m)."""
    return 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)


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
    if _scans(T, n, 1, N):
        X = _affine_scan(X0.T, A, C.permute(2, 0, 1), SCAN_BLOCK).permute(1, 2, 0)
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


def _first_order_only() -> None:
    """Raise in a backward pass asked for its own graph (``create_graph=True``): the recomputed
    and closed-form backward passes give first-order gradients only."""
    if torch.is_grad_enabled():
        raise RuntimeError(
            "kalman_filter: second derivatives (create_graph=True) need the plain graph of "
            "every step; pass checkpoint=0"
        )


class _Recompute(torch.autograd.Function):
    """``fn(*args)`` run without a graph; the backward pass runs it again under autograd.

    The recomputation repeats the same operations on the same inputs, so values and gradients
    are those of the plain graph (the forward may reuse covariance steps that repeat bit for
    bit: the steady-state reuse under autograd); the forward keeps no per-step graph (its
    nodes, not its tiny tensors, are what fills memory over long sequences). First-order
    gradients only.
    """

    @staticmethod
    def forward(ctx, fn, n_tensors, *args):  # type: ignore[override]
        # (For the covariance steps the last argument is ``reuse``: on in this graph-free pass,
        # where reusing a bitwise-repeated step changes nothing, off in the recomputation.)
        ctx.fn = fn
        ctx.n_tensors = n_tensors
        ctx.save_for_backward(*args[:n_tensors])
        ctx.rest = args[n_tensors:]
        with torch.no_grad():
            out = fn(*args)
        ctx.mark_non_differentiable(*(o for o in out if not o.is_floating_point()))
        return out

    @staticmethod
    def backward(ctx, *grads):  # type: ignore[override]
        _first_order_only()
        inputs = [a.detach().requires_grad_(a.requires_grad) for a in ctx.saved_tensors]
        rest = (*ctx.rest[:-1], False) if ctx.fn is _covariance_steps else ctx.rest
        with torch.enable_grad():
            out = ctx.fn(*inputs, *rest)
        pairs = [
            (o, g) for o, g in zip(out, grads, strict=True) if g is not None and o.requires_grad
        ]
        wrt = [a for a in inputs if a.requires_grad]
        got = iter(
            torch.autograd.grad(
                [o for o, _ in pairs], wrt, [g for _, g in pairs], allow_unused=True
            )
            if pairs and wrt
            else [None] * len(wrt)
        )
        return (
            None,
            None,
            *(next(got) if a.requires_grad else None for a in inputs),
            *([None] * len(ctx.rest)),
        )


def _steady_applies(
    P: Tensor,
    F: Tensor,
    H: Tensor,
    Q: Tensor,
    R: Tensor,
    observed: Tensor | None,
    seen: Tensor | None,
) -> bool:
    """Whether :class:`_SteadyCovariance` runs the pass: constant matrices and a P0 shared by
    the batch, nothing missing (then a bitwise steady state is a fixed point of one map)."""
    return all(a.dim() == 2 for a in (P, F, H, Q, R)) and observed is None and seen is None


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


class _SteadyCovariance(torch.autograd.Function):
    """The covariance pass with shared constant matrices and nothing missing, under autograd,
    with the steady-state reuse kept.

    Forward: graph-free, stopping at the bitwise steady state after h steps (the T - h steps
    after it are the same function at the same point P*, so they give the same outputs).
    Backward: the h head steps by the adjoint recursion of :class:`_AdjointCovariance` (from
    the forward's own P⁻, P, L, K), and the tail in closed form.
    Every tail step has the same vector-Jacobian product V at P*, linear in the
    cotangents v_k of its outputs: the adjoint of P obeys a_k = gP_k + W_rest g_{k+1} + W_P a_{k+1}
    (W the P-input block of V, materialised by one batched VJP over a basis), a linear recursion
    with a constant matrix solved by a prefix scan, and the parameters' gradient from the tail is
    V_θ(Σ_k v_k), one VJP. The same sums as the unrolled backward, in another order.
    """

    @staticmethod
    def forward(ctx, P0, F, H, Q, R, eye, T):  # type: ignore[override]
        with torch.no_grad():
            loop = _covariance_loop(P0, F, H, Q, R, None, None, eye, 0, T, reuse=True)
        out = _stack_steps(*loop)
        # The outputs: the head's steps for its adjoint; its last P is every tail step's point.
        ctx.save_for_backward(P0, F, H, Q, R, eye, *out[:4])
        ctx.h, ctx.T = T - loop[-1], T
        ctx.mark_non_differentiable(out[4])
        return out

    @staticmethod
    def backward(ctx, *grads):  # type: ignore[override]
        _first_order_only()
        P0, F, H, Q, R, eye, *outs = ctx.saved_tensors
        h, T = ctx.h, ctx.T
        cot = [
            torch.zeros_like(o) if g is None else g for g, o in zip(grads[:4], outs, strict=True)
        ]
        inputs = [a.detach().requires_grad_(a.requires_grad) for a in (P0, F, H, Q, R)]
        tail: list[Tensor | None] = [None] * 4
        head_cot = [c[:h] for c in cot]
        if h < T:
            tail, a_last = _steady_tail(inputs[1:], outs[1][h - 1], eye, cot, h)
            head_cot[1] = torch.cat([head_cot[1][: h - 1], a_last.unsqueeze(0)])
        head_steps = (o[:h] for o in outs)  # (P⁻, P, L, K) of the head
        head_grads = _adjoint_backward(P0, F, H, Q, R, eye, *head_steps, *head_cot)
        head = [gi if a.requires_grad else None for gi, a in zip(head_grads, inputs, strict=True)]
        theta = [
            t if g is None else (g if t is None else t + g)
            for t, g in zip(head[1:], tail, strict=True)
        ]
        return (head[0], *theta, None, None)


def _adjoint_applies(
    P: Tensor,
    F: Tensor,
    H: Tensor,
    Q: Tensor,
    R: Tensor,
    observed: Tensor | None,
    seen: Tensor | None,
    T: int,
) -> bool:
    """Whether :class:`_AdjointCovariance` runs the pass under autograd: F, H and P0 shared and
    constant, Q and R shared, constant or time-varying (T, ., .), nothing missing."""
    return (
        all(a.dim() == 2 for a in (P, F, H))
        and all(a.dim() == 2 or (a.dim() == 3 and a.shape[0] == T) for a in (Q, R))
        and observed is None
        and seen is None
    )


def _cholesky_vjp(L: Tensor, gL: Tensor) -> Tensor:
    """The cotangent of S from that of its Cholesky factor L (..., m, m): S̄ = L⁻ᵀ Φ L⁻¹ with
    Φ = ½ (tril(Lᵀ L̄) + tril(Lᵀ L̄, −1)ᵀ) (Murray 2016; torch's own formula, symmetric)."""
    X = (L.mT @ gL).tril()
    X = 0.5 * (X + X.tril(-1).mT)
    X = torch.linalg.solve_triangular(L.mT, X, upper=True)
    return torch.linalg.solve_triangular(L, X, upper=False, left=False)


def _summed(g: Tensor, like: Tensor) -> Tensor:
    """A per-step cotangent (T, ., .) reduced to the shape of the argument it belongs to."""
    return g.sum(0) if like.dim() == 2 else g


class _AdjointCovariance(torch.autograd.Function):
    """The covariance pass under autograd with shared F, H, P0 and shared Q, R (constant or
    one per step), nothing missing: a graph-free forward and the adjoint recursion as the
    backward, in closed form.

    Step k maps P_{k-1} to P⁻_k = sym(F P_{k-1} Fᵀ + Q_k), S_k = H P⁻_k Hᵀ + R_k = L_k L_kᵀ,
    K_k = P⁻_k Hᵀ S_k⁻¹ and P_k = sym(A_k P⁻_k A_kᵀ + K_k R_k K_kᵀ), A_k = I − K_k H. With
    cotangents Ḡ⁻_k, Ḡ_k, L̄_k, K̄_k of the outputs (P⁻, P, L, K):

        X_k = K̄_k S_k⁻¹,   S̄_k = −sym(K_kᵀ X_k) + chol_vjp(L_k, L̄_k)
        C_k = Ḡ⁻_k + X_k H + Hᵀ S̄_k H                     (everything but the adjoint chain)
        a_{k-1} = sym(Ḡ_{k-1}) + Fᵀ sym(C_k) F + Φ_kᵀ a_k Φ_k,   a_{T-1} = sym(Ḡ_{T-1}),
        Φ_k = A_k F

    a_k is the adjoint of P_k, and a_{-1} that of P0. The Joseph form's derivative in K is
    2 ā (K S − P⁻ Hᵀ), zero at the optimal gain, which is why the gain drops out of the chain
    (the plain graph's backward carries it as a rounding-level term). Then, for every step at
    once, M̄_k = sym(C_k) + A_kᵀ a_k A_k and

        Q̄_k = M̄_k,   R̄_k = S̄_k + K_kᵀ a_k K_k,   F̄ = Σ_k M̄_k F (P_{k-1} + P_{k-1}ᵀ),
        H̄ = Σ_k (X_kᵀ + 2 S̄_k H − 2 K_kᵀ a_k A_k) P⁻_k

    (sums over k for a constant Q or R). The chain is two small products a step; the plain
    graph's backward is about 40 autograd nodes a step. First-order gradients only.
    """

    @staticmethod
    def forward(ctx, P0, F, H, Q, R, eye, T):  # type: ignore[override]
        with torch.no_grad():
            out = _covariance_steps(P0, F, H, Q, R, None, None, eye, 0, T)
        ctx.save_for_backward(P0, F, H, Q, R, eye, *out[:4])
        ctx.mark_non_differentiable(out[4])
        ctx.set_materialize_grads(False)
        return out

    @staticmethod
    def backward(ctx, gPp, gP, gL, gK, _):  # type: ignore[override]
        _first_order_only()
        P0, F, H, Q, R, eye, Pp, P, L, K = ctx.saved_tensors
        grads = _adjoint_backward(P0, F, H, Q, R, eye, Pp, P, L, K, gPp, gP, gL, gK)
        needs = ctx.needs_input_grad[:5]
        return (*(g if need else None for g, need in zip(grads, needs, strict=True)), None, None)


def _adjoint_backward(
    P0: Tensor,
    F: Tensor,
    H: Tensor,
    Q: Tensor,
    R: Tensor,
    eye: Tensor,
    Pp: Tensor,
    P: Tensor,
    L: Tensor,
    K: Tensor,
    gPp: Tensor | None,
    gP: Tensor | None,
    gL: Tensor | None,
    gK: Tensor | None,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The gradients (P̄0, F̄, H̄, Q̄, R̄) of :class:`_AdjointCovariance`'s pass from the
    cotangents of its outputs (P⁻, P, L, K) (T, ., .) (None: zero), by the adjoint recursion of
    its docstring; Q̄ and R̄ have the shapes of Q and R (summed over steps when constant)."""
    T = Pp.shape[0]
    A = eye - K @ H  # (T, n, n)
    C = torch.zeros_like(Pp) if gPp is None else gPp
    gS = None
    gH = H.new_zeros(T, *H.shape)
    if gK is not None:
        X = torch.cholesky_solve(gK.mT, L).mT  # K̄ S⁻¹ (S is symmetric)
        C = C + X @ H
        gS = -_sym(K.mT @ X)
        gH = gH + X.mT @ Pp
    if gL is not None:
        gS_L = _cholesky_vjp(L, gL)
        gS = gS_L if gS is None else gS + gS_L
    if gS is not None:
        C = C + H.mT @ gS @ H
        gH = gH + 2.0 * (gS @ H) @ Pp
    C = _sym(C)
    G = None if gP is None else _sym(gP)
    D = F.mT @ C @ F  # (T, n, n): step k's share of the adjoint of P_{k-1}
    Phi = A @ F
    a = G[-1] if G is not None else torch.zeros_like(P0)
    adj = [a]
    for k in range(T - 1, 0, -1):  # a_{k-1} = sym(Ḡ_{k-1}) + D_k + Φ_kᵀ a_k Φ_k
        a = torch.addmm(D[k] if G is None else D[k] + G[k - 1], Phi[k].mT, a @ Phi[k])
        adj.append(a)
    gP0 = torch.addmm(D[0], Phi[0].mT, a @ Phi[0])
    a = _sym(torch.stack(adj[::-1]))  # a_k for k = 0 … T-1
    aA = a @ A
    M = C + A.mT @ aA
    P_prev = torch.cat([P0.unsqueeze(0), P[:-1]])
    gF = (M @ F @ (P_prev + P_prev.mT)).sum(0)
    gH = (gH - 2.0 * (K.mT @ aA) @ Pp).sum(0)
    gR = K.mT @ a @ K
    if gS is not None:
        gR = gR + gS
    return gP0, gF, gH, _summed(M, Q), _summed(gR, R)


def _steady_tail(
    theta: list[Tensor], P_star: Tensor, eye: Tensor, cot: list[Tensor], h: int
) -> tuple[list[Tensor | None], Tensor]:
    """The tail steps h..T-1 of :class:`_SteadyCovariance`'s backward: the gradients of
    (F, H, Q, R) through them, and the adjoint a_{h-1} of the head's last P (its own cotangent
    included). ``cot``: the cotangents of (P⁻, P, L, K), each (T, ., .)."""
    T = cot[0].shape[0]
    th = [a.detach().requires_grad_(a.requires_grad) for a in theta]
    Pst = P_star.detach().requires_grad_(True)
    with torch.enable_grad():
        Pp, g = _covariance_step(Pst, *th, eye)
        outs = (Pp, g.P, g.L, g.K)
    sizes = [o.numel() for o in outs]
    D, n2 = sum(sizes), sizes[1]
    # W (n², D): the vector-Jacobian product into the step's input P, one column per basis
    # cotangent of its outputs (one batched VJP).
    E = torch.eye(D, dtype=Pst.dtype, device=Pst.device)
    offs = [sum(sizes[:i]) for i in range(4)]
    basis = [
        E[:, o : o + z].reshape(D, *t.shape) for o, z, t in zip(offs, sizes, outs, strict=True)
    ]
    (Wt,) = torch.autograd.grad(outs, Pst, basis, is_grads_batched=True, retain_graph=True)
    W = Wt.reshape(D, n2).mT
    W_P = W[:, offs[1] : offs[1] + n2]
    W_rest = torch.cat([W[:, : offs[1]], W[:, offs[2] :]], 1)
    flat = [c.reshape(T, -1) for c in cot]
    g_rest = torch.cat([flat[0], flat[2], flat[3]], 1)
    # a_k = gP_k + W_rest g_rest_{k+1} + W_P a_{k+1} (k = T-2 … h-1), a_{T-1} = gP_{T-1}: in
    # reversed time j = T-1-k, a linear recursion with the constant matrix W_P.
    c = flat[1][h - 1 :].flip(0)
    c = torch.cat([c[:1], c[1:] + g_rest[h:].flip(0) @ W_rest.mT])
    a = _constant_affine_scan(W_P, c).flip(0)  # a[i] is a_{h-1+i}
    total = [flat[0][h:].sum(0), a[1:].sum(0), flat[2][h:].sum(0), flat[3][h:].sum(0)]
    total = [t.reshape(o.shape) for t, o in zip(total, outs, strict=True)]
    wrt = [t for t in th if t.requires_grad]
    got = iter(torch.autograd.grad(outs, wrt, total, allow_unused=True) if wrt else [])
    grads = [next(got) if t.requires_grad else None for t in th]
    return grads, a[0].reshape(P_star.shape)


def _constant_affine_scan(A: Tensor, c: Tensor) -> Tensor:
    """x_j = A x_{j-1} + c_j for j < L from x_{-1} = 0, with A (d, d) constant and c (L, d):
    an inclusive prefix scan over offsets 1, 2, 4, … with the powers of A by squaring."""
    d, Ad = 1, A
    while d < c.shape[0]:
        c = torch.cat([c[:d], c[d:] + c[:-d] @ Ad.mT])
        Ad = Ad @ Ad
        d *= 2
    return c


CHECKPOINT_LENGTH = 4096  # sequences longer than this are checkpointed under autograd
CHECKPOINT_CHUNK = 512


def _checkpoint_chunk(checkpoint: int | None, T: int, grad: bool) -> int:
    """The chunk length of checkpointed recursions, 0 for none (see :func:`kalman_filter`)."""
    if not grad:
        return 0
    if checkpoint is None:
        return CHECKPOINT_CHUNK if T > CHECKPOINT_LENGTH else 0
    return checkpoint if 0 < checkpoint < T else 0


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


PARALLEL_MIN_LENGTH = 256  # the covariance pass is a prefix scan from this many steps ...
PARALLEL_MAX_STATE = 8  # ... for states of at most this dimension (small batched products)
PARALLEL_MAX_PERIOD = 64  # a missing pattern repeating within this many steps is reused instead


def _parallel_applies(
    T: int,
    n: int,
    F: Tensor,
    H: Tensor,
    Q: Tensor,
    R: Tensor,
    observed: Tensor | None,
    seen: Tensor | None,
) -> bool:
    """Whether the forward covariance pass runs as :func:`_covariance_scan`: a long sequence
    (T ≥ ``PARALLEL_MIN_LENGTH``) of a small state (n ≤ ``PARALLEL_MAX_STATE``) whose loop
    would reuse nothing: time-varying matrices, or constant ones with steps missing in a
    pattern that does not repeat (a repeating one reaches a periodic orbit the loop reuses, as
    nothing missing reaches the steady state)."""
    if T < PARALLEL_MIN_LENGTH or n > PARALLEL_MAX_STATE:
        return False
    if not all(a.dim() == 2 for a in (F, H, Q, R)):
        return True
    if observed is None and seen is None:
        return False
    return not _repeats(observed, seen, T)


STEADY_SCAN_MIN_LENGTH = 64  # constant matrices: the head before the steady state is scanned
STEADY_SCAN_HEAD = 128  # ... over this many steps first (doubled until the scan has settled)
STEADY_SCAN_TOL = 16.0  # settled: the last quarter within this many ulps of P's largest entry


def _steady_scan_applies(
    P: Tensor,
    n: int,
    T: int,
    F: Tensor,
    H: Tensor,
    Q: Tensor,
    R: Tensor,
    observed: Tensor | None,
    seen: Tensor | None,
) -> bool:
    """Whether the forward covariance pass runs as :func:`_steady_scan`: constant matrices and
    a P0 shared by the batch, nothing missing, a small state and T ≥ ``STEADY_SCAN_MIN_LENGTH``
    (the loop would compute its 50-200 steps before the steady state one by one)."""
    return (
        T >= STEADY_SCAN_MIN_LENGTH
        and n <= PARALLEL_MAX_STATE
        and _steady_applies(P, F, H, Q, R, observed, seen)
    )


def _steady_scan(
    P0: Tensor, F: Tensor, H: Tensor, Q: Tensor, R: Tensor, eye: Tensor, T: int
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The covariance pass with constant matrices as a prefix scan of its head, and the
    steady state after it: :func:`_covariance_scan` over h = ``STEADY_SCAN_HEAD`` steps (log2 h
    batched steps instead of the loop's 50-200 sequential ones); when its P over the last
    quarter of the head stays within ``STEADY_SCAN_TOL`` ulps of its last value, the last
    step's results stand for the remaining T − h steps (expanded, as the loop does past its
    bitwise steady state); otherwise h doubles, up to T. Equal to the loop to rounding."""
    h = min(T, STEADY_SCAN_HEAD)
    while True:
        out = _covariance_scan(P0, F, H, Q, R, None, None, eye, h)
        P = out[1]
        tail = P[-max(2, h // 4) :]
        spread = float((tail - P[-1]).abs().max())
        if h == T or spread <= STEADY_SCAN_TOL * _eps(P.dtype) * float(P[-1].abs().max()):
            break
        h = min(2 * h, T)
    if h == T:
        return out
    return tuple(  # type: ignore[return-value]
        torch.cat([o, o[-1:].expand(T - h, *o.shape[1:])], 0) for o in out
    )


def _repeats(observed: Tensor | None, seen: Tensor | None, T: int) -> bool:
    """Whether the missing pattern's second half repeats with a period of at most
    ``PARALLEL_MAX_PERIOD`` steps (the same entries observed p steps apart, whole batch)."""
    cols = []
    if observed is not None:
        cols.append(observed.reshape(-1, T))
    if seen is not None:
        cols.append(seen.movedim(-2, -1).reshape(-1, T))
    pattern = torch.cat(cols, 0)[:, T // 2 :]
    return any(
        torch.equal(pattern[:, p:], pattern[:, :-p])
        for p in range(1, min(PARALLEL_MAX_PERIOD, pattern.shape[1] - 1) + 1)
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
        if n <= _SMALL_INVERSE:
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


_SMALL_INVERSE = 3  # matrices up to this size are inverted by cofactors, elementwise


def _small_inverse(X: Tensor) -> Tensor:
    """X⁻¹ for (..., n, n), n ≤ 3, by cofactors over the batch: a batched LU of many 2×2 or 3×3
    matrices costs its per-matrix overhead. For the scan's X = I + C J, whose determinant is at
    least 1, no pivoting is needed."""
    n = X.shape[-1]
    if n == 1:
        return 1.0 / X
    x = [[X[..., i, j] for j in range(n)] for i in range(n)]
    if n == 2:
        adj = [[x[1][1], -x[0][1]], [-x[1][0], x[0][0]]]
        det = x[0][0] * x[1][1] - x[0][1] * x[1][0]
    else:

        def cof(i: int, j: int) -> Tensor:
            r = [k for k in range(3) if k != i]
            c = [k for k in range(3) if k != j]
            minor = x[r[0]][c[0]] * x[r[1]][c[1]] - x[r[0]][c[1]] * x[r[1]][c[0]]
            return minor if (i + j) % 2 == 0 else -minor

        adj = [[cof(j, i) for j in range(3)] for i in range(3)]
        det = x[0][0] * adj[0][0] + x[0][1] * adj[1][0] + x[0][2] * adj[2][0]
    out = torch.stack([torch.stack(row, -1) for row in adj], -2)
    return out / det[..., None, None]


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


SCAN_BLOCK = 32  # block length of the mean pass's scan
SCAN_MAX_WORK = 512  # scan when one step is at most this many multiply-adds (overhead-bound)


def _scans(T: int, n: int, n_A: int, N: int) -> bool:
    """Whether the mean pass over T steps composes them by a scan: a step (n_A products of
    n×n matrices in the scan, N state vectors) is at most ``SCAN_MAX_WORK`` multiply-adds."""
    return T > 1 and n_A * n**3 + N * n <= SCAN_MAX_WORK


def _mean_steps(x: Tensor, A: Tensor, c: Tensor) -> tuple[Tensor]:
    """x_k = A_k x_{k-1} + c_k over the steps of A (..., k, n, n) and c (..., k, n), from x.

    A step is one small matrix-vector product, so a Python loop over steps costs its per-call
    overhead, not its arithmetic, when the batch is small. Then (one step at most
    ``SCAN_MAX_WORK`` multiply-adds) the steps are composed as a scan (:func:`_affine_scan`):
    about 2·log2(32) + T/32 calls instead of T. Larger batches loop over steps. The choice
    depends on shapes only, so a forward pass and its recomputation agree bit for bit.
    """
    n = x.shape[-1]
    shared = A.dim() == 3
    n_A = 1 if shared else A[..., 0, :, :].numel() // (n * n)
    if _scans(A.shape[-3], n, n_A, x.numel() // n) and (shared or A.shape[:-3] == c.shape[:-2]):
        return (_affine_scan(x, A, c, SCAN_BLOCK),)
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


def _solve_psd(A: Tensor, b: Tensor) -> Tensor:
    """A⁻¹ b for symmetric PSD A; where A is singular, the minimum-norm solution A⁺ b."""
    X, info = torch.linalg.solve_ex(A, b)
    if bool((info != 0).any()):
        X = torch.where((info != 0)[..., None, None], torch.linalg.pinv(A, hermitian=True) @ b, X)
    return X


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
