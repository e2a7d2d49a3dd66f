"""The choice of a run's calibrator, and the run directory's ``calibrator.json``.

:func:`select_calibrator` fits every calibrator the features allow
(:mod:`kalmanbc.calibration.calibrators`) and keeps the one with the lowest validation NLL. The
richer calibrators nest the global temperature, so their in-sample NLL can only be lower; when
the validation decisions carry episode ids the choice is therefore made on the NLL
cross-validated over episodes (each fold's decisions scored by the calibrator fitted on the other
folds), keeping the simplest calibrator within one standard error of the lowest, and every
calibrator is refitted on all validation decisions.

:func:`save_calibrator` and :func:`load_calibrator` write and read a run directory's
``calibrator.json`` (atomically).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kalmanbc._io import atomic_write_json, read_json, reading
from kalmanbc.calibration.calibrators import (
    DEFAULT_MIN_COUNT,
    Calibrator,
    IdentityCalibrator,
    IsotonicCalibrator,
    PositionCalibrator,
    TemperatureCalibrator,
    UncertaintyCalibrator,
    calibrator_from_dict,
)
from kalmanbc.calibration.features import (
    STEP_FEATURE,
    UNCERTAINTY_FEATURES,
    feature_values,
    step_values,
)
from kalmanbc.core.checks import check_int, check_logits_labels, to_numpy

FILE_FORMAT = "kalmanbc.calibrator"
FILE_FORMAT_VERSION = 1
CALIBRATOR_FILE = "calibrator.json"

__all__ = [
    "CALIBRATOR_FILE",
    "CalibratorSelection",
    "load_calibrator",
    "save_calibrator",
    "select_calibrator",
]


# --------------------------------------------------------------------------- selection
@dataclass
class CalibratorSelection:
    """Result of :func:`select_calibrator`.

    ``calibrators`` maps each candidate's name (``raw``, ``temperature``, ``position``,
    ``uncertainty:<feature>``) to the calibrator fitted on all validation decisions;
    ``figures[name]`` holds its in-sample validation ``nll`` and, when cross-validated, its
    out-of-fold ``cv_nll`` and ``cv_se``, the standard error of its per-decision out-of-fold NLL
    minus that of the candidate with the lowest ``cv_nll``. ``best``: with ``criterion`` ``nll``,
    the lowest in-sample NLL; with ``cv_nll``, the first-listed (simplest) candidate whose
    ``cv_nll`` is within its ``cv_se`` of the lowest (the one-standard-error rule).
    """

    best: str
    criterion: str
    calibrators: dict[str, Calibrator]
    figures: dict[str, dict[str, float | None]]
    n_folds: int | None = None
    n: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def calibrator(self) -> Calibrator:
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


def _fitters(
    features: Mapping[str, Any] | None, n_positions: int | None, min_count: int
) -> dict[str, Any]:
    """The candidate calibrators the features allow, simplest first: name -> fit(z, y, f)."""
    out: dict[str, Any] = {
        "raw": IdentityCalibrator.fit,
        "temperature": TemperatureCalibrator.fit,
    }
    have = set(features or {})
    if n_positions is not None and STEP_FEATURE in have:
        out["position"] = lambda z, y, f: PositionCalibrator.fit(z, y, f, n_positions, min_count)
    for name in sorted(have - {STEP_FEATURE}, key=lambda s: (s not in UNCERTAINTY_FEATURES, s)):
        out[f"uncertainty:{name}"] = lambda z, y, f, name=name: UncertaintyCalibrator.fit(
            z, y, f, name
        )
    out["isotonic"] = IsotonicCalibrator.fit  # the most flexible: listed last
    return out


def _subset(features: Mapping[str, Any] | None, idx: np.ndarray) -> dict[str, np.ndarray]:
    return {k: to_numpy(v, f"features[{k!r}]")[idx] for k, v in (features or {}).items()}


def _episode_folds(
    episodes: Any, n: int, n_folds: int, seed: int, against: str, notes: list[str]
) -> np.ndarray | None:
    """The fold ``(N,)`` of each validation decision, whole episodes per fold, or ``None``.

    ``episodes`` ``(N,)`` holds the decisions' episode ids (its shape is checked against
    ``against``'s N). With at least two distinct episodes, ``min(n_folds, #episodes)`` folds are
    assigned by a permutation of the episodes seeded with ``seed``; with none or one, ``None``
    (and a note for one episode).
    """
    if episodes is None:
        return None
    ep = to_numpy(episodes, "episodes")
    if ep.shape != (n,):
        raise ValueError(f"episodes: expected shape ({n},) to match {against}, got {ep.shape}")
    uniq, inv = np.unique(ep, return_inverse=True)
    if len(uniq) < 2:
        notes.append("one validation episode: selected by in-sample NLL")
        return None
    k = min(n_folds, len(uniq))
    perm = np.random.default_rng(seed).permutation(len(uniq))
    return (np.argsort(perm) % k)[inv]  # episode j -> fold (rank of j in perm) mod k


def _one_standard_error_choice(
    oof: Mapping[str, np.ndarray], figures: Mapping[str, dict[str, Any]]
) -> str:
    """The simplest (first-listed) candidate whose out-of-fold NLL is within one standard error
    (of its paired per-decision difference) of the lowest; sets each ``figures[name]["cv_se"]``.

    ``oof[name]`` ``(N,)``: the candidate's per-decision out-of-fold NLL, ``figures[name]
    ["cv_nll"]`` its mean, in the candidates' order, simplest first.
    """
    lowest = min(oof, key=lambda k: figures[k]["cv_nll"])
    for name in oof:
        diff = oof[name] - oof[lowest]
        n = len(diff)
        figures[name]["cv_se"] = float(diff.std(ddof=1) / math.sqrt(n)) if n > 1 else 0.0
    for name in oof:
        if figures[name]["cv_nll"] - figures[lowest]["cv_nll"] <= figures[name]["cv_se"]:
            return name
    return lowest


def select_calibrator(
    logits: Any,
    labels: Any,
    features: Mapping[str, Any] | None = None,
    *,
    n_positions: int | None = None,
    episodes: Any = None,
    n_folds: int = 3,
    seed: int = 0,
    min_count: int = DEFAULT_MIN_COUNT,
) -> CalibratorSelection:
    """Fit every applicable calibrator on validation logits ``(N, A)`` and labels ``(N,)``;
    keep the one with the lowest validation NLL.

    ``features`` maps names to ``(N,)`` arrays: ``"t"`` (step in episode) enables the position
    calibrator (with ``n_positions`` = L), every other entry an uncertainty calibrator on it.
    With ``episodes`` ``(N,)`` (the decisions' episode ids) and at least two distinct episodes,
    the NLL is cross-validated over ``min(n_folds, #episodes)`` folds of whole episodes, assigned
    by a permutation seeded with ``seed``, and the simplest candidate within one standard error
    of the lowest out-of-fold NLL is kept (so that a calibrator with more parameters must earn
    them); otherwise the lowest in-sample NLL decides. Candidates, simplest first: ``raw``,
    ``temperature``, ``position``, ``uncertainty:<feature>`` (``logdet_P``, ``logdet_S``,
    ``trace_P``, then the others, by name).
    """
    z, y = check_logits_labels(logits, labels)
    n = len(y)
    if n_positions is not None:
        n_positions = check_int("n_positions", n_positions, 1)
    n_folds = check_int("n_folds", n_folds, 2)
    seed = check_int("seed", seed, 0)
    min_count = check_int("min_count", min_count, 1)
    if features is not None:
        if not isinstance(features, Mapping):
            raise ValueError(
                f"features: expected a mapping of name to (N,) array, got {type(features).__name__}"
            )
        for k in features:
            if k == STEP_FEATURE:
                step_values(features, n)
            else:
                feature_values(features, k, n)
    notes: list[str] = []
    if n_positions is not None and STEP_FEATURE not in (features or {}):
        notes.append("no step feature 't': the position calibrator was not fitted")
    fitters = _fitters(features, n_positions, min_count)
    folds = _episode_folds(episodes, n, n_folds, seed, "logits", notes)
    if folds is None:
        # In-sample, the most flexible map always has the lowest NLL: no choice to make.
        fitters.pop("isotonic")
        notes.append("no cross-validation: the isotonic calibrator was not a candidate")
    calibrators: dict[str, Calibrator] = {}
    figures: dict[str, dict[str, float | None]] = {}
    oof: dict[str, np.ndarray] = {}  # out-of-fold NLL per decision
    for name, fit in fitters.items():
        c = fit(z, y, features)
        calibrators[name] = c
        figures[name] = {"nll": c.nll(z, y, features), "cv_nll": None, "cv_se": None}
        if folds is not None:
            terms = np.empty(n)
            for f in range(int(folds.max()) + 1):
                test = folds == f
                sub = fit(z[~test], y[~test], _subset(features, ~test))
                terms[test] = sub.nll_terms(z[test], y[test], _subset(features, test))
            oof[name] = terms
            figures[name]["cv_nll"] = float(terms.mean())
    criterion, best = _choose(fitters, figures, oof, folds)
    return CalibratorSelection(
        best=best,
        criterion=criterion,
        calibrators=calibrators,
        figures=figures,
        n_folds=None if folds is None else int(folds.max()) + 1,
        n=n,
        notes=notes,
    )


# --------------------------------------------------------------------------- files
def save_calibrator(
    path: str | os.PathLike[str],
    calibrator: Calibrator,
    selection: CalibratorSelection | None = None,
) -> Path:
    """Write ``{"format", "format_version", "calibrator", "selection"}`` to ``path``
    (a run directory's ``calibrator.json``), atomically."""
    if not isinstance(calibrator, Calibrator):
        raise ValueError(f"calibrator: expected a Calibrator, got {type(calibrator).__name__}")
    return _write_file(path, FILE_FORMAT, FILE_FORMAT_VERSION, calibrator, selection)


def load_calibrator(path: str | os.PathLike[str]) -> Calibrator:
    """The calibrator of a file written by :func:`save_calibrator`."""
    return _read_file(
        path, FILE_FORMAT, FILE_FORMAT_VERSION, "calibrator file", calibrator_from_dict
    )


def _choose(
    fitters: Any, figures: dict[str, dict[str, Any]], oof: dict[str, np.ndarray], folds: Any
) -> tuple[str, str]:
    """The criterion and the chosen candidate: the lowest in-sample NLL (the first minimum, the
    simplest) without folds, else the one-standard-error rule over the out-of-fold NLL terms.
    Shared by the discrete and the continuous selection."""
    if folds is None:
        return "nll", min(fitters, key=lambda k: figures[k]["nll"])
    return "cv_nll", _one_standard_error_choice(oof, figures)


def _write_file(
    path: str | os.PathLike[str], fmt: str, version: int, calibrator: Any, selection: Any
) -> Path:
    """``{"format", "format_version", "calibrator", "selection"}`` to ``path``, atomically: the
    layout of both calibrator files."""
    path = Path(path)
    atomic_write_json(
        path,
        {
            "format": fmt,
            "format_version": version,
            "calibrator": calibrator.to_dict(),
            "selection": None if selection is None else selection.to_dict(),
        },
    )
    return path


def _read_file(
    path: str | os.PathLike[str], fmt: str, version: int, what: str, from_dict: Any
) -> Any:
    """The calibrator of a file of format ``fmt`` (``what`` names it in errors)."""
    path = Path(path)
    d = read_json(path, dict, what)
    if d.get("format") != fmt:
        raise ValueError(f"{path}: expected a {fmt} file, got format {d.get('format')!r}")
    if d.get("format_version") != version:
        got = d.get("format_version")
        raise ValueError(f"{path}: expected format_version {version}, got {got!r}")
    with reading(path, what):
        return from_dict(d.get("calibrator"))
