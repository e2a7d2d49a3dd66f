"""How far a policy's confidence can be trusted: calibrators, selective prediction, probes.

:func:`confidence_report` takes a policy's decisions on the validation and the test episodes
(:class:`kalmanbc.evaluation.decisions.Decisions`: logits, labels, episode, step t, the filter's
uncertainty, latent and true state) and returns, in one JSON-ready dict:

``calibrators``
    every calibrator of :func:`kalmanbc.calibration.select_calibrator` fitted on the
    validation decisions: its parameters, its validation NLL (in-sample and cross-validated over
    episodes) and its test accuracy, ECE, NLL, Brier, AUROC and reliability bins;
``calibrator``
    the chosen one (lowest validation NLL, one-standard-error rule);
``selective``
    the risk-coverage curve and AURC on the test decisions of every calibrator's confidence
    (``raw`` is the policy's own); :func:`kalmanbc.calibration.selective.risk_coverage`;
``probe``
    for a policy with a latent (DKF, LSTM) on data with the true state: the linear probe from
    the latent to the true state, fitted on half of the test episodes and scored on the other
    half (:func:`kalmanbc.evaluation.probes.fit_linear_probe`), R² per state component.

:func:`write_confidence_artifacts` writes the chosen calibrator to the run directory
(``calibrator.json``, which deployment and evaluation load with
:func:`kalmanbc.calibration.load_calibrator`), the reliability diagram with one panel per
calibrator and the risk-coverage plot.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from kalmanbc.calibration.calibrators import Calibrator, IdentityCalibrator
from kalmanbc.calibration.features import STEP_FEATURE
from kalmanbc.calibration.metrics import N_BINS, offline_report, plot_reliability_diagram
from kalmanbc.calibration.selection import (
    CALIBRATOR_FILE,
    CalibratorSelection,
    save_calibrator,
    select_calibrator,
)
from kalmanbc.calibration.selective import plot_risk_coverage, risk_coverage_of_logits
from kalmanbc.core.rollout import mean_se
from kalmanbc.evaluation.probes import fit_linear_probe

#: Names of the true-state components of the environments the thesis uses (gymnasium order).
STATE_NAMES: dict[str, list[str]] = {
    "CartPole": ["cart position", "cart velocity", "pole angle", "pole angular velocity"],
    "Acrobot": ["cos θ1", "sin θ1", "cos θ2", "sin θ2", "θ1 velocity", "θ2 velocity"],
}

__all__ = [
    "STATE_NAMES",
    "calibrator_rows",
    "chosen_label",
    "confidence_report",
    "decision_features",
    "probe_rows",
    "state_names",
    "stored_calibrator_report",
    "summarise_confidence",
    "write_confidence_artifacts",
]


def state_names(env_id: str | None, dim: int) -> list[str]:
    """Names of the ``dim`` true-state components of ``env_id`` (``s0``, ``s1``, … if unknown)."""
    for prefix, names in STATE_NAMES.items():
        if env_id and env_id.startswith(prefix) and len(names) == dim:
            return list(names)
    return [f"s{j}" for j in range(dim)]


def decision_features(decisions: Any) -> dict[str, np.ndarray]:
    """The calibrators' features of a ``Decisions``: ``{"t": t, **uncertainty}``."""
    return {STEP_FEATURE: np.asarray(decisions.t), **dict(decisions.uncertainty or {})}


def confidence_report(
    val: Any,
    test: Any,
    n_positions: int,
    *,
    state_names: Sequence[str] | None = None,
    n_bins: int = N_BINS,
    seed: int = 0,
) -> tuple[dict[str, Any], CalibratorSelection]:
    """The report of the module docstring, and the calibrator selection (to save).

    ``val``, ``test``: decisions of one policy (``Decisions``); ``n_positions``: L of the position
    calibrator (the policy's context length, or a number of buckets for a streaming policy).
    """
    for name, d in (("val", val), ("test", test)):
        if not all(hasattr(d, a) for a in ("logits", "labels", "episode", "t", "uncertainty")):
            raise ValueError(
                f"{name}: expected Decisions (logits, labels, episode, t, uncertainty), got "
                f"{type(d).__name__}"
            )
    if np.asarray(val.logits).shape[1:] != np.asarray(test.logits).shape[1:]:
        raise ValueError(
            f"test: expected logits (N, {np.asarray(val.logits).shape[1]}) like val, got "
            f"{np.asarray(test.logits).shape}"
        )
    sel = select_calibrator(
        val.logits,
        val.labels,
        decision_features(val),
        n_positions=n_positions,
        episodes=val.episode,
        seed=seed,
    )
    f_test = decision_features(test)
    z, y = np.asarray(test.logits, dtype=np.float64), np.asarray(test.labels)
    calibrators: dict[str, Any] = {}
    selective: dict[str, Any] = {}
    for name, cal in sel.calibrators.items():
        zc = cal(z, f_test)
        calibrators[name] = {
            "label": cal.describe(),
            "params": cal.to_dict(),
            "validation": dict(sel.figures[name]),
            "test": offline_report(zc, y, n_bins=n_bins)["raw"],
        }
        selective[name] = risk_coverage_of_logits(zc, y).to_dict()
    report: dict[str, Any] = {
        "calibrator": sel.best,
        "criterion": sel.criterion,
        "n_folds": sel.n_folds,
        "notes": list(sel.notes),
        "n_positions": int(n_positions),
        "calibrators": calibrators,
        "selective": selective,
        "probe": None,
    }
    latent, state = getattr(test, "latent", None), getattr(test, "state", None)
    if latent is not None and state is not None and len(np.unique(test.episode)) >= 2:
        report["probe"] = fit_linear_probe(
            latent, state, test.episode, names=state_names, seed=seed
        ).to_dict()
    return report, sel


