"""Calibration of continuous actions: metrics and calibrators of per-dimension Gaussians.

The predictive distribution of action dimension d at decision i is a Gaussian in an unsquashed
space, optionally followed by the tanh squashing of the policy heads::

    u_id ~ N(μ_id, σ_id²),     a_id = g_d(u_id) = l_d + (h_d - l_d) (tanh(u_id) + 1) / 2
                                        = l_d + (h_d - l_d) expit(2 u_id)

with ``mu``, ``sigma`` and ``actions`` of shape ``(N, k)`` and the bounds ``low`` = l, ``high`` = h
of shape ``(k,)`` (both or neither; without them a = u, a plain Gaussian). A policy with a full
(Cholesky) covariance enters with σ_id = sqrt(Σ_i,dd): everything here is per dimension, on the
marginals (tanh acts on each dimension alone, so the marginal of a squashed joint Gaussian is the
squashed marginal).

Inverse and density. With v = (a - l) / (h - l) ∈ (0, 1), u = g⁻¹(a) = logit(v) / 2 and
g'(u) = 2 (h - l) v (1 - v), so

    log p(a) = log N(u; μ, σ²) - log g'(u)             (the log-det term of the change of variables)
    F(a)     = Φ((u - μ) / σ)                            (g is increasing: the PIT is the same in u)
    Q(p)     = g(μ + σ Φ⁻¹(p))                           (the quantile function)

An action exactly at a bound has u = ±∞ and density 0 or ∞. It is therefore clipped inside first:
v is clipped to ``[BOUND_EPS, 1 - BOUND_EPS]`` (``BOUND_EPS`` = 1e-6 of the width h - l), which
caps |u| at logit(1 - 10⁻⁶) / 2 ≈ 6.91 and the log-det term at log(2 (h - l) 10⁻⁶ (1 - 10⁻⁶)).
An action outside [l, h], a NaN or an infinity is an error, not clipped.

Metrics (per dimension d, means over i = 1..N; each returns a ``(k,)`` array):

``gaussian_nll``
    NLL_d = -(1/N) Σ_i log p(a_id), the squashed density with its log-det term when bounds are
    given, the Gaussian's otherwise. The joint NLL of a diagonal Gaussian is Σ_d NLL_d.
``interval_coverage``
    The central interval of level α is [Q((1 - α)/2), Q((1 + α)/2)]; a lies in it iff its PIT
    does in [(1 - α)/2, (1 + α)/2], so coverage_d(α) = (1/N) Σ_i [(1 - α)/2 ≤ p_id ≤ (1 + α)/2]
    with p_id = F_id(a_id) (for every calibrator, through its own CDF). A calibrated model covers
    α of the actions; ``INTERVAL_LEVELS`` = (0.5, 0.9, 0.95) are reported.
``pit_histogram``
    M = ``PIT_BINS`` (20) equal-width bins of the PIT, bin m = 1..M holding ((m-1)/M, m/M] and
    the first also 0, as the ECE's bins (:mod:`kalmanbc.calibration.metrics`). For a calibrated
    model the PIT is uniform on [0, 1], each bin holding N/M.
``pit_calibration_error``
    The continuous analogue of the ECE: the mean absolute difference between the empirical CDF
    Ĝ_d(τ) = (1/N) #{i: p_id ≤ τ} of the PIT and the uniform CDF τ at the M - 1 interior bin
    edges τ_j = j/M::

        PCE_d = (1/(M - 1)) Σ_{j=1..M-1} |Ĝ_d(j/M) - j/M|          (in [0, 1), 0 when calibrated)

    Ĝ_d(j/M) is the histogram's cumulative share up to bin j, so the histogram determines the
    error. |Ĝ(τ) - τ| is also the miscoverage of the one-sided interval (-∞, Q(τ)], so PCE is the
    mean miscoverage over the one-sided levels 0.05, 0.10, …, 0.95. A calibrated sample of N
    actions has E PCE ≈ (1/(M-1)) Σ_j sqrt(2 τ_j (1 - τ_j) / (π N)): 0.010 for N = 1000, 0.0023
    for N = 20 000 (the means of 300 simulated uniform samples: 0.0103, 0.0022).
``gaussian_crps``
    CRPS(F, a) = ∫ (F(y) - 1{y ≥ a})² dy, in the action's units (lower is better). For the
    Gaussian, with z = (a - μ)/σ, the closed form σ [z (2Φ(z) - 1) + 2φ(z) - 1/√π] (Gneiting and
    Raftery, 2007). For the squashed Gaussian (and any calibrated CDF) the quantile form

        CRPS = 2 ∫₀¹ (1{a < Q(p)} - p) (Q(p) - a) dp
             = 2 [∫₀^F(a) p (a - Q(p)) dp + ∫_F(a)^1 (1 - p) (Q(p) - a) dp]

    by Gauss-Legendre quadrature with ``CRPS_NODES`` (64) nodes on each of the two pieces, split
    at p = F(a) where the integrand has its kink (tested against scipy's adaptive quadrature of
    the defining integral and against Monte Carlo).

Calibrators (fitted on validation decisions). Each is a strictly increasing map r of the
standardised residual z = (u - μ)/σ: the calibrated distribution says r(z) ~ N(0, 1), so

    F̃(a) = Φ(r(z)),    log p̃(a) = log φ(r(z)) + log r'(z) - log σ - log g'(u),
    Q̃(p) = g(μ + σ r⁻¹(Φ⁻¹(p))),

and every metric above (PIT, coverage, NLL, CRPS by the quantile form) is available after it:

``raw`` (:class:`GaussianIdentityCalibrator`)
    r(z) = z: the policy's own distribution.
``variance`` (:class:`VarianceCalibrator`)
    r(z) = z / s_d, i.e. σ_id → s_d σ_id, one s_d > 0 per dimension, minimising the validation
    NLL_d. The log-det term depends on u only, not on σ, so the squashed NLL has the Gaussian's
    minimiser in u: the closed form s_d² = (1/N) Σ_i z_id², clipped to [10⁻², 10²] (tested
    against a bounded 1-D minimisation of the squashed NLL).
``isotonic`` (:class:`PITIsotonicCalibrator`)
    The recalibrated CDF R_d(F_id(a)) of Kuleshov et al. (2018), R_d non-decreasing and fitted
    on the validation PITs: the isotonic regression of the empirical CDF Ĝ_d(p_id) on p_id, which
    is Ĝ_d itself (already non-decreasing in p). Ĝ_d is a step function without a density, so R_d
    is its interpolation at K knots, piecewise linear in probit coordinates:
    R_d(p) = Φ(r_d(Φ⁻¹(p))), r_d piecewise linear through the knots (z_dj, Φ⁻¹(τ_j)), z_dj the
    validation residuals' empirical τ_j-quantile, τ_j = j/(K + 1) (j = 1..K), and linear beyond
    the end knots with the end segments' slopes. K = min(``n_knots``, N // ``MIN_PER_KNOT`` - 1)
    (99: τ = 0.01, …, 0.99), so each of the K + 1 intervals holds about N/(K + 1) ≥ 20
    validation actions; tied quantiles are merged into one knot (a jump of Ĝ becomes a steep
    segment). R_d is continuous and strictly increasing, so it has a density (r_d' is the slope
    of the segment that holds z; on a knot, the segment to its left) and an inverse. Why
    probit and not p itself: a map linear in p multiplies a whole tail by one constant and
    cannot make it heavier or lighter, and it cannot be extrapolated; in probit coordinates a
    single segment is a shift and a scale of the Gaussian, and the tails extend as the end
    segments'. On Student-t₃ actions (``docs/continuous_calibration_check.py``) the knots
    interpolated linearly in p give a test NLL of 0.910, the variance calibrator 0.755, the
    probit map 0.601.

:func:`select_continuous_calibrator` fits the three on validation decisions and keeps one by NLL
(summed over the dimensions), cross-validated over folds of whole episodes with the one-standard-
error rule when episode ids are given, exactly as :func:`kalmanbc.calibration.select_calibrator`
chooses among the discrete calibrators. :func:`save_continuous_calibrator` and
:func:`load_continuous_calibrator` write and read its JSON file. :func:`plot_pit_diagram` and
:func:`plot_coverage` draw the reliability (PIT) diagram and nominal against empirical coverage.

Every function takes numpy arrays or torch tensors (detached, moved to the CPU) and computes in
float64.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from scipy.special import expit, logit, ndtr, ndtri

from kalmanbc._io import atomic_write_json, read_json, reading, save_png
from kalmanbc.calibration.selection import _episode_folds, _one_standard_error_choice
from kalmanbc.core.checks import check_int, to_numpy

BOUND_EPS = 1e-6
INTERVAL_LEVELS = (0.5, 0.9, 0.95)
PIT_BINS = 20
CRPS_NODES = 64
DEFAULT_N_KNOTS = 99
MIN_PER_KNOT = 20
FILE_FORMAT = "kalmanbc.continuous_calibrator"
FILE_FORMAT_VERSION = 1
# The variance scale's bounds, as the temperature's: s within [1e-2, 1e2].
_SCALE_BOUNDS = (1e-2, 1e2)
_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)
# Rows per block of the CRPS quadrature: (block, k, 2 * CRPS_NODES) float64 temporaries.
_CRPS_BLOCK = 4096
_TINY, _EPSNEG = float(np.finfo(np.float64).tiny), float(np.finfo(np.float64).epsneg)

__all__ = [
    "BOUND_EPS",
    "CRPS_NODES",
    "DEFAULT_N_KNOTS",
    "INTERVAL_LEVELS",
    "MIN_PER_KNOT",
    "PIT_BINS",
    "ContinuousCalibrator",
    "ContinuousCalibratorSelection",
    "GaussianIdentityCalibrator",
    "PITIsotonicCalibrator",
    "VarianceCalibrator",
    "central_interval",
    "continuous_calibrator_from_dict",
    "continuous_report",
    "gaussian_crps",
    "gaussian_nll",
    "interval_coverage",
    "load_continuous_calibrator",
    "pit_calibration_error",
    "pit_histogram",
    "pit_values",
    "plot_coverage",
    "plot_pit_diagram",
    "save_continuous_calibrator",
    "select_continuous_calibrator",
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
    """The predictive distribution's arguments checked (module docstring), before any work."""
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
    clipped to ``[BOUND_EPS, 1 - BOUND_EPS]`` (module docstring); shapes ``(..., k)``."""
    lo, hi = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    v = np.clip((np.asarray(a, dtype=np.float64) - lo) / (hi - lo), BOUND_EPS, 1.0 - BOUND_EPS)
    return 0.5 * logit(v), np.log(2.0 * (hi - lo)) + np.log(v) + np.log1p(-v)


def _latent(x: _Inputs) -> tuple[np.ndarray, np.ndarray | float]:
    """u = g⁻¹(a) and log g'(u) (0 without bounds)."""
    assert x.actions is not None
    if x.low is None:
        return x.actions, 0.0
    return unsquash(x.actions, x.low, x.high)


