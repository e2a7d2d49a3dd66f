"""Tests of kalmanbc.evaluation.confidence on synthetic decisions."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.special import softmax

from kalmanbc.calibration import load_calibrator
from kalmanbc.evaluation.confidence import (
    calibrator_rows,
    confidence_report,
    probe_rows,
    state_names,
    summarise_confidence,
    write_confidence_artifacts,
)


def _decisions(seed: int, n_ep: int = 40, steps: int = 30) -> SimpleNamespace:
    """Over-confident at the first 4 steps of each episode (true temperature 4, else 1); a
    logdet_P that falls with the step (as a filter's does); a latent linear in the state."""
    rng = np.random.default_rng(seed)
    t = np.tile(np.arange(steps), n_ep)
    ep = np.repeat(np.arange(n_ep), steps)
    z = rng.normal(size=(len(t), 2)) * 3.0
    p = softmax(z / np.where(t < 4, 4.0, 1.0)[:, None], axis=1)
    y = (rng.random(len(t)) > p[:, 0]).astype(np.int64)
    state = rng.normal(size=(len(t), 4))
    latent = state @ rng.normal(size=(4, 6))
    return SimpleNamespace(
        logits=z.astype(np.float32),
        labels=y,
        episode=ep,
        t=t,
        uncertainty={"logdet_P": -np.minimum(t, 6).astype(np.float64)},
        latent=latent,
        state=state,
    )


@pytest.mark.slow
def test_report_fits_selects_and_scores(tmp_path) -> None:
    val, test = _decisions(0), _decisions(1)
    report, sel = confidence_report(
        val, test, n_positions=8, state_names=state_names("CartPole-v1", 4)
    )
    json.dumps(report)
    assert list(report["calibrators"]) == [
        "raw",
        "temperature",
        "position",
        "uncertainty:logdet_P",
        "isotonic",
    ]
    assert report["calibrator"] == sel.best and sel.best in ("position", "uncertainty:logdet_P")
    test_nll = {k: c["test"]["nll"] for k, c in report["calibrators"].items()}
    assert test_nll[sel.best] < test_nll["temperature"] < test_nll["raw"]
    acc = {c["test"]["accuracy"] for c in report["calibrators"].values()}
    assert len(acc) == 1  # temperatures never change the argmax
    # Down-weighting the over-confident early steps improves the ranking of confidences.
    assert report["selective"][sel.best]["aurc"] < report["selective"]["raw"]["aurc"]
    assert report["probe"]["r2"]["cart velocity"] > 0.999
    paths = write_confidence_artifacts(
        report,
        sel,
        run_dir=tmp_path,
        reliability_png=tmp_path / "rel.png",
        risk_coverage_png=tmp_path / "rc.png",
        title="synthetic",
    )
    assert load_calibrator(paths["calibrator"]) == sel.calibrator
    saved = json.loads((tmp_path / "calibrator.json").read_text())
    assert saved["selection"]["best"] == sel.best
    for k in ("reliability", "risk_coverage"):
        assert Path(paths[k]).read_bytes()[:4] == b"\x89PNG"


def test_no_probe_without_latent_and_a_bad_argument() -> None:
    val, test = _decisions(2), _decisions(3)
    test.latent = None
    report, _ = confidence_report(val, test, n_positions=4)
    assert report["probe"] is None
    with pytest.raises(ValueError, match="test: expected Decisions"):
        confidence_report(val, object(), n_positions=4)


def test_summary_and_markdown_over_trials() -> None:
    reps = [confidence_report(_decisions(2 * k), _decisions(2 * k + 1), 8)[0] for k in range(3)]
    s = summarise_confidence([*reps, None])
    assert s["trials"] == 3 and sum(s["chosen"].values()) == 3
    ece = [r["calibrators"]["temperature"]["test"]["ece"] for r in reps]
    assert s["calibrators"]["temperature"]["ece"]["mean"] == pytest.approx(np.mean(ece))
    assert s["aurc_raw"]["n"] == 3
    # the mean curves, point by point over the trials, raw and the chosen calibrator's
    curves = s["curves"]
    assert len(curves["coverage"]) == len(curves["raw"]) == len(curves["calibrated"]) > 10
    np.testing.assert_allclose(
        curves["raw"], np.mean([r["selective"]["raw"]["risk"] for r in reps], axis=0)
    )
    np.testing.assert_allclose(
        curves["calibrated"],
        np.mean([r["selective"][r["calibrator"]]["risk"] for r in reps], axis=0),
    )
    assert all(o <= r + 1e-12 for o, r in zip(curves["oracle"], curves["raw"], strict=True))
    assert set(s["probe_r2"]) == {"s0", "s1", "s2", "s3"}
    rows = calibrator_rows({"toy": {"dkf": s, "ff": None}}, model_names={"dkf": "DKF"})
    assert len(rows) == 5 and rows[2].startswith("| toy | DKF | position |")  # 5 calibrators
    (probe,) = probe_rows({"toy": {"dkf": s, "ff": None}}, titles={"toy": "Toy"})
    assert probe.startswith("| Toy | dkf | s0 ") and probe.count(";") == 3
    assert summarise_confidence([None]) is None
