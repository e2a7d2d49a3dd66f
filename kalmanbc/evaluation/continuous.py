"""Offline evaluation of a continuous policy (a Box action space): ``kalmanbc evaluate --test``.

The policy's Gaussian head gives, at every step of the test episodes (deployed as trained:
windows or streaming, :func:`~kalmanbc.evaluation.decisions.policy_decisions`), the pre-squash
mean ``mu`` and standard deviation ``σ = exp(clamp(s))`` ``(N, k)``; the report is
:func:`kalmanbc.calibration.continuous.continuous_report` of the squashed Gaussian on the
expert's actions, raw and after the run's continuous calibrator: per-dimension NLL, the coverage
of the central 50/90/95 % intervals, the PIT calibration error, the CRPS and the PIT histogram,
with the mean squared error of each distribution's median beside them (``mse``, per dimension):
raw, ``c + h tanh(mu)``, the action deployed by default; calibrated, the same after a variance
calibrator and the isotonic map's quantile at 1/2 after it (what ``calibrated_median=True``
deploys, :class:`kalmanbc.policies.DeployedPolicy`).

The calibrator is the run's ``calibrator.json`` (written by ``kalmanbc train``); with validation
data given explicitly (``--val``), or for a run without the file, it is chosen afresh on the
validation decisions (:func:`kalmanbc.calibration.continuous.select_continuous_calibrator`,
folds of whole episodes) and written into the run directory.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kalmanbc.calibration.continuous import (
    ContinuousCalibrator,
    continuous_report,
    pit_values,
    plot_coverage,
    plot_pit_diagram,
    save_continuous_calibrator,
    select_continuous_calibrator,
    squash,
)
from kalmanbc.calibration.selection import CALIBRATOR_FILE
from kalmanbc.data import Dataset
from kalmanbc.evaluation.decisions import policy_decisions
from kalmanbc.policies import Policy

__all__ = ["coverage_png_of", "evaluate_offline_continuous", "gaussian_decisions"]


def coverage_png_of(pit_png: str | Path) -> Path:
    """Where the coverage plot goes beside the PIT diagram ``pit_png``: ``NAME_coverage.png``."""
    p = Path(pit_png)
    return p.with_name(f"{p.stem}_coverage{p.suffix or '.png'}")


def gaussian_decisions(
    policy: Policy,
    ds: Dataset,
    episodes: Sequence[int] | np.ndarray | None = None,
    mode: str | None = None,
) -> dict[str, Any]:
    """``mu``, ``sigma``, ``actions`` ``(N, k)``, ``episode`` ``(N,)`` and the bounds ``low``,
    ``high`` ``(k,)`` (float64) of ``policy``'s Gaussian head at every step of ``episodes``."""
    gaussian = policy.gaussian
    if gaussian is None:
        raise ValueError(f"policy: expected a continuous policy, got a discrete {policy.kind}")
    d = policy_decisions(policy, ds, episodes, mode=mode)  # checks ds's action space
    mu, log_std = gaussian.split(torch.from_numpy(d.logits.astype(np.float64)))
    return {
        "mu": mu.numpy(),
        "sigma": log_std.exp().numpy(),
        "actions": d.labels.astype(np.float64),
        "episode": d.episode,
        "low": gaussian.low.numpy(),
        "high": gaussian.high.numpy(),
        "mode": d.mode,
    }


def _median_mse(
    cal: ContinuousCalibrator | None, g: dict[str, Any], scale_keeps_median: bool
) -> list[float]:
    """Per-dimension mean squared error of the distribution's median ``(k,)``."""
    if cal is None or scale_keeps_median:
        median = squash(g["mu"], g["low"], g["high"])
    else:
        median = cal.quantile(g["mu"], g["sigma"], 0.5, g["low"], g["high"])
    return ((median - g["actions"]) ** 2).mean(axis=0).tolist()


def evaluate_offline_continuous(
    policy: Policy,
    test: Dataset,
    val: Dataset | None,
    val_episodes: Sequence[int] | np.ndarray | None = None,
    calibrator: ContinuousCalibrator | None = None,
    run_dir: str | Path | None = None,
    pit_png: str | Path | None = None,
    title: str | None = None,
    mode: str | None = None,
) -> dict[str, Any]:
    """The continuous report of ``policy`` on every step of ``test`` (module docstring), raw and
    after ``calibrator`` (the run's); with ``calibrator`` None it is chosen on the
    ``val_episodes`` of ``val`` and written to ``run_dir/calibrator.json`` when ``run_dir`` is
    given. ``pit_png``: the PIT diagram there and the coverage plot beside it
    (:func:`coverage_png_of`), raw and calibrated."""
    if calibrator is None and val is None:
        raise ValueError("val: expected validation data or a stored calibrator, got neither")
    g = gaussian_decisions(policy, test, mode=mode)
    args = (g["mu"], g["sigma"], g["actions"], g["low"], g["high"])
    validation = None
    source = "the run's calibrator.json"
    if calibrator is None:
        assert val is not None
        v = gaussian_decisions(policy, val, val_episodes, mode=mode)
        selection = select_continuous_calibrator(
            v["mu"], v["sigma"], v["actions"], v["low"], v["high"], episodes=v["episode"]
        )
        calibrator = selection.calibrator
        validation = {"n": len(v["actions"]), "selection": selection.to_dict()}
        source = "chosen on the validation decisions"
        if run_dir is not None:
            path = Path(run_dir) / CALIBRATOR_FILE
            save_continuous_calibrator(path, calibrator, selection)
            # Relative to the run directory, like every path a run records.
            validation["calibrator_json"] = os.path.relpath(path, run_dir)
    report = continuous_report(*args, calibrator=calibrator)
    keeps = calibrator.gaussian_scale() is not None
    report["raw"]["mse"] = _median_mse(None, g, True)
    report["calibrated"]["mse"] = _median_mse(calibrator, g, keeps)
    report["kind"] = "continuous"
    report["mode"] = g["mode"]
    report["calibrator_source"] = source
    report["calibrator_params"] = calibrator.to_dict()
    report["validation"] = validation
    if pit_png is not None:
        raw_pit = pit_values(*args)
        cal_pit = calibrator.pit(*args)
        panels = {"raw": raw_pit, f"calibrated ({calibrator.describe()})": cal_pit}
        report["pit_png"] = str(plot_pit_diagram(pit_png, panels, title=title))
        report["coverage_png"] = str(plot_coverage(coverage_png_of(pit_png), panels, title=title))
    return report
