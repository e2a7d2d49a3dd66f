"""Which path a filter call takes: the thresholds and the predicates that choose it.

The strategies are equal to each other to rounding (or bit for bit, where documented); they
differ in speed and memory only, so the choice is a function of shapes and of whether a
gradient is needed, never of values (beyond the host-side pattern checks named below).
"""

from __future__ import annotations

import torch
from torch import Tensor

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


CHECKPOINT_LENGTH = 4096  # sequences longer than this are checkpointed under autograd


CHECKPOINT_CHUNK = 512


def _checkpoint_chunk(checkpoint: int | None, T: int, grad: bool) -> int:
    """The chunk length of checkpointed recursions, 0 for none (see :func:`kalman_filter`)."""
    if not grad:
        return 0
    if checkpoint is None:
        return CHECKPOINT_CHUNK if T > CHECKPOINT_LENGTH else 0
    return checkpoint if 0 < checkpoint < T else 0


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


_SMALL_INVERSE = 3  # matrices up to this size are inverted by cofactors, elementwise


SCAN_BLOCK = 32  # block length of the mean pass's scan


SCAN_MAX_WORK = 512  # scan when one step is at most this many multiply-adds (overhead-bound)


def _scans(T: int, n: int, n_A: int, N: int) -> bool:
    """Whether the mean pass over T steps composes them by a scan: a step (n_A products of
    n×n matrices in the scan, N state vectors) is at most ``SCAN_MAX_WORK`` multiply-adds."""
    return T > 1 and n_A * n**3 + N * n <= SCAN_MAX_WORK
