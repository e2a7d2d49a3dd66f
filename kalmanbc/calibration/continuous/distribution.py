"""The predictive distribution of continuous actions, and its calibrated form.

The tanh squashing a = g(u) and its inverse (:func:`squash`, :func:`unsquash`, the clip
``BOUND_EPS`` at the bounds); the checks of the distribution's arguments (``mu``, ``sigma``,
``actions`` ``(N, k)``, ``low``, ``high`` ``(k,)``); and :class:`ContinuousCalibrator`, the
distribution of a Gaussian (optionally squashed) through a strictly increasing map r of the
standardised residual z = (u - μ)/σ, with its PIT, density, NLL, quantiles, intervals, samples
and CRPS. The equations are in the package docstring (:mod:`kalmanbc.calibration.continuous`);
the maps r themselves in :mod:`kalmanbc.calibration.continuous.calibrators`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from scipy.special import expit, logit, ndtr, ndtri

from kalmanbc.core.checks import check_int, to_numpy

BOUND_EPS = 1e-6
CRPS_NODES = 64
_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)
# Rows per block of the CRPS quadrature: (block, k, 2 * CRPS_NODES) float64 temporaries.
_CRPS_BLOCK = 4096
_TINY, _EPSNEG = float(np.finfo(np.float64).tiny), float(np.finfo(np.float64).epsneg)

__all__ = [
    "BOUND_EPS",
    "CRPS_NODES",
    "ContinuousCalibrator",
    "squash",
    "unsquash",
]


# --------------------------------------------------------------------------- input checks
def _real(x: Any, name: str) -> np.ndarray:
    a = to_numpy(x, name)
    if a.dtype == bool or not (
        np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)
    ):
        raise ValueError(f"{name}: expected real numbers, got dtype {a.dtype}")
    return a.astype(np.float64, copy=False)


def _where(mask: np.ndarray) -> str:
    """Where the first True of ``mask`` ``(N, k)`` (or ``(k,)``) is, in words."""
    idx = np.unravel_index(int(np.argmax(mask)), mask.shape)
    if len(idx) == 1:
        return f"dimension {idx[0]}"
    return f"row {idx[0]}, dimension {idx[1]}"


def _check_finite(x: np.ndarray, name: str) -> None:
    bad = ~np.isfinite(x)
    if bad.any():
        raise ValueError(f"{name}: expected finite values, got {x[bad][0]} at {_where(bad)}")


@dataclass(frozen=True)
class _Inputs:
    """Checked float64 inputs: mu, sigma (N, k), actions (N, k) or None, low, high (k,) or None."""

    mu: np.ndarray
    sigma: np.ndarray
    actions: np.ndarray | None
    low: np.ndarray | None
    high: np.ndarray | None


def _check_inputs(
    mu: Any, sigma: Any, actions: Any = None, low: Any = None, high: Any = None
) -> _Inputs:
    """The predictive distribution's arguments checked (package docstring), before any work."""
    m = _real(mu, "mu")
    if m.ndim != 2 or m.shape[0] < 1 or m.shape[1] < 1:
        raise ValueError(f"mu: expected shape (N, k) with N >= 1 and k >= 1, got {m.shape}")
    k = m.shape[1]
    s = _real(sigma, "sigma")
    if s.shape != m.shape:
        raise ValueError(f"sigma: expected shape {m.shape} (N, k) to match mu, got {s.shape}")
    _check_finite(m, "mu")
    _check_finite(s, "sigma")
    if (s <= 0).any():
        bad = s <= 0
        raise ValueError(f"sigma: expected values > 0, got {s[bad][0]} at {_where(bad)}")
    if (low is None) != (high is None):
        given = "low" if high is None else "high"
        raise ValueError(f"low, high: expected both or neither, got only {given}")
    lo = hi = None
    if low is not None:
        lo, hi = _real(low, "low"), _real(high, "high")
        for name, b in (("low", lo), ("high", hi)):
            if b.shape != (k,):
                raise ValueError(
                    f"{name}: expected shape ({k},) (one bound per action dimension), got {b.shape}"
                )
            _check_finite(b, name)
        if (hi <= lo).any():
            d = int(np.argmax(hi <= lo))
            raise ValueError(
                f"high: expected values > low, got high[{d}] = {hi[d]} <= low[{d}] = {lo[d]}"
            )
    a = None
    if actions is not None:
        a = _real(actions, "actions")
        if a.shape != m.shape:
            raise ValueError(f"actions: expected shape {m.shape} (N, k) to match mu, got {a.shape}")
        _check_finite(a, "actions")
        if lo is not None:
            out = (a < lo) | (a > hi)
            if out.any():
                d = int(np.unravel_index(int(np.argmax(out)), out.shape)[1])
                raise ValueError(
                    f"actions: expected values inside [low, high], got {a[out][0]} at "
                    f"{_where(out)}, outside [{lo[d]}, {hi[d]}]"
                )
    return _Inputs(m, s, a, lo, hi)