def stored_calibrator_report(
    calibrator: Calibrator, test: Any, n_bins: int = N_BINS
) -> dict[str, Any]:
    """:func:`confidence_report`'s shape for a calibrator read from a file (no validation data
    at hand): ``raw`` and ``stored`` on the test decisions; no selection, no probe."""
    if not isinstance(calibrator, Calibrator):
        raise ValueError(f"calibrator: expected a Calibrator, got {type(calibrator).__name__}")
    z, y = np.asarray(test.logits, dtype=np.float64), np.asarray(test.labels)
    f_test = decision_features(test)
    cals = {"raw": IdentityCalibrator(), "stored": calibrator}
    out: dict[str, Any] = {
        "calibrator": "stored",
        "criterion": None,
        "n_folds": None,
        "notes": ["calibrator read from the run directory's calibrator.json, not refitted"],
        "calibrators": {},
        "selective": {},
        "probe": None,
    }
    for name, cal in cals.items():
        zc = cal(z, f_test)
        out["calibrators"][name] = {
            "label": cal.describe(),
            "params": cal.to_dict(),
            "validation": None,
            "test": offline_report(zc, y, n_bins=n_bins)["raw"],
        }
        out["selective"][name] = risk_coverage_of_logits(zc, y).to_dict()
    return out


def write_confidence_artifacts(
    report: Mapping[str, Any],
    selection: CalibratorSelection | None,
    *,
    run_dir: str | Path | None = None,
    reliability_png: str | Path | None = None,
    risk_coverage_png: str | Path | None = None,
    title: str | None = None,
) -> dict[str, str]:
    """Write what :func:`confidence_report` produced: ``calibrator.json`` into ``run_dir``, the
    reliability diagram (one panel per calibrator) and the risk-coverage plot (one curve per
    calibrator, the raw one dashed). Without a ``selection`` (a stored calibrator) nothing is
    saved. Returns the written paths by kind."""
    out: dict[str, str] = {}
    if run_dir is not None and selection is not None:
        out["calibrator"] = str(
            save_calibrator(Path(run_dir) / CALIBRATOR_FILE, selection.calibrator, selection)
        )
    cals = report["calibrators"]
    if reliability_png is not None:
        panels = {
            f"{name}{' (chosen)' if name == report['calibrator'] else ''}": c["test"]["reliability"]
            for name, c in cals.items()
        }
        out["reliability"] = str(plot_reliability_diagram(reliability_png, panels, title=title))
    if risk_coverage_png is not None:
        out["risk_coverage"] = str(
            plot_risk_coverage(risk_coverage_png, report["selective"], title=title, dashed=["raw"])
        )
    return out


