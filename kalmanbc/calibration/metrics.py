"""Offline metrics of a classifier's action predictions: accuracy and calibration.

Every function takes ``logits`` ``(N, K)`` (numpy or torch; N predictions over K ≥ 2 actions) and
``labels`` ``(N,)`` (ints in ``[0, K)``). Probabilities enter as logits too: ``log(p)`` is a valid
logit vector for ``p`` (``softmax(log p) = p``; zeros become ``-inf`` and stay zero). Everything is
computed in float64 from

    p_ik = softmax(z_i)_k = exp(z_ik) / Σ_j exp(z_ij)
    ŷ_i  = argmax_k p_ik,     c_i = max_k p_ik  (the top-1 confidence, in [1/K, 1])

Metrics (means over i = 1..N):

    accuracy   A   = (1/N) Σ_i [ŷ_i = y_i]
    NLL            = -(1/N) Σ_i log p_{i, y_i}
    Brier          = (1/N) Σ_i Σ_k (p_ik - [k = y_i])²            (multiclass; in [0, 2])
    ECE            = Σ_m (|B_m| / N) |acc(B_m) - conf(B_m)|       (M = 15 equal-width bins of c)
    AUROC          = P(c_i > c_j) + ½ P(c_i = c_j),  i right, j wrong (Mann-Whitney U / n₊n₋)

Bin convention of the ECE (Guo et al., 2017): M bins of width 1/M, bin m = 1..M holds the
confidences in ``((m-1)/M, m/M]`` and the first bin also holds 0, so ``[0, 1/M]``. A confidence of
exactly 1.0 falls in the last bin. The edges are the float64 values ``m / M``. torchmetrics'
``MulticlassCalibrationError`` uses ``[lo, hi)`` bins with float32 edges and puts a confidence of
exactly 1.0 in a bin of its own; the two agree except for confidences that lie exactly on an edge
(in practice: saturated float32 softmaxes equal to 1.0).

What ECE can and cannot say. Write U and O for the under- and over-confident parts of the ECE
(the bins with ``acc > conf`` and ``acc < conf``), and C̄ for the mean confidence. Then

    ECE = U + O ≥ |A - C̄|,    O ≤ 1 - A,    ECE ≤ 1 - A/K,

so an ECE above ``1 - A`` can only come from *under*-confidence, and it bounds the mean confidence
``C̄ ≤ 2 - A - ECE``; since ``p_{i,y_i} ≤ c_i``, Jensen's inequality gives ``NLL ≥ -log C̄``.
ECE also says nothing about ranking: a policy that always outputs the class frequencies has ECE
≈ 0 at chance accuracy. That is why the report adds the AUROC of the top-1 confidence, which is
0.5 when confidence does not separate right from wrong predictions. docs/metrics.md applies these
bounds to the thesis's Table 4.4.

Temperature scaling (Guo et al., 2017) divides the logits by one scalar T > 0 fitted on the
validation split by minimising the NLL; it leaves ŷ, hence the accuracy, unchanged.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.special import log_softmax
from scipy.stats import rankdata

from kalmanbc._io import save_png
from kalmanbc.core.checks import check_logits_labels, check_positive_int, to_numpy

N_BINS = 15

__all__ = [
    "N_BINS",
    "ReliabilityBins",
    "accuracy",
    "auroc",
    "brier_score",
    "calibration_bins",
    "confidence_auroc",
    "expected_calibration_error",
    "fit_temperature",
    "negative_log_likelihood",
    "offline_report",
    "plot_reliability_diagram",
    "reliability_bins",
    "top1",
]


# --------------------------------------------------------------------------- input checks
def _check_temperature(temperature: float) -> float:
    t = float(temperature)
    if not (math.isfinite(t) and t > 0):
        raise ValueError(f"temperature must be a finite number > 0, got {temperature!r}")
    return t


def _check_n_bins(n_bins: int) -> None:
    check_positive_int("n_bins", n_bins)


def top1(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Top-1 class ŷ ``(N,)`` and confidence c ``(N,)`` of logits ``(N, K)``."""
    logp = log_softmax(z, axis=1)
    pred = np.argmax(z, axis=1)
    conf = np.exp(np.take_along_axis(logp, pred[:, None], axis=1)[:, 0])
    return pred, conf


# --------------------------------------------------------------------------- metrics
def accuracy(logits: Any, labels: Any) -> float:
    """``A = (1/N) Σ_i [argmax_k z_ik = y_i]`` for logits ``(N, K)`` and labels ``(N,)``."""
    z, y = check_logits_labels(logits, labels)
    return float(np.mean(np.argmax(z, axis=1) == y))