def _check_level(level: Any, name: str = "level") -> float:
    ok = isinstance(level, (int, float, np.integer, np.floating)) and not isinstance(
        level, (bool, np.bool_)
    )
    if not ok or not 0.0 < float(level) < 1.0:
        raise ValueError(f"{name}: expected a number in (0, 1), got {level!r}")
    return float(level)


def _check_levels(levels: Any) -> np.ndarray:
    if isinstance(levels, (int, float, np.integer, np.floating)):
        levels = [levels]
    vals = [_check_level(v, "levels") for v in levels]
    if not vals:
        raise ValueError("levels: expected at least one level in (0, 1), got none")
    return np.asarray(vals, dtype=np.float64)


def _check_pit(pit: Any) -> np.ndarray:
    p = _real(pit, "pit")
    if p.ndim != 2 or p.shape[0] < 1 or p.shape[1] < 1:
        raise ValueError(f"pit: expected shape (N, k) with N >= 1 and k >= 1, got {p.shape}")
    if np.isnan(p).any() or p.min() < 0.0 or p.max() > 1.0:
        raise ValueError("pit: expected values in [0, 1] without NaN")
    return p


# --------------------------------------------------------------------------- the squashing map
def squash(u: Any, low: Any, high: Any) -> np.ndarray:
    """a = g(u) = l + (h - l) (tanh(u) + 1)/2 = l + (h - l) expit(2u), ``u`` ``(..., k)``,
    ``low``, ``high`` ``(k,)`` (expit form: no cancellation in tanh(u) + 1 for u ≪ 0)."""
    lo, hi = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    return lo + (hi - lo) * expit(2.0 * np.asarray(u, dtype=np.float64))


def unsquash(a: Any, low: Any, high: Any) -> tuple[np.ndarray, np.ndarray]:
    """u = g⁻¹(a) = logit(v)/2 and log g'(u) = log(2 (h - l) v (1 - v)), v = (a - l)/(h - l)
    clipped to ``[BOUND_EPS, 1 - BOUND_EPS]`` (package docstring); shapes ``(..., k)``."""
    lo, hi = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    v = np.clip((np.asarray(a, dtype=np.float64) - lo) / (hi - lo), BOUND_EPS, 1.0 - BOUND_EPS)
    return 0.5 * logit(v), np.log(2.0 * (hi - lo)) + np.log(v) + np.log1p(-v)


def _latent(x: _Inputs) -> tuple[np.ndarray, np.ndarray | float]:
    """u = g⁻¹(a) and log g'(u) (0 without bounds)."""
    assert x.actions is not None
    if x.low is None:
        return x.actions, 0.0
    return unsquash(x.actions, x.low, x.high)


