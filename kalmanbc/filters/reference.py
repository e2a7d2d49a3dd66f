"""The numpy reference Kalman filter, in float64.

Model (one step k = 1..T, the prior x0, P0 being the state *before* the first observation)::

    x_k = F_k x_{k-1} + B_k u_k + w_k,   w_k ~ N(0, Q_k)
    z_k = H_k x_k + v_k,                 v_k ~ N(0, R_k)

Each step predicts, then updates with z_k, exactly as filterpy's ``KalmanFilter.batch_filter``
(with ``update_first=False``) does. Predict::

    x⁻ = F x + B u
    P⁻ = F P Fᵀ + Q

Update (S is Cholesky-factorised, S = L Lᵀ, and solved; never inverted)::

    y = z - H x⁻                  innovation
    S = H P⁻ Hᵀ + R               innovation covariance
    K = P⁻ Hᵀ S⁻¹                 gain
    x = x⁻ + K y
    P = (I - K H) P⁻ (I - K H)ᵀ + K R Kᵀ    Joseph form, then symmetrised
    log p(z | past) = -½ (m log 2π + log det S + yᵀ S⁻¹ y),   NIS = yᵀ S⁻¹ y

Missing observations. A step whose observation is missing (NaN in every entry of z, or ``mask``
False) is predicted but not updated; it adds nothing to the log-likelihood and its NIS is NaN. A
step where only some entries of z are NaN is updated with the observed entries o ⊆ {1..m}: z_o,
the rows H_o of H and the block R_oo of R, so y_o = z_o - H_o x⁻, S_o = H_o P⁻ H_oᵀ + R_oo,
K_o = P⁻ H_oᵀ S_o⁻¹, and the log-likelihood and NIS are over |o| dimensions. It is computed at full
size with the selection D = diag(o) (the same numbers, and batchable)::

    H̃ = D H,   R̃ = D R D + (I - D),   ỹ = D y
    S̃ = D S D + (I - D)  (S_o, and 1 on the diagonal of the unobserved rows),   K̃ = [K_o | 0]

so that x, P, log det S̃ = log det S_o and ỹᵀ S̃⁻¹ ỹ = y_oᵀ S_o⁻¹ y_o are those of the selected rows.

Everything is batched over leading dimensions ``...`` that broadcast (see
:mod:`kalmanbc.filters._checks` for the shapes). The whole-sequence filter runs in two passes.
The covariances do not depend on the observed values, so the first pass computes P⁻, S, K and P
at the batch shape of (F, H, Q, R, P0) and of the pattern of missing entries only: with shared
matrices and a missing pattern that is the same in every sequence (or nothing missing), once for
the whole batch (the returned covariances are then read-only broadcast views). With constant
matrices, a step whose P_{k-1} and pattern equal, bit for bit, those of an earlier step repeats
that step's P⁻, S, K and P, so they are reused (identical results): past the steady state, with
or without missing steps, the covariance pass costs one hash a step. The second
pass runs the means as the equivalent linear recursion x_k = (I - K_k H_k)(F_k x_{k-1} + B_k u_k)
+ K_k z_k, one matrix-vector product a step; priors, innovations, log-likelihoods and NIS then
follow for all steps at once.

:mod:`kalmanbc.filters.torchkf` implements the same equations on tensors.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from kalmanbc.filters._checks import (
    check_control,
    check_covariance,
    check_filter_inputs,
    check_finite,
    check_last2,
    check_mask,
    check_matrix_shape,
    check_real,
    check_state_shape,
    failing_cholesky_index,
    not_positive_definite,
)
from kalmanbc.filters._reuse import StepReuse

_LOG_2PI = float(np.log(2.0 * np.pi))
_EPS64 = float(np.finfo(np.float64).eps)


class Update(NamedTuple):
    """Result of :func:`update`: posterior and innovation statistics."""

    x: np.ndarray  # (..., n) posterior mean
    P: np.ndarray  # (..., n, n) posterior covariance
    y: np.ndarray  # (..., m) innovation z - H x⁻
    S: np.ndarray  # (..., m, m) innovation covariance
    K: np.ndarray  # (..., n, m) Kalman gain
    log_likelihood: np.ndarray  # (...) log N(y; 0, S); 0 where missing
    nis: np.ndarray  # (...) yᵀ S⁻¹ y; NaN where missing


class FilterResult(NamedTuple):
    """Result of :func:`kalman_filter` over a sequence of T observations."""

    x_prior: np.ndarray  # (..., T, n) predicted means x⁻_k
    P_prior: np.ndarray  # (..., T, n, n) predicted covariances P⁻_k
    x: np.ndarray  # (..., T, n) filtered means
    P: np.ndarray  # (..., T, n, n) filtered covariances
    log_likelihoods: np.ndarray  # (..., T) per-step log-likelihood, 0 where missing
    nis: np.ndarray  # (..., T) normalised innovation squared, NaN where missing
    log_likelihood: np.ndarray  # (...) sum of the per-step log-likelihoods


class SmootherResult(NamedTuple):
    """Result of :func:`rts_smoother`."""

    x: np.ndarray  # (..., T, n) smoothed means
    P: np.ndarray  # (..., T, n, n) smoothed covariances
    G: np.ndarray  # (..., T, n, n) smoother gains (the last one is zero)


def _mT(a: np.ndarray) -> np.ndarray:
    return a.swapaxes(-1, -2)  # the method: np.swapaxes adds a dispatch layer per call


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + _mT(a))


def _mv(A: np.ndarray, v: np.ndarray, op=np.matmul) -> np.ndarray:
    """``op(A, v)`` for A (..., r, c) and v (..., c) with broadcasting batch dimensions.

    ``op`` is ``np.matmul`` (A v) or a solve. When A has fewer batch dimensions than v and they
    match v's trailing ones (a matrix shared by a batch), v's extra dimensions become columns of
    one right-hand side: one call per A instead of one per vector.
    """
    extra = v.ndim - (A.ndim - 1)
    if extra > 0 and A.shape[:-2] == v.shape[extra:-1]:
        if A.ndim == 2 and op is np.matmul:
            return v @ A.T
        cols = np.moveaxis(v.reshape(-1, *v.shape[extra:]), 0, -1)  # (*A batch, c, B)
        out = np.moveaxis(op(A, cols), -1, 0)
        return out.reshape(*v.shape[:-1], out.shape[-1])
    if op is not np.matmul and A.ndim > v.ndim + 1:
        # numpy < 2 reads a right-hand side of one dimension fewer than A as a stack of vectors,
        # not as a matrix to broadcast: give it A's batch so every version solves the same.
        v = np.broadcast_to(v, (*A.shape[:-2], v.shape[-1]))
    return op(A, v[..., None])[..., 0]


def _at(a: np.ndarray, k: int) -> np.ndarray:
    """Step k of a constant (ndim 2) or time-varying (time axis -3) matrix."""
    return a if a.ndim == 2 else a[..., k, :, :]


def _predict(x, P, F, Q, Bu):
    x = _mv(F, x) if Bu is None else _mv(F, x) + Bu
    return x, _sym(F @ P @ _mT(F) + Q)


def innovation_covariance(P_prior: np.ndarray, H: np.ndarray, R: np.ndarray) -> np.ndarray:
    """S = H P⁻ Hᵀ + R (..., m, m), as computed in the update (not symmetrised: the Cholesky
    factorisation reads its lower triangle). Shapes: P_prior (..., n, n), H (..., m, n),
    R (..., m, m), broadcasting."""
    return _innovation_covariance(H @ P_prior, H, R)


def _innovation_covariance(HP: np.ndarray, H: np.ndarray, R: np.ndarray) -> np.ndarray:
    return HP @ _mT(H) + R


def _gain(P, H, R, observed, step: int):
    """The covariance half of an update: (S, L, K, P) with S = L Lᵀ and the Joseph-form P.

    ``observed`` is None (all observed) or a bool array of P's batch shape; where a step is not
    observed, S may be anything and is replaced by I before factorising (its K is unused). S is
    left as computed: the Cholesky factorisation reads only its lower triangle.
    """
    HP = H @ P
    S = _innovation_covariance(HP, H, R)
    S, L = _cholesky_S(S, observed, step)
    # K = P Hᵀ S⁻¹, i.e. Kᵀ = L⁻ᵀ L⁻¹ H P: two triangular solves (numpy's batched solve).
    K = _mT(np.linalg.solve(_mT(L), np.linalg.solve(L, HP)))
    I_KH = np.eye(P.shape[-1]) - K @ H
    return S, L, K, _sym(I_KH @ P @ _mT(I_KH) + K @ R @ _mT(K))


def _cholesky_S(S, observed, step: int, formula: str = "H P⁻ Hᵀ + R"):
    """(S, L): the Cholesky factor L of an innovation covariance S (..., m, m), S = L Lᵀ.

    ``observed`` is None (all observed) or a bool array of S's batch shape; only the observed
    steps need a factorisation, so where one fails the unobserved ones are set to I and it is
    tried again (and that S is returned). The failing element is then found by factorising one
    at a time (eigenvalues can be positive where Cholesky still fails) and named in the error.
    """
    try:
        return S, np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        if observed is not None:
            S = np.where(observed[..., None, None], S, np.eye(S.shape[-1]))
        try:
            return S, np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            raise not_positive_definite(step, failing_cholesky_index(S), formula) from None


def _select(H, R, seen):
    """H̃ = D H and R̃ = D R D + (I - D) for D = diag(seen) (module docstring); seen (..., m) bool.

    ``seen`` None means every entry is observed: H and R are returned as they are.
    """
    if seen is None:
        return H, R
    H = np.where(seen[..., :, None], H, 0.0)
    R = np.where(seen[..., :, None] & seen[..., None, :], R, np.eye(R.shape[-1]))
    return H, R


def _missing_pattern(zs, mask):
    """(zs with NaN at 0, observed steps (..., T) or None, observed entries (..., T, m) or None).

    A step is observed unless every entry of z_k is NaN or mask_k is False; the entries are
    returned only when some observed step has a NaN entry (a partial update). Each pattern is
    reduced to one sequence (shape (T,) or (T, m)) when every sequence of the batch shares it,
    so that the covariance pass stays shared.
    """
    nan = np.isnan(zs)
    if mask is None and not nan.any():
        return zs, None, None
    observed = ~nan.all(-1)
    if mask is not None:
        observed = observed & mask
    seen = None
    if (nan.any(-1) & observed).any():
        seen = ~nan & observed[..., None]
        seen = _shared(seen, 2)
    return np.where(nan, 0.0, zs), _shared(observed, 1), seen


def _shared(a, core: int):
    """``a`` reduced to its last ``core`` axes when it is the same in every batch element."""
    if a.ndim == core:
        return a
    flat = a.reshape(-1, *a.shape[-core:])
    return flat[0] if (flat == flat[:1]).all() else a


def _innovation_stats(y, L, observed, seen=None):
    """Log-likelihood log N(y; 0, L Lᵀ) and NIS yᵀ (L Lᵀ)⁻¹ y over any batch (time included).

    With ``seen`` (..., m), y's unobserved entries are zeroed and the dimension is |seen|: with
    the factor L of S̃ (module docstring), these are the statistics of the observed entries.
    """
    dim = y.shape[-1]
    if seen is not None:
        y = np.where(seen, y, 0.0)
        dim = seen.sum(-1)
    w = _mv(L, y, np.linalg.solve)  # L w = y, so |w|² = yᵀ S⁻¹ y
    nis = np.sum(w * w, axis=-1)
    logdet = 2.0 * np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
    ll = -0.5 * (dim * _LOG_2PI + logdet + nis)
    if observed is not None:
        ll = np.where(observed, ll, 0.0)
        nis = np.where(observed, nis, np.nan)
    return ll, nis


def predict(
    x: np.ndarray,
    P: np.ndarray,
    F: np.ndarray,
    Q: np.ndarray,
    B: np.ndarray | None = None,
    u: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Predict one step: ``x⁻ = F x + B u``, ``P⁻ = F P Fᵀ + Q`` (symmetrised).

    Shapes: x (..., n), P (..., n, n), F and Q (..., n, n), B (..., n, k), u (..., k).
    """
    check_real({"x": x, "P": P, "F": F, "Q": Q, "B": B, "u": u})
    x, P, F, Q = (np.asarray(a, dtype=np.float64) for a in (x, P, F, Q))
    n = _check_state(x, P)
    check_last2("F", F, n, n)
    check_last2("Q", Q, n, n)
    check_finite("F", F)
    check_covariance("Q", Q, _EPS64)
    Bu = None
    if (B is None) != (u is None):
        raise ValueError("B and u: expected both or neither")
    if B is not None:
        B, u = np.asarray(B, dtype=np.float64), np.asarray(u, dtype=np.float64)
        check_control(B, u, n)
        Bu = _mv(B, u)
    return _predict(x, P, F, Q, Bu)


