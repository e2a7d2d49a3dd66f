"""The choice of a continuous calibrator, and its JSON file.

:func:`select_continuous_calibrator` fits ``raw``, ``variance`` and ``isotonic`` on validation
decisions and keeps one by NLL, cross-validated over folds of whole episodes with the
one-standard-error rule (the folds and the rule are those of
:mod:`kalmanbc.calibration.selection`); :func:`save_continuous_calibrator` and
:func:`load_continuous_calibrator` write and read the file (format ``FILE_FORMAT``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kalmanbc.calibration.continuous.calibrators import (
    DEFAULT_N_KNOTS,
    GaussianIdentityCalibrator,
    PITIsotonicCalibrator,
    VarianceCalibrator,
    continuous_calibrator_from_dict,
)
from kalmanbc.calibration.continuous.distribution import ContinuousCalibrator, _check_inputs
from kalmanbc.calibration.selection import _choose, _episode_folds, _read_file, _write_file
from kalmanbc.core.checks import check_int

FILE_FORMAT = "kalmanbc.continuous_calibrator"
FILE_FORMAT_VERSION = 1

__all__ = [
    "FILE_FORMAT",
    "FILE_FORMAT_VERSION",
    "ContinuousCalibratorSelection",
    "load_continuous_calibrator",
    "save_continuous_calibrator",
    "select_continuous_calibrator",
]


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
    criterion, best = _choose(fitters, figures, oof, folds)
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
    return _write_file(path, FILE_FORMAT, FILE_FORMAT_VERSION, calibrator, selection)


def load_continuous_calibrator(path: str | os.PathLike[str]) -> ContinuousCalibrator:
    """The calibrator of a file written by :func:`save_continuous_calibrator`."""
    return _read_file(
        path,
        FILE_FORMAT,
        FILE_FORMAT_VERSION,
        "continuous calibrator file",
        continuous_calibrator_from_dict,
    )
