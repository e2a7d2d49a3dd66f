"""Which path a filter call takes: the thresholds, the predicates, and :func:`choose`.

:func:`choose` names the strategy of each of the filter's two passes from the shapes of its
inputs, whether a gradient is needed and ``backward``/``checkpoint``:

covariance pass (P⁻, S's Cholesky factor, K, P)
    ``"steady_adjoint"``  under autograd, constant matrices, a shared P0, nothing missing: a
                          graph-free loop to the bitwise steady state, its backward the adjoint
                          recursion over the head and the tail in closed form
    ``"adjoint"``         under autograd, shared F, H, P0 with Q, R constant or one per step,
                          nothing missing: a graph-free loop, its backward the adjoint recursion
    ``"chunked"``         under autograd (long sequences, or ``checkpoint``): chunks of the loop
                          whose graphs are recomputed in the backward pass
    ``"steady_scan"``     no autograd, constant matrices, a shared P0, nothing missing, a small
                          state, T ≥ ``steady_scan_min_length``: the head before the steady
                          state as a prefix scan
    ``"parallel"``        no autograd, a long sequence of a small state whose loop would reuse
                          nothing: the whole pass as a prefix scan
    ``"loop"``            otherwise: step by step (reusing steps that repeat bit for bit,
                          outside autograd)

mean pass (x⁻, x, log-likelihoods, NIS)
    ``"shared"``          covariances shared by the batch, no chunks: the sequences as the
                          columns of one (T, n, N) array
    ``"chunked"``         under autograd with chunks: recomputed in the backward pass
    ``"steps"``           otherwise: the recursion at the batch shape

The order of the tests in :func:`choose` is part of the specification (the predicates overlap:
``"steady_adjoint"`` inputs also satisfy ``"adjoint"``'s). Inside a pass, two kernel choices
depend on the shapes of each call: the mean recursion composes its steps by a blocked scan or
loops over them (``recursion``: ``"scan"`` or ``"loop"``, :func:`scans`), and batches of small
triangular systems are solved row by row or by LAPACK (``solves``: ``"elementwise"`` or
``"lapack"``, :func:`small`).

Every strategy gives the same numbers to rounding (or bit for bit, where documented): they
differ in speed and memory. :func:`forced` names the strategy to take instead (the tests hold
each one against the others); a forced strategy that does not apply to the inputs raises.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from contextvars import ContextVar
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor


@dataclass(frozen=True)
class Thresholds:
    """Where one strategy pays more than another (measured on the CPU; docs/speed.md)."""

    # Under autograd, sequences longer than this are checkpointed, in chunks of this length.
    checkpoint_length: int = 4096
    checkpoint_chunk: int = 512
    # Constant matrices: the head before the steady state is scanned from this length, over
    # steady_scan_head steps first (doubled until the scan's last quarter is within
    # steady_scan_tol ulps of P's largest entry).
    steady_scan_min_length: int = 64
    steady_scan_head: int = 128
    steady_scan_tol: float = 16.0
    # The covariance pass is a prefix scan from this many steps, for states of at most
    # parallel_max_state (small batched products); a missing pattern repeating within
    # parallel_max_period steps is reused by the loop instead.
    parallel_min_length: int = 256
    parallel_max_state: int = 8
    parallel_max_period: int = 64
    # The mean recursion is a scan in blocks of scan_block steps when one step is at most
    # scan_max_work multiply-adds (overhead-bound).
    scan_block: int = 32
    scan_max_work: int = 512
    # Triangular systems of at most small_m are solved elementwise when a batch holds at
    # least small_batch of them (LAPACK is called once per matrix, 0.3-0.4 µs each;
    # measured at m = 2: 1,024 systems with 4 right-hand sides 77 µs against LAPACK's 447 µs,
    # 204,800 with one 1.8 ms against 13.5 ms; the Cholesky factorisation itself was slower
    # elementwise below about 10⁵ matrices, so it stays LAPACK's).
    small_m: int = 3
    small_batch: int = 256
    # The scan's matrices up to this size are inverted by cofactors, elementwise.
    small_inverse: int = 3


THRESHOLDS = Thresholds()

COVARIANCE = ("steady_adjoint", "adjoint", "chunked", "steady_scan", "parallel", "loop")
MEANS = ("shared", "chunked", "steps")
_KERNELS = {"recursion": ("scan", "loop"), "solves": ("elementwise", "lapack")}


class Strategy(NamedTuple):
    """The strategies of one filter call: ``covariance`` (one of :data:`COVARIANCE`), ``means``
    (one of :data:`MEANS`) and the chunk length of each pass's recomputed chunks (0: none)."""

    covariance: str
    means: str
    covariance_chunk: int = 0
    mean_chunk: int = 0


