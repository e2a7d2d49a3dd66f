"""Custom backward passes: recomputed chunks (checkpointing), the closed-form adjoint
recursion of the covariance pass and its steady-state tail."""

from __future__ import annotations

import torch
from torch import Tensor

from kalmanbc.filters.torchkf._dispatch import current, restored
from kalmanbc.filters.torchkf._linalg import _sym
from kalmanbc.filters.torchkf._step import _covariance_step
from kalmanbc.filters.torchkf.parallel import _constant_affine_scan
from kalmanbc.filters.torchkf.sequential import _covariance_loop, _covariance_steps, _stack_steps


def _first_order_only() -> None:
    """Raise in a backward pass asked for its own graph (``create_graph=True``): the recomputed
    and closed-form backward passes give first-order gradients only."""
    if torch.is_grad_enabled():
        raise RuntimeError(
            "kalman_filter: second derivatives (create_graph=True) need the plain graph of "
            "every step; pass backward='graph'"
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
        ctx.choices = current()  # the backward's recomputation takes the same kernels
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
        with torch.enable_grad(), restored(ctx.choices):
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
        ctx.choices = current()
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
            with restored(ctx.choices):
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
