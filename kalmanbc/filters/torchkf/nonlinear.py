"""The differentiable torch non-linear filters: the EKF, UKF and CKF of
:mod:`kalmanbc.filters.nonlinear` (read its docstring for the equations) on tensors, and their
RTS smoothers.

f and h are torch callables on batches of states, an ``nn.Module`` included:
f(x (..., n)[, u (..., k)]) -> (..., n) and h(x (..., n)) -> (..., m), acting on the last axis.
The EKF's Jacobians are F_jac and H_jac when given, else ``torch.func``'s forward mode, so a
learned f needs no hand-written Jacobian (the value and the Jacobian come from one pass): by
default one ``jvp`` on the batch repeated along a basis axis, or ``jacfwd`` under ``vmap``
(:func:`value_and_jacobian`). Every output is differentiable with respect to
every input (zs, Q, R, x0, P0, us and the parameters of f and h). The batch is never looped
over in Python; time is. Tensors keep their dtype (float32 or float64) and device.

An unobserved step (z_k all NaN, or ``mask`` False) is the partial update with no entry
observed: D = 0 gives H̃ = 0 (or Pxz̃ = 0), S̃ = I and K̃ = 0, so x = x⁻ and P = P⁻ exactly, with
no branch whose NaN could reach a gradient. Errors found during the pass (an S or a P⁻ that is
not positive definite) are raised after it, naming the first step (one host synchronisation).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any, NamedTuple

import torch
from torch import Tensor

from kalmanbc.filters._checks import (
    check_matrix_shape,
    check_model_output,
    check_nonlinear_inputs,
    check_tensors,
    not_positive_definite,
)
from kalmanbc.filters.nonlinear import CubatureSigmaPoints, _check_points, _SigmaPoints
from kalmanbc.filters.torchkf._linalg import (
    _as,
    _common,
    _eps,
    _mv,
    _solve_psd,
    _solve_triangular,
    _sym,
)
from kalmanbc.filters.torchkf._step import _gain, _innovation_stats, _missing_pattern, _select
from kalmanbc.filters.torchkf.sequential import SmootherResult, rts_smoother

_UKF_S = "Σ Wc (Z - ẑ)(Z - ẑ)ᵀ + R"


class NonlinearFilterResult(NamedTuple):
    """Result of the torch non-linear filters; fields as in
    :class:`kalmanbc.filters.nonlinear.NonlinearFilterResult`."""

    x_prior: Tensor  # (..., T, n)
    P_prior: Tensor  # (..., T, n, n)
    x: Tensor  # (..., T, n)
    P: Tensor  # (..., T, n, n)
    log_likelihoods: Tensor  # (..., T)
    nis: Tensor  # (..., T)
    log_likelihood: Tensor  # (...)
    F: Tensor | None  # (..., T, n, n) EKF: ∂f/∂x at x_{k-1}
    H: Tensor | None  # (..., T, m, n) EKF: ∂h/∂x at x⁻_k


class _Prepared(NamedTuple):
    zs: Tensor
    Q: Tensor
    R: Tensor
    x: Tensor  # x0 expanded to the batch
    P: Tensor  # P0 expanded to the batch
    us: Tensor | None
    observed: Tensor | None
    seen: Tensor | None
    use: Tensor | None  # (..., T, m) the entries each update uses (None: all)
    n: int
    m: int
    T: int
    batch: tuple[int, ...]


def _prepare(zs, Q, R, x0, P0, us, mask, validate) -> _Prepared:
    check_tensors({"zs": zs, "Q": Q, "R": R, "x0": x0, "P0": P0, "us": us})
    dtype, device = _common(zs, Q, R, x0, P0, us)
    zs, Q, R, x0, P0, us = (_as(a, dtype, device) for a in (zs, Q, R, x0, P0, us))
    d = check_nonlinear_inputs(zs, Q, R, x0, P0, us, mask, dtype_eps=_eps(dtype), values=validate)
    zs, observed, seen = _missing_pattern(zs, mask)
    use = seen
    if observed is not None:
        o = observed.unsqueeze(-1)
        use = o if seen is None else (seen & o)
        use = use.expand(*use.shape[:-1], d.m)
    x = x0.expand(*d.batch, d.n)
    P = P0.expand(*d.batch, d.n, d.n)
    if us is not None:
        us = us.expand(*d.batch, d.T, d.k)
    return _Prepared(zs, Q, R, x, P, us, observed, seen, use, d.n, d.m, d.T, d.batch)


def _at(a: Tensor, k: int) -> Tensor:
    return a if a.dim() == 2 else a[..., k, :, :]


def _call(name: str, fn: Callable[..., Any], x: Tensor, u: Tensor | None, dim: int, what: str):
    out = fn(x) if u is None else fn(x, u)
    if not isinstance(out, Tensor) or tuple(out.shape) != (*x.shape[:-1], dim):
        check_model_output(name, out, (*x.shape[:-1], dim), what)  # raises, naming fn
    return out


JACOBIANS = ("forward", "vmap")


def value_and_jacobian(
    fn: Callable[..., Any], x: Tensor, u: Tensor | None = None, method: str = "forward"
) -> tuple[Tensor, Tensor]:
    """(fn(x[, u]) (..., d), ∂fn/∂x (..., d, n)) in one forward-mode pass of ``torch.func``,
    differentiable (by ordinary autograd) in x, u and any tensor fn captures (an ``nn.Module``'s
    parameters). x is (..., n), u (..., k).

    ``method="vmap"``: ``vmap(jacfwd(fn))`` over the flattened batch, so fn sees one vector
    (n,) at a time. ``"forward"`` (the default): one ``torch.func.jvp`` of fn on the batch
    repeated along a new axis of n copies, copy j with tangent e_j, so that the tangent's row j
    is J e_j; it needs fn to act on the last axis of any batch (this module's convention for f
    and h) and gives the same numbers, 2-9x faster on the CPU (0.7 against 6 ms a call at
    B = 1, 1.0 against 2.0 ms at B = 1024, n = 3, m = 1), vmap's per-call overhead being gone.
    """
    from torch.func import jacfwd, jvp, vmap

    batch, n = x.shape[:-1], x.shape[-1]
    if method == "forward":
        # make_dual needs its own memory for each copy: contiguous, not expanded views.
        xr = x.unsqueeze(-2).expand(*batch, n, n).contiguous()
        E = torch.eye(n, dtype=x.dtype, device=x.device).expand(*batch, n, n).contiguous()
        if u is None:
            v, tangent = jvp(fn, (xr,), (E,))
        else:
            ur = u.unsqueeze(-2).expand(*batch, n, u.shape[-1])
            v, tangent = jvp(lambda a: fn(a, ur), (xr,), (E,))
        return v[..., 0, :], tangent.mT.to(v.dtype)
    xf = x.reshape(-1, n)

    def both(*a: Tensor) -> tuple[Tensor, Tensor]:
        out = fn(*a)
        return out, out

    if u is None:
        J, v = vmap(jacfwd(both, has_aux=True))(xf)
    else:
        uf = u.expand(*batch, u.shape[-1]).reshape(-1, u.shape[-1])
        J, v = vmap(jacfwd(both, argnums=0, has_aux=True))(xf, uf)
    # jacfwd can return a float64 Jacobian of a float32 function (seen for products with
    # Python floats in torch 2.x): it is cast to the value's dtype.
    return v.reshape(*batch, v.shape[-1]), J.to(v.dtype).reshape(*batch, J.shape[-2], n)


def _model(name, fn, jac, jac_name, x, u, dim, what, method="forward"):
    """(value, Jacobian) of a model function: the given Jacobian, or torch.func's."""
    n = x.shape[-1]
    if jac is None:
        v, J = value_and_jacobian(fn, x, u, method)
        if tuple(v.shape) != (*x.shape[:-1], dim):
            check_model_output(name, v, (*x.shape[:-1], dim), f"{name}{what}")
    else:
        v = _call(name, fn, x, u, dim, f"{name}{what}")
        given = jac(x) if u is None else jac(x, u)
        want = (*x.shape[:-1], dim, n)
        J = None
        if isinstance(given, Tensor) and tuple(given.shape[-2:]) == (dim, n):
            # a constant Jacobian may be given once, (d, n), for the whole batch
            with contextlib.suppress(RuntimeError):  # not broadcastable: reported below
                J = given.expand(*want)
        if J is None:
            check_model_output(jac_name, given, want, f"{jac_name}{what}")
    return v, J


