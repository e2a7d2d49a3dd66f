"""Argument validators shared by every layer, with one message style.

Every check raises ``ValueError("<name>: expected <what>, got <value>")`` before any work starts
and returns the value in its canonical type, so a caller writes ``n = check_positive_int("n", n)``.

The array validators at the end (:func:`to_numpy`, :func:`check_logits_labels`) serve the metrics,
the calibrators and selective prediction (:mod:`kalmanbc.calibration`) and the probes; they keep
the messages those have always raised (``"logits must have shape (N, K) ..."``).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")

__all__ = [
    "check_box_space",
    "check_choice",
    "check_int",
    "check_logits_labels",
    "check_names",
    "check_nonnegative_int",
    "check_number",
    "check_optional_positive_int",
    "check_positive_int",
    "to_numpy",
]


def _is_int(value: object) -> bool:
    # bool is an int subclass in Python, but True is never a meaningful count.
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def check_int(name: str, value: object, minimum: int | None = None) -> int:
    """``value`` as an ``int`` (``>= minimum`` when given); ValueError naming ``name`` otherwise."""
    if not _is_int(value) or (minimum is not None and value < minimum):  # type: ignore[operator]
        if minimum is None:
            what = "an int"
        elif minimum == 1:
            what = "a positive int"
        elif minimum == 0:
            what = "a non-negative int"
        else:
            what = f"an int >= {minimum}"
        raise ValueError(f"{name}: expected {what}, got {value!r}")
    return int(value)  # type: ignore[arg-type]


def check_positive_int(name: str, value: object) -> int:
    """``value`` as an ``int >= 1``."""
    return check_int(name, value, 1)


def check_nonnegative_int(name: str, value: object) -> int:
    """``value`` as an ``int >= 0`` (seeds, counters)."""
    return check_int(name, value, 0)


def check_optional_positive_int(name: str, value: object) -> int | None:
    """``None``, or ``value`` as an ``int >= 1``."""
    return None if value is None else check_positive_int(name, value)


def check_number(
    name: str,
    value: object,
    minimum: float = 0.0,
    strict: bool = True,
    below: float | None = None,
) -> float:
    """``value`` as a finite ``float`` ``> minimum`` (``>= minimum`` when not ``strict``) and,
    with ``below``, ``< below``."""
    ok = (
        isinstance(value, (int, float, np.integer, np.floating))
        and not isinstance(value, (bool, np.bool_))
        and np.isfinite(value)
        and (value > minimum if strict else value >= minimum)
        and (below is None or value < below)
    )
    if not ok:
        upper = "" if below is None else f" and < {below:g}"
        raise ValueError(
            f"{name}: expected a finite number {'>' if strict else '>='} {minimum:g}{upper}, "
            f"got {value!r}"
        )
    return float(value)  # type: ignore[arg-type]


def check_choice(name: str, value: T, choices: Iterable[T]) -> T:
    """``value`` if it is one of ``choices``."""
    options = tuple(choices)
    try:
        ok = value in options
    except TypeError:  # an unhashable or incomparable value is not a choice either
        ok = False
    if not ok:
        raise ValueError(f"{name}: expected one of {options}, got {value!r}")
    return value


def check_box_space(name: str, value: object) -> dict[str, Any]:
    """A Box action space as the data and the policies record it, ``{"kind": "box", "shape":
    [k], "low": [k], "high": [k]}`` with finite bounds and ``low < high``, in canonical form
    (int shape, float bounds); a ValueError naming ``name`` otherwise."""
    ok = isinstance(value, dict) and value.get("kind") == "box"
    if ok:
        assert isinstance(value, dict)
        shape, low, high = value.get("shape"), value.get("low"), value.get("high")
        ok = isinstance(shape, (list, tuple)) and len(shape) == 1 and _is_int(shape[0])
        ok = ok and int(shape[0]) >= 1  # type: ignore[index]
        if ok:
            k = int(shape[0])  # type: ignore[index]
            try:
                lo = np.asarray(low, dtype=np.float64)
                hi = np.asarray(high, dtype=np.float64)
            except (TypeError, ValueError):
                ok = False
            else:
                ok = (
                    lo.shape == (k,)
                    and hi.shape == (k,)
                    and bool(np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)))
                    and bool(np.all(lo < hi))
                )
    if not ok:
        raise ValueError(
            f"{name}: expected {{'kind': 'box', 'shape': [k], 'low': [k finite], 'high': "
            f"[k finite]}} with low < high, got {value!r}"
        )
    return {"kind": "box", "shape": [k], "low": lo.tolist(), "high": hi.tolist()}


def check_names(name: str, values: object, choices: Iterable[str]) -> tuple[str, ...]:
    """A non-empty sequence of names, each one of ``choices`` (a bare string is refused)."""
    options = tuple(choices)
    if (
        isinstance(values, str)
        or not isinstance(values, Iterable)
        or not (vals := tuple(values))  # type: ignore[arg-type]
        or any(v not in options for v in vals)
    ):
        raise ValueError(f"{name}: expected a non-empty list from {options}, got {values!r}")
    return vals


# --------------------------------------------------------------------------- arrays
def to_numpy(x: Any, name: str) -> np.ndarray:
    """``x`` (a numpy array, a torch tensor, a list, ...) as a numpy array, without importing
    torch: a tensor is detached and moved to the CPU first."""
    if hasattr(x, "detach") and hasattr(x, "cpu"):  # a torch tensor, without importing torch
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x)
    except Exception as exc:  # pragma: no cover - exotic inputs
        raise ValueError(f"{name} must be an array, got {type(x).__name__}") from exc


def check_logits_labels(logits: Any, labels: Any) -> tuple[np.ndarray, np.ndarray]:
    """Classifier outputs checked and returned as ``(z float64 (N, K), y int64 (N,))``: logits
    ``(N, K)`` with N >= 1 and K >= 2 (``-inf`` allowed, not NaN, ``+inf`` or an all ``-inf``
    row) and integer labels ``(N,)`` in ``[0, K)``."""
    z = to_numpy(logits, "logits")
    y = to_numpy(labels, "labels")
    if z.ndim != 2 or z.shape[0] < 1 or z.shape[1] < 2:
        raise ValueError(f"logits must have shape (N, K) with N >= 1 and K >= 2, got {z.shape}")
    if not (np.issubdtype(z.dtype, np.floating) or np.issubdtype(z.dtype, np.integer)):
        raise ValueError(f"logits must be real numbers, got dtype {z.dtype}")
    z = z.astype(np.float64, copy=False)
    # -inf is a legitimate logit (log of a zero probability); NaN and +inf are not.
    if np.isnan(z).any() or np.isposinf(z).any():
        raise ValueError("logits must not contain NaN or +inf")
    if np.isneginf(z).all(axis=1).any():
        raise ValueError("logits: a row is all -inf (no class has positive probability)")
    if y.shape != (z.shape[0],):
        raise ValueError(f"labels must have shape ({z.shape[0]},) to match logits, got {y.shape}")
    if y.dtype == bool or not np.issubdtype(y.dtype, np.integer):
        raise ValueError(f"labels must be integers, got dtype {y.dtype}")
    y = y.astype(np.int64, copy=False)
    if y.min() < 0 or y.max() >= z.shape[1]:
        raise ValueError(
            f"labels must lie in [0, {z.shape[1]}), got values in [{y.min()}, {y.max()}]"
        )
    return z, y