def update(
    x: np.ndarray,
    P: np.ndarray,
    z: np.ndarray,
    H: np.ndarray,
    R: np.ndarray,
    mask: np.ndarray | None = None,
) -> Update:
    """Update with one observation (equations in the module docstring).

    Shapes: x (..., n), P (..., n, n), z (..., m), H (..., m, n), R (..., m, m), mask (...) bool
    with True where z is used. A z whose entries are all NaN (or mask False) is missing: x and P
    are returned unchanged, the log-likelihood is 0 and the NIS NaN. A z with some NaN entries
    is used through its observed entries (module docstring); its y is 0 in the others, and S and
    K are the full-size S̃ and K̃.
    """
    check_real({"x": x, "P": P, "z": z, "H": H, "R": R})
    x, P, z, H, R = (np.asarray(a, dtype=np.float64) for a in (x, P, z, H, R))
    n = _check_state(x, P)
    if z.ndim < 1:
        raise ValueError(f"z: expected shape (..., m), got {tuple(z.shape)}")
    m = z.shape[-1]
    check_last2("H", H, m, n)
    check_last2("R", R, m, m)
    check_finite("z", z, allow_nan=True)
    check_finite("H", H)
    check_covariance("R", R, _EPS64)
    if mask is not None:
        check_mask("mask", mask)
    # One step is a sequence of length 1: the same pattern rules as the whole-sequence filter.
    z, observed, seen = _missing_pattern(
        z[..., None, :], None if mask is None else np.asarray(mask, dtype=bool)[..., None]
    )
    z = z[..., 0, :]
    observed = np.ones((), bool) if observed is None else observed[..., 0]
    seen = None if seen is None else seen[..., 0, :]
    H, R = _select(H, R, seen)
    batch = np.broadcast_shapes(observed.shape, P.shape[:-2], x.shape[:-1])
    P = np.broadcast_to(P, (*batch, n, n))
    S, L, K, P_post = _gain(P, H, R, observed, step=0)
    y = z - _mv(H, x)
    x_post = np.where(observed[..., None], x + _mv(K, y), x)
    P_post = np.where(observed[..., None, None], P_post, P)
    ll, nis = _innovation_stats(y, L, observed, seen)
    if seen is not None:
        y = np.where(seen, y, 0.0)
    return Update(x_post, P_post, y, _sym(S), K, ll, nis)


