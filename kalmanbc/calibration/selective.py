"""Selective prediction: the risk-coverage curve of a confidence and its area (AURC).

A policy that may abstain acts only on its most confident decisions. Sort the N decisions by
their confidence c_i, highest first, and keep the first k: the coverage is k / N and the risk the
error rate among the kept ones::

    risk(k) = (1/k) Σ_{j ≤ k} [ŷ_(j) ≠ y_(j)],     coverage(k) = k / N,   k = 1..N
    AURC    = (1/N) Σ_k risk(k)                     (Geifman et al., 2019)

so accuracy(k) = 1 - risk(k) is "the accuracy of the most confident fraction k/N of actions".
Ties: decisions of equal confidence cannot be ordered by it, so within a group of equal
confidences the errors are spread evenly: the kept errors at k inside a group are those of the
groups before it plus (k - k_before) · e_g / n_g. This is the expectation of risk(k) over every
ordering of the ties, a deterministic value that does not depend on the input order.

The best possible curve (every right decision before every wrong one; error rate r) has
``AURC* = r + (1 - r) log(1 - r)`` for large N; the excess AURC - AURC* (E-AURC) removes the
part that only reflects the accuracy. A confidence that does not rank at all (a constant) has a
flat curve at the overall risk r, so AURC = r.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kalmanbc._io import save_png
from kalmanbc.calibration.metrics import top1
from kalmanbc.core.checks import check_logits_labels, to_numpy

COVERAGES = (0.5, 0.8, 0.9, 0.95, 1.0)
CURVE_POINTS = 100

__all__ = [
    "COVERAGES",
    "RiskCoverage",
    "plot_risk_coverage",
    "risk_coverage",
    "risk_coverage_of_logits",
]


@dataclass(frozen=True)
class RiskCoverage:
    """A risk-coverage curve over k = 1..N kept decisions: ``coverage`` and ``risk`` ``(N,)``."""

    coverage: np.ndarray
    risk: np.ndarray
    oracle_risk: np.ndarray

    @property
    def n(self) -> int:
        return int(self.coverage.shape[0])

    @property
    def aurc(self) -> float:
        """``(1/N) Σ_k risk(k)``."""
        return float(self.risk.mean())

    @property
    def oracle_aurc(self) -> float:
        """The AURC of the best ranking (all right decisions first) at the same accuracy."""
        return float(self.oracle_risk.mean())

    @property
    def excess_aurc(self) -> float:
        """E-AURC = AURC - AURC*, ≥ 0."""
        return self.aurc - self.oracle_aurc

    def _index(self, coverage: float) -> int:
        """k - 1 for the smallest k with k / N ≥ ``coverage`` (in (0, 1])."""
        c = float(coverage)
        if not (0.0 < c <= 1.0):
            raise ValueError(f"coverage: expected a number in (0, 1], got {coverage!r}")
        # The tolerance keeps c = j / N (a float a hair above it) at k = j.
        return min(self.n, max(1, math.ceil(c * self.n - 1e-9))) - 1

    def risk_at(self, coverage: float) -> float:
        """The risk at the smallest k with k / N ≥ ``coverage`` (in (0, 1])."""
        return float(self.risk[self._index(coverage)])

    def accuracy_at(self, coverage: float) -> float:
        """The accuracy of the most confident ``coverage`` share of decisions."""
        return 1.0 - self.risk_at(coverage)

    def to_dict(self, points: int = CURVE_POINTS) -> dict[str, Any]:
        """JSON-ready: ``aurc``, ``oracle_aurc``, ``excess_aurc``, ``n``, ``accuracy_at`` at
        :data:`COVERAGES`, and the curve and the oracle's at ``points`` coverages j / points
        (j = 1..points)."""
        grid = np.arange(1, points + 1) / points
        return {
            "aurc": self.aurc,
            "oracle_aurc": self.oracle_aurc,
            "excess_aurc": self.excess_aurc,
            "n": self.n,
            "accuracy_at": {f"{c:g}": self.accuracy_at(c) for c in COVERAGES},
            "coverage": [float(c) for c in grid],
            "risk": [self.risk_at(c) for c in grid],
            "oracle_risk": [float(self.oracle_risk[self._index(c)]) for c in grid],
        }


def _curve(order_key: np.ndarray, wrong: np.ndarray) -> np.ndarray:
    """risk(k) ``(N,)`` keeping the decisions of highest ``order_key`` first, ties spread."""
    n = len(wrong)
    order = np.argsort(-order_key, kind="stable")
    key, err = order_key[order], wrong[order]
    # Groups of equal keys: start index of each group, and the cumulative errors at its end.
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    ends = np.r_[starts[1:], n]
    cum_end = np.cumsum(err)[ends - 1]
    cum_start = np.r_[0.0, cum_end[:-1]]
    group = np.repeat(np.arange(len(starts)), ends - starts)
    k = np.arange(1, n + 1)
    within = k - starts[group]  # how many of the group are kept at k
    share = (cum_end - cum_start)[group] / (ends - starts)[group]
    return (cum_start[group] + within * share) / k


def risk_coverage(confidence: Any, correct: Any) -> RiskCoverage:
    """The risk-coverage curve of confidences ``c`` ``(N,)`` for outcomes ``correct`` ``(N,)``
    (bool or 0/1): decisions kept in order of decreasing c (module docstring)."""
    c = to_numpy(confidence, "confidence")
    ok = to_numpy(correct, "correct")
    if c.ndim != 1 or c.size == 0:
        raise ValueError(f"confidence: expected shape (N,) with N >= 1, got {c.shape}")
    if not (np.issubdtype(c.dtype, np.floating) or np.issubdtype(c.dtype, np.integer)):
        raise ValueError(f"confidence: expected real numbers, got dtype {c.dtype}")
    if ok.shape != c.shape:
        raise ValueError(f"correct: expected shape {c.shape} to match confidence, got {ok.shape}")
    if not np.isin(ok, (0, 1)).all():
        raise ValueError("correct: expected booleans or 0/1")
    c = c.astype(np.float64)
    if np.isnan(c).any():
        raise ValueError("confidence: expected no NaN")
    wrong = 1.0 - ok.astype(np.float64)
    n = c.size
    return RiskCoverage(
        coverage=np.arange(1, n + 1) / n,
        risk=_curve(c, wrong),
        oracle_risk=_curve(-wrong, wrong),
    )


def risk_coverage_of_logits(logits: Any, labels: Any) -> RiskCoverage:
    """The risk-coverage curve of the top-1 confidence ``max_k softmax(z_i)_k`` of logits
    ``(N, A)`` against labels ``(N,)``: right where ``argmax_k z_ik = y_i``."""
    z, y = check_logits_labels(logits, labels)
    pred, conf = top1(z)
    return risk_coverage(conf, pred == y)


def plot_risk_coverage(
    path: str | os.PathLike[str],
    curves: Mapping[str, RiskCoverage | Mapping[str, Any]],
    title: str | None = None,
    dashed: Sequence[str] = (),
    colors: Mapping[str, str] | None = None,
    oracles: Sequence[str] | None = None,
) -> Path:
    """Write a PNG with one risk-coverage curve per entry of ``curves`` (a
    :class:`RiskCoverage` or its ``to_dict()``), atomically; the legend gives each AURC.
    Curves named in ``dashed`` are drawn dashed (for example the raw confidences), in the colour
    ``colors[name]`` where given. The oracle (every right decision kept before every wrong one)
    is drawn dotted: the first curve's, in gray and labelled, or, with ``oracles``, that of each
    curve named there, in its colour (several models on one plot, each with its own oracle)."""
    if not curves:
        raise ValueError("curves: expected at least one curve, got none")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.6, 4.4), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    colors = colors or {}
    first_oracle = None
    for name, rc in curves.items():
        if isinstance(rc, RiskCoverage):
            cov, risk, aurc = rc.coverage, rc.risk, rc.aurc
            oracle = (cov, rc.oracle_risk, rc.oracle_aurc)
        else:
            try:
                cov, risk, aurc = rc["coverage"], rc["risk"], rc["aurc"]
                oracle = None
                if "oracle_risk" in rc:
                    oracle = (cov, rc["oracle_risk"], rc.get("oracle_aurc", math.nan))
            except (KeyError, TypeError) as exc:
                raise ValueError(
                    f"curves[{name!r}]: expected a RiskCoverage or a dict with coverage, risk "
                    f"and aurc, got {type(rc).__name__}"
                ) from exc
        first_oracle = oracle if first_oracle is None else first_oracle
        line = ax.plot(
            cov,
            risk,
            linestyle="--" if name in dashed else "-",
            linewidth=1.2,
            color=colors.get(name),
            label=f"{name} (AURC {aurc:.4f})",
        )[0]
        if oracles is not None and name in oracles and oracle is not None:
            ax.plot(oracle[0], oracle[1], ":", color=line.get_color(), linewidth=0.8)
    if oracles is None and first_oracle is not None:
        ax.plot(
            first_oracle[0],
            first_oracle[1],
            ":",
            color="gray",
            linewidth=1,
            label=f"oracle (AURC {first_oracle[2]:.4f})",
        )
    ax.set(xlim=(0, 1), ylim=(0, None), xlabel="coverage", ylabel="risk (error rate of the kept)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    if title:
        ax.set_title(title, fontsize=9)
    path = Path(path)
    save_png(fig, path, dpi=110)
    return path
