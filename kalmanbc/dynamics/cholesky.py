"""Covariance matrices from unconstrained parameters, symmetric positive definite by construction.

A covariance C (r×r) is stored as a vector θ of free real numbers (``p`` of them)::

    full       p = r (r + 1) / 2:  θ = [d_1..d_r, o_1..o_{r(r-1)/2}]
    diagonal   p = r:              θ = [d_1..d_r]

    L_ii = softplus(d_i)           (positive diagonal: the Cholesky factor is unique)
    L_ij = o_k  (i > j)            (strictly lower triangle, row-major order), 0 above
    C    = L Lᵀ + ε I              (symmetrised)

``ε`` (``min_eigenvalue``) is the small floor: every eigenvalue of C is at least ε for every θ,
so C is symmetric positive definite after any gradient step and along any ODE trajectory, and
the filter's Cholesky factorisations never fail. :func:`params_from_covariance` inverts the map
(for initialisation).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as nnf
from torch import Tensor

from kalmanbc.core.checks import check_positive_int

__all__ = [
    "cholesky_factor",
    "covariance",
    "isotropic_params",
    "num_params",
    "params_from_covariance",
]


def num_params(r: int, diagonal: bool = False) -> int:
    """Length p of θ for an r×r covariance: r (diagonal) or r (r + 1) / 2 (full)."""
    r = check_positive_int("r (matrix size)", r)
    return r if diagonal else r * (r + 1) // 2


_INDEX_CACHE: dict[tuple[int, bool, str], Tensor] = {}


def _gather_index(r: int, diagonal: bool, device: torch.device) -> Tensor:
    """Index into ``[d_1..d_r, o_1.., 0]`` giving the r·r row-major entries of L (0 above)."""
    key = (r, diagonal, str(device))
    idx = _INDEX_CACHE.get(key)
    if idx is None:
        p = num_params(r, diagonal)
        # A normal tensor even when first built under inference_mode: it is reused with autograd.
        with torch.inference_mode(False):
            idx = torch.full((r, r), p, dtype=torch.long)  # p: the appended zero
            idx[range(r), range(r)] = torch.arange(r)
            if not diagonal:
                rows, cols = torch.tril_indices(r, r, offset=-1)
                idx[rows, cols] = r + torch.arange(rows.numel())
            idx = idx.reshape(-1).to(device)
        _INDEX_CACHE[key] = idx
    return idx


def _check_theta(theta: Tensor, r: int, diagonal: bool) -> None:
    p = num_params(r, diagonal)
    if not isinstance(theta, Tensor) or theta.dim() < 1 or theta.shape[-1] != p:
        shape = tuple(theta.shape) if isinstance(theta, Tensor) else type(theta).__name__
        kind = "diagonal" if diagonal else "full"
        raise ValueError(
            f"theta: expected shape (..., {p}) for a {kind} {r}x{r} covariance, got {shape}"
        )


def cholesky_factor(theta: Tensor, r: int, diagonal: bool = False) -> Tensor:
    """L (..., r, r), lower triangular with diagonal softplus(d) > 0, from θ (..., p)."""
    _check_theta(theta, r, diagonal)
    d = nnf.softplus(theta[..., :r])
    vals = torch.cat([d, theta[..., r:], theta.new_zeros(*theta.shape[:-1], 1)], dim=-1)
    return vals[..., _gather_index(r, diagonal, theta.device)].reshape(*theta.shape[:-1], r, r)


def covariance(
    theta: Tensor, r: int, diagonal: bool = False, min_eigenvalue: float = 1e-4
) -> Tensor:
    """C = L Lᵀ + ε I (..., r, r) from θ (..., p); every eigenvalue of C is ≥ ε = min_eigenvalue."""
    if not min_eigenvalue > 0:
        raise ValueError(f"min_eigenvalue: expected > 0, got {min_eigenvalue!r}")
    L = cholesky_factor(theta, r, diagonal)
    eye = torch.eye(r, dtype=theta.dtype, device=theta.device)
    if diagonal:  # L Lᵀ is diag(L_ii²): no matmul needed
        return torch.diag_embed(torch.diagonal(L, dim1=-2, dim2=-1) ** 2) + min_eigenvalue * eye
    C = L @ L.mT
    return 0.5 * (C + C.mT) + min_eigenvalue * eye


def _inverse_softplus(v: Tensor) -> Tensor:
    # log(exp(v) - 1) written so that it neither overflows for large v nor loses digits for small v.
    return v + torch.log(-torch.expm1(-v))


def params_from_covariance(
    C: Tensor, diagonal: bool = False, min_eigenvalue: float = 1e-4
) -> Tensor:
    """θ (..., p) with ``covariance(θ) == C`` (to rounding); C (..., r, r) must exceed ε I.

    For ``diagonal=True`` only the diagonal of C is used.
    """
    if not isinstance(C, Tensor) or C.dim() < 2 or C.shape[-1] != C.shape[-2]:
        shape = tuple(C.shape) if isinstance(C, Tensor) else type(C).__name__
        raise ValueError(f"C: expected a square matrix shaped (..., r, r), got {shape}")
    r = C.shape[-1]
    eye = torch.eye(r, dtype=C.dtype, device=C.device)
    if diagonal:
        var = torch.diagonal(C, dim1=-2, dim2=-1) - min_eigenvalue
        if bool((var <= 0).any()):
            raise ValueError(
                f"C: expected diagonal entries > min_eigenvalue={min_eigenvalue}, "
                f"got min {float(torch.diagonal(C, dim1=-2, dim2=-1).min()):.3g}"
            )
        return _inverse_softplus(torch.sqrt(var))
    L, info = torch.linalg.cholesky_ex(C - min_eigenvalue * eye)
    if bool((info != 0).any()):
        raise ValueError(f"C: expected C - {min_eigenvalue}·I to be positive definite, it is not")
    rows, cols = torch.tril_indices(r, r, offset=-1, device=C.device)
    d = _inverse_softplus(torch.diagonal(L, dim1=-2, dim2=-1))
    return torch.cat([d, L[..., rows, cols]], dim=-1)


def isotropic_params(
    r: int, variance: float, diagonal: bool = False, min_eigenvalue: float = 1e-4
) -> Tensor:
    """θ (p,) of ``variance · I`` (float32); ``variance`` must exceed ``min_eigenvalue``."""
    if not variance > min_eigenvalue:
        raise ValueError(f"variance: expected > min_eigenvalue={min_eigenvalue}, got {variance!r}")
    d = math.sqrt(variance - min_eigenvalue)
    theta = torch.zeros(num_params(r, diagonal))
    theta[:r] = float(_inverse_softplus(torch.tensor(d, dtype=torch.float64)))
    return theta