def negative_log_likelihood(logits: Any, labels: Any) -> float:
    """``NLL = -(1/N) Σ_i log softmax(z_i)_{y_i}`` (natural log), the mean cross-entropy.

    ``+inf`` if a true class has probability exactly zero (a ``-inf`` logit); that is the honest
    value, not an error.
    """
    z, y = check_logits_labels(logits, labels)
    logp = log_softmax(z, axis=1)
    return float(-np.mean(logp[np.arange(len(y)), y]))


def brier_score(logits: Any, labels: Any) -> float:
    """Multiclass Brier score ``(1/N) Σ_i Σ_k (p_ik - [k = y_i])²``, in ``[0, 2]``.

    Summed over the K classes and averaged over the N predictions (Brier, 1950); some libraries
    divide by K as well.
    """
    z, y = check_logits_labels(logits, labels)
    p = np.exp(log_softmax(z, axis=1))
    p[np.arange(len(y)), y] -= 1.0
    return float(np.mean(np.sum(p * p, axis=1)))


@dataclass(frozen=True)
class ReliabilityBins:
    """Per-bin statistics of a reliability diagram; shapes ``(M,)`` except ``edges (M + 1,)``.

    ``confidence`` and ``accuracy`` are the means over the bin's predictions, NaN where
    ``count`` is 0 (an empty bin has no mean; it carries zero weight in the ECE).
    """

    edges: np.ndarray
    count: np.ndarray
    confidence: np.ndarray
    accuracy: np.ndarray

    @property
    def ece(self) -> float:
        """``Σ_m (|B_m| / N) |acc(B_m) - conf(B_m)|`` over the non-empty bins."""
        full = self.count > 0
        w = self.count[full] / self.count.sum()
        return float(np.sum(w * np.abs(self.accuracy[full] - self.confidence[full])))

    def to_dict(self) -> dict[str, list[float | None] | list[int]]:
        """JSON-ready lists; empty bins' means are ``None``."""

        def _list(a: np.ndarray) -> list[float | None]:
            return [None if c == 0 else float(v) for v, c in zip(a, self.count, strict=True)]

        return {
            "edges": [float(e) for e in self.edges],
            "count": [int(c) for c in self.count],
            "confidence": _list(self.confidence),
            "accuracy": _list(self.accuracy),
        }