def _check_first(name, fn, jac, jac_name, x, u, dim, what, method):
    """The first call, checked for shape and finiteness, so a bad model fails before the loop."""
    v, J = _model(name, fn, jac, jac_name, x, u, dim, what, method)
    check_model_output(name, v, (*x.shape[:-1], dim), f"{name}{what}")
    check_model_output(jac_name, J, (*x.shape[:-1], dim, x.shape[-1]), f"{jac_name}{what}")


def _finish(p: _Prepared, xps, Pps, xs, Ps, ys, Ls, Fs=None, Hs=None) -> NonlinearFilterResult:
    y = torch.stack(ys, -2)
    ll, nis = _innovation_stats(y, torch.stack(Ls, -3), p.observed, p.seen)
    ll = ll.expand(*p.batch, p.T)
    return NonlinearFilterResult(
        x_prior=torch.stack(xps, -2),
        P_prior=torch.stack(Pps, -3),
        x=torch.stack(xs, -2),
        P=torch.stack(Ps, -3),
        log_likelihoods=ll,
        nis=nis.expand(*p.batch, p.T),
        log_likelihood=ll.sum(-1),
        F=None if Fs is None else torch.stack(Fs, -3),
        H=None if Hs is None else torch.stack(Hs, -3),
    )


def _raise_first(infos: list[Tensor], what: Callable[[int], ValueError]) -> None:
    """Raise ``what(step)`` for the first step whose info is non-zero (one host sync)."""
    if not infos:
        return
    bad = torch.stack([(i != 0).any() for i in infos])
    if bool(bad.any()):
        raise what(int(torch.nonzero(bad)[0, 0]))