# --------------------------------------------------------------------------- across trials
def summarise_confidence(reports: Sequence[Mapping[str, Any] | None]) -> dict[str, Any] | None:
    """Mean ± SE over trials of the :func:`confidence_report` dicts ``reports`` (one per trial
    of a setting and model; ``None`` entries are skipped): per calibrator its test ECE, NLL and
    Brier and its validation NLL; how often each was chosen; the AURC of the raw and of the
    chosen calibrator's confidence, and their risk-coverage curves (``curves``: the mean risk
    over trials at the shared coverages j / 100, raw, calibrated and the oracle's); the probe's
    R² per state component. ``None`` if no trial has a report."""
    reps = [r for r in reports if r]
    if not reps:
        return None
    names = list(dict.fromkeys(n for r in reps for n in r["calibrators"]))
    per_cal: dict[str, Any] = {}
    for name in names:
        have = [r["calibrators"][name] for r in reps if name in r["calibrators"]]
        per_cal[name] = {
            **{k: mean_se([c["test"][k] for c in have]) for k in ("ece", "nll", "brier")},
            "val_nll": mean_se([c["validation"]["nll"] for c in have]),
            "val_cv_nll": mean_se([c["validation"].get("cv_nll") for c in have]),
            "aurc": mean_se([r["selective"][name]["aurc"] for r in reps if name in r["selective"]]),
        }
    chosen = [r["calibrator"] for r in reps]
    out: dict[str, Any] = {
        "trials": len(reps),
        "calibrators": per_cal,
        "chosen": {n: chosen.count(n) for n in names if chosen.count(n)},
        "chosen_ece": mean_se([r["calibrators"][r["calibrator"]]["test"]["ece"] for r in reps]),
        "chosen_nll": mean_se([r["calibrators"][r["calibrator"]]["test"]["nll"] for r in reps]),
        "aurc_raw": mean_se([r["selective"]["raw"]["aurc"] for r in reps]),
        "aurc_calibrated": mean_se([r["selective"][r["calibrator"]]["aurc"] for r in reps]),
        "curves": _mean_curves(reps),
        "probe_r2": None,
    }
    probes = [r["probe"] for r in reps if r.get("probe")]
    if probes:
        comps = list(dict.fromkeys(c for p in probes for c in p["r2"]))
        out["probe_r2"] = {c: mean_se([p["r2"].get(c) for p in probes]) for c in comps}
    return out


def chosen_label(chosen: Mapping[str, int]) -> str:
    """The calibrator a model deploys, from :func:`summarise_confidence`'s ``chosen`` counts (a
    name: trials that chose it): the name where every trial chose the same, else each name with
    its count, most chosen first (``"position 9, temperature 1"``): trials of one model may
    deploy different calibrators."""
    if not chosen:
        raise ValueError("chosen: expected at least one calibrator's count, got none")
    if len(chosen) == 1:
        return next(iter(chosen))
    ranked = sorted(chosen.items(), key=lambda kv: (-kv[1], kv[0]))
    return ", ".join(f"{name} {count}" for name, count in ranked)


def _mean_curves(reps: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
    """The risk-coverage curves of the raw and the chosen calibrator's confidence, averaged over
    the trials ``reps`` point by point (every report samples the same coverages); ``None`` for
    reports written without curves."""
    raw = [r["selective"]["raw"] for r in reps]
    cal = [r["selective"][r["calibrator"]] for r in reps]
    if not all("risk" in c for c in raw + cal):
        return None
    coverage = raw[0]["coverage"]
    if any(not np.allclose(c["coverage"], coverage) for c in raw + cal):
        raise ValueError("the trials' risk-coverage curves sample different coverages")

    def mean(curves: list[Mapping[str, Any]], key: str) -> list[float]:
        return np.mean([c[key] for c in curves], axis=0).tolist()

    return {
        "coverage": list(coverage),
        "raw": mean(raw, "risk"),
        "calibrated": mean(cal, "risk"),
        "oracle": mean(raw, "oracle_risk"),
    }


def _ms(x: Mapping[str, Any] | None, digits: int = 4) -> str:
    if not x or x.get("mean") is None:
        return "-"
    se = x.get("se")
    return f"{x['mean']:.{digits}f}" + ("" if se is None else f" ± {se:.{digits}f}")


def calibrator_rows(
    summaries: Mapping[str, Mapping[str, Mapping[str, Any] | None]],
    titles: Mapping[str, str] | None = None,
    model_names: Mapping[str, str] | None = None,
) -> list[str]:
    """Markdown table rows ``| setting | model | calibrator | ECE | NLL | validation NLL (CV) |
    chosen | AURC |`` of :func:`summarise_confidence` results ``summaries[setting][model]``."""
    titles, model_names = titles or {}, model_names or {}
    rows = []
    for setting, models in summaries.items():
        for model, s in models.items():
            if not s:
                continue
            for name, c in s["calibrators"].items():
                rows.append(
                    f"| {titles.get(setting, setting)} | {model_names.get(model, model)} | "
                    f"{name} | {_ms(c['ece'])} | {_ms(c['nll'])} | {_ms(c['val_cv_nll'])} | "
                    f"{s['chosen'].get(name, 0)}/{s['trials']} | {_ms(c['aurc'])} |"
                )
    return rows


def probe_rows(
    summaries: Mapping[str, Mapping[str, Mapping[str, Any] | None]],
    titles: Mapping[str, str] | None = None,
    model_names: Mapping[str, str] | None = None,
) -> list[str]:
    """Markdown table rows ``| setting | model | R² per true-state component |``."""
    titles, model_names = titles or {}, model_names or {}
    rows = []
    for setting, models in summaries.items():
        for model, s in models.items():
            if s and s.get("probe_r2"):
                cells = "; ".join(f"{c} {_ms(v, 3)}" for c, v in s["probe_r2"].items())
                rows.append(
                    f"| {titles.get(setting, setting)} | {model_names.get(model, model)} | "
                    f"{cells} |"
                )
    return rows