# The forced choices, as an immutable mapping (a ContextVar default must not be mutable).
_FORCED: ContextVar[tuple[tuple[str, str], ...]] = ContextVar("kalmanbc_torchkf_forced", default=())


def _forced() -> dict[str, str]:
    return dict(_FORCED.get())


@contextlib.contextmanager
def forced(
    covariance: str | None = None,
    means: str | None = None,
    recursion: str | None = None,
    solves: str | None = None,
) -> Iterator[None]:
    """Within the block, filter calls take the named strategies (None: chosen as usual).

    ``covariance`` from :data:`COVARIANCE`, ``means`` from :data:`MEANS`, ``recursion``
    ``"scan"`` or ``"loop"``, ``solves`` ``"elementwise"`` or ``"lapack"`` (module docstring).
    Recomputed chunks and closed-form backward passes run their backward with the choices of
    their forward pass.
    """
    names = {"covariance": covariance, "means": means, "recursion": recursion, "solves": solves}
    allowed = {"covariance": COVARIANCE, "means": MEANS, **_KERNELS}
    for key, value in names.items():
        if value is not None and value not in allowed[key]:
            raise ValueError(f"{key}: expected one of {allowed[key]}, got {value!r}")
    merged = {**_forced(), **{k: v for k, v in names.items() if v is not None}}
    token = _FORCED.set(tuple(merged.items()))
    try:
        yield
    finally:
        _FORCED.reset(token)


def current() -> dict[str, str]:
    """The strategies forced now (for a backward pass to run with its forward's)."""
    return _forced()


@contextlib.contextmanager
def restored(choices: dict[str, str]) -> Iterator[None]:
    """Run with exactly ``choices`` forced (from :func:`current` in a forward pass)."""
    token = _FORCED.set(tuple(choices.items()))
    try:
        yield
    finally:
        _FORCED.reset(token)


def small(L: Tensor) -> bool:
    """Whether (..., m, m) is a batch of many small triangular systems, to be solved row by row
    (``solves="elementwise"``) rather than by LAPACK."""
    choice = _forced().get("solves")
    if choice is not None:
        return choice == "elementwise" and L.dim() > 2
    m = L.shape[-1]
    return L.dim() > 2 and m <= THRESHOLDS.small_m and L.numel() >= THRESHOLDS.small_batch * m * m


def scans(T: int, n: int, n_A: int, N: int) -> bool:
    """Whether the mean pass over T steps composes them by a scan (``recursion="scan"``): a
    step (n_A products of n×n matrices in the scan, N state vectors) is at most
    ``scan_max_work`` multiply-adds."""
    choice = _forced().get("recursion")
    if choice is not None:
        return T > 1 and choice == "scan"
    return T > 1 and n_A * n**3 + N * n <= THRESHOLDS.scan_max_work


def checkpoint_chunk(checkpoint: int | None, T: int, grad: bool, backward: str) -> int:
    """The chunk length of checkpointed recursions, 0 for none (see ``kalman_filter``): by
    default sequences longer than ``checkpoint_length`` under autograd, and never with
    ``backward="graph"`` unless ``checkpoint`` asks for chunks."""
    if not grad:
        return 0
    if checkpoint is None:
        long = THRESHOLDS.checkpoint_length < T and backward == "auto"
        return THRESHOLDS.checkpoint_chunk if long else 0
    return checkpoint if 0 < checkpoint < T else 0


def steady_applies(
    P: Tensor,
    F: Tensor,
    H: Tensor,
    Q: Tensor,
    R: Tensor,
    observed: Tensor | None,
    seen: Tensor | None,
) -> bool:
    """Constant matrices and a P0 shared by the batch, nothing missing (then a bitwise steady
    state is a fixed point of one map): where ``"steady_adjoint"`` and ``"steady_scan"`` run."""
    return all(a.dim() == 2 for a in (P, F, H, Q, R)) and observed is None and seen is None


def adjoint_applies(
    P: Tensor,
    F: Tensor,
    H: Tensor,
    Q: Tensor,
    R: Tensor,
    observed: Tensor | None,
    seen: Tensor | None,
    T: int,
) -> bool:
    """F, H and P0 shared and constant, Q and R shared, constant or time-varying (T, ., .),
    nothing missing: where ``"adjoint"`` runs."""
    return (
        all(a.dim() == 2 for a in (P, F, H))
        and all(a.dim() == 2 or (a.dim() == 3 and a.shape[0] == T) for a in (Q, R))
        and observed is None
        and seen is None
    )