# ------------------------------------------------------------------- the calibrated distribution
class ContinuousCalibrator:
    """Base class: the calibrated distribution of a Gaussian (optionally squashed) through a
    strictly increasing map r of the standardised residual z = (u - μ)/σ (package docstring)::

        F̃(a) = Φ(r(z)),   log p̃(a) = log φ(r(z)) + log r'(z) - log σ - log g'(u),
        Q̃(p) = g(μ + σ r⁻¹(Φ⁻¹(p)))

    r = identity for ``raw``, z/s for ``variance``, piecewise linear for ``isotonic``. Every
    method takes ``mu``, ``sigma`` ``(N, k)``, ``actions`` ``(N, k)`` where it needs them and the
    optional bounds ``low``, ``high`` ``(k,)``, and returns float64 arrays.
    """

    kind: ClassVar[str] = ""

    def __init__(self, n_dims: int) -> None:
        self.n_dims = check_int("n_dims", n_dims, 1)

    @property
    def n_parameters(self) -> int:
        """The number of fitted parameters."""
        raise NotImplementedError

    def gaussian_scale(self) -> np.ndarray | None:
        """s ``(k,)`` where r(z) = z/s (the calibrated distribution is N(μ, (sσ)²) before the
        squashing), ``None`` where r is not a scale."""
        return None

    # r, r⁻¹ and log r' on arrays whose axis 1 is the action dimension: (N, k) or (N, k, n).
    def _r(self, z: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _r_inverse(self, w: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _log_dr(self, z: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _inputs(self, mu: Any, sigma: Any, actions: Any, low: Any, high: Any) -> _Inputs:
        x = _check_inputs(mu, sigma, actions, low, high)
        if x.mu.shape[1] != self.n_dims:
            raise ValueError(
                f"mu: expected {self.n_dims} action dimensions (the calibrator's), got shape "
                f"{x.mu.shape}"
            )
        return x

    def _residual(self, x: _Inputs) -> tuple[np.ndarray, np.ndarray | float]:
        """z = (u - μ)/σ and log g'(u)."""
        u, log_det = _latent(x)
        return (u - x.mu) / x.sigma, log_det

    def _quantile(self, x: _Inputs, p: np.ndarray) -> np.ndarray:
        """Q̃(p) for levels p of shape (N, k) or (N, k, n)."""
        extra = (slice(None), slice(None)) + (None,) * (p.ndim - 2)
        u = x.mu[extra] + x.sigma[extra] * self._r_inverse(ndtri(p))
        if x.low is None:
            return u
        shape = (1, -1) + (1,) * (p.ndim - 2)
        return squash(u, x.low.reshape(shape), np.asarray(x.high).reshape(shape))

    # Public methods.
    def scale_sigma(self, sigma: Any) -> Any:
        """σ · s ``(N, k)`` for a calibrator whose r is a scale (``raw``, ``variance``): a float64
        array for numpy input, a tensor of the input's dtype and device for torch input
        (deployment samples N(μ, (sσ)²) before the squashing)."""
        s = self.gaussian_scale()
        if s is None:
            raise ValueError(f"{self.kind}: not a variance calibrator; use quantile() or sample()")
        sig = _real(sigma, "sigma")
        if sig.ndim != 2 or sig.shape[1] != self.n_dims:
            raise ValueError(f"sigma: expected shape (N, {self.n_dims}), got {sig.shape}")
        if hasattr(sigma, "detach") and hasattr(sigma, "new_tensor"):  # torch, not imported
            return sigma * sigma.new_tensor(s)
        return sig * s

    def pit(self, mu: Any, sigma: Any, actions: Any, low: Any = None, high: Any = None) -> Any:
        """The calibrated PIT F̃(a) = Φ(r(z)) ``(N, k)``, in [0, 1]."""
        z, _ = self._residual(self._inputs(mu, sigma, actions, low, high))
        return ndtr(self._r(z))

    def log_density(
        self, mu: Any, sigma: Any, actions: Any, low: Any = None, high: Any = None
    ) -> np.ndarray:
        """log p̃(a) = -r(z)²/2 - log √(2π) + log r'(z) - log σ - log g'(u) ``(N, k)``."""
        x = self._inputs(mu, sigma, actions, low, high)
        z, log_det = self._residual(x)
        w = self._r(z)
        return -0.5 * w * w - _LOG_SQRT_2PI + self._log_dr(z) - np.log(x.sigma) - log_det

    def nll_terms(
        self, mu: Any, sigma: Any, actions: Any, low: Any = None, high: Any = None
    ) -> np.ndarray:
        """Per-decision, per-dimension NLL ``(N, k)``."""
        return -self.log_density(mu, sigma, actions, low, high)

    def nll(self, mu: Any, sigma: Any, actions: Any, low: Any = None, high: Any = None) -> Any:
        """Mean NLL per dimension ``(k,)``; its sum is the NLL of the diagonal joint."""
        return self.nll_terms(mu, sigma, actions, low, high).mean(axis=0)

    def quantile(self, mu: Any, sigma: Any, p: Any, low: Any = None, high: Any = None) -> Any:
        """The calibrated quantile Q̃(p) ``(N, k)`` of level ``p`` (a number in [0, 1] or an
        ``(N, k)`` array of them); ±∞ (the bounds, when given) at p = 0 and 1."""
        x = self._inputs(mu, sigma, None, low, high)
        q = _real(p, "p")
        if q.shape not in ((), x.mu.shape):
            raise ValueError(f"p: expected a number or shape {x.mu.shape}, got {q.shape}")
        if np.isnan(q).any() or q.min() < 0.0 or q.max() > 1.0:
            raise ValueError("p: expected levels in [0, 1] without NaN")
        return self._quantile(x, np.broadcast_to(q, x.mu.shape))

    def interval(
        self, mu: Any, sigma: Any, level: float, low: Any = None, high: Any = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The central interval of ``level`` α: (Q̃((1 - α)/2), Q̃((1 + α)/2)), each ``(N, k)``."""
        alpha = _check_level(level)
        lower = self.quantile(mu, sigma, (1.0 - alpha) / 2.0, low, high)
        return lower, self.quantile(mu, sigma, (1.0 + alpha) / 2.0, low, high)

    def sample(
        self, mu: Any, sigma: Any, low: Any = None, high: Any = None, seed: int = 0
    ) -> np.ndarray:
        """One action per decision ``(N, k)`` from the calibrated distribution: Q̃(V), V uniform,
        drawn with ``numpy.random.default_rng(seed)``."""
        x = self._inputs(mu, sigma, None, low, high)
        rng = np.random.default_rng(check_int("seed", seed, 0))
        return self._quantile(x, rng.random(x.mu.shape))

    def crps_terms(
        self, mu: Any, sigma: Any, actions: Any, low: Any = None, high: Any = None
    ) -> np.ndarray:
        """Per-decision, per-dimension CRPS ``(N, k)`` of the calibrated distribution (module
        docstring: the closed form for an unbounded Gaussian, else the quantile quadrature)."""
        x = self._inputs(mu, sigma, actions, low, high)
        assert x.actions is not None
        s = self.gaussian_scale()
        if s is not None and x.low is None:
            sig = x.sigma * s
            z = (x.actions - x.mu) / sig
            pdf = np.exp(-0.5 * z * z - _LOG_SQRT_2PI)
            return sig * (z * (2.0 * ndtr(z) - 1.0) + 2.0 * pdf - 1.0 / math.sqrt(math.pi))
        z, _ = self._residual(x)
        P = ndtr(self._r(z))
        # The action as the distribution sees it: clipped inside the bounds like u.
        a = x.actions if x.low is None else squash(x.mu + x.sigma * z, x.low, x.high)
        t, w = np.polynomial.legendre.leggauss(CRPS_NODES)
        t, w = (t + 1.0) / 2.0, w / 2.0  # nodes and weights on [0, 1]
        out = np.empty_like(a)
        n = CRPS_NODES
        for start in range(0, len(a), _CRPS_BLOCK):
            b = slice(start, start + _CRPS_BLOCK)
            Pb, ab = P[b][..., None], a[b][..., None]
            below, above = Pb * t, Pb + (1.0 - Pb) * t  # the nodes of [0, F(a)] and [F(a), 1]
            xb = _Inputs(x.mu[b], x.sigma[b], None, x.low, x.high)
            # An F(a) of exactly 0 or 1 puts nodes on 0 or 1, where Φ⁻¹ is infinite (their
            # weight is 0): keep every node inside.
            p = np.clip(np.concatenate([below, above], axis=-1), _TINY, 1.0 - _EPSNEG)
            Q = self._quantile(xb, p)
            left = (below * (ab - Q[..., :n]) * w).sum(-1) * Pb[..., 0]
            right = ((1.0 - above) * (Q[..., n:] - ab) * w).sum(-1) * (1.0 - Pb[..., 0])
            out[b] = 2.0 * (left + right)
        return out

    def crps(self, mu: Any, sigma: Any, actions: Any, low: Any = None, high: Any = None) -> Any:
        """Mean CRPS per dimension ``(k,)``, in the action's units."""
        return self.crps_terms(mu, sigma, actions, low, high).mean(axis=0)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready parameters with a ``kind`` field; :func:`continuous_calibrator_from_dict`
        inverts it."""
        raise NotImplementedError

    def describe(self) -> str:
        """A short label for tables and plots."""
        return self.kind

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.to_dict()})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ContinuousCalibrator) and self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]
