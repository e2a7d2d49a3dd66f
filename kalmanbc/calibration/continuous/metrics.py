"""The metrics of continuous actions, per action dimension.

NLL (:func:`gaussian_nll`), the PIT (:func:`pit_values`), central intervals and their coverage
(:func:`central_interval`, :func:`interval_coverage`), the PIT histogram and calibration error
(:func:`pit_histogram`, :func:`pit_calibration_error`), CRPS (:func:`gaussian_crps`), each of the
policy's own distribution (the ``raw`` calibrator), and :func:`continuous_report`, all of them of
the raw and a calibrated distribution in one dict. Definitions in the package docstring
(:mod:`kalmanbc.calibration.continuous`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from kalmanbc.calibration.continuous.calibrators import GaussianIdentityCalibrator
from kalmanbc.calibration.continuous.distribution import (
    ContinuousCalibrator,
    _check_inputs,
    _check_levels,
    _check_pit,
    _Inputs,
)
from kalmanbc.core.checks import check_int

INTERVAL_LEVELS = (0.5, 0.9, 0.95)
PIT_BINS = 20

__all__ = [
    "INTERVAL_LEVELS",
    "PIT_BINS",
    "central_interval",
    "continuous_report",
    "gaussian_crps",
    "gaussian_nll",
    "interval_coverage",
    "pit_calibration_error",
    "pit_histogram",
    "pit_values",
]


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
    """Mean CRPS per dimension ``(k,)`` (package docstring)."""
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
    """PCE_d = (1/(M - 1)) Σ_{j=1..M-1} |Ĝ_d(j/M) - j/M| ``(k,)`` (package docstring), Ĝ_d the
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
    """Every metric of the package docstring, in one JSON-ready dict: ``raw`` for the policy's own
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