def extended_kalman_filter(
    zs: Tensor,
    f: Callable[..., Any],
    h: Callable[..., Any],
    Q: Tensor,
    R: Tensor,
    x0: Tensor,
    P0: Tensor,
    F_jac: Callable[..., Any] | None = None,
    H_jac: Callable[..., Any] | None = None,
    us: Tensor | None = None,
    mask: Tensor | None = None,
    jacobian: str = "forward",
    validate: bool = True,
) -> NonlinearFilterResult:
    """The EKF, as :func:`kalmanbc.filters.nonlinear.extended_kalman_filter`; a Jacobian that
    is None comes from ``torch.func`` forward mode (exact, not finite differences):
    ``jacobian="forward"`` or ``"vmap"`` (``jacfwd`` under ``vmap``), as in
    :func:`value_and_jacobian`. The update is the linear filter's (``torchkf._step._gain``)
    with the Jacobian as H.

    Shapes: zs (..., T, m); x0 (..., n); P0 (..., n, n); Q (n, n) or (..., T, n, n); R (m, m)
    or (..., T, m, m); us (..., T, k); mask (..., T) bool.
    """
    if jacobian not in JACOBIANS:
        raise ValueError(f"jacobian: expected one of {JACOBIANS}, got {jacobian!r}")
    p = _prepare(zs, Q, R, x0, P0, us, mask, validate)
    x, P = p.x, p.P
    u0 = None if p.us is None else p.us[..., 0, :]
    _check_first("f", f, F_jac, "F_jac", x, u0, p.n, "(x0)", jacobian)
    _check_first("h", h, H_jac, "H_jac", x, None, p.m, "(x0)", jacobian)
    eye = torch.eye(p.n, dtype=x.dtype, device=x.device)
    xps, Pps, xs, Ps, ys, Ls, Fs, Hs, infos = ([] for _ in range(9))
    for k in range(p.T):
        u = None if p.us is None else p.us[..., k, :]
        xp, F = _model("f", f, F_jac, "F_jac", x, u, p.n, f" at step {k}", jacobian)
        Pp = _sym(F @ P @ F.mT + _at(p.Q, k))
        hx, H = _model("h", h, H_jac, "H_jac", xp, None, p.m, f" at step {k}", jacobian)
        use = None if p.use is None else p.use[..., k, :]
        H_sel, R_sel = _select(H, _at(p.R, k), use)
        g = _gain(Pp, H_sel, R_sel, eye)
        y = p.zs[..., k, :] - hx
        if use is not None:
            y = torch.where(use, y, torch.zeros_like(y))
        x, P = xp + _mv(g.K, y), g.P
        for seq, v in zip(
            (xps, Pps, xs, Ps, ys, Ls, Fs, Hs, infos),
            (xp, Pp, x, P, y, g.L, F, H, g.info),
            strict=True,
        ):
            seq.append(v)
    # A non-finite Jacobian makes S non-finite too: name the Jacobian first.
    _raise_first(
        [
            torch.stack([~torch.isfinite(F).all(), ~torch.isfinite(H).all()])
            for F, H in zip(Fs, Hs, strict=True)
        ],
        lambda k: ValueError(
            f"F_jac, H_jac: expected finite Jacobians, got a non-finite one at step {k} (of f at "
            f"x[{k - 1}] or of h at x⁻[{k}])"
        ),
    )
    _raise_first(infos, not_positive_definite)
    return _finish(p, xps, Pps, xs, Ps, ys, Ls, Fs, Hs)


