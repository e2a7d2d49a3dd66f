"""Argument validators shared by every layer, with one message style.

Every check raises ``ValueError("<name>: expected <what>, got <value>")`` before any work starts
and returns the value in its canonical type, so a caller writes ``n = check_positive_int("n", n)``.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TypeVar

import numpy as np

T = TypeVar("T")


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
