"""Reuse of covariance steps that repeat bit for bit, shared by the numpy and torch filters."""

from __future__ import annotations

from typing import Any

import numpy as np


class StepReuse:
    """Which earlier covariance step a step repeats, bit for bit (constant matrices only).

    With constant F, H, Q, R, a step's P⁻, S, K and P are a function of its P_{k-1} and of
    which entries it observes; a step whose inputs equal an earlier step's, bit for bit,
    reuses that step's results (identical numbers). Steps are indexed by a hash of P_{k-1}'s
    bytes and the pattern, and a hit is confirmed by comparing the arrays. With nothing missing,
    the first step that repeats its predecessor is the bitwise steady state: every later step
    repeats it too, and no more hashing is done. A periodic pattern (a sensor that reports every
    j-th step) reaches a periodic orbit that is reused the same way; a random pattern does not
    (each gap perturbs P for longer than the gaps last), so after ``give_up`` lookups in a row
    without a hit the lookups stop.
    """

    give_up = 1024

    def __init__(self, enabled: bool, nothing_missing: bool) -> None:
        self.enabled, self.nothing_missing = enabled, nothing_missing
        self.index: dict[tuple[int, bytes, bytes], list[int]] = {}
        self.inputs: list[np.ndarray] = []
        self.frozen: int | None = None
        self.misses = 0
        self.hits = 0  # steps reused (read by the tests)

    def lookup(self, k: int, P: Any, observed: Any = None, seen: Any = None) -> int | None:
        """The earlier step that step k repeats (P is its P_{k-1}), or None; numpy arrays or
        CPU tensors outside autograd."""
        if not self.enabled:
            return None
        if self.frozen is not None:
            self.hits += 1
            return self.frozen
        a = np.asarray(P)
        key = (
            hash(a.tobytes()),
            b"" if observed is None else np.asarray(observed).tobytes(),
            b"" if seen is None else np.asarray(seen).tobytes(),
        )
        for j in self.index.get(key, ()):
            if np.array_equal(self.inputs[j], a):
                if self.nothing_missing and j == k - 1:
                    self.frozen = j
                self.inputs.append(self.inputs[j])
                self.misses = 0
                self.hits += 1
                return j
        self.index.setdefault(key, []).append(k)
        self.inputs.append(a)
        self.misses += 1
        self.enabled = self.misses < self.give_up
        return None