def extended_rts_smoother(result: NonlinearFilterResult) -> SmootherResult:
    """The RTS smoother of an EKF result: :func:`torchkf.rts_smoother` with the Jacobians F_k
    the filter used (equations in ``reference.rts_smoother``)."""
    if result.F is None:
        raise ValueError(
            "result: expected an extended_kalman_filter result (with its Jacobians F), got one "
            "of a sigma-point filter; use unscented_rts_smoother"
        )
    return rts_smoother(result, result.F)


class _Weights(NamedTuple):
    Wm: Tensor  # (N,)
    Wc: Tensor  # (N, 1), to scale the deviations' rows


def _weights(points: _SigmaPoints, like: Tensor) -> _Weights:
    return _Weights(
        torch.as_tensor(points.Wm, dtype=like.dtype, device=like.device),
        torch.as_tensor(points.Wc, dtype=like.dtype, device=like.device).unsqueeze(-1),
    )


def sigma_points(points: _SigmaPoints, x: Tensor, P: Tensor) -> tuple[Tensor, Tensor]:
    """(χ (..., N, n), info (...)) of x (..., n), P (..., n, n), as
    ``nonlinear._SigmaPoints.sigma_points``; info is non-zero where P is not positive definite."""
    if points.scale_after:
        L, info = torch.linalg.cholesky_ex(P)
        L = L * points.scale**0.5
    else:
        L, info = torch.linalg.cholesky_ex(points.scale * P)
    xc = x.unsqueeze(-2)
    cols = L.mT  # row j = column j of L
    parts = [xc + cols, xc - cols]
    if points.central:  # (torch.broadcast_shapes would cost more than the rest of the step)
        parts.insert(0, xc.expand(*parts[0].shape[:-2], 1, x.shape[-1]))
    return torch.cat(parts, -2), info