def steady_scan_pays(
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
    """Whether ``"steady_scan"`` is chosen without autograd: where it applies, with a small
    state and T ≥ ``steady_scan_min_length`` (the loop would compute its 50-200 steps before
    the steady state one by one)."""
    return (
        THRESHOLDS.steady_scan_min_length <= T
        and n <= THRESHOLDS.parallel_max_state
        and steady_applies(P, F, H, Q, R, observed, seen)
    )


def parallel_pays(
    T: int,
    n: int,
    F: Tensor,
    H: Tensor,
    Q: Tensor,
    R: Tensor,
    observed: Tensor | None,
    seen: Tensor | None,
) -> bool:
    """Whether ``"parallel"`` is chosen without autograd: a long sequence (T ≥
    ``parallel_min_length``) of a small state (n ≤ ``parallel_max_state``) whose loop would
    reuse nothing: time-varying matrices, or constant ones with steps missing in a pattern that
    does not repeat (a repeating one reaches a periodic orbit the loop reuses, as nothing
    missing reaches the steady state)."""
    if THRESHOLDS.parallel_min_length > T or n > THRESHOLDS.parallel_max_state:
        return False
    if not all(a.dim() == 2 for a in (F, H, Q, R)):
        return True
    if observed is None and seen is None:
        return False
    return not repeats(observed, seen, T)


def repeats(observed: Tensor | None, seen: Tensor | None, T: int) -> bool:
    """Whether the missing pattern's second half repeats with a period of at most
    ``parallel_max_period`` steps (the same entries observed p steps apart, whole batch)."""
    cols = []
    if observed is not None:
        cols.append(observed.reshape(-1, T))
    if seen is not None:
        cols.append(seen.movedim(-2, -1).reshape(-1, T))
    pattern = torch.cat(cols, 0)[:, T // 2 :]
    return any(
        torch.equal(pattern[:, p:], pattern[:, :-p])
        for p in range(1, min(THRESHOLDS.parallel_max_period, pattern.shape[1] - 1) + 1)
    )


def choose(
    P: Tensor,
    F: Tensor,
    H: Tensor,
    Q: Tensor,
    R: Tensor,
    B: Tensor | None,
    observed: Tensor | None,
    seen: Tensor | None,
    n: int,
    T: int,
    grad_covariance: bool,
    grad: bool,
    checkpoint: int | None,
    backward: str,
) -> Strategy:
    """The strategies of a filter call (module docstring) from its prepared inputs: P the prior
    at the covariance pass's batch shape, ``observed``/``seen`` the missing pattern,
    ``grad_covariance`` whether the covariance pass needs a gradient, ``grad`` whether
    anything does. A strategy forced by :func:`forced` is taken if it applies, else raises."""
    force = _forced()
    cov_chunk = checkpoint_chunk(checkpoint, T, grad_covariance, backward)
    closed_form = grad_covariance and backward == "auto"
    steady = steady_applies(P, F, H, Q, R, observed, seen)
    adjoint = adjoint_applies(P, F, H, Q, R, observed, seen, T)
    cov = force.get("covariance")
    if cov is None:
        if closed_form and steady:
            cov = "steady_adjoint"
        elif closed_form and adjoint:
            cov = "adjoint"
        elif cov_chunk:
            cov = "chunked"
        elif not grad_covariance and steady_scan_pays(P, n, T, F, H, Q, R, observed, seen):
            cov = "steady_scan"
        elif not grad_covariance and parallel_pays(T, n, F, H, Q, R, observed, seen):
            cov = "parallel"
        else:
            cov = "loop"
    else:
        needs = {"steady_adjoint": steady, "steady_scan": steady, "adjoint": adjoint}
        if not needs.get(cov, True):
            raise ValueError(
                f"covariance: the strategy {cov!r} does not apply to these inputs (it needs "
                "shared F, H, P0, constant matrices for the steady state, nothing missing)"
            )
        if cov == "chunked" and not cov_chunk:
            cov_chunk = min(checkpoint or THRESHOLDS.checkpoint_chunk, max(T - 1, 1))
    mean_chunk = checkpoint_chunk(checkpoint, T, grad, backward)
    # P is at the covariance pass's batch shape: 2-D when the batch shares its covariances.
    shared_ok = P.dim() == 2 and (B is None or B.dim() <= 3)
    means = force.get("means")
    if means is None:
        if shared_ok and not mean_chunk:
            means = "shared"
        elif mean_chunk:
            means = "chunked"
        else:
            means = "steps"
    elif means == "shared" and not shared_ok:
        raise ValueError(
            "means: the strategy 'shared' needs covariances shared by the batch (matrices "
            "without batch dimensions, a shared P0 and missing pattern), got batched ones"
        )
    elif means == "chunked" and not mean_chunk:
        mean_chunk = min(checkpoint or THRESHOLDS.checkpoint_chunk, max(T - 1, 1))
    return Strategy(cov, means, cov_chunk if cov == "chunked" else 0, mean_chunk)
