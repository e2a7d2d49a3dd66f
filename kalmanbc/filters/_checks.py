"""Input checks shared by the numpy reference and the torch filter.

Both filters accept the same arguments, so they share one set of checks: the shape rules work on
anything with ``.shape`` and the value checks run on a float64 numpy copy. Every failure is a
``ValueError`` that names the argument, what was expected and what was given, raised before any
filtering starts.

Shape conventions (``...`` are batch dimensions that broadcast against each other)::

    zs   (..., T, m)        observations; NaN marks a missing observation
    x0   (..., n)           prior mean, the state before the first observation
    P0   (..., n, n)        prior covariance
    F    (n, n)    or (..., T, n, n)   constant or time-varying state transition
    H    (m, n)    or (..., T, m, n)   constant or time-varying observation model
    Q    (n, n)    or (..., T, n, n)   process noise covariance
    R    (m, m)    or (..., T, m, m)   measurement noise covariance
    B    (n, k)    or (..., T, n, k)   control model; with us (..., T, k)
    mask (..., T)      bool, True where the observation is used

A matrix argument with two dimensions is constant; with three or more, its time axis is -3.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


def _type_name(a: Any) -> str:
    t = type(a)
    return t.__name__ if t.__module__ == "builtins" else f"{t.__module__}.{t.__name__}"


def check_real(named: dict[str, Any]) -> None:
    """Refuse complex arrays (numpy would drop the imaginary part when casting to float64)."""
    for name, a in named.items():
        if a is not None and np.iscomplexobj(a):
            raise ValueError(f"{name}: expected real values, got {np.asarray(a).dtype}")


def check_tensors(named: dict[str, Any]) -> None:
    """The torch filter's arguments: real tensors, floating ones in float32 or float64.

    Checked before torch sees them: a numpy array would fail inside ``torch.promote_types``, a
    complex tensor would be cast to real silently, and half precision has no Cholesky kernel.
    """
    for name, a in named.items():
        if a is None:
            continue
        dtype = getattr(a, "dtype", None)
        if not hasattr(a, "detach") or not hasattr(dtype, "is_complex"):
            raise ValueError(
                f"{name}: expected a torch.Tensor, got {_type_name(a)} (convert with "
                "torch.as_tensor, or filter numpy arrays with kalmanbc.filters.reference)"
            )
        if dtype.is_complex:
            raise ValueError(f"{name}: expected real values, got {dtype}")
        if dtype.is_floating_point and dtype.itemsize < 4:
            raise ValueError(
                f"{name}: expected float32 or float64, got {dtype} (half precision is too coarse "
                "for the covariance recursion and has no Cholesky factorisation)"
            )


def failing_cholesky_index(S: np.ndarray) -> tuple[int, ...] | None:
    """The first batch index of ``S (..., m, m)`` whose Cholesky factorisation fails (None for an
    unbatched S, or if every element factorises on its own)."""
    if S.ndim == 2:
        return None
    for idx in np.ndindex(*S.shape[:-2]):
        try:
            np.linalg.cholesky(S[idx])
        except np.linalg.LinAlgError:
            return tuple(int(i) for i in idx)
    return None


def to_numpy(a: Any) -> np.ndarray:
    """A float64 numpy copy of an array or tensor (for value checks only)."""
    if hasattr(a, "detach"):  # torch.Tensor, without importing torch here
        a = a.detach().cpu()
        if a.is_floating_point():
            a = a.double()
        return a.numpy()
    return np.asarray(a, dtype=np.float64)


def _shape(a: Any) -> tuple[int, ...]:
    return tuple(int(s) for s in a.shape)


@dataclass(frozen=True)
class Dims:
    """Sizes resolved from the arguments of a whole-sequence filter."""

    n: int
    m: int
    T: int
    k: int | None
    batch: tuple[int, ...]


def check_matrix_shape(name: str, a: Any, rows: int, cols: int, T: int | None) -> tuple[int, ...]:
    """Check a constant ``(rows, cols)`` or time-varying ``(..., T, rows, cols)`` matrix.

    Returns its batch shape (``()`` for a constant or unbatched time-varying matrix).
    """
    shape = _shape(a)
    want = f"({rows}, {cols})" + ("" if T is None else f" or (..., T={T}, {rows}, {cols})")
    if len(shape) < 2 or shape[-2:] != (rows, cols):
        raise ValueError(f"{name}: expected shape {want}, got {shape}")
    if len(shape) == 2:
        return ()
    if T is None:
        raise ValueError(f"{name}: expected shape {want}, got {shape}")
    if shape[-3] != T:
        raise ValueError(
            f"{name}: a time-varying {name} needs T={T} on axis -3 (the length of zs), "
            f"expected shape {want}, got {shape}"
        )
    return shape[:-3]


def check_last2(name: str, a: Any, rows: int, cols: int) -> None:
    """Check a per-step matrix ``(..., rows, cols)`` (the step functions' arguments)."""
    shape = _shape(a)
    if len(shape) < 2 or shape[-2:] != (rows, cols):
        raise ValueError(f"{name}: expected shape (..., {rows}, {cols}), got {shape}")


def check_state_shape(x: Any, P: Any) -> int:
    """Check x (..., n) and P (..., n, n); return n."""
    xs, ps = _shape(x), _shape(P)
    if len(xs) < 1 or xs[-1] < 1:
        raise ValueError(f"x: expected shape (..., n), got {xs}")
    n = xs[-1]
    if len(ps) < 2 or ps[-2:] != (n, n):
        raise ValueError(f"P: expected shape (..., {n}, {n}) with n={n} from x, got {ps}")
    return n


def check_control(B: Any, u: Any, n: int) -> None:
    """Check a per-step control model B (..., n, k) and input u (..., k)."""
    bs, us = _shape(B), _shape(u)
    if len(bs) < 2 or bs[-2] != n or len(us) < 1 or us[-1] != bs[-1]:
        raise ValueError(f"B, u: expected shapes (..., {n}, k) and (..., k), got {bs} and {us}")


def broadcast_batch(named: dict[str, tuple[int, ...]]) -> tuple[int, ...]:
    """Broadcast the batch shapes of the arguments, naming them when they do not broadcast."""
    try:
        return tuple(np.broadcast_shapes(*named.values()))
    except ValueError:
        given = ", ".join(f"{k} {v}" for k, v in named.items())
        raise ValueError(f"batch dimensions do not broadcast: {given}") from None


def largest_observation(a: Any) -> float:
    """The largest ``|z|`` the filters take in ``a``'s precision: ``1e-4·sqrt(max float)``
    (1.3e150 in float64, 1.8e15 in float32). The squared innovations and their sums over the
    steps must stay finite; above ``sqrt(max float)`` they overflow, and the log-likelihood
    becomes -inf and the NIS inf with no error."""
    dtype = getattr(a, "dtype", None)
    single = getattr(dtype, "is_floating_point", False) and getattr(dtype, "itemsize", 8) == 4
    return float(np.sqrt(np.finfo(np.float32 if single else np.float64).max)) * 1e-4


def check_finite(name: str, a: Any, allow_nan: bool = False) -> None:
    """Refuse infinite (and, unless ``allow_nan``, NaN) entries. ``allow_nan`` is for the
    observations, where NaN marks a missing one: those are also refused above
    :func:`largest_observation`."""
    v = to_numpy(a)
    bad = np.isinf(v) if allow_nan else ~np.isfinite(v)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        what = "infinite" if allow_nan else "non-finite"
        raise ValueError(f"{name}: expected finite entries, got a {what} value {v[idx]} at {idx}")
    if allow_nan:
        limit = largest_observation(a)
        with np.errstate(invalid="ignore"):
            big = np.abs(v) > limit
        if big.any():
            idx = tuple(int(i) for i in np.argwhere(big)[0])
            raise ValueError(
                f"{name}: observation {v[idx]:.3g} at {idx} is too large for the filter (|z| must "
                f"be below {limit:.2g} in this precision, or its square overflows); rescale the "
                "observations"
            )


def check_mask(name: str, a: Any) -> None:
    """A mask is bool (True where the observation is used); 0/1 integers are accepted too. A
    float mask is refused: 0.5 would silently count as True."""
    dtype = getattr(a, "dtype", None)
    if str(dtype) in ("bool", "torch.bool"):
        return
    v = a.detach().cpu().numpy() if hasattr(a, "detach") else np.asarray(a)
    if v.dtype == bool:
        return
    if np.issubdtype(v.dtype, np.integer) and np.isin(v, (0, 1)).all():
        return
    odd = v[~np.isin(v, (0, 1))] if v.dtype.kind in "iuf" else v.reshape(-1)
    example = f", such as {odd.reshape(-1)[0]!r}" if odd.size else ""
    raise ValueError(
        f"{name}: expected bool values (True where the observation is used), got {v.dtype}{example}"
    )


def _mask_batch(mask: Any, T: int) -> tuple[int, ...]:
    """The batch shape of a ``mask`` (..., T) of bools, checked (its shape, then its values)."""
    mshape = _shape(mask)
    if len(mshape) < 1 or mshape[-1] != T:
        raise ValueError(f"mask: expected shape (..., T={T}), got {mshape}")
    check_mask("mask", mask)
    return mshape[:-1]


def check_covariance(name: str, a: Any, dtype_eps: float) -> None:
    """Check that ``a`` (..., r, r) is finite, symmetric and positive semi-definite.

    Singular positive semi-definite matrices are accepted (filterpy's ``Q_discrete_white_noise``
    is rank-deficient). Tolerances are relative to the matrix's scale and to the precision of the
    given dtype: asymmetry above ``sqrt(eps)·max|a|``, or an eigenvalue below
    ``-sqrt(eps)·max|λ|``, is an error.
    """
    check_finite(name, a)
    v = to_numpy(a)
    tol = np.sqrt(dtype_eps)
    scale = np.abs(v).max(axis=(-2, -1), initial=0.0)
    asym = np.abs(v - np.swapaxes(v, -1, -2)).max(axis=(-2, -1), initial=0.0)
    if np.any(asym > tol * scale):
        idx = np.unravel_index(np.argmax(asym - tol * scale), asym.shape)
        where = f" at batch/time index {tuple(int(i) for i in idx)}" if asym.ndim else ""
        raise ValueError(
            f"{name}: expected a symmetric matrix, got max|{name} - {name}ᵀ| = "
            f"{float(asym[idx]):.3g}{where} (scale {float(scale[idx]):.3g})"
        )
    eig = np.linalg.eigvalsh(0.5 * (v + np.swapaxes(v, -1, -2)))
    lo = eig[..., 0]
    hi = np.abs(eig).max(axis=-1)
    if np.any(lo < -tol * hi):
        idx = np.unravel_index(np.argmin(lo + tol * hi), lo.shape)
        where = f" at batch/time index {tuple(int(i) for i in idx)}" if lo.ndim else ""
        raise ValueError(
            f"{name}: expected a positive semi-definite matrix, got an eigenvalue "
            f"{float(lo[idx]):.3g}{where}"
        )


def check_filter_inputs(
    zs: Any,
    F: Any,
    H: Any,
    Q: Any,
    R: Any,
    x0: Any,
    P0: Any,
    B: Any = None,
    us: Any = None,
    mask: Any = None,
    *,
    dtype_eps: float = float(np.finfo(np.float64).eps),
    values: bool = True,
) -> Dims:
    """Check every argument of a whole-sequence filter; return the resolved sizes.

    ``values=False`` checks shapes only (for hot loops whose covariances are SPD by construction).
    """
    zshape = _shape(zs)
    if len(zshape) < 2:
        raise ValueError(f"zs: expected shape (..., T, m), got {zshape}")
    T, m = zshape[-2:]
    if T < 1 or m < 1:
        raise ValueError(f"zs: expected T >= 1 and m >= 1 in shape (..., T, m), got {zshape}")
    xshape = _shape(x0)
    if len(xshape) < 1 or xshape[-1] < 1:
        raise ValueError(f"x0: expected shape (..., n), got {xshape}")
    n = xshape[-1]
    batches: dict[str, tuple[int, ...]] = {"zs": zshape[:-2], "x0": xshape[:-1]}
    pshape = _shape(P0)
    if len(pshape) < 2 or pshape[-2:] != (n, n):
        raise ValueError(f"P0: expected shape (..., {n}, {n}) with n={n} from x0, got {pshape}")
    batches["P0"] = pshape[:-2]
    batches["F"] = check_matrix_shape("F", F, n, n, T)
    batches["H"] = check_matrix_shape("H", H, m, n, T)
    batches["Q"] = check_matrix_shape("Q", Q, n, n, T)
    batches["R"] = check_matrix_shape("R", R, m, m, T)
    k = None
    if (B is None) != (us is None):
        raise ValueError(
            "B and us: expected both or neither, got only " + ("B" if us is None else "us")
        )
    if B is not None:
        bshape = _shape(B)
        if len(bshape) < 2:
            raise ValueError(f"B: expected shape ({n}, k) or (..., T={T}, {n}, k), got {bshape}")
        k = bshape[-1]
        batches["B"] = check_matrix_shape("B", B, n, k, T)
        ushape = _shape(us)
        if len(ushape) < 2 or ushape[-2:] != (T, k):
            raise ValueError(f"us: expected shape (..., T={T}, k={k}), got {ushape}")
        batches["us"] = ushape[:-2]
    if mask is not None:
        batches["mask"] = _mask_batch(mask, T)
    batch = broadcast_batch(batches)
    if values:
        check_finite("zs", zs, allow_nan=True)
        check_finite("x0", x0)
        check_finite("F", F)
        check_finite("H", H)
        if B is not None:
            check_finite("B", B)
            check_finite("us", us)
        for name, a in (("Q", Q), ("R", R), ("P0", P0)):
            check_covariance(name, a, dtype_eps)
    return Dims(n=n, m=m, T=T, k=k, batch=batch)


def not_positive_definite(
    step: int, batch_index: tuple[int, ...] | None = None, formula: str = "H P⁻ Hᵀ + R"
) -> ValueError:
    """The error for an innovation covariance S that cannot be Cholesky-factorised; ``formula``
    is how S was formed (the sigma-point filters form it from their points)."""
    where = f" (batch index {batch_index})" if batch_index else ""
    return ValueError(
        f"innovation covariance S = {formula} is not positive definite at step {step}{where}; "
        "check that R is positive definite or that H P⁻ Hᵀ is"
    )


def check_nonlinear_inputs(
    zs: Any,
    Q: Any,
    R: Any,
    x0: Any,
    P0: Any,
    us: Any = None,
    mask: Any = None,
    *,
    dtype_eps: float = float(np.finfo(np.float64).eps),
    values: bool = True,
) -> Dims:
    """The array arguments of a non-linear filter (EKF, UKF, CKF): the shapes of
    :func:`check_filter_inputs` without F, H and B (the model is f and h), and ``us (..., T, k)``
    as f's second argument. Returns the resolved sizes."""
    zshape = _shape(zs)
    if len(zshape) < 2 or zshape[-2] < 1 or zshape[-1] < 1:
        raise ValueError(f"zs: expected shape (..., T, m) with T, m >= 1, got {zshape}")
    T, m = zshape[-2:]
    xshape = _shape(x0)
    if len(xshape) < 1 or xshape[-1] < 1:
        raise ValueError(f"x0: expected shape (..., n), got {xshape}")
    n = xshape[-1]
    pshape = _shape(P0)
    if len(pshape) < 2 or pshape[-2:] != (n, n):
        raise ValueError(f"P0: expected shape (..., {n}, {n}) with n={n} from x0, got {pshape}")
    batches: dict[str, tuple[int, ...]] = {"zs": zshape[:-2], "x0": xshape[:-1], "P0": pshape[:-2]}
    batches["Q"] = check_matrix_shape("Q", Q, n, n, T)
    batches["R"] = check_matrix_shape("R", R, m, m, T)
    k = None
    if us is not None:
        ushape = _shape(us)
        if len(ushape) < 2 or ushape[-2] != T:
            raise ValueError(f"us: expected shape (..., T={T}, k), got {ushape}")
        k = ushape[-1]
        batches["us"] = ushape[:-2]
    if mask is not None:
        batches["mask"] = _mask_batch(mask, T)
    batch = broadcast_batch(batches)
    if values:
        check_finite("zs", zs, allow_nan=True)
        check_finite("x0", x0)
        if us is not None:
            check_finite("us", us)
        for name, a in (("Q", Q), ("R", R), ("P0", P0)):
            check_covariance(name, a, dtype_eps)
    return Dims(n=n, m=m, T=T, k=k, batch=batch)


def check_model_output(name: str, value: Any, expected: tuple[int, ...], what: str) -> None:
    """A user model function's output (f, h or a Jacobian): the expected shape, finite.

    ``what`` says which call it was (say ``"f(x0)"``), so that the message names the function,
    the call, the expected and the given shape.
    """
    shape = _shape(value) if hasattr(value, "shape") else None
    if shape != tuple(expected):
        got = shape if shape is not None else _type_name(value)
        raise ValueError(f"{name}: {what} should return shape {tuple(expected)}, got {got}")
    v = to_numpy(value)
    if not np.isfinite(v).all():
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(v))[0])
        raise ValueError(
            f"{name}: {what} returned a non-finite value {v[idx]} at {idx}; expected finite entries"
        )
