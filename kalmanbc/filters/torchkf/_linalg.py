"""Small linear-algebra kernels of the torch filter: broadcasting products and solves,
batched small triangular systems and inverses, dtype/device promotion."""

from __future__ import annotations

import torch
from torch import Tensor

from kalmanbc.filters.torchkf._dispatch import small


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


def _solve_triangular(L: Tensor, b: Tensor, upper: bool) -> Tensor:
    """``torch.linalg.solve_triangular(L, b, upper=upper)`` for L (..., m, m), b (..., m, c).

    For a batch of small L, forward (or back) substitution row by row on the batch at once.
    """
    if not small(L):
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


def _addmm(C: Tensor, A: Tensor, B: Tensor, alpha: float = 1.0) -> Tensor:
    """C + alpha A B as one fused op where the shapes allow (2-D or 3-D), else three."""
    if A.dim() == B.dim() == C.dim() == 2:
        return torch.addmm(C, A, B, alpha=alpha)
    if A.dim() == B.dim() == C.dim() == 3 and A.shape[0] == B.shape[0] == C.shape[0]:
        return torch.baddbmm(C, A, B, alpha=alpha)
    return C + alpha * (A @ B)


def _logdet(L: Tensor) -> Tensor:
    """log det(L Lᵀ) (...) of Cholesky factors L (..., m, m)."""
    return 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)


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


def _solve_psd(A: Tensor, b: Tensor) -> Tensor:
    """A⁻¹ b for symmetric PSD A; where A is singular, the minimum-norm solution A⁺ b."""
    X, info = torch.linalg.solve_ex(A, b)
    if bool((info != 0).any()):
        X = torch.where((info != 0)[..., None, None], torch.linalg.pinv(A, hermitian=True) @ b, X)
    return X