# --------------------------------------------------------------------------- calibrators
class ContinuousCalibrator:
    """Base class: the calibrated distribution of a Gaussian (optionally squashed) through a
    strictly increasing map r of the standardised residual z = (u - μ)/σ (module docstring)::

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


def _per_dim(s: np.ndarray, z: np.ndarray) -> np.ndarray:
    """``s`` ``(k,)`` shaped to broadcast along axis 1 of ``z`` ``(N, k, ...)``."""
    return s.reshape((1, -1) + (1,) * (z.ndim - 2))


class GaussianIdentityCalibrator(ContinuousCalibrator):
    """``raw``: r(z) = z, the policy's own N(μ, σ²) (squashed where bounds are given)."""

    kind = "gaussian_raw"

    @property
    def n_parameters(self) -> int:
        return 0

    def gaussian_scale(self) -> np.ndarray:
        return np.ones(self.n_dims)

    def _r(self, z: np.ndarray) -> np.ndarray:
        return z

    def _r_inverse(self, w: np.ndarray) -> np.ndarray:
        return w

    def _log_dr(self, z: np.ndarray) -> np.ndarray:
        return np.zeros_like(z)

    @classmethod
    def fit(
        cls, mu: Any, sigma: Any, actions: Any, low: Any = None, high: Any = None
    ) -> GaussianIdentityCalibrator:
        x = _check_inputs(mu, sigma, actions, low, high)
        return cls(x.mu.shape[1])

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "n_dims": self.n_dims}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> GaussianIdentityCalibrator:
        return cls(d["n_dims"])

    def describe(self) -> str:
        return "raw"