def _transform(w: _Weights, X: Tensor, noise: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    mean = w.Wm @ X
    dX = X - mean.unsqueeze(-2)
    return mean, dX, dX.mT @ (w.Wc * dX) + noise


def unscented_kalman_filter(
    zs: Tensor,
    f: Callable[..., Any],
    h: Callable[..., Any] | Tensor,
    Q: Tensor,
    R: Tensor,
    x0: Tensor,
    P0: Tensor,
    points: _SigmaPoints,
    us: Tensor | None = None,
    mask: Tensor | None = None,
    redraw: bool = True,
    validate: bool = True,
) -> NonlinearFilterResult:
    """The UKF, as :func:`kalmanbc.filters.nonlinear.unscented_kalman_filter` (the same sigma
    point objects). Shapes as in :func:`extended_kalman_filter`.

    ``h`` may be a matrix H (m, n): a linear observation z = H x + v. The sigma points
    transform a linear h exactly (ẑ = H x⁻, S = H P⁻ Hᵀ + R, Pxz = P⁻ Hᵀ), so the update is then
    the linear filter's, Joseph form, and no sigma points are redrawn for it: the same numbers
    as h = lambda x: x @ H.mT to rounding, and P stays positive definite in float32 where
    P⁻ - K S Kᵀ can lose it (a learned f with n = 24 latent states, the DKF's ``filter="ukf"``).
    """
    p = _prepare(zs, Q, R, x0, P0, us, mask, validate)
    points = _check_points(points, p.n)
    x, P = p.x, p.P
    u0 = None if p.us is None else p.us[..., 0, :]
    check_model_output("f", _call("f", f, x, u0, p.n, "f(x0)"), (*p.batch, p.n), "f(x0)")
    H_lin = None
    if isinstance(h, Tensor):
        if tuple(h.shape) != (p.m, p.n):
            raise ValueError(
                f"h: expected a callable or a matrix H shaped (m, n) = ({p.m}, {p.n}), got "
                f"shape {tuple(h.shape)}"
            )
        H_lin = _as(h, x.dtype, x.device)
        eye = torch.eye(p.n, dtype=x.dtype, device=x.device)
        redraw = False  # h is not evaluated at sigma points
    else:
        check_model_output("h", _call("h", h, x, None, p.m, "h(x0)"), (*p.batch, p.m), "h(x0)")
    w = _weights(points, x)
    xps, Pps, xs, Ps, ys, Ls, infos, sig_infos = ([] for _ in range(8))
    for k in range(p.T):
        u = None if p.us is None else p.us[..., k, :].unsqueeze(-2)
        chi, info = sigma_points(points, x, P)
        sig_infos.append(info)
        X = _call("f", f, chi, u, p.n, f"f(sigma points) at step {k}")
        xp, _, Pp = _transform(w, X, _at(p.Q, k))
        Pp = _sym(Pp)
        use = None if p.use is None else p.use[..., k, :]
        if H_lin is not None:
            H_sel, R_sel = _select(H_lin, _at(p.R, k), use)
            g = _gain(Pp, H_sel, R_sel, eye)
            infos.append(g.info)
            y = p.zs[..., k, :] - xp @ H_lin.mT
            if use is not None:
                y = torch.where(use, y, torch.zeros_like(y))
            x, P = xp + _mv(g.K, y), g.P
            for seq, v in zip((xps, Pps, xs, Ps, ys, Ls), (xp, Pp, x, P, y, g.L), strict=True):
                seq.append(v)
            continue
        if redraw:
            Xh, info = sigma_points(points, xp, Pp)
            sig_infos.append(info)
        else:
            Xh = X
        Z = _call("h", h, Xh, None, p.m, f"h(sigma points) at step {k}")
        zp, dZ, S = _transform(w, Z, _at(p.R, k))
        Pxz = (Xh - xp.unsqueeze(-2)).mT @ (w.Wc * dZ)
        PxzT, S = _select(Pxz.mT, S, use)
        L, info = torch.linalg.cholesky_ex(S)
        infos.append(info)
        # K = Pxz S⁻¹: Kᵀ = L⁻ᵀ L⁻¹ Pxzᵀ, two triangular solves.
        K = _solve_triangular(L.mT, _solve_triangular(L, PxzT, upper=False), upper=True).mT
        Pxz = PxzT.mT
        P = _sym(Pp - Pxz @ K.mT - K @ PxzT + K @ S @ K.mT)
        y = p.zs[..., k, :] - zp
        if use is not None:
            y = torch.where(use, y, torch.zeros_like(y))
        x = xp + _mv(K, y)
        for seq, v in zip((xps, Pps, xs, Ps, ys, Ls), (xp, Pp, x, P, y, L), strict=True):
            seq.append(v)
    per_step = 2 if redraw else 1
    _raise_first(
        sig_infos,
        lambda i: ValueError(
            f"{'P' if i % per_step == 0 else 'P⁻'} at step {i // per_step} is not positive "
            "definite: the sigma points need its Cholesky factor"
        ),
    )
    formula = "H P⁻ Hᵀ + R" if H_lin is not None else _UKF_S
    _raise_first(infos, lambda k: not_positive_definite(k, None, formula))
    return _finish(p, xps, Pps, xs, Ps, ys, Ls)


def cubature_kalman_filter(
    zs: Tensor,
    f: Callable[..., Any],
    h: Callable[..., Any],
    Q: Tensor,
    R: Tensor,
    x0: Tensor,
    P0: Tensor,
    us: Tensor | None = None,
    mask: Tensor | None = None,
    redraw: bool = True,
    validate: bool = True,
) -> NonlinearFilterResult:
    """The CKF: :func:`unscented_kalman_filter` with ``CubatureSigmaPoints``; ``redraw`` as in
    :func:`kalmanbc.filters.nonlinear.cubature_kalman_filter`."""
    n = x0.shape[-1] if getattr(x0, "dim", lambda: 0)() else 0
    points = CubatureSigmaPoints(n) if n >= 1 else None
    return unscented_kalman_filter(zs, f, h, Q, R, x0, P0, points, us, mask, redraw, validate)


def unscented_rts_smoother(
    result: NonlinearFilterResult,
    f: Callable[..., Any],
    Q: Tensor,
    points: _SigmaPoints,
    us: Tensor | None = None,
) -> SmootherResult:
    """The unscented RTS smoother, as
    :func:`kalmanbc.filters.nonlinear.unscented_rts_smoother` (equations there)."""
    check_tensors({"Q": Q, "us": us})
    T, n = result.x.shape[-2:]
    check_matrix_shape("Q", Q, n, n, T)
    points = _check_points(points, n)
    Q = Q.to(dtype=result.x.dtype, device=result.x.device)
    batch = result.x.shape[:-2]
    if us is not None:
        if us.dim() < 2 or us.shape[-2] != T:
            raise ValueError(f"us: expected shape (..., T={T}, k), got {tuple(us.shape)}")
        us = us.to(dtype=result.x.dtype, device=result.x.device).expand(*batch, T, us.shape[-1])
    w = _weights(points, result.x)
    x_f, P_f = result.x.unbind(-2), result.P.unbind(-3)
    xs: list[Tensor] = [x_f[-1]] * T
    Ps: list[Tensor] = [P_f[-1]] * T
    Gs: list[Tensor] = [torch.zeros_like(P_f[-1])] * T
    infos = []
    for k in range(T - 2, -1, -1):
        x, P = x_f[k], P_f[k]
        chi, info = sigma_points(points, x, P)
        infos.append(info)
        u = None if us is None else us[..., k + 1, :].unsqueeze(-2)
        X = _call("f", f, chi, u, n, f"f(sigma points) at step {k}")
        xb, dX, Pb = _transform(w, X, _at(Q, k + 1))
        C = (chi - x.unsqueeze(-2)).mT @ (w.Wc * dX)
        G = _solve_psd(_sym(Pb), C.mT).mT
        xs[k] = x + _mv(G, xs[k + 1] - xb)
        Ps[k] = _sym(P + G @ (Ps[k + 1] - Pb) @ G.mT)
        Gs[k] = G
    _raise_first(
        infos,
        lambda i: ValueError(
            f"P at step {T - 2 - i} is not positive definite: the sigma points need its "
            "Cholesky factor"
        ),
    )
    return SmootherResult(torch.stack(xs, -2), torch.stack(Ps, -3), torch.stack(Gs, -3))