def _check_state(x: np.ndarray, P: np.ndarray) -> int:
    n = check_state_shape(x, P)
    check_finite("x", x)
    check_covariance("P", P, _EPS64)
    return n


def kalman_filter(
    zs: np.ndarray,
    F: np.ndarray,
    H: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    x0: np.ndarray,
    P0: np.ndarray,
    B: np.ndarray | None = None,
    us: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    validate: bool = True,
) -> FilterResult:
    """Filter a whole sequence: for k = 1..T, predict with F_k, Q_k, B_k u_k, then update with z_k.

    Shapes: zs (..., T, m); x0 (..., n); P0 (..., n, n); F (n, n) or (..., T, n, n);
    H (m, n) or (..., T, m, n); Q (n, n) or (..., T, n, n); R (m, m) or (..., T, m, m);
    B (n, k) or (..., T, n, k) with us (..., T, k); mask (..., T) bool, True where z_k is used.
    (x0, P0) is the prior before the first observation. Raises ``ValueError`` on bad input before
    any work, and names the step where S is not positive definite.
    """
    check_real({"zs": zs, "F": F, "H": H, "Q": Q, "R": R, "x0": x0, "P0": P0, "B": B, "us": us})
    zs, F, H, Q, R, x0, P0 = (np.asarray(a, dtype=np.float64) for a in (zs, F, H, Q, R, x0, P0))
    if B is not None:
        B = np.asarray(B, dtype=np.float64)
    if us is not None:
        us = np.asarray(us, dtype=np.float64)
    if mask is not None:
        check_mask("mask", mask)
        mask = np.asarray(mask, dtype=bool)
    d = check_filter_inputs(zs, F, H, Q, R, x0, P0, B, us, mask, values=validate)
    zs, observed, seen = _missing_pattern(zs, mask)
    # The covariance recursion depends on F, H, Q, R, P0 and which entries are observed, never
    # on the observed values: run it at the batch shape of those arguments only.
    cov_batch = np.broadcast_shapes(
        *(a.shape[:-3] for a in (F, H, Q, R) if a.ndim > 2),
        P0.shape[:-2],
        () if observed is None else observed.shape[:-1],
        () if seen is None else seen.shape[:-2],
    )
    # Pass 1, the covariances: P⁻_k, S_k = L_k L_kᵀ, K_k and P_k, with K_k = 0 where z_k is
    # missing (then P_k = P⁻_k).
    P = np.broadcast_to(P0, (*cov_batch, d.n, d.n))
    Pps, Ps, Ls, Ks = [], [], [], []
    reuse = StepReuse(all(a.ndim == 2 for a in (F, H, Q, R)), observed is None and seen is None)
    for k in range(d.T):
        obs_k = None if observed is None else observed[..., k]
        seen_k = None if seen is None else seen[..., k, :]
        j = reuse.lookup(k, P, obs_k, seen_k)
        if j is not None:
            for seq in (Pps, Ps, Ls, Ks):
                seq.append(seq[j])
            P = Ps[j]
            continue
        Fk = _at(F, k)
        Pp = _sym(Fk @ P @ _mT(Fk) + _at(Q, k))
        Hk, Rk = _select(_at(H, k), _at(R, k), seen_k)
        _, L, K, P = _gain(Pp, Hk, Rk, obs_k, step=k)
        if obs_k is not None:
            K = np.where(obs_k[..., None, None], K, 0.0)
            P = np.where(obs_k[..., None, None], P, Pp)
        Pps.append(Pp)
        Ps.append(P)
        Ls.append(L)
        Ks.append(K)
    P_prior, P_post = np.stack(Pps, axis=-3), np.stack(Ps, axis=-3)
    L, K = np.stack(Ls, axis=-3), np.stack(Ks, axis=-3)
    # Pass 2, the means: x_k = x⁻_k + K_k (z_k - H_k x⁻_k) with x⁻_k = F_k x_{k-1} + B_k u_k is
    # the linear recursion x_k = A_k x_{k-1} + c_k, A_k = (I - K_k H_k) F_k,
    # c_k = K_k z_k + (I - K_k H_k) B_k u_k: one matrix-vector product a step. (In a partial
    # update K̃'s unobserved columns are exactly 0, so K̃ H = K̃ H̃ and K̃ z = K̃ D z.)
    I_KH = np.eye(d.n) - K @ H
    A = I_KH @ F
    c = _mv(K, zs)
    Bu = None
    if B is not None:
        Bu = _mv(B, us)
        c = c + _mv(I_KH, Bu)
    c = np.broadcast_to(c, (*d.batch, d.T, d.n))
    x = np.broadcast_to(x0, (*d.batch, d.n))
    xs = []
    for k in range(d.T):
        x = _mv(A[..., k, :, :], x) + c[..., k, :]
        xs.append(x)
    x_post = np.stack(xs, axis=-2)
    # The priors and innovations follow without recursion.
    x_prev = np.concatenate(
        [np.broadcast_to(x0, (*d.batch, d.n))[..., None, :], x_post[..., :-1, :]], -2
    )
    x_prior = _mv(F, x_prev) if Bu is None else _mv(F, x_prev) + Bu
    y = zs - _mv(H, x_prior)
    ll, nis = _innovation_stats(y, L, observed, seen)
    ll = np.broadcast_to(ll, (*d.batch, d.T))
    return FilterResult(
        x_prior=np.broadcast_to(x_prior, (*d.batch, d.T, d.n)),
        P_prior=np.broadcast_to(P_prior, (*d.batch, d.T, d.n, d.n)),
        x=x_post,
        P=np.broadcast_to(P_post, (*d.batch, d.T, d.n, d.n)),
        log_likelihoods=ll,
        nis=np.broadcast_to(nis, (*d.batch, d.T)),
        log_likelihood=ll.sum(axis=-1),
    )