class VarianceCalibrator(ContinuousCalibrator):
    """``variance``: r(z) = z/s_d, i.e. σ_id → s_d σ_id, one scale per dimension (module
    docstring).

    Args:
        scale: s ``(k,)``, each a finite number > 0.
    """

    kind = "gaussian_variance"

    def __init__(self, scale: Sequence[float]) -> None:
        s = np.asarray(scale, dtype=np.float64)
        if s.ndim != 1 or s.size < 1 or not np.isfinite(s).all() or (s <= 0).any():
            raise ValueError(
                f"scale: expected a list of k >= 1 finite numbers > 0, got {list(np.ravel(s))}"
            )
        super().__init__(s.size)
        self.scale = s

    @property
    def n_parameters(self) -> int:
        return self.n_dims

    def gaussian_scale(self) -> np.ndarray:
        return self.scale

    def _r(self, z: np.ndarray) -> np.ndarray:
        return z / _per_dim(self.scale, z)

    def _r_inverse(self, w: np.ndarray) -> np.ndarray:
        return w * _per_dim(self.scale, w)

    def _log_dr(self, z: np.ndarray) -> np.ndarray:
        return np.broadcast_to(-np.log(_per_dim(self.scale, z)), z.shape)

    @classmethod
    def fit(
        cls, mu: Any, sigma: Any, actions: Any, low: Any = None, high: Any = None
    ) -> VarianceCalibrator:
        """s_d = sqrt((1/N) Σ_i z_id²), z = (u - μ)/σ, the NLL's minimiser (module docstring),
        clipped to [10⁻², 10²]."""
        x = _check_inputs(mu, sigma, actions, low, high)
        u, _ = _latent(x)
        z = (u - x.mu) / x.sigma
        return cls(np.clip(np.sqrt(np.mean(z * z, axis=0)), *_SCALE_BOUNDS))

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "scale": self.scale.tolist()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> VarianceCalibrator:
        return cls(d["scale"])

    def describe(self) -> str:
        return "σ × " + ", ".join(f"{s:.3f}" for s in self.scale)