def calibration_bins(confidence: Any, correct: Any, n_bins: int = N_BINS) -> ReliabilityBins:
    """Bin confidences ``c (N,)`` in ``[0, 1]`` with outcomes ``correct (N,)`` (bool or 0/1).

    Bin m (1-based) of M = ``n_bins`` is ``((m-1)/M, m/M]``; the first is ``[0, 1/M]``.
    """
    _check_n_bins(n_bins)
    c = to_numpy(confidence, "confidence").astype(np.float64)
    ok = to_numpy(correct, "correct")
    if c.ndim != 1 or c.size == 0:
        raise ValueError(f"confidence must have shape (N,) with N >= 1, got {c.shape}")
    if ok.shape != c.shape:
        raise ValueError(f"correct must have shape {c.shape} to match confidence, got {ok.shape}")
    if np.isnan(c).any() or c.min() < 0.0 or c.max() > 1.0:
        raise ValueError("confidence must lie in [0, 1] without NaN")
    if not np.isin(ok, (0, 1)).all():
        raise ValueError("correct must be booleans or 0/1")
    ok = ok.astype(np.float64)
    edges = np.arange(n_bins + 1, dtype=np.float64) / n_bins
    # side="left" gives the i with edges[i-1] < c <= edges[i], i.e. the bins (lo, hi]; c = 0 gives
    # i = 0, which the clip puts into the first bin.
    idx = np.clip(np.searchsorted(edges, c, side="left") - 1, 0, n_bins - 1)
    count = np.bincount(idx, minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        conf_mean = np.bincount(idx, weights=c, minlength=n_bins) / count
        acc_mean = np.bincount(idx, weights=ok, minlength=n_bins) / count
    return ReliabilityBins(edges=edges, count=count, confidence=conf_mean, accuracy=acc_mean)


def reliability_bins(logits: Any, labels: Any, n_bins: int = N_BINS) -> ReliabilityBins:
    """Bins of the top-1 confidence ``c_i = max_k softmax(z_i)_k`` against ``[ŷ_i = y_i]``."""
    z, y = check_logits_labels(logits, labels)
    pred, conf = top1(z)
    return calibration_bins(conf, pred == y, n_bins)


def expected_calibration_error(logits: Any, labels: Any, n_bins: int = N_BINS) -> float:
    """ECE ``Σ_m (|B_m|/N) |acc(B_m) - conf(B_m)|`` over M = ``n_bins`` equal-width bins of the
    top-1 confidence (bins ``(lo, hi]``, the first ``[0, 1/M]``; see the module docstring)."""
    return reliability_bins(logits, labels, n_bins).ece


def auroc(positive: Any, negative: Any) -> float:
    """P(s₊ > s₋) + ½ P(s₊ = s₋) for scores of positives and negatives: the Mann-Whitney
    statistic U / (n₊ n₋), with r_i the (average, for ties) rank of s_i among all scores::

        AUROC = (Σ_{i positive} r_i - n₊(n₊+1)/2) / (n₊ n₋)

    1: every positive scores above every negative; 0.5: no separation.
    """
    p = np.asarray(positive, dtype=np.float64).ravel()
    q = np.asarray(negative, dtype=np.float64).ravel()
    if p.size == 0 or q.size == 0 or np.isnan(p).any() or np.isnan(q).any():
        raise ValueError(
            f"positive, negative: expected non-empty score arrays without NaN, got sizes "
            f"{p.size} and {q.size}"
        )
    ranks = rankdata(np.concatenate([p, q]), method="average")
    u = ranks[: p.size].sum() - p.size * (p.size + 1) / 2.0
    return float(u / (p.size * q.size))


def confidence_auroc(logits: Any, labels: Any) -> float | None:
    """AUROC of the top-1 confidence as a score for "this prediction is right".

    With n₊ right and n₋ wrong predictions and r_i the rank of c_i among all N confidences
    (ties get their average rank), the Mann-Whitney statistic gives

        AUROC = (Σ_{i right} r_i - n₊(n₊+1)/2) / (n₊ n₋)
              = P(c_right > c_wrong) + ½ P(c_right = c_wrong).

    0.5: confidence does not separate right from wrong; 1: every right prediction is more
    confident than every wrong one. ``None`` when all predictions are right or all are wrong
    (no pair to compare; the AUROC is undefined).
    """
    z, y = check_logits_labels(logits, labels)
    pred, conf = top1(z)
    right = pred == y
    n_pos = int(right.sum())
    n_neg = len(y) - n_pos
    if n_pos == 0 or n_neg == 0:
        return None
    return auroc(conf[right], conf[~right])


def fit_temperature(
    logits: Any, labels: Any, bounds: tuple[float, float] = (1e-2, 1e2), xatol: float = 1e-6
) -> float:
    """Temperature ``T* = argmin_T NLL(z / T)`` on (validation) logits ``(N, K)``.

    With β = 1/T, ``NLL(β) = (1/N) Σ_i [logsumexp(β z_i) - β z_{i,y_i}]`` is convex in β (a
    log-sum-exp of functions linear in β), so as a function of ``u = log T`` it has a single
    minimum; bounded Brent search on u in ``[log lo, log hi]`` (scipy's ``minimize_scalar``,
    deterministic, no random start) finds it to ``xatol`` in u. When every prediction is right
    and separable, the NLL keeps falling as T → 0, and the lower bound is returned.
    """
    z, y = check_logits_labels(logits, labels)
    lo, hi = (float(b) for b in bounds)
    if not (0 < lo < hi and math.isfinite(hi)):
        raise ValueError(f"bounds must satisfy 0 < lo < hi < inf, got {bounds!r}")
    # Subtracting each row's max does not change softmax(z / T) and keeps exp() finite: every
    # row of β z then has max 0, so Σ_k exp(β z_ik) lies in [1, K] and its log needs no further
    # shift (one pass over z per evaluation instead of log_softmax's three).
    z = z - z.max(axis=1, keepdims=True)
    zy = z[np.arange(len(y)), y]

    def nll(u: float) -> float:
        beta = math.exp(-u)
        return float(np.mean(np.log(np.exp(z * beta).sum(axis=1))) - beta * np.mean(zy))

    res = minimize_scalar(
        nll, bounds=(math.log(lo), math.log(hi)), method="bounded", options={"xatol": xatol}
    )
    return float(math.exp(res.x))


# --------------------------------------------------------------------------- report
def _summary(z: np.ndarray, y: np.ndarray, n_bins: int) -> dict[str, Any]:
    bins = reliability_bins(z, y, n_bins)
    _, conf = top1(z)
    return {
        "accuracy": accuracy(z, y),
        "ece": bins.ece,
        "nll": negative_log_likelihood(z, y),
        "brier": brier_score(z, y),
        "auroc": confidence_auroc(z, y),
        "mean_confidence": float(conf.mean()),
        "reliability": bins.to_dict(),
    }


def offline_report(
    logits: Any, labels: Any, temperature: float | None = None, n_bins: int = N_BINS
) -> dict[str, Any]:
    """All offline metrics of logits ``(N, K)`` against labels ``(N,)``, in one JSON-ready dict.

    ``raw`` holds accuracy, ECE, NLL, Brier, the confidence AUROC, the mean confidence and the
    reliability bins of ``z``; when ``temperature`` T (fitted on the validation split with
    :func:`fit_temperature`) is given, ``scaled`` holds the same for ``z / T``, else ``None``.
    """
    z, y = check_logits_labels(logits, labels)
    _check_n_bins(n_bins)
    t = None if temperature is None else _check_temperature(temperature)
    return {
        "n": len(y),
        "n_classes": z.shape[1],
        "n_bins": n_bins,
        "raw": _summary(z, y, n_bins),
        "temperature": t,
        "scaled": None if t is None else _summary(z / t, y, n_bins),
    }


def _as_bins(b: ReliabilityBins | Mapping[str, Any]) -> ReliabilityBins:
    if isinstance(b, ReliabilityBins):
        return b
    try:
        count = np.asarray(b["count"], dtype=np.int64)
        return ReliabilityBins(
            edges=np.asarray(b["edges"], dtype=np.float64),
            count=count,
            confidence=np.array([np.nan if v is None else v for v in b["confidence"]], float),
            accuracy=np.array([np.nan if v is None else v for v in b["accuracy"]], float),
        )
    except (KeyError, TypeError) as exc:
        raise ValueError(
            "panels values must be ReliabilityBins or dicts with edges, count, confidence and "
            f"accuracy (as in offline_report's 'reliability'), got {type(b).__name__}"
        ) from exc


def plot_reliability_diagram(
    path: str | os.PathLike[str],
    panels: Mapping[str, ReliabilityBins | Mapping[str, Any]],
    title: str | None = None,
) -> Path:
    """Write a reliability diagram PNG with one panel per entry of ``panels`` (for example
    ``{"raw": ..., "T = 1.4": ...}``), atomically, and return its path.

    Each panel shows per bin the accuracy (bars) against the diagonal ``acc = conf``, the gap to
    the bin's mean confidence, and the share of predictions per bin; the title gives the ECE.
    """
    if not panels:
        raise ValueError("panels must hold at least one set of bins, got none")
    bins = {name: _as_bins(b) for name, b in panels.items()}
    # The object-oriented API with an Agg canvas: no pyplot global state, no display needed.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.2 * len(bins), 4.4), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(bins), squeeze=False)[0]
    for ax, (name, b) in zip(axes, bins.items(), strict=True):
        width = np.diff(b.edges)
        full = b.count > 0
        left, acc, conf = b.edges[:-1][full], b.accuracy[full], b.confidence[full]
        # Three stacked parts that never overlap, so every colour on the plot is in the legend:
        # accuracy up to min(acc, conf), then the gap to the confidence above it (over-confident
        # bins) or the rest of the accuracy above the confidence (under-confident bins).
        low = np.minimum(acc, conf)
        bars = {"edgecolor": "black", "linewidth": 0.5, "align": "edge"}
        ax.bar(left, low, width=width[full], color="tab:blue", label="accuracy", **bars)
        ax.bar(
            left,
            np.maximum(acc - conf, 0.0),
            bottom=low,
            width=width[full],
            color="tab:green",
            label="accuracy above confidence",
            **bars,
        )
        ax.bar(
            left,
            np.maximum(conf - acc, 0.0),
            bottom=low,
            width=width[full],
            color="tab:red",
            alpha=0.45,
            hatch="//",
            label="confidence above accuracy",
            **bars,
        )
        ax.plot([0, 1], [0, 1], "k--", linewidth=1, label="perfect calibration")
        share = b.count / b.count.sum()
        ax.step(
            b.edges[:-1],
            share,
            where="post",
            color="tab:gray",
            linewidth=1,
            label="share of predictions",
        )
        ax.set(
            xlim=(0, 1),
            ylim=(0, 1),
            xlabel="top-1 confidence",
            ylabel="accuracy",
            title=f"{name}: ECE {b.ece:.4f} (n = {int(b.count.sum())})",
        )
        ax.legend(loc="upper left", fontsize=7, framealpha=0.9)
    if title:
        fig.suptitle(title)
    path = Path(path)
    save_png(fig, path, dpi=110)
    return path