def _solve_psd(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A⁻¹ b for symmetric PSD A; where A is singular, the minimum-norm solution A⁺ b.

    A singular P⁻ (a rank-deficient Q and P0, say) leaves the smoother gain undetermined along
    its null space; the pseudo-inverse gain is the standard choice there.
    """
    try:
        return np.linalg.solve(A, b)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(A, hermitian=True) @ b


def rts_smoother(result: FilterResult, F: np.ndarray) -> SmootherResult:
    """Rauch-Tung-Striebel smoother over a :func:`kalman_filter` result.

    For k = T-1 down to 1, with F_{k+1} the transition into step k+1::

        G_k  = P_k F_{k+1}ᵀ (P⁻_{k+1})⁻¹        (solved; the pseudo-inverse where P⁻ is singular)
        xs_k = x_k + G_k (xs_{k+1} - x⁻_{k+1})
        Ps_k = P_k + G_k (Ps_{k+1} - P⁻_{k+1}) G_kᵀ   (symmetrised)

    F is (n, n) or (..., T, n, n), as given to the filter. Matches filterpy's ``rts_smoother``.
    """
    check_real({"F": F})
    F = np.asarray(F, dtype=np.float64)
    T, n = result.x.shape[-2:]
    check_matrix_shape("F", F, n, n, T)
    xs = [None] * T
    Ps = [None] * T
    Gs = [np.zeros_like(result.P[..., 0, :, :])] * T
    xs[-1] = result.x[..., -1, :]
    Ps[-1] = result.P[..., -1, :, :]
    for k in range(T - 2, -1, -1):
        Fk = _at(F, k + 1)
        P = result.P[..., k, :, :]
        Pp = result.P_prior[..., k + 1, :, :]
        # P⁻ is symmetric, so Gᵀ = (P⁻)⁻¹ F P solves one linear system.
        G = _mT(_solve_psd(Pp, Fk @ P))
        xs[k] = result.x[..., k, :] + _mv(G, xs[k + 1] - result.x_prior[..., k + 1, :])
        Ps[k] = _sym(P + G @ (Ps[k + 1] - Pp) @ _mT(G))
        Gs[k] = G
    return SmootherResult(np.stack(xs, axis=-2), np.stack(Ps, axis=-3), np.stack(Gs, axis=-3))


class KalmanFilter:
    """A thin stateful wrapper in filterpy's style: ``kf.predict(); kf.update(z)``.

    Attributes use textbook names: ``x (n,)``, ``P (n, n)``, ``F``, ``H (m, n)``, ``Q``, ``R``,
    ``B (n, k)``, and after an update ``y``, ``S``, ``K``, ``log_likelihood``, ``nis``.
    """

    def __init__(self, dim_x: int, dim_z: int, dim_u: int = 0) -> None:
        if dim_x < 1 or dim_z < 1 or dim_u < 0:
            raise ValueError(
                f"dim_x, dim_z >= 1 and dim_u >= 0 expected, got {dim_x}, {dim_z}, {dim_u}"
            )
        self.x = np.zeros(dim_x)
        self.P = np.eye(dim_x)
        self.F = np.eye(dim_x)
        self.H = np.zeros((dim_z, dim_x))
        self.Q = np.eye(dim_x)
        self.R = np.eye(dim_z)
        self.B = np.zeros((dim_x, dim_u)) if dim_u else None
        self.y = np.zeros(dim_z)
        self.S = np.zeros((dim_z, dim_z))
        self.K = np.zeros((dim_x, dim_z))
        self.log_likelihood = 0.0
        self.nis = float("nan")

    def predict(self, u: np.ndarray | None = None) -> None:
        B = None if u is None else self.B
        self.x, self.P = predict(self.x, self.P, self.F, self.Q, B, u)

    def update(self, z: np.ndarray | None) -> None:
        if z is None:
            return
        u = update(self.x, self.P, z, self.H, self.R)
        self.x, self.P, self.y, self.S, self.K = u.x, u.P, u.y, u.S, u.K
        self.log_likelihood, self.nis = float(u.log_likelihood), float(u.nis)

    def filter(self, zs: np.ndarray, us: np.ndarray | None = None) -> FilterResult:
        """Filter ``zs (T, m)`` from the current state with the current matrices."""
        B = None if us is None else self.B
        return kalman_filter(zs, self.F, self.H, self.Q, self.R, self.x, self.P, B, us)