class PITIsotonicCalibrator(ContinuousCalibrator):
    """``isotonic``: r_d piecewise linear through the knots (z_dj, w_dj) and linear beyond the
    end knots with the end segments' slopes (slope 1 with a single knot); the recalibrated PIT
    is R_d(p) = Φ(r_d(Φ⁻¹(p))) (module docstring).

    Args:
        z, w: per dimension, the knots: ``z[d]`` (standardised residuals) and ``w[d]`` (their
            calibrated values Φ⁻¹(level)), each strictly increasing and finite.
    """

    kind = "gaussian_isotonic"

    def __init__(self, z: Sequence[Sequence[float]], w: Sequence[Sequence[float]]) -> None:
        if len(z) != len(w) or len(z) < 1:
            raise ValueError(
                f"z, w: expected one list of knots per dimension each (k >= 1), got {len(z)} "
                f"and {len(w)}"
            )
        zs, ws, slopes = [], [], []
        for d, (zd, wd) in enumerate(zip(z, w, strict=True)):
            a, b = np.asarray(zd, dtype=np.float64), np.asarray(wd, dtype=np.float64)
            if a.ndim != 1 or a.shape != b.shape or a.size < 1:
                raise ValueError(
                    f"z[{d}], w[{d}]: expected two 1-d lists of the same length >= 1, got "
                    f"{a.shape}, {b.shape}"
                )
            if not (np.isfinite(a).all() and np.isfinite(b).all()):
                raise ValueError(f"z[{d}], w[{d}]: expected finite knots")
            if (np.diff(a) <= 0).any() or (np.diff(b) <= 0).any():
                raise ValueError(f"z[{d}], w[{d}]: expected strictly increasing knots")
            inner = np.diff(b) / np.diff(a)
            end = inner if inner.size else np.ones(1)
            zs.append(a)
            ws.append(b)
            slopes.append(np.concatenate([end[:1], inner, end[-1:]]))  # below, inside, above
        super().__init__(len(zs))
        self.z, self.w = zs, ws
        self._slopes = slopes

    @property
    def n_parameters(self) -> int:
        return int(sum(2 * a.size for a in self.z))

    @classmethod
    def fit(
        cls,
        mu: Any,
        sigma: Any,
        actions: Any,
        low: Any = None,
        high: Any = None,
        n_knots: int = DEFAULT_N_KNOTS,
    ) -> PITIsotonicCalibrator:
        """Knots at the validation residuals' empirical quantiles z_dj of the levels
        τ_j = j/(K + 1), w_dj = Φ⁻¹(τ_j), j = 1..K, K = min(``n_knots``, N // ``MIN_PER_KNOT``
        - 1), at least 1; tied quantiles merged into the tie's top knot (module docstring)."""
        n_knots = check_int("n_knots", n_knots, 1)
        x = _check_inputs(mu, sigma, actions, low, high)
        u, _ = _latent(x)
        res = (u - x.mu) / x.sigma
        K = max(1, min(n_knots, len(res) // MIN_PER_KNOT - 1))
        levels = np.arange(1, K + 1) / (K + 1)
        w_all = ndtri(levels)
        zs, ws = [], []
        for d in range(res.shape[1]):
            q = np.quantile(res[:, d], levels)
            kz, kw = [float(q[0])], [float(w_all[0])]
            for zj, wj in zip(q[1:], w_all[1:], strict=True):
                if zj > kz[-1]:
                    kz.append(float(zj))
                    kw.append(float(wj))
                else:  # a tie (a jump of the empirical CDF): one knot at its top
                    kw[-1] = float(wj)
            zs.append(kz)
            ws.append(kw)
        return cls(zs, ws)

    def _apply(self, v: np.ndarray, xs: list[np.ndarray], ys: list[np.ndarray], inv: bool) -> Any:
        out = np.empty_like(v)
        for d in range(self.n_dims):
            s = self._slopes[d]
            lo, hi = (1.0 / s[0], 1.0 / s[-1]) if inv else (s[0], s[-1])
            vd = v[:, d]
            y = np.interp(vd, xs[d], ys[d])
            with np.errstate(invalid="ignore"):  # ±inf beyond the ends stays ±inf
                y = np.where(vd < xs[d][0], ys[d][0] + lo * (vd - xs[d][0]), y)
                y = np.where(vd > xs[d][-1], ys[d][-1] + hi * (vd - xs[d][-1]), y)
            out[:, d] = y
        return out

    def _r(self, z: np.ndarray) -> np.ndarray:
        return self._apply(z, self.z, self.w, inv=False)

    def _r_inverse(self, w: np.ndarray) -> np.ndarray:
        return self._apply(w, self.w, self.z, inv=True)

    def _log_dr(self, z: np.ndarray) -> np.ndarray:
        out = np.empty_like(z)
        for d in range(self.n_dims):
            # Segment 0 is below the first knot, segment K above the last; on a knot, the
            # segment to its left, which holds the mass of a tie merged into that knot.
            seg = np.searchsorted(self.z[d], z[:, d], side="left")
            out[:, d] = np.log(self._slopes[d])[seg]
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "z": [a.tolist() for a in self.z],
            "w": [b.tolist() for b in self.w],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PITIsotonicCalibrator:
        return cls(d["z"], d["w"])

    def describe(self) -> str:
        return "isotonic PIT (" + ", ".join(str(a.size) for a in self.z) + " knots)"


_KINDS: dict[str, type[ContinuousCalibrator]] = {
    c.kind: c for c in (GaussianIdentityCalibrator, VarianceCalibrator, PITIsotonicCalibrator)
}


def continuous_calibrator_from_dict(d: Mapping[str, Any]) -> ContinuousCalibrator:
    """The calibrator of a ``to_dict()`` mapping (dispatch on its ``kind``)."""
    if not isinstance(d, Mapping) or d.get("kind") not in _KINDS:
        got = d.get("kind") if isinstance(d, Mapping) else type(d).__name__
        raise ValueError(f"calibrator: expected a dict with kind in {tuple(_KINDS)}, got {got!r}")
    try:
        return _KINDS[d["kind"]].from_dict(d)  # type: ignore[attr-defined]
    except KeyError as exc:
        raise ValueError(f"calibrator of kind {d['kind']!r}: missing field {exc}") from exc


# --------------------------------------------------------------------------- metrics
def _raw(k: int) -> GaussianIdentityCalibrator:
    return GaussianIdentityCalibrator(k)


def gaussian_nll(mu: Any, sigma: Any, actions: Any, low: Any = None, high: Any = None) -> Any:
    """NLL_d ``(k,)``: -(1/N) Σ_i log p(a_id), with the log-det term when bounds are given."""
    x = _check_inputs(mu, sigma, actions, low, high)
    return _raw(x.mu.shape[1]).nll(x.mu, x.sigma, x.actions, x.low, x.high)


def pit_values(mu: Any, sigma: Any, actions: Any, low: Any = None, high: Any = None) -> Any:
    """The PIT p_id = F_id(a_id) = Φ((u_id - μ_id)/σ_id) ``(N, k)``."""
    x = _check_inputs(mu, sigma, actions, low, high)
    return _raw(x.mu.shape[1]).pit(x.mu, x.sigma, x.actions, x.low, x.high)


def gaussian_crps(mu: Any, sigma: Any, actions: Any, low: Any = None, high: Any = None) -> Any:
    """Mean CRPS per dimension ``(k,)`` (module docstring)."""
    x = _check_inputs(mu, sigma, actions, low, high)
    return _raw(x.mu.shape[1]).crps(x.mu, x.sigma, x.actions, x.low, x.high)


def central_interval(
    mu: Any, sigma: Any, level: float, low: Any = None, high: Any = None
) -> tuple[np.ndarray, np.ndarray]:
    """The central interval (Q((1 - α)/2), Q((1 + α)/2)) of level α, each ``(N, k)``."""
    x = _check_inputs(mu, sigma, None, low, high)
    return _raw(x.mu.shape[1]).interval(x.mu, x.sigma, level, x.low, x.high)


def interval_coverage(pit: Any, levels: Any = INTERVAL_LEVELS) -> Any:
    """coverage_d(α) = (1/N) Σ_i [(1 - α)/2 ≤ p_id ≤ (1 + α)/2] ``(L, k)`` for the PIT ``(N, k)``
    (of any calibrator) and ``levels`` α ``(L,)`` in (0, 1)."""
    p = _check_pit(pit)
    alpha = _check_levels(levels)[:, None, None]
    inside = (p >= (1.0 - alpha) / 2.0) & (p <= (1.0 + alpha) / 2.0)
    return inside.mean(axis=1)


def pit_histogram(pit: Any, n_bins: int = PIT_BINS) -> tuple[np.ndarray, np.ndarray]:
    """Edges ``(M + 1,)`` and counts ``(M, k)`` of M = ``n_bins`` equal-width bins of the PIT
    ``(N, k)``: bin m = 1..M holds ((m-1)/M, m/M], the first also 0."""
    p = _check_pit(pit)
    M = check_int("n_bins", n_bins, 2)
    edges = np.arange(M + 1, dtype=np.float64) / M
    # side="left" gives the i with edges[i-1] < p <= edges[i]; p = 0 gives 0, clipped to bin 1.
    idx = np.clip(np.searchsorted(edges, p, side="left") - 1, 0, M - 1)
    counts = np.stack([np.bincount(idx[:, d], minlength=M) for d in range(p.shape[1])], axis=1)
    return edges, counts


def pit_calibration_error(pit: Any, n_bins: int = PIT_BINS) -> Any:
    """PCE_d = (1/(M - 1)) Σ_{j=1..M-1} |Ĝ_d(j/M) - j/M| ``(k,)`` (module docstring), Ĝ_d the
    empirical CDF of the PIT ``(N, k)`` and M = ``n_bins``."""
    edges, counts = pit_histogram(pit, n_bins)
    G = np.cumsum(counts, axis=0)[:-1] / counts.sum(axis=0)  # Ĝ at the interior edges
    return np.abs(G - edges[1:-1, None]).mean(axis=0)


def _summary(
    cal: ContinuousCalibrator, x: _Inputs, levels: np.ndarray, n_bins: int
) -> dict[str, Any]:
    nll = cal.nll(x.mu, x.sigma, x.actions, x.low, x.high)
    pit = cal.pit(x.mu, x.sigma, x.actions, x.low, x.high)
    cov = interval_coverage(pit, levels)
    pce = pit_calibration_error(pit, n_bins)
    crps = cal.crps(x.mu, x.sigma, x.actions, x.low, x.high)
    edges, counts = pit_histogram(pit, n_bins)
    return {
        "nll": float(nll.sum()),
        "nll_per_dim": nll.tolist(),
        "coverage": {f"{a:g}": c.tolist() for a, c in zip(levels, cov, strict=True)},
        "pit_error": float(pce.mean()),
        "pit_error_per_dim": pce.tolist(),
        "crps_per_dim": crps.tolist(),
        "pit_histogram": {"edges": edges.tolist(), "count": counts.T.tolist()},
    }


def continuous_report(
    mu: Any,
    sigma: Any,
    actions: Any,
    low: Any = None,
    high: Any = None,
    calibrator: ContinuousCalibrator | None = None,
    levels: Any = INTERVAL_LEVELS,
    n_bins: int = PIT_BINS,
) -> dict[str, Any]:
    """Every metric of the module docstring, in one JSON-ready dict: ``raw`` for the policy's own
    distribution and, with ``calibrator``, ``calibrated`` (else ``None``). Each holds the NLL
    (summed over dimensions, and per dimension), the coverage per level (``"0.9"``: per
    dimension), the PIT calibration error (mean over dimensions, and per dimension), the CRPS and
    the PIT histogram's counts per dimension."""
    x = _check_inputs(mu, sigma, actions, low, high)
    lv = _check_levels(levels)
    n_bins = check_int("n_bins", n_bins, 2)
    if calibrator is not None and not isinstance(calibrator, ContinuousCalibrator):
        raise ValueError(
            f"calibrator: expected a ContinuousCalibrator, got {type(calibrator).__name__}"
        )
    return {
        "n": int(x.mu.shape[0]),
        "n_dims": int(x.mu.shape[1]),
        "bounded": x.low is not None,
        "n_bins": n_bins,
        "raw": _summary(_raw(x.mu.shape[1]), x, lv, n_bins),
        "calibrator": None if calibrator is None else calibrator.describe(),
        "calibrated": None if calibrator is None else _summary(calibrator, x, lv, n_bins),
    }


# --------------------------------------------------------------------------- selection
@dataclass
class ContinuousCalibratorSelection:
    """Result of :func:`select_continuous_calibrator`, as
    :class:`kalmanbc.calibration.CalibratorSelection` for the discrete calibrators:
    ``calibrators`` (``raw``, ``variance``, ``isotonic``) fitted on all validation decisions,
    ``figures[name]`` with the in-sample ``nll`` (summed over dimensions), ``nll_per_dim`` and,
    when cross-validated, ``cv_nll`` and ``cv_se``; ``best`` by ``criterion``."""

    best: str
    criterion: str
    calibrators: dict[str, ContinuousCalibrator]
    figures: dict[str, dict[str, Any]]
    n_folds: int | None = None
    n: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def calibrator(self) -> ContinuousCalibrator:
        """The chosen calibrator."""
        return self.calibrators[self.best]

    def to_dict(self) -> dict[str, Any]:
        return {
            "best": self.best,
            "criterion": self.criterion,
            "n_folds": self.n_folds,
            "n": self.n,
            "notes": list(self.notes),
            "candidates": {
                name: {**self.figures[name], "calibrator": cal.to_dict()}
                for name, cal in self.calibrators.items()
            },
        }


def select_continuous_calibrator(
    mu: Any,
    sigma: Any,
    actions: Any,
    low: Any = None,
    high: Any = None,
    *,
    episodes: Any = None,
    n_folds: int = 3,
    seed: int = 0,
    n_knots: int = DEFAULT_N_KNOTS,
) -> ContinuousCalibratorSelection:
    """Fit ``raw``, ``variance`` and ``isotonic`` on validation ``mu``, ``sigma``, ``actions``
    ``(N, k)`` (bounds ``(k,)`` optional) and keep one by NLL summed over the dimensions.

    With ``episodes`` ``(N,)`` (the decisions' episode ids) and at least two distinct episodes,
    the NLL is cross-validated over ``min(n_folds, #episodes)`` folds of whole episodes (assigned
    by a permutation seeded with ``seed``) and the simplest candidate within one standard error
    of the lowest out-of-fold NLL is kept; otherwise the in-sample NLL decides between ``raw``
    and ``variance`` (in-sample the most flexible map, ``isotonic``, would always win, so it is
    then not a candidate), as :func:`kalmanbc.calibration.select_calibrator` does.
    """
    x = _check_inputs(mu, sigma, actions, low, high)
    n = int(x.mu.shape[0])
    n_folds = check_int("n_folds", n_folds, 2)
    seed = check_int("seed", seed, 0)
    n_knots = check_int("n_knots", n_knots, 1)
    notes: list[str] = []
    fitters: dict[str, Any] = {
        "raw": GaussianIdentityCalibrator.fit,
        "variance": VarianceCalibrator.fit,
        "isotonic": lambda m, s, a, lo, hi: PITIsotonicCalibrator.fit(m, s, a, lo, hi, n_knots),
    }
    folds = _episode_folds(episodes, n, n_folds, seed, "mu", notes)
    if folds is None:
        fitters.pop("isotonic")
        notes.append("no cross-validation: the isotonic calibrator was not a candidate")
    acts = x.actions
    assert acts is not None
    args = (x.mu, x.sigma, acts, x.low, x.high)
    calibrators: dict[str, ContinuousCalibrator] = {}
    figures: dict[str, dict[str, Any]] = {}
    oof: dict[str, np.ndarray] = {}
    for name, fit in fitters.items():
        c = fit(*args)
        calibrators[name] = c
        per_dim = c.nll(*args)
        figures[name] = {
            "nll": float(per_dim.sum()),
            "nll_per_dim": per_dim.tolist(),
            "cv_nll": None,
            "cv_se": None,
        }
        if folds is not None:
            terms = np.empty(n)
            for f in range(int(folds.max()) + 1):
                test = folds == f
                sub = fit(x.mu[~test], x.sigma[~test], acts[~test], x.low, x.high)
                terms[test] = sub.nll_terms(
                    x.mu[test], x.sigma[test], acts[test], x.low, x.high
                ).sum(axis=1)
            oof[name] = terms
            figures[name]["cv_nll"] = float(terms.mean())
    if folds is None:
        criterion = "nll"
        best = min(fitters, key=lambda k: figures[k]["nll"])  # first minimum: the simplest
    else:
        criterion = "cv_nll"
        best = _one_standard_error_choice(oof, figures)
    return ContinuousCalibratorSelection(
        best=best,
        criterion=criterion,
        calibrators=calibrators,
        figures=figures,
        n_folds=None if folds is None else int(folds.max()) + 1,
        n=n,
        notes=notes,
    )


# --------------------------------------------------------------------------- files
def save_continuous_calibrator(
    path: str | os.PathLike[str],
    calibrator: ContinuousCalibrator,
    selection: ContinuousCalibratorSelection | None = None,
) -> Path:
    """Write ``{"format", "format_version", "calibrator", "selection"}`` to ``path``,
    atomically."""
    if not isinstance(calibrator, ContinuousCalibrator):
        raise ValueError(
            f"calibrator: expected a ContinuousCalibrator, got {type(calibrator).__name__}"
        )
    path = Path(path)
    atomic_write_json(
        path,
        {
            "format": FILE_FORMAT,
            "format_version": FILE_FORMAT_VERSION,
            "calibrator": calibrator.to_dict(),
            "selection": None if selection is None else selection.to_dict(),
        },
    )
    return path


def load_continuous_calibrator(path: str | os.PathLike[str]) -> ContinuousCalibrator:
    """The calibrator of a file written by :func:`save_continuous_calibrator`."""
    path = Path(path)
    d = read_json(path, dict, "continuous calibrator file")
    if d.get("format") != FILE_FORMAT:
        raise ValueError(f"{path}: expected a {FILE_FORMAT} file, got format {d.get('format')!r}")
    if d.get("format_version") != FILE_FORMAT_VERSION:
        got = d.get("format_version")
        raise ValueError(f"{path}: expected format_version {FILE_FORMAT_VERSION}, got {got!r}")
    with reading(path, "continuous calibrator file"):
        return continuous_calibrator_from_dict(d.get("calibrator"))


# --------------------------------------------------------------------------- plots
def _pooled_pit(panels: Mapping[str, Any], what: str) -> dict[str, np.ndarray]:
    if not panels:
        raise ValueError(f"{what}: expected at least one PIT array, got none")
    out = {}
    for name, pit in panels.items():
        p = _real(pit, f"{what}[{name!r}]").ravel()
        if p.size == 0 or np.isnan(p).any() or p.min() < 0.0 or p.max() > 1.0:
            raise ValueError(f"{what}[{name!r}]: expected PIT values in [0, 1] without NaN")
        out[name] = p[:, None]
    return out


def plot_pit_diagram(
    path: str | os.PathLike[str],
    panels: Mapping[str, Any],
    n_bins: int = PIT_BINS,
    title: str | None = None,
) -> Path:
    """Write a reliability (PIT) diagram PNG with one column per entry of ``panels`` (a name to
    a PIT array ``(N,)`` or ``(N, k)``, its dimensions pooled; pass ``pit[:, d]`` for one),
    atomically, and return its path.

    Top: the PIT histogram as a density (1 for a calibrated model) with the ±2 binomial standard
    errors of a uniform sample of that size. Bottom: the empirical CDF Ĝ of the PIT at the bin
    edges against the uniform τ; the title gives the PIT calibration error, the mean of |Ĝ - τ|
    over the interior edges. A ∪-shaped histogram (Ĝ steep at the ends) is an over-confident
    model, a ∩-shaped one an under-confident model, a slope one way a biased mean.
    """
    pits = _pooled_pit(panels, "panels")
    M = check_int("n_bins", n_bins, 2)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.2 * len(pits), 7.0), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, len(pits), squeeze=False)
    for j, (name, p) in enumerate(pits.items()):
        edges, counts = pit_histogram(p, M)
        n = int(counts.sum())
        density = counts[:, 0] * M / n
        band = 2.0 * M * math.sqrt((1.0 / M) * (1.0 - 1.0 / M) / n)
        top, bottom = axes[0, j], axes[1, j]
        top.bar(
            edges[:-1],
            density,
            width=1.0 / M,
            align="edge",
            color="tab:blue",
            edgecolor="black",
            linewidth=0.5,
            label="PIT density",
        )
        top.axhspan(1.0 - band, 1.0 + band, color="tab:gray", alpha=0.25, label="uniform ± 2 SE")
        top.axhline(1.0, color="black", linestyle="--", linewidth=1, label="calibrated")
        pce = float(pit_calibration_error(p, M)[0])
        top.set(
            xlim=(0, 1),
            ylim=(0, max(2.0, float(density.max()) * 1.1)),
            xlabel="PIT F(a)",
            ylabel="density",
            title=f"{name}: PIT error {pce:.4f} (n = {n})",
        )
        top.legend(loc="upper center", fontsize=7, framealpha=0.9)
        G = np.concatenate([[0.0], np.cumsum(counts[:, 0]) / n])
        bottom.plot([0, 1], [0, 1], "k--", linewidth=1, label="calibrated")
        bottom.plot(edges, G, "o-", color="tab:blue", markersize=3, label="empirical CDF of PIT")
        bottom.set(xlim=(0, 1), ylim=(0, 1), xlabel="level τ", ylabel="share of PIT ≤ τ")
        bottom.grid(alpha=0.3)
        bottom.legend(loc="upper left", fontsize=7, framealpha=0.9)
    if title:
        fig.suptitle(title)
    path = Path(path)
    save_png(fig, path, dpi=110)
    return path


