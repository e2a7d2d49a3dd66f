"""Plots of continuous calibration: the reliability (PIT) diagram and the coverage curve.

:func:`plot_pit_diagram` (the PIT histogram as a density and its empirical CDF against the
uniform) and :func:`plot_coverage` (the central intervals' empirical coverage against their
nominal level), each written as a PNG, atomically. matplotlib is imported on the first call.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from kalmanbc._io import save_png
from kalmanbc.calibration.continuous.distribution import _check_levels, _real
from kalmanbc.calibration.continuous.metrics import (
    INTERVAL_LEVELS,
    PIT_BINS,
    interval_coverage,
    pit_calibration_error,
    pit_histogram,
)
from kalmanbc.core.checks import check_int

__all__ = ["plot_coverage", "plot_pit_diagram"]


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