def plot_coverage(
    path: str | os.PathLike[str],
    curves: Mapping[str, Any],
    levels: Any = None,
    title: str | None = None,
) -> Path:
    """Write a PNG of the central intervals' empirical coverage against their nominal level, one
    line per entry of ``curves`` (a name to a PIT array ``(N,)`` or ``(N, k)``, dimensions
    pooled), atomically, and return its path. ``levels`` (default 0.05, 0.10, …, 0.95, 0.99) are
    the nominal levels; ``INTERVAL_LEVELS`` are marked, and the legend gives each curve's 90 %
    coverage. Below the diagonal: intervals too narrow (over-confident)."""
    pits = _pooled_pit(curves, "curves")
    lv = _check_levels(np.r_[np.arange(1, 20) / 20, 0.99] if levels is None else levels)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.2, 4.6), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    marks = np.asarray(INTERVAL_LEVELS)
    for name, p in pits.items():
        cov = interval_coverage(p, lv)[:, 0]
        at90 = float(interval_coverage(p, 0.9)[0, 0])
        line = ax.plot(lv, cov, "-", linewidth=1.2, label=f"{name} (90 %: {at90:.3f})")[0]
        ax.plot(marks, interval_coverage(p, marks)[:, 0], "o", color=line.get_color(), markersize=4)
    ax.plot([0, 1], [0, 1], "k--", linewidth=1, label="calibrated")
    ax.set(
        xlim=(0, 1),
        ylim=(0, 1),
        xlabel="nominal level of the central interval",
        ylabel="share of actions inside",
    )
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
    if title:
        ax.set_title(title)
    path = Path(path)
    save_png(fig, path, dpi=110)
    return path
